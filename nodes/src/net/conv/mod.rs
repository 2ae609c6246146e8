//! A faster CPU convolution: im2col into the layout the
//! `gemm` crate's microkernels read without repacking, then one GEMM per
//! column tile, written straight into the NCHW output with the bias
//! pre-filled. burn flex's convolution spends about half its time packing
//! its im2col matrix (measured with `perf` on the network); this path
//! avoids that. Under autodiff (training) the same forward runs as a burn
//! backend extension with a hand-written backward on the same GEMM: the
//! weight gradient `dY · colsᵀ`, the input gradient `col2im(Wᵀ · dY)`, both
//! split over threads by rows (burn flex's own backward is a direct,
//! single-threaded convolution). It runs where it is exact and useful: the
//! CPU backend, f32, one group, explicit symmetric padding. Everything
//! else, and the reference the tests compare against, is `Conv2d::forward`.

use burn::backend::autodiff::{
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

/// Values of the largest im2col tile (16 MiB of f32).
const TILE_VALUES: usize = 1 << 22;

/// `conv.forward(x)`, on the fast path where it applies.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    conv2d_path(conv, x, ConvPath::Auto)
}

/// Which CPU convolution runs (benchmarks and tests compare them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvPath {
    /// The direct kernel where the CPU has it and the shape suits it, else
    /// im2col + GEMM; burn's own where neither applies.
    Auto,
    /// The direct AVX2 kernel (falls back to `Auto` where it cannot run).
    Direct,
    /// im2col + GEMM.
    Gemm,
    /// burn's `Conv2d::forward`, the reference.
    Burn,
}

/// Whether this CPU runs the direct convolution kernel (AVX2 and FMA).
pub fn direct_available() -> bool {
    direct::available()
}

/// `conv.forward(x)` on `path`. Under autodiff the GEMM extension op runs
/// (its forward on the direct kernel where `Auto` would choose it).
pub fn conv2d_path(conv: &Conv2d, x: Tensor<4>, path: ConvPath) -> Tensor<4> {
    if path == ConvPath::Burn {
        return conv.forward(x);
    }
    match fast_geometry(conv, &x) {
        Some(g) if x.device().is_autodiff() => {
            differentiable(conv.weight.val(), bias_of(conv, &g, &x), x, g)
        }
        Some(g) => fast(
            conv.weight.val(),
            conv.bias.as_ref().map(|b| b.val()),
            x,
            g,
            path,
        ),
        None => conv.forward(x),
    }
}

/// `convs[i].forward(x)` for every i, as one convolution when they have one
/// geometry (the ConvGRU's z and r gates): their weights stacked along the
/// output channels, so the input is unfolded once and one GEMM with more
/// rows runs. Exact: each output channel is its own dot products.
pub fn conv2d_stacked(convs: &[&Conv2d], x: Tensor<4>) -> Vec<Tensor<4>> {
    let same = convs.windows(2).all(|w| {
        let (a, b) = (w[0], w[1]);
        a.weight.dims()[1..] == b.weight.dims()[1..]
            && a.stride == b.stride
            && a.dilation == b.dilation
            && a.groups == b.groups
            && a.padding == b.padding
            && a.bias.is_some() == b.bias.is_some()
    });
    let geometry = convs.first().and_then(|c| fast_geometry(c, &x));
    let Some(mut g) = geometry.filter(|_| same && convs.len() > 1) else {
        return convs.iter().map(|c| conv2d(c, x.clone())).collect();
    };
    let outs: Vec<usize> = convs.iter().map(|c| c.weight.dims()[0]).collect();
    g.c_out = outs.iter().sum();
    let weight = Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0);
    let bias = convs
        .iter()
        .map(|c| c.bias.as_ref().map(|b| b.val()))
        .collect::<Option<Vec<_>>>()
        .map(|b| Tensor::cat(b, 0));
    let all = if x.device().is_autodiff() {
        let bias = bias.unwrap_or_else(|| Tensor::<1>::zeros([g.c_out], &x.device()));
        differentiable(weight, bias, x, g)
    } else {
        fast(weight, bias, x, g, ConvPath::Auto)
    };
    let mut start = 0;
    outs.iter()
        .map(|&n| {
            let part = all.clone().narrow(1, start, n);
            start += n;
            part
        })
        .collect()
}

