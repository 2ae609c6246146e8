//! The GEMM convolution as a differentiable burn backend extension: the
//! forward on the host paths, the backward on the GEMM (`gemm.rs`).

use burn::backend::autodiff::{
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, TensorData};

use super::gemm::conv2d_grads_host;
use super::{ConvPath, Geometry, conv_on_host};
use crate::tensor::flex::{contiguous_f32 as flex_f32, slice as flex_slice};

/// The convolution as the backend extension op on (x, weight, bias): the
/// host kernels read the flex buffers in place, and autodiff records it.
pub(super) fn differentiable(
    weight: Tensor<4>,
    bias: Tensor<1>,
    x: Tensor<4>,
    g: Geometry,
) -> Tensor<4> {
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
        // MVSFLOW_CONV=gemm keeps the whole backward on im2col + GEMM.
        let direct_dw = super::path_from_env() != ConvPath::Gemm;
        let (dx, dw, db) = conv2d_grads_host(
            flex_slice(&x),
            flex_slice(&w),
            flex_slice(&dy),
            &g,
            need_x,
            direct_dw,
        );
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
