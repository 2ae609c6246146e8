//! A direct convolution kernel for x86-64 with AVX2 and FMA, chosen at run
//! time (`is_x86_feature_detected!`); other CPUs use the im2col + GEMM path.
//!
//! No im2col matrix: the input is copied into a zero-padded buffer in
//! groups of 8 channels (each pixel's 8 channels adjacent; per band of
//! output rows the input rows the band reads, where those fit L2 and
//! overlap little, else the whole image at once), and a
//! register-blocked microkernel computes 6 output pixels of one row times
//! 16 output channels (12 ymm accumulators) by broadcasting one input
//! value per pixel and multiplying it with two vectors of packed weights,
//! for every input channel and kernel tap; the values one group and tap
//! broadcast are 6 consecutive pixels' 48 values. The weights are packed
//! once per call as `[channel block][group][kh][kw][channel][16]` (zero
//! past `c_out`), which is c_out·c_in·kh·kw values, about 1/(2·pixels) of
//! the call's arithmetic. Work is split over bands (a job blocks its rows,
//! then runs every channel block over them) or, for the whole image, over
//! (channel block, output row) pairs; a job's sums (pixel, 16 channels) go
//! to the NCHW output by 8x8 transposes in registers, 8 pixels of 8
//! channels per store (the scalar scatter into 16 planes cost up to a
//! quarter of a 64-channel 3x3's time).
//!
//! Machines with AVX-512 run this AVX2 kernel too (a 16-lane variant is
//! the next step where such a machine is at hand to measure it).

use rayon::prelude::*;

use super::Geometry;

/// Output channels per block: two 8-lane vectors.
pub(super) const CO_BLOCK: usize = 16;
/// Output pixels per microkernel call.
const PX: usize = 6;

/// Whether the direct kernel runs on this CPU.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the direct kernel suits `g` (and the CPU has it): enough output
/// channels to fill the blocks, and any stride or dilation.
pub(super) fn suits(g: &Geometry) -> bool {
    g.c_out >= 8 && available()
}

/// Packed weights whose first value sits on a 64-byte boundary, so each
/// `CO_BLOCK` group of 16 values is one cache line: the microkernel loads
/// it as two 8-lane vectors, and with the allocator's 16-byte alignment one
/// of the two could straddle two lines (a split load takes a second load
/// slot). No speed difference measured on AMD EPYC; it rules the split out.
pub(super) struct Packed {
    buf: Pooled,
    offset: usize,
}

impl std::ops::Deref for Packed {
    type Target = [f32];

    fn deref(&self) -> &[f32] {
        &self.buf[self.offset..]
    }
}

/// `weight` (c_out, c_in, kh, kw) as `[block][channel group][kh][kw][channel
/// of the group][CO_BLOCK]`, the order the microkernel reads them (groups of
/// [`CB`] input channels, the last one possibly shorter), blocks in parallel
/// (training packs every convolution's weights on every call, forward and
/// backward).
pub(super) fn pack_weights(weight: &[f32], g: &Geometry) -> Packed {
    let blocks = g.c_out.div_ceil(CO_BLOCK);
    let taps = g.kh * g.kw;
    let per_block = g.c_in * taps * CO_BLOCK;
    // 15 values of room to start on a 64-byte boundary; this thread's
    // reused buffer (a fresh allocation per call fragments the heap).
    let mut buf = take_buffer(blocks * per_block + 15);
    let offset = buf.as_ptr().align_offset(64).min(15);
    buf[offset..offset + blocks * per_block]
        .par_chunks_mut(per_block.max(1))
        .enumerate()
        .for_each(|(blk, dst)| {
            dst.fill(0.0);
            let lanes = CO_BLOCK.min(g.c_out - blk * CO_BLOCK);
            for lane in 0..lanes {
                let src = &weight[(blk * CO_BLOCK + lane) * g.c_in * taps..][..g.c_in * taps];
                for ci in 0..g.c_in {
                    let (group, c) = (ci / CB * CB, ci % CB);
                    let n = CB.min(g.c_in - group);
                    for t in 0..taps {
                        dst[((group * taps + t * n) + c) * CO_BLOCK + lane] = src[ci * taps + t];
                    }
                }
            }
        });
    Packed { buf, offset }
}

/// Input channels per group of the blocked padded input: one pixel's 8
/// channels are adjacent, so the values a microkernel call broadcasts for
/// one group and tap are 6 consecutive pixels' 48 values (3 cache lines)
/// instead of 48 values of 48 rows.
const CB: usize = 8;