/// The bias of `conv`, or a constant zero one (its gradient goes nowhere).
fn bias_of(conv: &Conv2d, g: &Geometry, x: &Tensor<4>) -> Tensor<1> {
    match &conv.bias {
        Some(b) => b.val(),
        None => Tensor::<1>::zeros([g.c_out], &x.device()),
    }
}

/// The autodiff path: the extension op on (x, weight, bias).
fn differentiable(weight: Tensor<4>, bias: Tensor<1>, x: Tensor<4>, g: Geometry) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as ConvGemmBackend>::conv_gemm(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        g.stride[0],
        g.stride[1],
        g.pad[0],
        g.pad[1],
        g.dilation[0],
        g.dilation[1],
    ))
}

/// The differentiable GEMM convolution: x (B, Cin, H, W), weight
/// (Cout, Cin, kh, kw), bias (Cout), stride, padding, dilation per axis.
#[backend_extension(Flex, Autodiff)]
pub trait ConvGemmBackend: Backend {
    #[allow(clippy::too_many_arguments)]
    fn conv_gemm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        stride_h: usize,
        stride_w: usize,
        pad_h: usize,
        pad_w: usize,
        dil_h: usize,
        dil_w: usize,
    ) -> FloatTensor<Self>;
}

/// The backward kernels behind [`ConvGemmBackend`] on autodiff.
pub trait ConvGemmGrads: Backend {
    /// (dx, dweight, dbias) for output gradient `grad`.
    fn conv_gemm_grads(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        spec: [usize; 6],
        need_x: bool,
    ) -> (
        Option<FloatTensor<Self>>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    );
}

use crate::tensor::flex::{contiguous_f32 as flex_f32, slice as flex_slice};

mod direct;
#[cfg(test)]
mod tests;

/// The geometry of x and weight shapes with `spec` = [stride h, w, pad h,
/// w, dilation h, w].
fn geometry_of(xs: &[usize], ws: &[usize], spec: [usize; 6]) -> Geometry {
    let out =
        |n: usize, k: usize, s: usize, d: usize, p: usize| (n + 2 * p - (d * (k - 1) + 1)) / s + 1;
    Geometry {
        batch: xs[0],
        c_in: xs[1],
        height: xs[2],
        width: xs[3],
        c_out: ws[0],
        kh: ws[2],
        kw: ws[3],
        stride: [spec[0], spec[1]],
        dilation: [spec[4], spec[5]],
        pad: [spec[2], spec[3]],
        out_h: out(xs[2], ws[2], spec[0], spec[4], spec[2]),
        out_w: out(xs[3], ws[3], spec[1], spec[5], spec[3]),
    }
}

impl ConvGemmBackend for Flex {
    fn conv_gemm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        stride_h: usize,
        stride_w: usize,
        pad_h: usize,
        pad_w: usize,
        dil_h: usize,
        dil_w: usize,
    ) -> FloatTensor<Self> {
        let [x, w, b] = [x, weight, bias].map(flex_f32);
        let g = geometry_of(
            &x.shape(),
            &w.shape(),
            [stride_h, stride_w, pad_h, pad_w, dil_h, dil_w],
        );
        let out = conv_on_host(
            flex_slice(&x),
            flex_slice(&w),
            Some(flex_slice(&b)),
            &g,
            ConvPath::Auto,
        );
        FlexTensor::from_data(TensorData::new(out, [g.batch, g.c_out, g.out_h, g.out_w]))
    }
}

impl ConvGemmGrads for Flex {
    fn conv_gemm_grads(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        spec: [usize; 6],
        need_x: bool,
    ) -> (
        Option<FloatTensor<Self>>,
        FloatTensor<Self>,
        FloatTensor<Self>,
    ) {
        let [x, w, dy] = [x, weight, grad].map(flex_f32);
        let (xs, ws) = (x.shape().to_vec(), w.shape().to_vec());
        let g = geometry_of(&xs, &ws, spec);
        let (dx, dw, db) =
            conv2d_grads_host(flex_slice(&x), flex_slice(&w), flex_slice(&dy), &g, need_x);
        (
            dx.map(|v| FlexTensor::from_data(TensorData::new(v, xs))),
            FlexTensor::from_data(TensorData::new(dw, ws)),
            FlexTensor::from_data(TensorData::new(db, [g.c_out])),
        )
    }
}

