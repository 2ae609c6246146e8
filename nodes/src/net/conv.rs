//! A faster CPU convolution for inference: im2col into the layout the
//! `gemm` crate's microkernels read without repacking, then one GEMM per
//! column tile, written straight into the NCHW output with the bias
//! pre-filled. burn flex's convolution spends about half its time packing
//! its im2col matrix (measured with `perf` on the network); this path
//! avoids that. It runs where it is exact and useful: the CPU backend, f32,
//! no autodiff (training keeps burn's differentiable convolution), one
//! group, explicit symmetric padding. Everything else, and the reference
//! the tests compare against, is `Conv2d::forward`.

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

/// Values of the largest im2col tile (16 MiB of f32).
const TILE_VALUES: usize = 1 << 22;

/// `conv.forward(x)`, on the fast path where it applies.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    match fast_geometry(conv, &x) {
        Some(g) => fast(conv, x, g),
        None => conv.forward(x),
    }
}

#[derive(Clone, Copy, Debug)]
struct Geometry {
    batch: usize,
    c_in: usize,
    height: usize,
    width: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: [usize; 2],
    dilation: [usize; 2],
    pad: [usize; 2],
    out_h: usize,
    out_w: usize,
}

fn fast_geometry(conv: &Conv2d, x: &Tensor<4>) -> Option<Geometry> {
    let device = x.device();
    if device.is_autodiff()
        || x.dtype() != DType::F32
        || !crate::net::sampled_dot::fused_available(&device, DType::F32)
        || conv.groups != 1
    {
        return None;
    }
    let pad = match conv.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            [top, left]
        }
        PaddingConfig2d::Valid => [0, 0],
        _ => return None,
    };
    let [batch, c_in, height, width] = x.dims();
    let [c_out, wc_in, kh, kw] = conv.weight.dims();
    if wc_in != c_in {
        return None; // let burn report the mismatch
    }
    let out = |n: usize, k: usize, s: usize, d: usize, p: usize| {
        let span = d * (k - 1) + 1;
        (n + 2 * p).checked_sub(span).map(|v| v / s + 1)
    };
    let out_h = out(height, kh, conv.stride[0], conv.dilation[0], pad[0])?;
    let out_w = out(width, kw, conv.stride[1], conv.dilation[1], pad[1])?;
    Some(Geometry {
        batch,
        c_in,
        height,
        width,
        c_out,
        kh,
        kw,
        stride: conv.stride,
        dilation: conv.dilation,
        pad,
        out_h,
        out_w,
    })
}

fn host(t: Tensor<4>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap_or_default()
}

fn fast(conv: &Conv2d, x: Tensor<4>, g: Geometry) -> Tensor<4> {
    let device = x.device();
    let input = host(x);
    let weight = host(conv.weight.val());
    let bias: Option<Vec<f32>> = conv.bias.as_ref().and_then(|b| {
        b.val()
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .ok()
    });
    let out = conv2d_host(&input, &weight, bias.as_deref(), &g);
    Tensor::from_data(
        TensorData::new(out, [g.batch, g.c_out, g.out_h, g.out_w]),
        &device,
    )
}