/// The padded input of one image in groups of [`CB`] channels: (hp, group,
/// wp, lanes) with `lanes` = min(CB, c_in) (an input of fewer channels, such
/// as an image's 3, is stored without empty lanes), the lanes of a short
/// last group past `c_in` unspecified (never read), with slack after it so
/// a microkernel call past the end of a row reads inside the buffer. Holds
/// the padded rows from `y0` on (all of them, or a band of them).
struct Blocked {
    data: Pooled,
    wp: usize,
    groups: usize,
    lanes: usize,
    y0: usize,
}

/// Values per padded row of a [`Blocked`] input for `g` (all groups).
fn blocked_row_len(g: &Geometry) -> usize {
    g.c_in.div_ceil(CB) * (g.width + 2 * g.pad[1]) * CB.min(g.c_in)
}

/// `x` (c_in, height, width) as a [`Blocked`] padded input for `g`, every
/// row, rows in parallel.
fn pad_blocked(x: &[f32], g: &Geometry) -> Blocked {
    let hp = g.height + 2 * g.pad[0];
    let mut padded = blocked_buffer(g, 0..hp);
    let row = blocked_row_len(g);
    padded.data[..hp * row]
        .par_chunks_mut(row)
        .enumerate()
        .for_each(|(y, dst)| fill_blocked_row(x, g, y, dst));
    padded
}

/// Padded rows `rows` of `x` as a [`Blocked`] input, on this thread.
fn pad_blocked_rows(x: &[f32], g: &Geometry, rows: std::ops::Range<usize>) -> Blocked {
    let mut padded = blocked_buffer(g, rows.clone());
    let row = blocked_row_len(g);
    for (y, dst) in rows.zip(padded.data.chunks_exact_mut(row)) {
        fill_blocked_row(x, g, y, dst);
    }
    padded
}

/// An unfilled [`Blocked`] buffer for padded rows `rows`, with its slack
/// zeroed.
fn blocked_buffer(g: &Geometry, rows: std::ops::Range<usize>) -> Blocked {
    let lanes = CB.min(g.c_in);
    let slack = (PX * g.stride[1] + (g.kw - 1) * g.dilation[1] + 1) * lanes;
    let len = rows.len() * blocked_row_len(g);
    let mut data = take_buffer(len + slack);
    data[len..].fill(0.0);
    Blocked {
        data,
        wp: g.width + 2 * g.pad[1],
        groups: g.c_in.div_ceil(CB),
        lanes,
        y0: rows.start,
    }
}

/// Padded row `y` of `x` (all groups) into `dst`: zeros in the border,
/// the image's channels interleaved in groups of [`CB`] inside. Every value
/// is written (the buffers are reused).
fn fill_blocked_row(x: &[f32], g: &Geometry, y: usize, dst: &mut [f32]) {
    let (top, left) = (g.pad[0], g.pad[1]);
    if y < top || y >= top + g.height {
        dst.fill(0.0);
        return;
    }
    let y = y - top;
    let lanes = CB.min(g.c_in);
    let wp = g.width + 2 * left;
    let plane = g.height * g.width;
    for (group, dst) in dst.chunks_exact_mut(wp * lanes).enumerate() {
        let c0 = group * CB;
        let n = CB.min(g.c_in - c0);
        dst[..left * lanes].fill(0.0);
        dst[(left + g.width) * lanes..].fill(0.0);
        let body = &mut dst[left * lanes..(left + g.width) * lanes];
        let rows = |c: usize| &x[(c0 + c) * plane + y * g.width..][..g.width];
        if n == CB && available() {
            let rows: [&[f32]; CB] = std::array::from_fn(rows);
            // SAFETY: `available` checked AVX2; `body` holds width
            // pixels of CB values.
            unsafe { interleave8_avx2(rows, body) };
            continue;
        }
        match n {
            1 => interleave_short::<1>(std::array::from_fn(rows), body, lanes),
            2 => interleave_short::<2>(std::array::from_fn(rows), body, lanes),
            3 => interleave_short::<3>(std::array::from_fn(rows), body, lanes),
            4 => interleave_short::<4>(std::array::from_fn(rows), body, lanes),
            5 => interleave_short::<5>(std::array::from_fn(rows), body, lanes),
            6 => interleave_short::<6>(std::array::from_fn(rows), body, lanes),
            7 => interleave_short::<7>(std::array::from_fn(rows), body, lanes),
            _ => interleave_short::<8>(std::array::from_fn(rows), body, lanes),
        }
    }
}

