//! 3x3 convolutions with stride 1 and padding 1 (the update block's GRU
//! gates, its motion encoder and delta head, the encoders' residual
//! blocks) by Winograd's minimal filtering F(m x m, 3x3): each m x m block
//! of output pixels ("tile") is `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A` for its
//! (m+2) x (m+2) input patch `d`. Two variants: F(2x2, 3x3) (16 products
//! per tile and channel pair instead of 36, 2.25 times fewer) and
//! F(4x4, 3x3) (36 instead of 144, 4 times fewer; the default). The
//! (m+2)² products over the channels are as many matrix products
//! `M_ξ = U_ξ · V_ξ` (`U_ξ` = c_out x c_in transformed weights, `V_ξ` =
//! c_in x tiles transformed input), which run on the pointwise kernel's
//! 6 x 16 microkernel.
//!
//! F(2x2)'s transforms only add and subtract (and halve, in G), so its
//! result differs from the direct sum by rounding alone: relative to the
//! largest output value about 1e-6 in the tests (the direct kernel about
//! 3e-7). F(4x4)'s transforms multiply by up to 8 (and G by up to 16/15),
//! which loses a little more: 2-5e-6 in the tests (weights transformed in
//! f64). `MVSFLOW_WINOGRAD=2` selects F(2x2, 3x3) for the whole process.
//!
//! Work is split over jobs of a variant's number of tiles (row-major over
//! the tile grid, so small maps fill a job from several tile rows). A job
//! combines the patch rows for each row of `Bᵀ` (contiguous vector
//! multiply-adds), splits the columns into m phases (column `m k + p` into
//! phase p, so the column combination is contiguous too), and then for
//! each of the (m+2)² points forms `V_ξ` (c_in x tiles, in L2), multiplies
//! it by the packed `U_ξ` and adds the product with its coefficients of
//! `Aᵀ · A` into the job's m x m output blocks, which go to the NCHW
//! output with the bias at the end. That generic job runs any variant from
//! its tables; F(4x4) runs [`tile_job4`] instead, with the transforms
//! written out in registers (8 tiles per vector) and the generic job as
//! its tested reference. The weights are transformed and packed once per
//! call (`[block of 6][ξ][c_in][6]`, zero past c_out).
//! x86-64 with AVX2 and FMA, chosen at run time like the direct kernel.

use rayon::prelude::*;

use super::Geometry;
use super::direct::{self, Pooled, take_buffer};
use super::pointwise::{LANES, ROWS, kernel_avx2};

/// Fewest input and output channels for which the transforms pay: the
/// 64-channel shapes run 1.5-1.8x faster than on the direct kernel; the
/// encoders' 32-channel 3x3 (`encoder.layer1`) ran no faster with F(2x2)
/// but about 1.3x faster with F(4x4) (six alternating runs on 2 AMD EPYC
/// cores: 117-159 GFLOP/s-equivalent against the direct kernel's
/// 80-131). Under 32 the short sums leave the transforms and the output
/// stores too large a share.
const MIN_CHANNELS: usize = 32;

/// One Winograd variant F(m x m, 3x3): its matrices (rows padded to 6
/// entries; `Bᵀ` and `G` have m + 2 rows, `Aᵀ` m) and its job size.
#[derive(Debug)]
pub(super) struct Variant {
    /// The output tile's side m; the input patch is m + 2 wide.
    pub(super) m: usize,
    bt: &'static [[f32; 6]],
    g: &'static [[f64; 3]],
    at: &'static [[f32; 6]],
    /// Tiles per job: F(2x2)'s generic job keeps one `V_ξ` of c_in x tiles
    /// values (62 KB at 241 channels and 64 tiles) and c_out x 4 x tiles
    /// output blocks; F(4x4)'s register job all 36 (555 KB at 16 tiles).
    tiles: usize,
}

/// F(2x2, 3x3): `Bᵀ d` row i is `d[a] ± d[b]`, `G` halves.
pub(super) const F2: Variant = Variant {
    m: 2,
    bt: &[
        [1.0, 0.0, -1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, -1.0, 0.0, 0.0],
    ],
    g: &[
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
    ],
    at: &[
        [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, -1.0, -1.0, 0.0, 0.0],
    ],
    tiles: 64,
};

