//! 1x1 convolutions without padding (the encoders' shortcuts and
//! projections, the update block's first correlation layer): a matrix
//! product `out = W · X` read and written in the NCHW layout as it is. The
//! direct kernel would copy the input into its blocked layout and scatter
//! its output back, which for a 1x1 (c_in multiply-adds per output value,
//! not 9·c_in) costs about as much as the arithmetic.
//!
//! The microkernel computes 6 output channels times 16 consecutive pixels
//! (12 ymm accumulators, started at the bias) by loading 16 pixels of one
//! input channel as two vectors and broadcasting the 6 channels' weights,
//! for every input channel; weights are packed as `[block of 6][c_in][6]`
//! (zero past `c_out`). Work is split over tiles of [`TILE`] pixels, every
//! output channel of a tile in one job: the job first copies the tile's
//! input (the sampled pixels, where a stride skips some) into strips of
//! `[c_in][16]`, contiguous, so that every block of output channels reads
//! it in order from L1/L2. Read in place, the rows of one strip lie a
//! channel plane apart, at 96x128 or 240x320 features a multiple of
//! 4 KiB, and evict each other from the L1's sets: the copy made the
//! encoders' 64-channel 1x1s about 1.4x faster (alternating runs on 2 AMD
//! EPYC cores). x86-64 with AVX2 and FMA, chosen at run time.

use rayon::prelude::*;

use super::Geometry;
use super::direct::{self, Pooled, take_buffer};

/// Output channels per microkernel call (broadcast weights).
pub(super) const ROWS: usize = 6;
/// Output pixels per microkernel call: two 8-lane vectors.
pub(super) const LANES: usize = 16;
/// Pixels per job.
const TILE: usize = 64;

/// Whether this kernel suits `g` (and the CPU has it): a 1x1 without
/// padding and enough output channels for the blocks (fewer go to the
/// narrow kernel).
pub(super) fn suits(g: &Geometry) -> bool {
    g.kh == 1 && g.kw == 1 && g.pad == [0, 0] && g.c_out >= 8 && direct::available()
}

/// `weight` (c_out, c_in) as `[block][c_in][ROWS]`, zero past `c_out`, in
/// this thread's reused buffer (back to the pool when dropped).
fn pack(weight: &[f32], g: &Geometry) -> Pooled {
    let blocks = g.c_out.div_ceil(ROWS);
    let mut packed = take_buffer(blocks * g.c_in * ROWS);
    packed.fill(0.0);
    for co in 0..g.c_out {
        let (blk, r) = (co / ROWS, co % ROWS);
        for ci in 0..g.c_in {
            packed[(blk * g.c_in + ci) * ROWS + r] = weight[co * g.c_in + ci];
        }
    }
    packed
}

