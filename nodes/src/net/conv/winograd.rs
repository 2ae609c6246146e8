//! 3x3 convolutions with stride 1 and padding 1 (the update block's GRU
//! gates, its motion encoder and delta head, the encoders' residual
//! blocks) by Winograd's minimal filtering F(2x2, 3x3): each 2x2 block of
//! output pixels ("tile") is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` for its 4x4
//! input patch `d`, so a tile costs 16 multiply-adds per input and output
//! channel instead of 36 (2.25 times fewer). The 16 products over the
//! channels are 16 matrix products `M_ξ = U_ξ · V_ξ` (`U_ξ` = c_out x c_in
//! transformed weights, `V_ξ` = c_in x tiles transformed input), which run
//! on the pointwise kernel's 6 x 16 microkernel.
//!
//! The transforms only add and subtract (and halve, in G), so the result
//! differs from the direct sum by rounding alone: relative to the largest
//! output value about 1e-6 in the tests (the direct kernel about 3e-7).
//!
//! Work is split over jobs of up to [`TILES`] tiles (row-major over the
//! tile grid, so small maps fill a job from several tile rows). A job
//! combines the patch rows for each row of `Bᵀ` (contiguous vector adds),
//! splits the columns into even and odd (so the column combination is
//! contiguous too), and then for each of the 16 points forms `V_ξ`
//! (c_in x tiles, in L2), multiplies it by the packed `U_ξ` and adds the
//! product with its ±1 coefficients of `Aᵀ · A` into the job's 2x2 output
//! blocks, which go to the NCHW output with the bias at the end. The
//! weights are transformed and packed once per call (`[block of 6][ξ]
//! [c_in][6]`, zero past c_out). x86-64 with AVX2 and FMA, chosen at run
//! time like the direct kernel.

use rayon::prelude::*;

use super::Geometry;
use super::direct::{self, give_buffer, take_buffer};
use super::pointwise::{LANES, ROWS, kernel_avx2};

/// Tiles (2x2 output blocks) of one tile row per job: `V_ξ` is c_in x 64
/// values (62 KB at 241 channels), the output blocks c_out x 4 x 64.
const TILES: usize = 64;
/// Fewest input and output channels for which the transforms pay: the
/// 64-channel shapes run 1.5-1.8x faster than on the direct kernel, the
/// encoders' 32-channel 3x3 no faster (the short sums over 32 channels
/// leave the transforms and the 2x2 stores a larger share).
const MIN_CHANNELS: usize = 48;

/// `Bᵀ`'s rows as (row a, row b, sign): row i of `Bᵀ d` is `d[a] + sign·d[b]`.
const BT: [(usize, usize, f32); 4] = [(0, 2, -1.0), (1, 2, 1.0), (2, 1, -1.0), (1, 3, -1.0)];
/// `Aᵀ` (2 x 4): output row (column) a of a tile from the 4 rows (columns).
const AT: [[f32; 4]; 2] = [[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, -1.0, -1.0]];

/// Whether this kernel suits `g` (and the CPU has it): a 3x3 with stride
/// 1, no dilation and padding 1, with enough channels on both sides.
pub(super) fn suits(g: &Geometry) -> bool {
    g.kh == 3
        && g.kw == 3
        && g.stride == [1, 1]
        && g.dilation == [1, 1]
        && g.pad == [1, 1]
        && g.c_in >= MIN_CHANNELS
        && g.c_out >= MIN_CHANNELS
        && direct::available()
}

/// `G g Gᵀ` of every (c_out, c_in) 3x3 kernel `g` of `weight`, packed as
/// `[block of ROWS][ξ][c_in][ROWS]` (zero past c_out), blocks in parallel
/// (training transforms every call's weights, forward and backward), in
/// this thread's reused buffer ([`take_buffer`]; a fresh multi-megabyte
/// allocation per call grew glibc's heap by fragmentation, view after view).
fn transform_weights(weight: &[f32], g: &Geometry) -> Vec<f32> {
    let blocks = g.c_out.div_ceil(ROWS);
    let per_block = 16 * g.c_in * ROWS;
    let mut packed = take_buffer(blocks * per_block);
    packed
        .par_chunks_mut(per_block.max(1))
        .enumerate()
        .for_each(|(blk, dst)| {
            dst.fill(0.0);
            for r in 0..ROWS.min(g.c_out - blk * ROWS) {
                let co = blk * ROWS + r;
                for ci in 0..g.c_in {
                    let k = &weight[(co * g.c_in + ci) * 9..][..9];
                    let u = transform_kernel(k.try_into().expect("3x3"));
                    for (xi, v) in u.into_iter().enumerate() {
                        dst[(xi * g.c_in + ci) * ROWS + r] = v;
                    }
                }
            }
        });
    packed
}

