//! Convolutions with fewer output channels than one vector of the direct
//! kernel (the disparity heads' 3x3 256 -> 1): vectorised over output
//! pixels instead of channels. For each output row and block of
//! [`PX`] pixels, every (input channel, tap) adds one broadcast weight
//! times [`PX`] contiguous input values to accumulators that stay in
//! registers; no im2col matrix (which for 256 -> 1 is 2304 x pixels,
//! written and read once for one dot product per pixel). Stride 1, any
//! kernel size, padding and dilation. Compiled for AVX2+FMA (chosen at run
//! time) and portably.

use rayon::prelude::*;

use super::Geometry;
use super::direct::{self, pad_with_slack};

/// Output pixels per block: four 8-lane vectors.
const PX: usize = 32;

/// Whether this kernel suits `g`: few output channels, stride 1.
pub(super) fn suits(g: &Geometry) -> bool {
    g.c_out < 8 && g.stride == [1, 1]
}

/// The convolution of NCHW `input` by `weight` (c_out, c_in, kh, kw); the
/// caller checked [`suits`].
pub(super) fn conv2d_narrow(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
) -> Vec<f32> {
    let out_plane = g.out_h * g.out_w;
    let mut out = vec![0.0f32; g.batch * g.c_out * out_plane];
    let in_image = g.c_in * g.height * g.width;
    let taps = g.c_in * g.kh * g.kw;
    let fma = direct::available();
    for (b, image) in out.chunks_mut((g.c_out * out_plane).max(1)).enumerate() {
        // A block at a row's end reads up to PX values past it.
        let slack = PX + (g.kw - 1) * g.dilation[1] + 1;
        let x = pad_with_slack(&input[b * in_image..][..in_image], g, slack);
        let rows = g.c_in * x.wp;
        // One job per (channel, output row); their rows are disjoint.
        image
            .par_chunks_mut(g.out_w.max(1))
            .enumerate()
            .for_each(|(job, dst)| {
                let (co, oy) = (job / g.out_h, job % g.out_h);
                let w = &weight[co * taps..][..taps];
                let add = bias.map_or(0.0, |b| b[co]);
                for ox0 in (0..g.out_w).step_by(PX) {
                    // Tap (ci, i, j) reads the padded row (oy + i·dy, ci)
                    // from column ox0 + j·dx.
                    let start =
                        |ci: usize, i: usize| (oy + i * g.dilation[0]) * rows + ci * x.wp + ox0;
                    let sums = if fma {
                        // SAFETY: `direct::available` checked AVX2 and FMA.
                        unsafe { block_fma(&x.data, w, g, &start) }
                    } else {
                        block(&x.data, w, g, &start, |a, x, w| a + x * w)
                    };
                    let n = PX.min(g.out_w - ox0);
                    for (d, s) in dst[ox0..ox0 + n].iter_mut().zip(sums) {
                        *d = s + add;
                    }
                }
            });
    }
    out
}

/// The sums of one block of [`PX`] output pixels: over every input
/// channel and tap, `acc = madd(acc, x, w)`.
#[inline(always)]
fn block(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    start: &impl Fn(usize, usize) -> usize,
    madd: impl Fn(f32, f32, f32) -> f32,
) -> [f32; PX] {
    let mut acc = [0.0f32; PX];
    let mut taps = w.iter();
    for ci in 0..g.c_in {
        for i in 0..g.kh {
            let row = start(ci, i);
            for j in 0..g.kw {
                let wv = *taps.next().unwrap_or(&0.0);
                let seg: &[f32; PX] = x[row + j * g.dilation[1]..][..PX]
                    .try_into()
                    .expect("PX values");
                for (a, &v) in acc.iter_mut().zip(seg) {
                    *a = madd(*a, v, wv);
                }
            }
        }
    }
    acc
}

/// [`block`] with fused multiply-adds on AVX2 vectors.
///
/// # Safety
/// The CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_fma(
    x: &[f32],
    w: &[f32],
    g: &Geometry,
    start: &impl Fn(usize, usize) -> usize,
) -> [f32; PX] {
    block(x, w, g, start, |a, x, w| x.mul_add(w, a))
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn block_fma(
    _x: &[f32],
    _w: &[f32],
    _g: &Geometry,
    _start: &impl Fn(usize, usize) -> usize,
) -> [f32; PX] {
    unreachable!("FMA is detected only on x86-64")
}