/// F(4x4, 3x3) with the points 0, 1, -1, 2, -1/2 and ∞: in f32 about half
/// the error of Lavin and Gray's 0, ±1, ±2 (simulated over 241 channels of
/// uniform data: 3.9e-6 against 7.8e-6 of the largest output), for a few
/// more terms in `Bᵀ`. Every `Bᵀ` and `Aᵀ` entry is exact in binary.
pub(super) const F4: Variant = Variant {
    m: 4,
    bt: &F4_BT,
    g: &[
        [1.0, 0.0, 0.0],
        [-1.0 / 3.0, -1.0 / 3.0, -1.0 / 3.0],
        [1.0 / 3.0, -1.0 / 3.0, 1.0 / 3.0],
        [1.0 / 15.0, 2.0 / 15.0, 4.0 / 15.0],
        [-16.0 / 15.0, 8.0 / 15.0, -4.0 / 15.0],
        [0.0, 0.0, 1.0],
    ],
    at: &F4_AT,
    tiles: 16,
};

const F4_BT: [[f32; 6]; 6] = [
    [1.0, 1.5, -2.0, -1.5, 1.0, 0.0],
    [0.0, -1.0, -2.5, -0.5, 1.0, 0.0],
    [0.0, 1.0, 0.5, -2.5, 1.0, 0.0],
    [0.0, -0.5, -1.0, 0.5, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 1.0, 1.5, -2.0, -1.5, 1.0],
];

const F4_AT: [[f32; 6]; 4] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -0.5, 0.0],
    [0.0, 1.0, 1.0, 4.0, 0.25, 0.0],
    [0.0, 1.0, -1.0, 8.0, -0.125, 1.0],
];

/// The variant `conv2d_winograd` runs: `MVSFLOW_WINOGRAD` = 2 or 4 (read
/// once), F(4x4, 3x3) without it.
pub(super) fn variant() -> &'static Variant {
    static CHOICE: std::sync::OnceLock<&'static Variant> = std::sync::OnceLock::new();
    CHOICE.get_or_init(|| match std::env::var("MVSFLOW_WINOGRAD").as_deref() {
        Ok("2") => &F2,
        Ok("4") | Err(_) => &F4,
        Ok(other) => {
            tracing::warn!("MVSFLOW_WINOGRAD={other}: expected 2 or 4; using 4");
            &F4
        }
    })
}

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
fn transform_weights(v: &Variant, weight: &[f32], g: &Geometry) -> Pooled {
    let points = (v.m + 2) * (v.m + 2);
    let blocks = g.c_out.div_ceil(ROWS);
    let per_block = points * g.c_in * ROWS;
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
                    let u = transform_kernel(v, k.try_into().expect("3x3"));
                    for (xi, &value) in u[..points].iter().enumerate() {
                        dst[(xi * g.c_in + ci) * ROWS + r] = value;
                    }
                }
            }
        });
    packed
}

/// `G k Gᵀ` ((m+2) x (m+2), row-major) of one 3x3 kernel `k` (row-major),
/// in f64 and rounded once.
fn transform_kernel(v: &Variant, k: &[f32; 9]) -> [f32; 36] {
    let n = v.m + 2;
    // G k: n x 3.
    let mut gk = [[0.0f64; 3]; 6];
    for (a, row) in gk.iter_mut().enumerate().take(n) {
        for (c, value) in row.iter_mut().enumerate() {
            *value = (0..3).map(|r| v.g[a][r] * f64::from(k[r * 3 + c])).sum();
        }
    }
    let mut u = [0.0f32; 36];
    for a in 0..n {
        for b in 0..n {
            u[a * n + b] = (0..3).map(|c| gk[a][c] * v.g[b][c]).sum::<f64>() as f32;
        }
    }
    u
}

/// The convolution of NCHW `input` by `weight` (c_out, c_in, 3, 3) with
/// the process's [`variant`]; the caller checked [`suits`].
pub(super) fn conv2d_winograd(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    conv2d_winograd_with(variant(), input, weight, bias, g)
}

/// [`conv2d_winograd`] with the variant `v`: F(4x4, 3x3) transforms 8
/// tiles at a time in registers ([`tile_job4`]), F(2x2, 3x3) runs the
/// generic job.
pub(super) fn conv2d_winograd_with(
    v: &Variant,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    conv2d_jobs(v, v.m == 4, input, weight, bias, g)
}

/// [`conv2d_winograd_with`] on the generic job ([`tile_job`]), which runs
/// any variant from its tables: the reference the register transforms
/// are tested against.
#[cfg(test)]
pub(super) fn conv2d_winograd_generic(
    v: &Variant,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    conv2d_jobs(v, false, input, weight, bias, g)
}