/// `G k Gᵀ` (4x4, row-major) of one 3x3 kernel `k` (row-major), with
/// `G = [[1, 0, 0], [½, ½, ½], [½, -½, ½], [0, 0, 1]]`.
fn transform_kernel(k: &[f32; 9]) -> [f32; 16] {
    let gk = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
    // G k: the 4 rows' combinations, column by column.
    let cols: [[f32; 4]; 3] = std::array::from_fn(|c| gk(k[c], k[3 + c], k[6 + c]));
    let mut u = [0.0f32; 16];
    for i in 0..4 {
        let row = gk(cols[0][i], cols[1][i], cols[2][i]);
        u[i * 4..][..4].copy_from_slice(&row);
    }
    u
}

/// The convolution of NCHW `input` by `weight` (c_out, c_in, 3, 3); the
/// caller checked [`suits`].
pub(super) fn conv2d_winograd(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    let (h, w) = (g.height, g.width);
    let tiles = h.div_ceil(2) * w.div_ceil(2);
    let per_image = tiles.div_ceil(TILES);
    let len = g.batch * g.c_out * h * w;
    let packed = transform_weights(weight, g);
    // Not zeroed: every output value is written exactly once (each job
    // writes its tiles' 2x2 pixels of every channel).
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let out_addr = out.as_mut_ptr() as usize;
    (0..g.batch * per_image).into_par_iter().for_each(|job| {
        let (b, k) = (job / per_image, job % per_image);
        let first = k * TILES;
        let image = &input[b * g.c_in * h * w..][..g.c_in * h * w];
        // SAFETY: image b's planes start inside the output's capacity; the
        // job writes only the pixels of its tiles, which no other job
        // writes.
        let dst = unsafe { (out_addr as *mut f32).add(b * g.c_out * h * w) };
        // SAFETY: `suits` checked AVX2 and FMA; `dst` as above.
        unsafe {
            tile_job(
                image,
                &packed,
                bias,
                g,
                first,
                TILES.min(tiles - first),
                dst,
            )
        };
    });
    give_buffer(packed);
    // SAFETY: the jobs wrote all `len` values (the jobs of an image cover
    // its tiles, which cover its pixels, in every channel), and f32 has no
    // invalid bit patterns.
    unsafe { out.set_len(len) };
    out
}

/// A run of tiles along one tile row: tile row, first tile column, count,
/// and its first column in the job's `V` and output blocks.
#[derive(Clone, Copy)]
struct Segment {
    ty: usize,
    tx0: usize,
    n: usize,
    at: usize,
}