impl<B: Backend + ConvGemmBackend + ConvGemmGrads, C: CheckpointStrategy> ConvGemmBackend
    for Autodiff<B, C>
{
    fn conv_gemm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        stride_h: usize,
        stride_w: usize,
        pad_h: usize,
        pad_w: usize,
        dil_h: usize,
        dil_w: usize,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct ConvBackward;
        impl<B: Backend + ConvGemmGrads> Backward<B, 3> for ConvBackward {
            /// x, weight, spec.
            type State = (FloatTensor<B>, FloatTensor<B>, [usize; 6]);

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node_x, node_w, node_b] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x, w, spec) = ops.state;
                let (dx, dw, db) = B::conv_gemm_grads(x, w, grad, spec, node_x.is_some());
                if let (Some(node), Some(dx)) = (node_x, dx) {
                    grads.register::<B>(node.id, dx);
                }
                if let Some(node) = node_w {
                    grads.register::<B>(node.id, dw);
                }
                if let Some(node) = node_b {
                    grads.register::<B>(node.id, db);
                }
            }
        }
        let spec = [stride_h, stride_w, pad_h, pad_w, dil_h, dil_w];
        match ConvBackward
            .prepare::<C>([x.node(), weight.node(), bias.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let out = B::conv_gemm(
                    x.primitive().clone(),
                    weight.primitive().clone(),
                    bias.primitive().clone(),
                    stride_h,
                    stride_w,
                    pad_h,
                    pad_w,
                    dil_h,
                    dil_w,
                );
                prep.finish((x.into_primitive(), weight.into_primitive(), spec), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv_gemm(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
                stride_h,
                stride_w,
                pad_h,
                pad_w,
                dil_h,
                dil_w,
            )),
        }
    }
}

/// Row blocks `[r0, r1)` of `rows`, about two per thread.
fn row_blocks(rows: usize) -> Vec<(usize, usize)> {
    let threads = rayon::current_num_threads().max(1);
    let step = rows.div_ceil(2 * threads).max(1);
    (0..rows)
        .step_by(step)
        .map(|r| (r, (r + step).min(rows)))
        .collect()
}

