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
//!
//! Where the CPU has AVX2 and FMA (checked at run time), kernels without
//! an im2col matrix take the shapes they suit, forward and backward:
//! `winograd` (3x3, stride 1, padding 1, at least 32 channels each side:
//! Winograd's F(4x4, 3x3), 1/4 of the multiply-adds; F(2x2, 3x3), 4/9, with
//! `MVSFLOW_WINOGRAD=2`), `pointwise` (1x1
//! without padding: a matrix product on the NCHW data),
//! `direct` (at least 8 output channels: a blocked padded input, 6 pixels
//! x 16 channels in registers; also the weight gradient and the input
//! gradient of stride-1 convolutions) and `narrow` (fewer than 8 output
//! channels: vectorised over pixels). im2col + GEMM stays the fallback and
//! the reference they are tested against (`MVSFLOW_CONV=gemm`).

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Tensor, TensorData};

mod autodiff;
mod direct;
mod gemm;
mod narrow;
mod pointwise;
#[cfg(test)]
mod tests;
mod winograd;

use autodiff::differentiable;
pub use autodiff::{ConvGemmBackend, ConvGemmGrads};
use gemm::conv2d_host;

/// `conv.forward(x)`, on the fast path where it applies; the environment
/// variable `MVSFLOW_CONV` = `direct`, `gemm` or `burn` forces a path for
/// the whole process (to compare them, or to rule a kernel out).
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    conv2d_path(conv, x, path_from_env())
}

/// The path `MVSFLOW_CONV` asks for (read once), `Auto` without it.
pub fn path_from_env() -> ConvPath {
    static PATH: std::sync::OnceLock<ConvPath> = std::sync::OnceLock::new();
    *PATH.get_or_init(|| match std::env::var("MVSFLOW_CONV").as_deref() {
        Ok("direct") => ConvPath::Direct,
        Ok("gemm") => ConvPath::Gemm,
        Ok("burn") => ConvPath::Burn,
        Ok("auto") | Err(_) => ConvPath::Auto,
        Ok(other) => {
            tracing::warn!(
                "MVSFLOW_CONV={other}: expected direct, gemm or burn; using the default"
            );
            ConvPath::Auto
        }
    })
}

/// Which CPU convolution runs (benchmarks and tests compare them).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvPath {
    /// The Winograd, pointwise or direct kernel where the CPU has them and
    /// the shape suits one, else im2col + GEMM; burn's own where neither
    /// applies.
    Auto,
    /// The direct AVX2 kernels: the pointwise one for 1x1s without
    /// padding, else the blocked one (falls back to `Auto` where neither
    /// can run).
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