/// One job: the `n` tiles from `first` (row-major over the image's tile
/// grid, so a job may span several tile rows), every output channel,
/// written to `out` (the image's NCHW output planes).
///
/// # Safety
/// The CPU has AVX2 and FMA; `out` holds the image's c_out x H x W values
/// and no other thread writes this job's pixels.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
unsafe fn tile_job(
    image: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    first: usize,
    n: usize,
    out: *mut f32,
) {
    let (h, w, c_in, c_out) = (g.height, g.width, g.c_in, g.c_out);
    let tiles_x = w.div_ceil(2);
    let mut segments = Vec::new();
    let mut t = first;
    while t < first + n {
        let (ty, tx0) = (t / tiles_x, t % tiles_x);
        let len = (tiles_x - tx0).min(first + n - t);
        segments.push(Segment {
            ty,
            tx0,
            n: len,
            at: t - first,
        });
        t += len;
    }
    // Tiles rounded up to the microkernel's 16; the extra columns are
    // zero and not stored.
    let np = n.div_ceil(LANES) * LANES;
    // Even and odd patch columns of every segment: n + 1 each per segment.
    let half = n + segments.len();
    let blocks = c_out.div_ceil(ROWS);
    let per_block = 16 * c_in * ROWS;
    let (eo_len, v_len, m_len, y_len) = (c_in * 2 * half, c_in * np, c_out * np, c_out * 4 * np);
    let row_len = 2 * (n + 1);
    let mut scratch = take_buffer(eo_len + v_len + m_len + y_len + row_len);
    let (eo, rest) = scratch.split_at_mut(eo_len);
    let (v, rest) = rest.split_at_mut(v_len);
    let (m, rest) = rest.split_at_mut(m_len);
    let (y, row) = rest.split_at_mut(y_len);
    y.fill(0.0);
    v.fill(0.0);
    let zero_bias = [0.0f32; ROWS];
    for (i, &(ra, rb, sign)) in BT.iter().enumerate() {
        // Row i of Bᵀ d for every channel and segment, split into even and
        // odd patch columns: E[k] = column c0 + 2k, O[k] = column c0 + 2k
        // + 1 (c0 = the segment's first patch column, padding 1). A
        // segment's E and O sit at 2·(at + index) in the channel's run.
        for (si, seg) in segments.iter().enumerate() {
            let span = 2 * (seg.n + 1);
            let c0 = 2 * seg.tx0 as isize - 1;
            let lo = (-c0).max(0) as usize;
            let hi = ((w as isize - c0).max(0) as usize).min(span);
            let base = 2 * (seg.at + si);
            for ci in 0..c_in {
                let plane = &image[ci * h * w..][..h * w];
                let line = |r: usize| {
                    let yy = (2 * seg.ty + r).checked_sub(1).filter(|&yy| yy < h);
                    yy.map(|yy| &plane[yy * w..][..w])
                };
                let row = &mut row[..span];
                row.fill(0.0);
                // Columns c0 .. c0 + span that lie inside the image.
                if lo < hi {
                    let x0 = (c0 + lo as isize) as usize;
                    let dst = &mut row[lo..hi];
                    match (line(ra), line(rb)) {
                        (Some(a), Some(bb)) => {
                            for ((d, &p), &q) in dst.iter_mut().zip(&a[x0..]).zip(&bb[x0..]) {
                                *d = p + sign * q;
                            }
                        }
                        (Some(a), None) => dst.copy_from_slice(&a[x0..][..hi - lo]),
                        (None, Some(bb)) => {
                            for (d, &q) in dst.iter_mut().zip(&bb[x0..]) {
                                *d = sign * q;
                            }
                        }
                        (None, None) => {}
                    }
                }
                let (e, o) = eo[ci * 2 * half + base..][..span].split_at_mut(seg.n + 1);
                // SAFETY: the caller guarantees AVX2.
                unsafe { deinterleave(row, e, o) };
            }
        }
        for j in 0..4 {
            // V_ξ = column j of (Bᵀ d) B for every channel and tile.
            for (si, seg) in segments.iter().enumerate() {
                let base = 2 * (seg.at + si);
                for ci in 0..c_in {
                    let (e, o) = eo[ci * 2 * half + base..][..2 * (seg.n + 1)].split_at(seg.n + 1);
                    let vr = &mut v[ci * np + seg.at..][..seg.n];
                    let (e1, o1) = (&e[1..], &o[1..]);
                    match j {
                        0 => vr
                            .iter_mut()
                            .zip(e)
                            .zip(e1)
                            .for_each(|((d, a), b)| *d = a - b),
                        1 => vr
                            .iter_mut()
                            .zip(o)
                            .zip(e1)
                            .for_each(|((d, a), b)| *d = a + b),
                        2 => vr
                            .iter_mut()
                            .zip(e1)
                            .zip(o)
                            .for_each(|((d, a), b)| *d = a - b),
                        _ => vr
                            .iter_mut()
                            .zip(o)
                            .zip(o1)
                            .for_each(|((d, a), b)| *d = a - b),
                    }
                }
            }
            let xi = i * 4 + j;
            for blk in 0..blocks {
                let rows = ROWS.min(c_out - blk * ROWS);
                let u = &packed[blk * per_block + xi * c_in * ROWS..][..c_in * ROWS];
                for q in (0..np).step_by(LANES) {
                    // SAFETY: the caller guarantees the features; V has
                    // c_in rows of np values, M c_out rows of np, and q + 16
                    // <= np.
                    unsafe {
                        kernel_avx2(
                            v.as_ptr().add(q),
                            np,
                            u,
                            &zero_bias,
                            m.as_mut_ptr().add(blk * ROWS * np + q),
                            np,
                            rows,
                        );
                    }
                }
            }
            // Y[a][b] += Aᵀ[a][i] · Aᵀ[b][j] · M_ξ for the nonzero ones.
            for a in 0..2 {
                for bb in 0..2 {
                    let c = AT[a][i] * AT[bb][j];
                    if c == 0.0 {
                        continue;
                    }
                    for co in 0..c_out {
                        let yr = &mut y[(co * 4 + a * 2 + bb) * np..][..n];
                        let mr = &m[co * np..][..n];
                        if c > 0.0 {
                            yr.iter_mut().zip(mr).for_each(|(d, s)| *d += s);
                        } else {
                            yr.iter_mut().zip(mr).for_each(|(d, s)| *d -= s);
                        }
                    }
                }
            }
        }
    }
    // The 2x2 blocks into the NCHW planes, plus the bias.
    for seg in &segments {
        let cols = (2 * seg.n).min(w - 2 * seg.tx0);
        for co in 0..c_out {
            let bias = bias.map_or(0.0, |b| b[co]);
            for a in 0..2 {
                let yy = 2 * seg.ty + a;
                if yy >= h {
                    break;
                }
                let (y0, y1) = (
                    &y[(co * 4 + a * 2) * np + seg.at..][..seg.n],
                    &y[(co * 4 + a * 2 + 1) * np + seg.at..][..seg.n],
                );
                // SAFETY: row yy < h of plane co, columns 2·tx0 .. + cols
                // <= w.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(out.add((co * h + yy) * w + 2 * seg.tx0), cols)
                };
                // SAFETY: the caller guarantees AVX2.
                unsafe { interleave(y0, y1, bias, dst) };
            }
        }
    }
    give_buffer(scratch);
}