/// The gradients of the convolution for output gradient `dy` (NCHW):
/// (dx if asked, dweight, dbias), per image of the batch:
/// `dW += dY · colsᵀ`, `dcols = Wᵀ · dY`, `dx = col2im(dcols)`.
fn conv2d_grads_host(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    g: &Geometry,
    need_x: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let k = g.c_in * g.kh * g.kw;
    let pixels = g.out_h * g.out_w;
    let plane = g.height * g.width;
    let mut dw = vec![0.0f32; g.c_out * k];
    let mut db = vec![0.0f32; g.c_out];
    let mut dx = need_x.then(|| vec![0.0f32; g.batch * g.c_in * plane]);
    let mut cols = vec![0.0f32; k * pixels];
    let mut dcols = if need_x {
        vec![0.0f32; k * pixels]
    } else {
        vec![]
    };
    for b in 0..g.batch {
        let xb = &x[b * g.c_in * plane..][..g.c_in * plane];
        let dyb = &dy[b * g.c_out * pixels..][..g.c_out * pixels];
        for (c, d) in db.iter_mut().enumerate() {
            *d += dyb[c * pixels..][..pixels].iter().sum::<f32>();
        }
        im2col_parallel(xb, g, &mut cols);
        let dw_addr = dw.as_mut_ptr() as usize;
        row_blocks(g.c_out).into_par_iter().for_each(|(r0, r1)| {
            // SAFETY: disjoint row blocks of dW (c_out x k, row stride k);
            // dY rows r0..r1 (stride pixels) and cols (k x pixels) are read only.
            unsafe {
                gemm::gemm(
                    r1 - r0,
                    k,
                    pixels,
                    (dw_addr as *mut f32).add(r0 * k),
                    1,
                    k as isize,
                    true,
                    dyb.as_ptr().add(r0 * pixels),
                    1,
                    pixels as isize,
                    cols.as_ptr(),
                    pixels as isize,
                    1,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        });
        if let Some(dx) = dx.as_mut() {
            let dc_addr = dcols.as_mut_ptr() as usize;
            row_blocks(k).into_par_iter().for_each(|(r0, r1)| {
                // SAFETY: disjoint row blocks of dcols (k x pixels); Wᵀ rows
                // r0..r1 are columns of W (c_out x k, row stride k).
                unsafe {
                    gemm::gemm(
                        r1 - r0,
                        pixels,
                        g.c_out,
                        (dc_addr as *mut f32).add(r0 * pixels),
                        1,
                        pixels as isize,
                        false,
                        w.as_ptr().add(r0),
                        k as isize,
                        1,
                        dyb.as_ptr(),
                        1,
                        pixels as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
            });
            let dxb = &mut dx[b * g.c_in * plane..][..g.c_in * plane];
            let taps = g.kh * g.kw;
            dxb.par_chunks_mut(plane)
                .zip(dcols.par_chunks(taps * pixels))
                .for_each(|(dst, rows)| col2im_channel(rows, g, dst));
        }
    }
    (dx, dw, db)
}

/// im2col of a whole image (k x pixels), channels split over threads.
fn im2col_parallel(x: &[f32], g: &Geometry, cols: &mut [f32]) {
    let pixels = g.out_h * g.out_w;
    let plane = g.height * g.width;
    let taps = g.kh * g.kw;
    let one = Geometry { c_in: 1, ..*g };
    cols.par_chunks_mut(taps * pixels)
        .enumerate()
        .for_each(|(c, dst)| im2col(&x[c * plane..][..plane], &one, 0, pixels, dst));
}

/// Add the im2col rows of one input channel (taps x pixels) back into its plane.
fn col2im_channel(rows: &[f32], g: &Geometry, dst: &mut [f32]) {
    let pixels = g.out_h * g.out_w;
    for i in 0..g.kh {
        for j in 0..g.kw {
            let row = &rows[(i * g.kw + j) * pixels..][..pixels];
            let dy = (i * g.dilation[0]) as isize - g.pad[0] as isize;
            let dx = (j * g.dilation[1]) as isize - g.pad[1] as isize;
            for oy in 0..g.out_h {
                let y = (oy * g.stride[0]) as isize + dy;
                if y < 0 || y >= g.height as isize {
                    continue;
                }
                let drow = &mut dst[y as usize * g.width..][..g.width];
                let src = &row[oy * g.out_w..][..g.out_w];
                for (ox, v) in src.iter().enumerate() {
                    let xx = (ox * g.stride[1]) as isize + dx;
                    if xx >= 0 && xx < g.width as isize {
                        drow[xx as usize] += v;
                    }
                }
            }
        }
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
    if x.dtype() != DType::F32 || !crate::tensor::device::on_cpu(&device) || conv.groups != 1 {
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

fn fast(
    weight: Tensor<4>,
    bias: Option<Tensor<1>>,
    x: Tensor<4>,
    g: Geometry,
    path: ConvPath,
) -> Tensor<4> {
    let device = x.device();
    let input = host(x);
    let weight = host(weight);
    let bias: Option<Vec<f32>> =
        bias.and_then(|b| b.into_data().convert::<f32>().try_into_vec::<f32>().ok());
    let out = conv_on_host(&input, &weight, bias.as_deref(), &g, path);
    Tensor::from_data(
        TensorData::new(out, [g.batch, g.c_out, g.out_h, g.out_w]),
        &device,
    )
}

/// The convolution on host NCHW data by `path` (`Burn` is not a host path:
/// it means `Auto` here).
fn conv_on_host(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    path: ConvPath,
) -> Vec<f32> {
    if path != ConvPath::Gemm && direct::suits(g) {
        let packed = direct::pack_weights(weight, g);
        direct::conv2d_direct(input, &packed, bias, g)
    } else {
        conv2d_host(input, weight, bias, g)
    }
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
    tiles.par_iter().for_each(|&(b, p0)| {
        with_scratch(if identity { 0 } else { k * tile }, |col| {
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
        })
    });
    out
}

thread_local! {
    /// Each worker's im2col buffer, kept between calls (a fresh one per
    /// tile costs page faults on every convolution).
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `f` on `len` values of this thread's scratch buffer (contents
/// unspecified: `f` writes before it reads).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, 0.0);
        }
        f(&mut s[..len])
    })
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