/// The convolution of NCHW `input` by `weight` (c_out, c_in, 1, 1); the
/// caller checked [`suits`].
pub(super) fn conv2d_pointwise(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    let pixels = g.out_h * g.out_w;
    let len = g.batch * g.c_out * pixels;
    let packed = pack(weight, g);
    let blocks = g.c_out.div_ceil(ROWS);
    let bias: Vec<f32> = (0..blocks * ROWS)
        .map(|co| match bias {
            Some(b) if co < g.c_out => b[co],
            _ => 0.0,
        })
        .collect();
    let in_image = g.c_in * g.height * g.width;
    // Not zeroed: every value is written exactly once below (each job
    // writes every channel of its tile).
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let out_addr = out.as_mut_ptr() as usize;
    let tiles = pixels.div_ceil(TILE);
    for b in 0..g.batch {
        let image = &input[b * in_image..][..in_image];
        (0..tiles).into_par_iter().for_each(|tile| {
            let p0 = tile * TILE;
            let n = TILE.min(pixels - p0);
            // SAFETY: image b's planes start inside the output's capacity.
            let dst = unsafe { (out_addr as *mut f32).add(b * g.c_out * pixels) };
            // The tile's input as strips of 16 pixels, each [c_in][16] and
            // contiguous (the last zero-padded): every block of output
            // channels reads it from L1/L2 in order. Read in place, the
            // channel rows lie `pixels` apart, often a multiple of 4 KiB,
            // and thrash the L1's sets.
            let strips = n.div_ceil(LANES);
            let strip_len = g.c_in * LANES;
            let mut xs = take_buffer(strips * strip_len);
            let plane = g.height * g.width;
            // Where a strided 1x1 samples the tile's pixels in a plane.
            let mut offsets = [0usize; TILE];
            if g.stride != [1, 1] {
                for (k, o) in offsets[..n].iter_mut().enumerate() {
                    let (oy, ox) = ((p0 + k) / g.out_w, (p0 + k) % g.out_w);
                    *o = oy * g.stride[0] * g.width + ox * g.stride[1];
                }
            }
            for ci in 0..g.c_in {
                let src = &image[ci * plane..][..plane];
                for s in 0..strips {
                    let d = &mut xs[s * strip_len + ci * LANES..][..LANES];
                    let first = p0 + s * LANES;
                    let m = LANES.min(p0 + n - first);
                    if g.stride == [1, 1] {
                        d[..m].copy_from_slice(&src[first..][..m]);
                    } else {
                        for (v, &o) in d[..m].iter_mut().zip(&offsets[s * LANES..]) {
                            *v = src[o];
                        }
                    }
                    d[m..].fill(0.0);
                }
            }
            for blk in 0..blocks {
                let rows = ROWS.min(g.c_out - blk * ROWS);
                let w = &packed[blk * g.c_in * ROWS..][..g.c_in * ROWS];
                let bias: &[f32; ROWS] = bias[blk * ROWS..][..ROWS].try_into().expect("ROWS");
                for s in 0..strips {
                    let q = s * LANES;
                    let m = LANES.min(n - q);
                    let xp = xs[s * strip_len..].as_ptr();
                    if m == LANES {
                        // SAFETY: `suits` checked AVX2 and FMA; the strip
                        // holds c_in rows of 16; pixels p0 + q .. + 16 <=
                        // pixels of the `rows` output rows from blk·6, in
                        // this job's tile.
                        unsafe {
                            kernel_avx2(
                                xp,
                                LANES,
                                w,
                                bias,
                                dst.add(blk * ROWS * pixels + p0 + q),
                                pixels,
                                rows,
                            );
                        }
                    } else {
                        let mut sums = [0.0f32; ROWS * LANES];
                        // SAFETY: as above, into a local block (row stride 16).
                        unsafe {
                            kernel_avx2(xp, LANES, w, bias, sums.as_mut_ptr(), LANES, rows);
                        }
                        for r in 0..rows {
                            let co = blk * ROWS + r;
                            for (k, &v) in sums[r * LANES..][..m].iter().enumerate() {
                                // SAFETY: channel co < c_out, pixel < pixels,
                                // inside this job's tile.
                                unsafe { *dst.add(co * pixels + p0 + q + k) = v };
                            }
                        }
                    }
                }
            }
        });
    }
    // SAFETY: the jobs wrote all `len` values (every image, tile, channel
    // and pixel of the tile), and f32 has no invalid bit patterns.
    unsafe { out.set_len(len) };
    out
}

/// `out[r][0..16]` = `bias[r]` + Σ over the `c_in` input rows of `x` (16
/// values each, `x_stride` apart) times `w[ci][r]`, for the first `rows`
/// of the 6 output rows (`out_stride` apart).
///
/// # Safety
/// The CPU has AVX2 and FMA; `x` holds `w.len() / 6` rows of 16 values at
/// that stride, `out` `rows` rows of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn kernel_avx2(
    x: *const f32,
    x_stride: usize,
    w: &[f32],
    bias: &[f32; ROWS],
    out: *mut f32,
    out_stride: usize,
    rows: usize,
) {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees the features and the bounds.
    unsafe {
        let mut acc: [[__m256; 2]; ROWS] = std::array::from_fn(|r| {
            let b = _mm256_set1_ps(bias[r]);
            [b, b]
        });
        let mut xp = x;
        for wc in w.chunks_exact(ROWS) {
            let x0 = _mm256_loadu_ps(xp);
            let x1 = _mm256_loadu_ps(xp.add(8));
            xp = xp.add(x_stride);
            for (a, wv) in acc.iter_mut().zip(wc) {
                let v = _mm256_broadcast_ss(wv);
                a[0] = _mm256_fmadd_ps(v, x0, a[0]);
                a[1] = _mm256_fmadd_ps(v, x1, a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate().take(rows) {
            _mm256_storeu_ps(out.add(r * out_stride), a[0]);
            _mm256_storeu_ps(out.add(r * out_stride + 8), a[1]);
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn kernel_avx2(
    _x: *const f32,
    _x_stride: usize,
    _w: &[f32],
    _bias: &[f32; ROWS],
    _out: *mut f32,
    _out_stride: usize,
    _rows: usize,
) {
    unreachable!("the pointwise kernel is chosen only on x86-64 with AVX2")
}