/// The convolution on host NCHW data: column tiles of the output run in
/// parallel, each with its own im2col buffer and a single-threaded GEMM.
fn conv2d_host(input: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Geometry) -> Vec<f32> {
    let k = g.c_in * g.kh * g.kw;
    let pixels = g.out_h * g.out_w;
    let mut out = vec![0.0f32; g.batch * g.c_out * pixels];
    if let Some(bias) = bias {
        for (row, o) in out.chunks_mut(pixels.max(1)).enumerate() {
            o.fill(bias[row % g.c_out]);
        }
    }
    let identity = g.kh == 1
        && g.kw == 1
        && g.stride == [1, 1]
        && g.pad == [0, 0]
        && (g.out_h, g.out_w) == (g.height, g.width);
    // At least two tiles per thread, at most TILE_VALUES of im2col each.
    let threads = rayon::current_num_threads().max(1);
    let tile = pixels
        .div_ceil(2 * threads)
        .clamp(1, (TILE_VALUES / k.max(1)).max(16));
    let tiles: Vec<(usize, usize)> = (0..g.batch)
        .flat_map(|b| (0..pixels).step_by(tile).map(move |p0| (b, p0)))
        .collect();
    let dst_addr = out.as_mut_ptr() as usize;
    tiles.par_iter().for_each_init(
        || vec![0.0f32; if identity { 0 } else { k * tile }],
        |col, &(b, p0)| {
            let n = tile.min(pixels - p0);
            let x = &input[b * g.c_in * g.height * g.width..][..g.c_in * g.height * g.width];
            let (rhs, rhs_rs): (&[f32], usize) = if identity {
                (&x[p0..], pixels)
            } else {
                im2col(x, g, p0, n, &mut col[..k * n]);
                (&col[..k * n], n)
            };
            let dst = dst_addr as *mut f32;
            // dst (c_out x n, row stride `pixels`) += W (c_out x k) * rhs (k x n).
            // SAFETY: tiles are disjoint column ranges of disjoint batch
            // planes of `out`, which outlives the parallel loop; every
            // pointer/stride pair addresses inside its slice: dst rows start
            // at p0 and span n <= pixels - p0 columns, W is c_out x k
            // row-major, rhs is k rows of stride rhs_rs >= n.
            unsafe {
                gemm::gemm(
                    g.c_out,
                    n,
                    k,
                    dst.add(b * g.c_out * pixels + p0),
                    1,
                    pixels as isize,
                    bias.is_some(),
                    weight.as_ptr(),
                    1,
                    k as isize,
                    rhs.as_ptr(),
                    1,
                    rhs_rs as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        },
    );
    out
}

/// Output pixels `p0..p0 + n` of one image as a (k x n) matrix, row
/// `(c * kh + i) * kw + j` = input channel c shifted by kernel tap (i, j).
fn im2col(x: &[f32], g: &Geometry, p0: usize, n: usize, col: &mut [f32]) {
    let plane = g.height * g.width;
    col.chunks_mut(n).enumerate().for_each(|(row, dst)| {
        let c = row / (g.kh * g.kw);
        let (i, j) = ((row / g.kw) % g.kh, row % g.kw);
        let src = &x[c * plane..][..plane];
        let dy = (i * g.dilation[0]) as isize - g.pad[0] as isize;
        let dx = (j * g.dilation[1]) as isize - g.pad[1] as isize;
        let mut p = p0;
        let mut o = 0;
        while o < n {
            let (oy, ox) = (p / g.out_w, p % g.out_w);
            // The rest of this output row, at most what is left of the tile.
            let run = (g.out_w - ox).min(n - o);
            let y = (oy * g.stride[0]) as isize + dy;
            let row_dst = &mut dst[o..o + run];
            if y < 0 || y >= g.height as isize {
                row_dst.fill(0.0);
            } else {
                let src_row = &src[y as usize * g.width..][..g.width];
                // Output columns t whose input column (ox + t)·s + dx is
                // inside the row: t in [lo, hi).
                let s = g.stride[1] as isize;
                let first = ox as isize * s + dx;
                let lo = if first >= 0 {
                    0
                } else {
                    ((-first + s - 1) / s) as usize
                };
                let hi = if first >= g.width as isize {
                    0
                } else {
                    (((g.width as isize - 1 - first) / s + 1) as usize).min(run)
                };
                let lo = lo.min(hi);
                row_dst[..lo].fill(0.0);
                row_dst[hi..].fill(0.0);
                let start = (first + lo as isize * s) as usize;
                if s == 1 {
                    row_dst[lo..hi].copy_from_slice(&src_row[start..start + (hi - lo)]);
                } else {
                    for (t, v) in row_dst[lo..hi].iter_mut().enumerate() {
                        *v = src_row[start + t * s as usize];
                    }
                }
            }
            o += run;
            p += run;
        }
    });
}

#[cfg(test)]
mod tests {
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Device;

    use super::*;
    use crate::net::parity::{Recorded, check};

    fn values(t: Tensor<4>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32")
    }

    /// The fast path against burn's convolution over kernel sizes, strides,
    /// padding, dilation, bias and batch, including a tiled case.
    #[test]
    fn fast_conv_matches_burn() {
        let device = Device::flex();
        let cases: &[([usize; 4], usize, usize, usize, usize, usize, bool)] = &[
            // (x dims, c_out, kernel, stride, pad, dilation, bias)
            ([2, 3, 17, 23], 5, 7, 2, 3, 1, true),
            ([1, 8, 12, 10], 6, 3, 1, 1, 1, true),
            ([1, 8, 12, 10], 6, 3, 2, 1, 1, false),
            ([2, 5, 9, 11], 4, 1, 1, 0, 1, true),
            ([1, 4, 9, 11], 3, 1, 2, 0, 1, true),
            ([1, 3, 15, 13], 2, 3, 1, 2, 2, true),
            ([1, 2, 8, 9], 3, 5, 1, 0, 1, true),
            ([1, 300, 40, 50], 3, 3, 1, 1, 1, true), // k * pixels > one tile
        ];
        for &(dims, c_out, k, s, p, d, bias) in cases {
            let conv = Conv2dConfig::new([dims[1], c_out], [k, k])
                .with_stride([s, s])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .with_dilation([d, d])
                .with_bias(bias)
                .init(&device);
            let x = Tensor::<4>::random(
                dims,
                burn::tensor::Distribution::Uniform(-1.0, 1.0),
                &device,
            );
            assert!(fast_geometry(&conv, &x).is_some(), "{dims:?} k{k}");
            let expected = values(conv.forward(x.clone()));
            let got = values(conv2d(&conv, x));
            let expected = Recorded {
                shape: vec![expected.len()],
                data: expected,
                data_f64: None,
            };
            check(
                &format!("conv {dims:?} -> {c_out}, k{k} s{s} p{p} d{d}"),
                &got,
                &expected,
                1e-5,
            );
        }
    }

    #[test]
    fn autodiff_and_other_devices_use_burn() {
        let conv = Conv2dConfig::new([2, 2], [3, 3]).init(&Device::flex().autodiff());
        let x = Tensor::<4>::zeros([1, 2, 5, 5], &Device::flex().autodiff());
        assert!(fast_geometry(&conv, &x).is_none());
    }
}