/// `conv.forward(x)` on `path`. `Auto` (and everything under autodiff)
/// runs as the backend extension op, which reads the tensors' buffers in
/// place; the forced paths copy them out first (the benchmark's reference).
pub fn conv2d_path(conv: &Conv2d, x: Tensor<4>, path: ConvPath) -> Tensor<4> {
    if path == ConvPath::Burn {
        return conv.forward(x);
    }
    match fast_geometry(conv, &x) {
        Some(g) if x.device().is_autodiff() || path == ConvPath::Auto => {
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
    let Some(g) = stacked_geometry(convs, &x) else {
        return convs.iter().map(|c| conv2d(c, x.clone())).collect();
    };
    let all = stacked(convs, x, g);
    let mut start = 0;
    convs
        .iter()
        .map(|c| {
            let n = c.weight.dims()[0];
            let part = all.clone().narrow(1, start, n);
            start += n;
            part
        })
        .collect()
}

/// [`conv2d_stacked`]'s outputs as one tensor, concatenated along the
/// channels (as the stacked convolution computes them).
pub fn conv2d_stacked_whole(convs: &[&Conv2d], x: Tensor<4>) -> Tensor<4> {
    match stacked_geometry(convs, &x) {
        Some(g) => stacked(convs, x, g),
        None => Tensor::cat(convs.iter().map(|c| conv2d(c, x.clone())).collect(), 1),
    }
}

/// The geometry of `convs` stacked along their outputs, when they can run
/// as one convolution (same input channels, kernel, stride, dilation,
/// groups, padding and bias, on the default path).
fn stacked_geometry(convs: &[&Conv2d], x: &Tensor<4>) -> Option<Geometry> {
    let same = convs.windows(2).all(|w| {
        let (a, b) = (w[0], w[1]);
        a.weight.dims()[1..] == b.weight.dims()[1..]
            && a.stride == b.stride
            && a.dilation == b.dilation
            && a.groups == b.groups
            && a.padding == b.padding
            && a.bias.is_some() == b.bias.is_some()
    });
    if !same || convs.len() < 2 || path_from_env() != ConvPath::Auto {
        return None;
    }
    let mut g = fast_geometry(convs[0], x)?;
    g.c_out = convs.iter().map(|c| c.weight.dims()[0]).sum();
    Some(g)
}

/// The stacked convolution of `convs` with geometry `g`.
fn stacked(convs: &[&Conv2d], x: Tensor<4>, g: Geometry) -> Tensor<4> {
    let weight = Tensor::cat(convs.iter().map(|c| c.weight.val()).collect(), 0);
    let bias = convs
        .iter()
        .map(|c| c.bias.as_ref().map(|b| b.val()))
        .collect::<Option<Vec<_>>>()
        .map(|b| Tensor::cat(b, 0));
    let bias = bias.unwrap_or_else(|| Tensor::<1>::zeros([g.c_out], &x.device()));
    differentiable(weight, bias, x, g)
}

/// The bias of `conv`, or a constant zero one (its gradient goes nowhere).
fn bias_of(conv: &Conv2d, g: &Geometry, x: &Tensor<4>) -> Tensor<1> {
    match &conv.bias {
        Some(b) => b.val(),
        None => Tensor::<1>::zeros([g.c_out], &x.device()),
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

/// The host kernels, in the order [`kernel_for`] tries them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
    Winograd,
    Pointwise,
    Direct,
    Narrow,
    Gemm,
}

/// The kernel that runs `g` on `path` (`Burn` is not a host path: it means
/// `Auto` here). Winograd only on `Auto`: `Direct` keeps the direct kernel,
/// the reference the others are measured against.
fn kernel_for(g: &Geometry, path: ConvPath) -> Kernel {
    if path == ConvPath::Gemm {
        Kernel::Gemm
    } else if path != ConvPath::Direct && winograd::suits(g) {
        Kernel::Winograd
    } else if pointwise::suits(g) {
        Kernel::Pointwise
    } else if direct::suits(g) {
        Kernel::Direct
    } else if narrow::suits(g) {
        Kernel::Narrow
    } else {
        Kernel::Gemm
    }
}

/// The kernel `conv2d` runs for `conv` on `x`, for benchmarks to report:
/// `winograd`, `pointwise`, `direct`, `narrow`, `gemm` (im2col + GEMM) or
/// `burn` (where the fast path does not apply).
pub fn auto_kernel(conv: &Conv2d, x: &Tensor<4>) -> &'static str {
    match fast_geometry(conv, x).map(|g| kernel_for(&g, ConvPath::Auto)) {
        None => "burn",
        Some(Kernel::Winograd) => "winograd",
        Some(Kernel::Pointwise) => "pointwise",
        Some(Kernel::Direct) => "direct",
        Some(Kernel::Narrow) => "narrow",
        Some(Kernel::Gemm) => "gemm",
    }
}

/// The convolution on host NCHW data by `path`.
fn conv_on_host(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    g: &Geometry,
    path: ConvPath,
) -> Vec<f32> {
    match kernel_for(g, path) {
        Kernel::Winograd => winograd::conv2d_winograd(input, weight, bias, g),
        Kernel::Pointwise => pointwise::conv2d_pointwise(input, weight, bias, g),
        Kernel::Direct => {
            let packed = direct::pack_weights(weight, g);
            direct::conv2d_direct(input, &packed, bias, g)
        }
        Kernel::Narrow => narrow::conv2d_narrow(input, weight, bias, g),
        Kernel::Gemm => conv2d_host(input, weight, bias, g),
    }
}