/// `dst[stride·x + c] = rows[c][x]` for the N channels of a group (an
/// image's 3, or a short last group), pixel by pixel: the channel loop
/// unrolled (a loop per channel over strided stores was a tenth of the
/// first layer's time).
fn interleave_short<const N: usize>(rows: [&[f32]; N], dst: &mut [f32], stride: usize) {
    for (x, px) in dst.chunks_exact_mut(stride).enumerate() {
        for c in 0..N {
            px[c] = rows[c][x];
        }
    }
}

/// The padded input of one image, row by row with the channels of a row
/// together: (hp, c_in, wp), so the rows one output row reads are a few
/// contiguous regions (not c_in·kh pages apart), with `slack` values after
/// it so a microkernel call past the end of a row reads inside the buffer.
pub(super) struct Padded {
    pub(super) data: Pooled,
    pub(super) wp: usize,
}

/// The padded input of one image with `slack` values after it.
pub(super) fn pad_with_slack(x: &[f32], g: &Geometry, slack: usize) -> Padded {
    let (hp, wp) = (g.height + 2 * g.pad[0], g.width + 2 * g.pad[1]);
    let mut data = take_buffer(g.c_in * hp * wp + slack);
    let plane = g.height * g.width;
    let (top, left) = (g.pad[0], g.pad[1]);
    let row_group = g.c_in * wp;
    // Only the border is zeroed: the buffer is reused. Rows in parallel:
    // a large input's copy is several milliseconds on one core.
    let (head, body) = data.split_at_mut(top * row_group);
    head.fill(0.0);
    let (body, tail) = body.split_at_mut(g.height * row_group);
    tail.fill(0.0);
    body.par_chunks_mut(row_group)
        .enumerate()
        .for_each(|(y, group)| {
            for (c, row) in group.chunks_exact_mut(wp).enumerate() {
                row[..left].fill(0.0);
                row[left..left + g.width].copy_from_slice(&x[c * plane + y * g.width..][..g.width]);
                row[left + g.width..].fill(0.0);
            }
        });
    Padded { data, wp }
}

thread_local! {
    /// Buffers this thread used before (padded inputs, packed weights, the
    /// backward's transposed gradients and im2col matrices), for the next
    /// call: a fresh buffer per call costs page faults on every
    /// convolution, and fresh multi-megabyte buffers of varying sizes grow
    /// glibc's heap by fragmentation over a long run.
    static BUFFERS: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Buffers kept per thread (a call holds up to three: packed weights, a
/// padded input and a transposed gradient or im2col matrix).
const KEPT_BUFFERS: usize = 3;

/// A buffer of this thread's pool ([`take_buffer`]); dropping it gives it
/// back to the pool of the thread that drops it.
pub(super) struct Pooled(Vec<f32>);

impl std::ops::Deref for Pooled {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.0
    }
}

impl std::ops::DerefMut for Pooled {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.0
    }
}

impl Drop for Pooled {
    fn drop(&mut self) {
        give_buffer(std::mem::take(&mut self.0));
    }
}

/// A buffer of `len` values (contents unspecified): the smallest of this
/// thread's kept buffers that holds `len`, else a new one.
pub(super) fn take_buffer(len: usize) -> Pooled {
    let reused = BUFFERS.with(|b| {
        let mut b = b.borrow_mut();
        let i = (0..b.len())
            .filter(|&i| b[i].capacity() >= len)
            .min_by_key(|&i| b[i].capacity())?;
        Some(b.swap_remove(i))
    });
    let mut v = reused.unwrap_or_default();
    v.resize(len, 0.0);
    Pooled(v)
}

fn give_buffer(v: Vec<f32>) {
    if v.capacity() == 0 {
        return;
    }
    BUFFERS.with(|b| {
        let mut b = b.borrow_mut();
        b.push(v);
        if b.len() > KEPT_BUFFERS {
            // Keep the largest: they serve every smaller request.
            b.sort_by_key(|v| std::cmp::Reverse(v.capacity()));
            b.truncate(KEPT_BUFFERS);
        }
    });
}