fn conv2d_jobs(
    v: &Variant,
    registers: bool,
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    let (h, w) = (g.height, g.width);
    let tiles = h.div_ceil(v.m) * w.div_ceil(v.m);
    let per_image = tiles.div_ceil(v.tiles);
    let len = g.batch * g.c_out * h * w;
    let packed = transform_weights(v, weight, g);
    // Not zeroed: every output value is written exactly once (each job
    // writes its tiles' m x m pixels of every channel).
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let out_addr = out.as_mut_ptr() as usize;
    (0..g.batch * per_image).into_par_iter().for_each(|job| {
        let (b, k) = (job / per_image, job % per_image);
        let first = k * v.tiles;
        let image = &input[b * g.c_in * h * w..][..g.c_in * h * w];
        // SAFETY: image b's planes start inside the output's capacity; the
        // job writes only the pixels of its tiles, which no other job
        // writes.
        let dst = unsafe { (out_addr as *mut f32).add(b * g.c_out * h * w) };
        let count = v.tiles.min(tiles - first);
        // SAFETY: `suits` checked AVX2 and FMA; `dst` as above.
        unsafe {
            if registers {
                tile_job4(image, &packed, bias, g, first, count, dst)
            } else {
                tile_job(v, image, &packed, bias, g, first, count, dst)
            }
        };
    });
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

impl Segment {
    /// The segment's patch columns for tiles of side `m` in an image `w`
    /// wide: (span, first column c0 (padding 1, so possibly -1), and the
    /// range lo..hi of the span that lies inside the image).
    fn columns(&self, m: usize, w: usize) -> (usize, isize, usize, usize) {
        let span = m * self.n + 2;
        let c0 = (m * self.tx0) as isize - 1;
        let lo = (-c0).max(0) as usize;
        let hi = ((w as isize - c0).max(0) as usize).min(span);
        (span, c0, lo, hi)
    }
}

/// `buf` cut into consecutive slices of the given lengths (the rest last).
fn carve<const N: usize>(buf: &mut [f32], lens: [usize; N]) -> [&mut [f32]; N] {
    let mut rest = buf;
    lens.map(|len| {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(len);
        rest = tail;
        head
    })
}

/// The runs along tile rows of the `n` tiles from `first` (row-major over
/// a grid `tiles_x` tiles wide).
fn segments(tiles_x: usize, first: usize, n: usize) -> Vec<Segment> {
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
    segments
}

/// One job: the `n` tiles from `first` (row-major over the image's tile
/// grid, so a job may span several tile rows), every output channel,
/// written to `out` (the image's NCHW output planes).
///
/// # Safety
/// The CPU has AVX2 and FMA; `out` holds the image's c_out x H x W values
/// and no other thread writes this job's pixels.
#[allow(clippy::too_many_arguments)]
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
unsafe fn tile_job(
    v: &Variant,
    image: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    first: usize,
    n: usize,
    out: *mut f32,
) {
    let (h, w, c_in, c_out) = (g.height, g.width, g.c_in, g.c_out);
    let (m, side) = (v.m, v.m + 2);
    let segments = segments(w.div_ceil(m), first, n);
    // Tiles rounded up to the microkernel's 16; the extra columns are
    // zero and not stored.
    let np = n.div_ceil(LANES) * LANES;
    // The m phases of every segment's patch columns: n + 1 values each.
    let half = n + segments.len();
    let blocks = c_out.div_ceil(ROWS);
    let per_block = side * side * c_in * ROWS;
    let (ph_len, v_len, m_len, y_len) =
        (c_in * m * half, c_in * np, c_out * np, c_out * m * m * np);
    let row_len = m * n + 2;
    let mut scratch = take_buffer(ph_len + v_len + m_len + y_len + row_len);
    let [phases, vt, mt, y, row] = carve(&mut scratch, [ph_len, v_len, m_len, y_len, row_len]);
    y.fill(0.0);
    vt.fill(0.0);
    let zero_bias = [0.0f32; ROWS];
    for i in 0..side {
        // Row i of Bᵀ d for every channel and segment, split into the m
        // phases of its patch columns: phase p holds columns c0 + m k + p
        // (c0 = the segment's first patch column, padding 1). A segment's
        // phases sit at m·(at + index) in the channel's run, n + 1 apart.
        for (si, seg) in segments.iter().enumerate() {
            let (span, c0, lo, hi) = seg.columns(m, w);
            let base = m * (seg.at + si);
            for ci in 0..c_in {
                let plane = &image[ci * h * w..][..h * w];
                let row = &mut row[..span];
                row.fill(0.0);
                // Columns c0 .. c0 + span that lie inside the image.
                if lo < hi {
                    let x0 = (c0 + lo as isize) as usize;
                    let dst = &mut row[lo..hi];
                    for (r, &coef) in v.bt[i][..side].iter().enumerate() {
                        let yy = (m * seg.ty + r).checked_sub(1).filter(|&yy| yy < h);
                        let Some(yy) = yy.filter(|_| coef != 0.0) else {
                            continue;
                        };
                        let src = &plane[yy * w + x0..][..hi - lo];
                        dst.iter_mut().zip(src).for_each(|(d, &s)| *d += coef * s);
                    }
                }
                let ph = &mut phases[ci * m * half + base..][..m * (seg.n + 1)];
                // SAFETY: the caller guarantees AVX2.
                unsafe { deinterleave(m, row, ph, seg.n + 1) };
            }
        }
        for j in 0..side {
            // V_ξ = column j of (Bᵀ d) B for every channel and tile: patch
            // column c of tile t is phase c mod m at t + c / m.
            for (si, seg) in segments.iter().enumerate() {
                let base = m * (seg.at + si);
                let stride = seg.n + 1;
                for ci in 0..c_in {
                    let ph = &phases[ci * m * half + base..][..m * stride];
                    let vr = &mut vt[ci * np + seg.at..][..seg.n];
                    let mut assigned = false;
                    for (c, &coef) in v.bt[j][..side].iter().enumerate() {
                        if coef == 0.0 {
                            continue;
                        }
                        let src = &ph[(c % m) * stride + c / m..][..seg.n];
                        if assigned {
                            vr.iter_mut().zip(src).for_each(|(d, &s)| *d += coef * s);
                        } else {
                            vr.iter_mut().zip(src).for_each(|(d, &s)| *d = coef * s);
                            assigned = true;
                        }
                    }
                }
            }
            let xi = i * side + j;
            for blk in 0..blocks {
                let rows = ROWS.min(c_out - blk * ROWS);
                let u = &packed[blk * per_block + xi * c_in * ROWS..][..c_in * ROWS];
                for q in (0..np).step_by(LANES) {
                    // SAFETY: the caller guarantees the features; V has
                    // c_in rows of np values, M c_out rows of np, and q + 16
                    // <= np.
                    unsafe {
                        kernel_avx2(
                            vt.as_ptr().add(q),
                            np,
                            u,
                            &zero_bias,
                            mt.as_mut_ptr().add(blk * ROWS * np + q),
                            np,
                            rows,
                        );
                    }
                }
            }
            // Y[a][b] += Aᵀ[a][i] · Aᵀ[b][j] · M_ξ for the nonzero ones.
            for a in 0..m {
                for bb in 0..m {
                    let c = v.at[a][i] * v.at[bb][j];
                    if c == 0.0 {
                        continue;
                    }
                    for co in 0..c_out {
                        let yr = &mut y[(co * m * m + a * m + bb) * np..][..n];
                        let mr = &mt[co * np..][..n];
                        if c == 1.0 {
                            yr.iter_mut().zip(mr).for_each(|(d, s)| *d += s);
                        } else if c == -1.0 {
                            yr.iter_mut().zip(mr).for_each(|(d, s)| *d -= s);
                        } else {
                            yr.iter_mut().zip(mr).for_each(|(d, &s)| *d += c * s);
                        }
                    }
                }
            }
        }
    }
    // The m x m blocks into the NCHW planes, plus the bias.
    for seg in &segments {
        let cols = (m * seg.n).min(w - m * seg.tx0);
        for co in 0..c_out {
            let bias = bias.map_or(0.0, |b| b[co]);
            for a in 0..m {
                let yy = m * seg.ty + a;
                if yy >= h {
                    break;
                }
                let src = &y[(co * m * m + a * m) * np + seg.at..];
                // SAFETY: row yy < h of plane co, columns m·tx0 .. + cols
                // <= w.
                let dst = unsafe {
                    std::slice::from_raw_parts_mut(out.add((co * h + yy) * w + m * seg.tx0), cols)
                };
                // SAFETY: the caller guarantees AVX2.
                unsafe { interleave(m, src, np, seg.n, bias, dst) };
            }
        }
    }
}

/// `[e(0), .., e(5)]` with `k` = 0..5 spelled out (unrolled for sure).
macro_rules! six {
    ($k:ident => $e:expr) => {
        [
            {
                let $k = 0;
                $e
            },
            {
                let $k = 1;
                $e
            },
            {
                let $k = 2;
                $e
            },
            {
                let $k = 3;
                $e
            },
            {
                let $k = 4;
                $e
            },
            {
                let $k = 5;
                $e
            },
        ]
    };
}

/// `Bᵀ x` for [`F4_BT`], written out (the test against the table-driven
/// job checks it); callable where AVX2 and FMA are enabled.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
fn bt4(x: [std::arch::x86_64::__m256; 6]) -> [std::arch::x86_64::__m256; 6] {
    use std::arch::x86_64::*;
    let k = _mm256_set1_ps;
    let [x0, x1, x2, x3, x4, x5] = x;
    [
        // x0 + 1.5 x1 - 2 x2 - 1.5 x3 + x4
        _mm256_fmadd_ps(
            k(1.5),
            _mm256_sub_ps(x1, x3),
            _mm256_fmadd_ps(k(-2.0), x2, _mm256_add_ps(x0, x4)),
        ),
        // -x1 - 2.5 x2 - 0.5 x3 + x4
        _mm256_fmadd_ps(
            k(-2.5),
            x2,
            _mm256_fmadd_ps(k(-0.5), x3, _mm256_sub_ps(x4, x1)),
        ),
        // x1 + 0.5 x2 - 2.5 x3 + x4
        _mm256_fmadd_ps(
            k(-2.5),
            x3,
            _mm256_fmadd_ps(k(0.5), x2, _mm256_add_ps(x4, x1)),
        ),
        // -0.5 x1 - x2 + 0.5 x3 + x4
        _mm256_fmadd_ps(k(0.5), _mm256_sub_ps(x3, x1), _mm256_sub_ps(x4, x2)),
        // 2 x1 - x2 - 2 x3 + x4
        _mm256_fmadd_ps(k(2.0), _mm256_sub_ps(x1, x3), _mm256_sub_ps(x4, x2)),
        // x1 + 1.5 x2 - 2 x3 - 1.5 x4 + x5
        _mm256_fmadd_ps(
            k(1.5),
            _mm256_sub_ps(x2, x4),
            _mm256_fmadd_ps(k(-2.0), x3, _mm256_add_ps(x1, x5)),
        ),
    ]
}

/// `Aᵀ x` for [`F4_AT`], written out; callable where AVX2 and FMA are
/// enabled.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2,fma")]
fn at4(x: [std::arch::x86_64::__m256; 6]) -> [std::arch::x86_64::__m256; 4] {
    use std::arch::x86_64::*;
    let k = _mm256_set1_ps;
    let [x0, x1, x2, x3, x4, x5] = x;
    let (sum, diff) = (_mm256_add_ps(x1, x2), _mm256_sub_ps(x1, x2));
    [
        _mm256_add_ps(_mm256_add_ps(x0, sum), _mm256_add_ps(x3, x4)),
        _mm256_fmadd_ps(k(2.0), x3, _mm256_fmadd_ps(k(-0.5), x4, diff)),
        _mm256_fmadd_ps(k(4.0), x3, _mm256_fmadd_ps(k(0.25), x4, sum)),
        _mm256_fmadd_ps(
            k(8.0),
            x3,
            _mm256_fmadd_ps(k(-0.125), x4, _mm256_add_ps(diff, x5)),
        ),
    ]
}

/// [`tile_job`] for F(4x4, 3x3) with the transforms in registers, 8 tiles
/// per vector: for each channel the 6 patch rows are split into their 4
/// column phases once, then each group of 8 tiles loads its 6 x 6
/// patches from them (phase `c mod 4` at `t + c / 4`), applies `Bᵀ` down
/// the columns and along the rows and stores the 36 transformed values
/// into `V` (`[ξ][c_in][tiles]`, all points at once). After the 36
/// products (`M`, `[ξ][c_out][tiles]`) `Aᵀ` runs the same way per output
/// channel, and the 4 x 4 blocks go to the NCHW planes with the bias.
///
/// # Safety
/// As [`tile_job`].
// The transposed reads (`cols[c][i]`, `z[i][b]`) index both axes.
#[allow(clippy::needless_range_loop)]
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
unsafe fn tile_job4(
    image: &[f32],
    packed: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    first: usize,
    n: usize,
    out: *mut f32,
) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX2 and FMA by the caller; every load and store below is
    // inside its buffer (the bounds are stated where they are not plain).
    unsafe {
        use std::arch::x86_64::*;
        let (h, w, c_in, c_out) = (g.height, g.width, g.c_in, g.c_out);
        let segments = segments(w.div_ceil(4), first, n);
        let np = n.div_ceil(LANES) * LANES;
        // A phase holds n + 1 columns, rounded up so that a group of 8
        // tiles from t reads up to t + 8 + 1.
        let plen = n.div_ceil(8) * 8 + 1;
        let blocks = c_out.div_ceil(ROWS);
        let per_block = 36 * c_in * ROWS;
        let (ph_len, v_len, m_len, y_len, row_len) = (
            6 * 4 * plen,
            36 * c_in * np,
            36 * c_out * np,
            16 * np,
            4 * n + 2,
        );
        let mut scratch = take_buffer(ph_len + v_len + m_len + y_len + row_len);
        let [ph, vt, mt, yt, row] = carve(&mut scratch, [ph_len, v_len, m_len, y_len, row_len]);
        // The masked stores below write columns 0..n of every V row; the
        // columns past the job's tiles multiply as zeros (their products
        // are not stored). The phases' stale tails reach only lanes past a
        // segment's tiles, which are not stored either.
        if n < np {
            for row in vt.chunks_exact_mut(np) {
                row[n..].fill(0.0);
            }
        }
        ph.fill(0.0);
        const MASK: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
        for seg in &segments {
            let (span, c0, lo, hi) = seg.columns(4, w);
            for ci in 0..c_in {
                let plane = &image[ci * h * w..][..h * w];
                for r in 0..6 {
                    let dst = &mut ph[r * 4 * plen..][..4 * plen];
                    let yy = (4 * seg.ty + r).checked_sub(1).filter(|&yy| yy < h);
                    match yy {
                        Some(yy) if lo == 0 && hi == span => {
                            let x0 = c0 as usize;
                            deinterleave(4, &plane[yy * w + x0..][..span], dst, plen);
                        }
                        Some(yy) if lo < hi => {
                            let row = &mut row[..span];
                            row.fill(0.0);
                            let x0 = (c0 + lo as isize) as usize;
                            row[lo..hi].copy_from_slice(&plane[yy * w + x0..][..hi - lo]);
                            deinterleave(4, row, dst, plen);
                        }
                        _ => dst.fill(0.0),
                    }
                }
                let p = ph.as_ptr();
                for t in (0..seg.n).step_by(8) {
                    // Column c of the 8 patches: rows 0..6, then Bᵀ down it.
                    let mut cols = [[_mm256_setzero_ps(); 6]; 6];
                    for (c, col) in cols.iter_mut().enumerate() {
                        // r·4·plen + phase·plen + t + c/4 + 8 <= 6·4·plen.
                        let x =
                            six!(r => _mm256_loadu_ps(p.add((r * 4 + c % 4) * plen + t + c / 4)));
                        *col = bt4(x);
                    }
                    let mask = _mm256_loadu_si256(
                        MASK.as_ptr().add(8 - (seg.n - t).min(8)) as *const __m256i
                    );
                    for i in 0..6 {
                        let v = bt4(six!(c => cols[c][i]));
                        for (j, &vj) in v.iter().enumerate() {
                            // Lanes from seg.at + t below seg.at + seg.n <= n.
                            let at = ((i * 6 + j) * c_in + ci) * np + seg.at + t;
                            _mm256_maskstore_ps(vt.as_mut_ptr().add(at), mask, vj);
                        }
                    }
                }
            }
        }
        let zero_bias = [0.0f32; ROWS];
        for xi in 0..36 {
            let v = vt.as_ptr().add(xi * c_in * np);
            for blk in 0..blocks {
                let rows = ROWS.min(c_out - blk * ROWS);
                let u = &packed[blk * per_block + xi * c_in * ROWS..][..c_in * ROWS];
                for q in (0..np).step_by(LANES) {
                    kernel_avx2(
                        v.add(q),
                        np,
                        u,
                        &zero_bias,
                        mt.as_mut_ptr().add((xi * c_out + blk * ROWS) * np + q),
                        np,
                        rows,
                    );
                }
            }
        }
        let m = mt.as_ptr();
        for co in 0..c_out {
            for t in (0..n).step_by(8) {
                // t + 8 <= np: np is a multiple of 16 at least n.
                let mut z = [[_mm256_setzero_ps(); 4]; 6];
                for (i, zi) in z.iter_mut().enumerate() {
                    let x = six!(j => _mm256_loadu_ps(m.add(((i * 6 + j) * c_out + co) * np + t)));
                    *zi = at4(x);
                }
                for b in 0..4 {
                    let y = at4(six!(i => z[i][b]));
                    for (a, &ya) in y.iter().enumerate() {
                        _mm256_storeu_ps(yt.as_mut_ptr().add((a * 4 + b) * np + t), ya);
                    }
                }
            }
            let bias = bias.map_or(0.0, |b| b[co]);
            for seg in &segments {
                let cols = (4 * seg.n).min(w - 4 * seg.tx0);
                for a in 0..4 {
                    let yy = 4 * seg.ty + a;
                    if yy >= h {
                        break;
                    }
                    // Row yy < h of plane co, columns 4·tx0 .. + cols <= w.
                    let dst = std::slice::from_raw_parts_mut(
                        out.add((co * h + yy) * w + 4 * seg.tx0),
                        cols,
                    );
                    interleave(4, &yt[a * 4 * np + seg.at..], np, seg.n, bias, dst);
                }
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (image, packed, bias, g, first, n, out);
        unreachable!("the Winograd kernel is chosen only on x86-64 with AVX2");
    }
}

/// `phases[p · stride + k] = row[m k + p]` for every column of `row`.
///
/// # Safety
/// The CPU has AVX2.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
unsafe fn deinterleave(m: usize, row: &[f32], phases: &mut [f32], stride: usize) {
    let count = (row.len() / m).min(stride);
    let mut k = 0;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX2 by the caller; 8 m values from m k and 8 per phase from
    // k are in bounds while k + 8 <= count.
    unsafe {
        use std::arch::x86_64::*;
        let (src, dst) = (row.as_ptr(), phases.as_mut_ptr());
        match m {
            2 => {
                while k + 8 <= count {
                    let v0 = _mm256_loadu_ps(src.add(2 * k));
                    let v1 = _mm256_loadu_ps(src.add(2 * k + 8));
                    // Within each 128-bit lane: v0's evens, v1's evens (odds).
                    let ev = _mm256_shuffle_ps::<0b10_00_10_00>(v0, v1);
                    let od = _mm256_shuffle_ps::<0b11_01_11_01>(v0, v1);
                    // Lanes (v0 lo, v1 lo, v0 hi, v1 hi) -> (v0 lo, v0 hi, v1 lo, v1 hi).
                    let fix = |v: __m256| {
                        _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(
                            v,
                        )))
                    };
                    _mm256_storeu_ps(dst.add(k), fix(ev));
                    _mm256_storeu_ps(dst.add(stride + k), fix(od));
                    k += 8;
                }
            }
            4 => {
                while k + 8 <= count {
                    // r_q = columns 4(k + 2q) .. + 8: (a b c d | a b c d).
                    let r: [__m256; 4] =
                        std::array::from_fn(|q| _mm256_loadu_ps(src.add(4 * k + 8 * q)));
                    // Quads k, k+4 / k+1, k+5 / k+2, k+6 / k+3, k+7.
                    let q0 = _mm256_permute2f128_ps::<0x20>(r[0], r[2]);
                    let q1 = _mm256_permute2f128_ps::<0x31>(r[0], r[2]);
                    let q2 = _mm256_permute2f128_ps::<0x20>(r[1], r[3]);
                    let q3 = _mm256_permute2f128_ps::<0x31>(r[1], r[3]);
                    let pd = _mm256_castps_pd;
                    // (a b of quads 0,1 | 4,5), (c d of 0,1 | 4,5), same for 2,3 | 6,7.
                    let s0 = _mm256_castpd_ps(_mm256_unpacklo_pd(pd(q0), pd(q1)));
                    let s1 = _mm256_castpd_ps(_mm256_unpackhi_pd(pd(q0), pd(q1)));
                    let s2 = _mm256_castpd_ps(_mm256_unpacklo_pd(pd(q2), pd(q3)));
                    let s3 = _mm256_castpd_ps(_mm256_unpackhi_pd(pd(q2), pd(q3)));
                    _mm256_storeu_ps(dst.add(k), _mm256_shuffle_ps::<0b10_00_10_00>(s0, s2));
                    _mm256_storeu_ps(
                        dst.add(stride + k),
                        _mm256_shuffle_ps::<0b11_01_11_01>(s0, s2),
                    );
                    _mm256_storeu_ps(
                        dst.add(2 * stride + k),
                        _mm256_shuffle_ps::<0b10_00_10_00>(s1, s3),
                    );
                    _mm256_storeu_ps(
                        dst.add(3 * stride + k),
                        _mm256_shuffle_ps::<0b11_01_11_01>(s1, s3),
                    );
                    k += 8;
                }
            }
            _ => {}
        }
    }
    for (c, &value) in row.iter().enumerate().skip(m * k) {
        if c / m < stride {
            phases[(c % m) * stride + c / m] = value;
        }
    }
}