/// `e[k] = pair[2k]`, `o[k] = pair[2k + 1]` for the pairs of `pairs`.
///
/// # Safety
/// The CPU has AVX2.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
unsafe fn deinterleave(pairs: &[f32], e: &mut [f32], o: &mut [f32]) {
    let n = (pairs.len() / 2).min(e.len()).min(o.len());
    let mut k = 0;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX2 by the caller; 16 values from 2k and 8 from k are in
    // bounds while k + 8 <= n.
    unsafe {
        use std::arch::x86_64::*;
        while k + 8 <= n {
            let v0 = _mm256_loadu_ps(pairs.as_ptr().add(2 * k));
            let v1 = _mm256_loadu_ps(pairs.as_ptr().add(2 * k + 8));
            // Within each 128-bit lane: v0's evens, v1's evens (odds).
            let ev = _mm256_shuffle_ps::<0b10_00_10_00>(v0, v1);
            let od = _mm256_shuffle_ps::<0b11_01_11_01>(v0, v1);
            // Lanes (v0 lo, v1 lo, v0 hi, v1 hi) -> (v0 lo, v0 hi, v1 lo, v1 hi).
            let ev = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(ev)));
            let od = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(od)));
            _mm256_storeu_ps(e.as_mut_ptr().add(k), ev);
            _mm256_storeu_ps(o.as_mut_ptr().add(k), od);
            k += 8;
        }
    }
    for k in k..n {
        e[k] = pairs[2 * k];
        o[k] = pairs[2 * k + 1];
    }
}

/// `dst[2t] = bias + y0[t]`, `dst[2t + 1] = bias + y1[t]` (as far as `dst`
/// reaches).
///
/// # Safety
/// The CPU has AVX2.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
unsafe fn interleave(y0: &[f32], y1: &[f32], bias: f32, dst: &mut [f32]) {
    let n = y0.len().min(y1.len()).min(dst.len() / 2);
    let mut t = 0;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX2 by the caller; 8 values from t and 16 from 2t are in
    // bounds while t + 8 <= n.
    unsafe {
        use std::arch::x86_64::*;
        let b = _mm256_set1_ps(bias);
        while t + 8 <= n {
            let a = _mm256_add_ps(b, _mm256_loadu_ps(y0.as_ptr().add(t)));
            let c = _mm256_add_ps(b, _mm256_loadu_ps(y1.as_ptr().add(t)));
            // (a0 c0 a1 c1 | a4 c4 a5 c5) and (a2 c2 a3 c3 | a6 c6 a7 c7).
            let lo = _mm256_unpacklo_ps(a, c);
            let hi = _mm256_unpackhi_ps(a, c);
            _mm256_storeu_ps(
                dst.as_mut_ptr().add(2 * t),
                _mm256_permute2f128_ps::<0x20>(lo, hi),
            );
            _mm256_storeu_ps(
                dst.as_mut_ptr().add(2 * t + 8),
                _mm256_permute2f128_ps::<0x31>(lo, hi),
            );
            t += 8;
        }
    }
    for (k, d) in dst.iter_mut().enumerate().skip(2 * t) {
        *d = bias + if k % 2 == 0 { y0[k / 2] } else { y1[k / 2] };
    }
}