/// The 8x8 transpose of `r` (`out[j][i] = r[i][j]`) in registers.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn transpose8_avx2(r: [std::arch::x86_64::__m256; 8]) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(s0, s4),
        _mm256_permute2f128_ps::<0x20>(s1, s5),
        _mm256_permute2f128_ps::<0x20>(s2, s6),
        _mm256_permute2f128_ps::<0x20>(s3, s7),
        _mm256_permute2f128_ps::<0x31>(s0, s4),
        _mm256_permute2f128_ps::<0x31>(s1, s5),
        _mm256_permute2f128_ps::<0x31>(s2, s6),
        _mm256_permute2f128_ps::<0x31>(s3, s7),
    ]
}

/// `dst[8·x + c] = rows[c][x]`: 8 channel rows of one image row as its
/// pixels' 8 channels, 8 pixels at a time by an 8x8 transpose in registers
/// (the scalar loop's strided stores cost more than the convolution's
/// arithmetic on the small inputs of training).
///
/// # Safety
/// The CPU has AVX2; every row holds `dst.len() / 8` values.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn interleave8_avx2(rows: [&[f32]; CB], dst: &mut [f32]) {
    use std::arch::x86_64::*;
    let width = dst.len() / CB;
    let full = width / 8 * 8;
    // SAFETY: loads read 8 values at x < full <= width of each row; stores
    // write 8 pixels' 8 values at x + 8 <= width pixels of `dst`.
    unsafe {
        for x in (0..full).step_by(8) {
            let r: [__m256; 8] = std::array::from_fn(|c| _mm256_loadu_ps(rows[c].as_ptr().add(x)));
            let out = dst.as_mut_ptr().add(x * CB);
            let pixels = transpose8_avx2(r);
            for (k, v) in pixels.into_iter().enumerate() {
                _mm256_storeu_ps(out.add(k * CB), v);
            }
        }
    }
    for x in full..width {
        for (c, row) in rows.iter().enumerate() {
            dst[x * CB + c] = row[x];
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn interleave8_avx2(_rows: [&[f32]; CB], _dst: &mut [f32]) {
    unreachable!("AVX2 is checked before")
}

/// dX of the convolution `g` for output gradient `dy`, when `g` has stride
/// 1 and the direct kernel suits the transposed convolution: dY padded by
/// `dilation·(k - 1) - pad` and convolved with the weights flipped in space
/// and transposed in channels gives dX exactly. `None` otherwise (the
/// caller uses im2col + GEMM).
pub(super) fn input_gradient(weight: &[f32], dy: &[f32], g: &Geometry) -> Option<Vec<f32>> {
    let reach = |k: usize, d: usize, p: usize| (d * (k - 1)).checked_sub(p);
    let t = Geometry {
        batch: g.batch,
        c_in: g.c_out,
        height: g.out_h,
        width: g.out_w,
        c_out: g.c_in,
        kh: g.kh,
        kw: g.kw,
        stride: [1, 1],
        dilation: g.dilation,
        pad: [
            reach(g.kh, g.dilation[0], g.pad[0])?,
            reach(g.kw, g.dilation[1], g.pad[1])?,
        ],
        out_h: g.height,
        out_w: g.width,
    };
    if g.stride != [1, 1] || !suits(&t) {
        return None;
    }
    let taps = g.kh * g.kw;
    let mut flipped = vec![0.0f32; weight.len()];
    for co in 0..g.c_out {
        for ci in 0..g.c_in {
            for t_ in 0..taps {
                flipped[(ci * g.c_out + co) * taps + (taps - 1 - t_)] =
                    weight[(co * g.c_in + ci) * taps + t_];
            }
        }
    }
    // The forward dispatch: Winograd, pointwise or (as `suits` holds) direct.
    Some(super::conv_on_host(
        dy,
        &flipped,
        None,
        &t,
        super::ConvPath::Auto,
    ))
}

/// Rows of the implicit im2col matrix (input channel and tap) per weight
/// gradient microkernel call.
const ITEMS: usize = 6;

/// dW of the convolution `g` (c_out, c_in, kh, kw) for output gradient
/// `dy`, summed over the batch, without an im2col matrix: for 6 (channel,
/// tap) pairs and 16 output channels at a time, Σ over the output pixels
/// of dY (16 channels of a pixel adjacent, transposed once per image) times
/// the input value under the pixel at that tap (the blocked padded input).
/// `None` where the CPU lacks AVX2 and FMA (the caller uses im2col + GEMM).
pub(super) fn weight_gradient(x: &[f32], dy: &[f32], g: &Geometry) -> Option<Vec<f32>> {
    if !available() {
        return None;
    }
    let taps = g.kh * g.kw;
    let k = g.c_in * taps;
    let pixels = g.out_h * g.out_w;
    let blocks = g.c_out.div_ceil(CO_BLOCK);
    let chunks = k.div_ceil(ITEMS);
    let in_image = g.c_in * g.height * g.width;
    let mut dw = vec![0.0f32; g.c_out * k];
    let dw_addr = dw.as_mut_ptr() as usize;
    for b in 0..g.batch {
        let padded = pad_blocked(&x[b * in_image..][..in_image], g);
        let dyb = &dy[b * g.c_out * pixels..][..g.c_out * pixels];
        // dY as (block, pixel, 16 channels), zero past c_out.
        let mut dyt = take_buffer(blocks * pixels * CO_BLOCK);
        dyt.par_chunks_mut(pixels * CO_BLOCK)
            .enumerate()
            .for_each(|(blk, dst)| {
                let lanes = CO_BLOCK.min(g.c_out - blk * CO_BLOCK);
                if lanes < CO_BLOCK {
                    dst.fill(0.0);
                }
                for lane in 0..lanes {
                    let src = &dyb[(blk * CO_BLOCK + lane) * pixels..][..pixels];
                    for (px, &v) in dst.chunks_exact_mut(CO_BLOCK).zip(src) {
                        px[lane] = v;
                    }
                }
            });
        // Where item (channel, tap) reads, relative to an output pixel's
        // corner of the padded input.
        let (wp, groups, lanes) = (padded.wp, padded.groups, padded.lanes);
        let offset = |item: usize| {
            let (ci, t) = (item / taps, item % taps);
            let (i, j) = (t / g.kw, t % g.kw);
            ((i * g.dilation[0] * groups + ci / CB) * wp + j * g.dilation[1]) * lanes + ci % CB
        };
        // Chunks of one block in a row: the block's dY stays in L2 and
        // consecutive chunks read the same channels.
        (0..blocks * chunks).into_par_iter().for_each(|job| {
            let (blk, chunk) = (job / chunks, job % chunks);
            let items = chunk * ITEMS..(chunk * ITEMS + ITEMS).min(k);
            // A short last chunk repeats its first item (result unused).
            let offsets: [usize; ITEMS] = std::array::from_fn(|n| {
                offset(if items.start + n < items.end {
                    items.start + n
                } else {
                    items.start
                })
            });
            let mut sums = [[0.0f32; CO_BLOCK]; ITEMS];
            let dyt = &dyt[blk * pixels * CO_BLOCK..][..pixels * CO_BLOCK];
            // SAFETY: `available` checked AVX2 and FMA; every offset plus
            // the last pixel's corner is inside the padded buffer.
            unsafe { weight_kernel_avx2(&padded, dyt, &offsets, g, &mut sums) };
            let dw = dw_addr as *mut f32;
            for lane in 0..CO_BLOCK.min(g.c_out - blk * CO_BLOCK) {
                for (n, item) in items.clone().enumerate() {
                    // SAFETY: row blk·16 + lane < c_out, column item < k;
                    // each job owns its (block, chunk) of dW.
                    unsafe { *dw.add((blk * CO_BLOCK + lane) * k + item) += sums[n][lane] };
                }
            }
        });
    }
    Some(dw)
}

/// `sums[n][lane]` = Σ over output pixels of `dyt[pixel][lane]` times the
/// padded input at `offsets[n]` from the pixel's corner.
///
/// # Safety
/// The CPU has AVX2 and FMA; `dyt` holds `out_h·out_w` pixels of 16 values;
/// every offset is inside the padded buffer from every pixel's corner.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weight_kernel_avx2(
    x: &Blocked,
    dyt: &[f32],
    offsets: &[usize; ITEMS],
    g: &Geometry,
    sums: &mut [[f32; CO_BLOCK]; ITEMS],
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees the features and the bounds.
    unsafe {
        let base = x.data.as_ptr();
        let at: [*const f32; ITEMS] = std::array::from_fn(|n| base.add(offsets[n]));
        let row_step = g.stride[0] * x.groups * x.wp * x.lanes;
        let sx = g.stride[1] * x.lanes;
        let mut d = dyt.as_ptr();
        let mut acc = [[_mm256_setzero_ps(); 2]; ITEMS];
        for oy in 0..g.out_h {
            let mut p = oy * row_step;
            for _ in 0..g.out_w {
                let w0 = _mm256_loadu_ps(d);
                let w1 = _mm256_loadu_ps(d.add(8));
                d = d.add(CO_BLOCK);
                for (a, &src) in acc.iter_mut().zip(&at) {
                    let v = _mm256_broadcast_ss(&*src.add(p));
                    a[0] = _mm256_fmadd_ps(v, w0, a[0]);
                    a[1] = _mm256_fmadd_ps(v, w1, a[1]);
                }
                p += sx;
            }
        }
        for (s, a) in sums.iter_mut().zip(acc) {
            _mm256_storeu_ps(s.as_mut_ptr(), a[0]);
            _mm256_storeu_ps(s.as_mut_ptr().add(8), a[1]);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn weight_kernel_avx2(
    _x: &Blocked,
    _dyt: &[f32],
    _offsets: &[usize; ITEMS],
    _g: &Geometry,
    _sums: &mut [[f32; CO_BLOCK]; ITEMS],
) {
    unreachable!("the direct kernel is chosen only on x86-64 with AVX2")
}

thread_local! {
    /// One output row's sums (pixel block, pixel, lane) of
    /// [`conv2d_direct`], reused from job to job: a fresh zeroed row per
    /// job wrote as many values as the whole output.
    static ROW: std::cell::RefCell<Vec<[[f32; CO_BLOCK]; PX]>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Input channels per pass over an output row (4 groups): their weights
/// (c·kh·kw·16 values, 18 KiB for 3x3) stay in L1 while the row's pixel
/// blocks use them.
const CI_CHUNK: usize = 32;

/// The convolution of NCHW `input` with weights packed by
/// [`pack_weights`]; the caller checked [`suits`].
pub(super) fn conv2d_direct(
    input: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    let out_plane = g.out_h * g.out_w;
    let len = g.batch * g.c_out * out_plane;
    // Not zeroed: every value is written exactly once below (each job
    // writes its blocks' channels of its output rows, every column).
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let blocks = g.c_out.div_ceil(CO_BLOCK);
    let in_image = g.c_in * g.height * g.width;
    let image = |b: usize| &input[b * in_image..][..in_image];
    // Image b's planes (inside the capacity).
    let base = out.as_mut_ptr() as usize;
    let planes = |b: usize| base + b * g.c_out * out_plane * std::mem::size_of::<f32>();
    match band_rows(g) {
        // Bands of output rows: a job blocks the input rows its band reads
        // into a buffer that stays in L2, then runs every channel block on
        // it (the whole image blocked first went out to memory and came
        // back once per block: a tenth of a stride-2 3x3's time).
        Some(band) => {
            let bands = g.out_h.div_ceil(band);
            (0..g.batch * bands).into_par_iter().for_each(|job| {
                let (b, k) = (job / bands, job % bands);
                let rows = k * band..((k + 1) * band).min(g.out_h);
                let y0 = rows.start * g.stride[0];
                let y1 = (rows.end - 1) * g.stride[0] + (g.kh - 1) * g.dilation[0] + 1;
                let padded = pad_blocked_rows(image(b), g, y0..y1);
                for blk in 0..blocks {
                    for oy in rows.clone() {
                        output_row(&padded, packed, bias, g, blk, oy, planes(b));
                    }
                }
            });
        }
        None => {
            for b in 0..g.batch {
                let padded = pad_blocked(image(b), g);
                let dst = planes(b);
                // The blocks of one output row in a row: they read the same
                // input rows, which stay in L2 from one block to the next.
                (0..blocks * g.out_h).into_par_iter().for_each(|job| {
                    let (blk, oy) = (job % blocks, job / blocks);
                    output_row(&padded, packed, bias, g, blk, oy, dst);
                });
            }
        }
    }
    // SAFETY: the jobs wrote all `len` values (every image, channel block,
    // channel of the block, output row and column), and f32 has no invalid
    // bit patterns.
    unsafe { out.set_len(len) };
    out
}

/// Bytes of blocked input rows a band of [`conv2d_direct`] holds at most:
/// with the weights of a block, well inside a 512 KiB L2.
const BAND_BYTES: usize = 384 << 10;

/// Output rows per band where banding suits `g`: as many as fit
/// [`BAND_BYTES`] of input rows, at most a quarter of the image (work for
/// both threads), and `None` where the bands' overlapping input rows would
/// block more than 1.25 times the input (large rows, stride 1).
pub(super) fn band_rows(g: &Geometry) -> Option<usize> {
    let row = blocked_row_len(g) * std::mem::size_of::<f32>();
    let span = (g.kh - 1) * g.dilation[0] + 1;
    let s = g.stride[0];
    let fit = BAND_BYTES / row.max(1);
    if fit < span {
        return None;
    }
    let band = ((fit - span) / s + 1).min(g.out_h.div_ceil(4)).max(1);
    let read = (band - 1) * s + span;
    (read * 4 <= band * s * 5).then_some(band)
}

/// Output row `oy` of channel block `blk` into the planes of one image
/// at address `planes`, from `padded` (which holds the rows it reads).
fn output_row(
    padded: &Blocked,
    packed: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    blk: usize,
    oy: usize,
    planes: usize,
) {
    let taps = g.kh * g.kw;
    let out_plane = g.out_h * g.out_w;
    let row_blocks = g.out_w.div_ceil(PX);
    let weights = &packed[blk * g.c_in * taps * CO_BLOCK..][..g.c_in * taps * CO_BLOCK];
    let lanes = CO_BLOCK.min(g.c_out - blk * CO_BLOCK);
    ROW.with_borrow_mut(|row| {
        // The row's sums: pixel block, pixel, lane (this thread's buffer;
        // the first channel chunk overwrites it).
        if row.len() < row_blocks {
            row.resize(row_blocks, [[0.0; CO_BLOCK]; PX]);
        }
        let row = &mut row[..row_blocks];
        for ci0 in (0..g.c_in).step_by(CI_CHUNK) {
            let ci1 = (ci0 + CI_CHUNK).min(g.c_in);
            let w = &weights[ci0 * taps * CO_BLOCK..ci1 * taps * CO_BLOCK];
            for (rb, tile) in row.iter_mut().enumerate() {
                let (cis, fresh, ox) = (ci0..ci1, ci0 == 0, rb * PX);
                // SAFETY: `suits` checked AVX2 and FMA; the kernel reads
                // `PX` pixels of each padded row from this block's first,
                // inside the buffer thanks to its slack, of rows `padded`
                // holds; the channel count is the one dispatched on.
                unsafe {
                    match (g.c_in % CB, g.c_in) {
                        (0, _) => kernel_avx2::<CB>(padded, w, g, cis, oy, ox, tile, fresh),
                        (_, 3) => kernel_avx2::<3>(padded, w, g, cis, oy, ox, tile, fresh),
                        _ => kernel_avx2::<0>(padded, w, g, cis, oy, ox, tile, fresh),
                    }
                };
            }
        }
        let dst = planes as *mut f32;
        // Full runs of 8 pixels by 8x8 transposes, the rest below.
        let done = if available() {
            let sums = row.as_flattened().as_flattened();
            let co0 = blk * CO_BLOCK;
            // SAFETY: AVX2 checked; channels co0 .. co0 + lanes < c_out,
            // row oy, columns < out_w / 8 · 8 of this image's planes, this
            // job's own (block, row).
            unsafe {
                store_transposed_avx2(
                    sums,
                    lanes,
                    bias.map(|b| &b[co0..co0 + lanes]),
                    dst.add(co0 * out_plane + oy * g.out_w),
                    out_plane,
                    g.out_w,
                )
            }
        } else {
            0
        };
        for lane in 0..lanes {
            let co = blk * CO_BLOCK + lane;
            let add = bias.map_or(0.0, |b| b[co]);
            let sums = row.as_flattened();
            for (x, px) in sums.iter().enumerate().take(g.out_w).skip(done) {
                // SAFETY: channel `co` < c_out, row oy, column x < out_w of
                // this image's planes; each job owns its (block, row), so
                // writes are disjoint.
                unsafe { *dst.add(co * out_plane + oy * g.out_w + x) = px[lane] + add };
            }
        }
    });
}

/// Writes `sums` (pixel, 16 lanes) of one output row as channel rows:
/// `dst[lane·plane + x] = sums[16·x + lane] + bias[lane]` for the first
/// `lanes` lanes and x below `width / 8 · 8`, 8 pixels by 8 channels at a
/// time; returns how many pixels it wrote.
///
/// # Safety
/// The CPU has AVX2; `dst` is valid for those writes; `sums` holds at
/// least `width` pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn store_transposed_avx2(
    sums: &[f32],
    lanes: usize,
    bias: Option<&[f32]>,
    dst: *mut f32,
    plane: usize,
    width: usize,
) -> usize {
    use std::arch::x86_64::*;
    let full = width / 8 * 8;
    // SAFETY: the caller guarantees AVX2 and the bounds.
    unsafe {
        for half in 0..lanes.div_ceil(8) {
            let n = 8.min(lanes - half * 8);
            let add: [__m256; 8] = std::array::from_fn(|c| {
                _mm256_set1_ps(bias.map_or(0.0, |b| b.get(half * 8 + c).copied().unwrap_or(0.0)))
            });
            for x in (0..full).step_by(8) {
                let r: [__m256; 8] = std::array::from_fn(|k| {
                    _mm256_loadu_ps(sums.as_ptr().add((x + k) * CO_BLOCK + half * 8))
                });
                let channels = transpose8_avx2(r);
                for c in 0..n {
                    let v = _mm256_add_ps(channels[c], add[c]);
                    _mm256_storeu_ps(dst.add((half * 8 + c) * plane + x), v);
                }
            }
        }
    }
    full
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn store_transposed_avx2(
    _sums: &[f32],
    _lanes: usize,
    _bias: Option<&[f32]>,
    _dst: *mut f32,
    _plane: usize,
    _width: usize,
) -> usize {
    unreachable!("AVX2 is checked before")
}

/// `tile[p][lane]` = Σ over the channels `cis` (a run of whole groups of
/// [`CB`], the last one possibly short) and the taps of the input under
/// output pixel (oy, ox0 + p) times the packed weight of channel `lane` of
/// the block (`weights` starts at channel `cis.start`), plus `tile`'s
/// values unless `fresh`. Every group has `N` channels where `N` > 0 (the
/// channel loop unrolled), else the last may be short.
///
/// # Safety
/// The CPU has AVX2 and FMA; `weights` holds the packed weights of `cis`;
/// every group of `cis` has `N` channels if `N` > 0.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_avx2<const N: usize>(
    x: &Blocked,
    weights: &[f32],
    g: &Geometry,
    cis: std::ops::Range<usize>,
    oy: usize,
    ox0: usize,
    tile: &mut [[f32; CO_BLOCK]; PX],
    fresh: bool,
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees AVX2 and FMA and that every address
    // read is inside the padded buffer (its slack covers row ends).
    unsafe {
        let (sx, dx, dy) = (
            g.stride[1] * x.lanes,
            g.dilation[1] * x.lanes,
            g.dilation[0],
        );
        let row_values = x.wp * x.lanes;
        let base = x.data.as_ptr();
        let mut w = weights.as_ptr();
        let mut acc = [[_mm256_setzero_ps(); 2]; PX];
        if !fresh {
            for (a, t) in acc.iter_mut().zip(tile.iter()) {
                a[0] = _mm256_loadu_ps(t.as_ptr());
                a[1] = _mm256_loadu_ps(t.as_ptr().add(8));
            }
        }
        for group in (cis.start / CB)..cis.end.div_ceil(CB) {
            let n = if N > 0 {
                N
            } else {
                CB.min(cis.end - group * CB)
            };
            for i in 0..g.kh {
                let y = oy * g.stride[0] + i * dy - x.y0;
                let row = base.add((y * x.groups + group) * row_values + ox0 * sx);
                for j in 0..g.kw {
                    let px = row.add(j * dx);
                    for c in 0..n {
                        let w0 = _mm256_loadu_ps(w);
                        let w1 = _mm256_loadu_ps(w.add(8));
                        w = w.add(CO_BLOCK);
                        for (p, a) in acc.iter_mut().enumerate() {
                            let v = _mm256_broadcast_ss(&*px.add(p * sx + c));
                            a[0] = _mm256_fmadd_ps(v, w0, a[0]);
                            a[1] = _mm256_fmadd_ps(v, w1, a[1]);
                        }
                    }
                }
            }
        }
        for (t, a) in tile.iter_mut().zip(acc) {
            _mm256_storeu_ps(t.as_mut_ptr(), a[0]);
            _mm256_storeu_ps(t.as_mut_ptr().add(8), a[1]);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_avx2<const N: usize>(
    _x: &Blocked,
    _weights: &[f32],
    _g: &Geometry,
    _cis: std::ops::Range<usize>,
    _oy: usize,
    _ox0: usize,
    _tile: &mut [[f32; CO_BLOCK]; PX],
    _fresh: bool,
) {
    unreachable!("the direct kernel is chosen only on x86-64 with AVX2")
}