/// `dst[m t + b] = bias + src[b · stride + t]` for the `n` tiles t (as far
/// as `dst` reaches).
///
/// # Safety
/// The CPU has AVX2.
#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2"))]
unsafe fn interleave(m: usize, src: &[f32], stride: usize, n: usize, bias: f32, dst: &mut [f32]) {
    let n = n.min(dst.len() / m);
    let mut t = 0;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AVX2 by the caller; 8 values per phase from t and 8 m from
    // m t are in bounds while t + 8 <= n.
    unsafe {
        use std::arch::x86_64::*;
        let b = _mm256_set1_ps(bias);
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        let load = |p: usize, t: usize| _mm256_add_ps(b, _mm256_loadu_ps(s.add(p * stride + t)));
        match m {
            2 => {
                while t + 8 <= n {
                    let (a, c) = (load(0, t), load(1, t));
                    // (a0 c0 a1 c1 | a4 c4 a5 c5) and (a2 c2 a3 c3 | a6 c6 a7 c7).
                    let lo = _mm256_unpacklo_ps(a, c);
                    let hi = _mm256_unpackhi_ps(a, c);
                    _mm256_storeu_ps(d.add(2 * t), _mm256_permute2f128_ps::<0x20>(lo, hi));
                    _mm256_storeu_ps(d.add(2 * t + 8), _mm256_permute2f128_ps::<0x31>(lo, hi));
                    t += 8;
                }
            }
            4 => {
                while t + 8 <= n {
                    let p: [__m256; 4] = std::array::from_fn(|q| load(q, t));
                    let pd = _mm256_castps_pd;
                    // (a0 b0 a1 b1 | a4 b4 a5 b5), (a2 b2 a3 b3 | ...), same for c d.
                    let ab_lo = pd(_mm256_unpacklo_ps(p[0], p[1]));
                    let ab_hi = pd(_mm256_unpackhi_ps(p[0], p[1]));
                    let cd_lo = pd(_mm256_unpacklo_ps(p[2], p[3]));
                    let cd_hi = pd(_mm256_unpackhi_ps(p[2], p[3]));
                    // Quads (t | t+4), (t+1 | t+5), (t+2 | t+6), (t+3 | t+7).
                    let q0 = _mm256_castpd_ps(_mm256_unpacklo_pd(ab_lo, cd_lo));
                    let q1 = _mm256_castpd_ps(_mm256_unpackhi_pd(ab_lo, cd_lo));
                    let q2 = _mm256_castpd_ps(_mm256_unpacklo_pd(ab_hi, cd_hi));
                    let q3 = _mm256_castpd_ps(_mm256_unpackhi_pd(ab_hi, cd_hi));
                    _mm256_storeu_ps(d.add(4 * t), _mm256_permute2f128_ps::<0x20>(q0, q1));
                    _mm256_storeu_ps(d.add(4 * t + 8), _mm256_permute2f128_ps::<0x20>(q2, q3));
                    _mm256_storeu_ps(d.add(4 * t + 16), _mm256_permute2f128_ps::<0x31>(q0, q1));
                    _mm256_storeu_ps(d.add(4 * t + 24), _mm256_permute2f128_ps::<0x31>(q2, q3));
                    t += 8;
                }
            }
            _ => {}
        }
    }
    for (k, out) in dst.iter_mut().enumerate().skip(m * t) {
        *out = bias + src[(k % m) * stride + k / m];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 phase splits and joins against their definitions, for both
    /// tile sizes, lengths with and without a vector tail.
    #[test]
    fn phase_splits_and_joins_match_their_definition() {
        if !direct::available() {
            eprintln!("phase_splits_and_joins_match_their_definition: skipped, no AVX2");
            return;
        }
        for m in [2, 4] {
            for tiles in [1, 7, 8, 9, 16, 23, 32] {
                let stride = tiles + 1;
                let row: Vec<f32> = (0..m * tiles + 2).map(|c| c as f32 * 1.5 - 3.0).collect();
                let mut phases = vec![f32::NAN; m * stride];
                // SAFETY: AVX2 checked above.
                unsafe { deinterleave(m, &row, &mut phases, stride) };
                for (c, &value) in row.iter().enumerate() {
                    assert_eq!(
                        phases[(c % m) * stride + c / m],
                        value,
                        "m {m} tiles {tiles} column {c}"
                    );
                }
                let src: Vec<f32> = (0..m * stride).map(|k| k as f32 * 0.25 + 1.0).collect();
                for cols in [m * tiles, m * tiles - 1] {
                    let mut dst = vec![f32::NAN; cols];
                    // SAFETY: AVX2 checked above.
                    unsafe { interleave(m, &src, stride, tiles, 0.5, &mut dst) };
                    for (k, &value) in dst.iter().enumerate() {
                        assert_eq!(
                            value,
                            0.5 + src[(k % m) * stride + k / m],
                            "m {m} tiles {tiles} pixel {k}"
                        );
                    }
                }
            }
        }
    }
}
