//! The fused correlation sampling: for every reference pixel and hypothesis,
//! bilinearly sample the neighbour's feature map at the projected position
//! and dot it with the reference feature (the `alt_cuda_corr` kernel of the
//! reference, radius 0). One pass, no gathered `B x K x P x C` intermediate,
//! and a hand-written backward, so under autodiff the op keeps only its
//! inputs (O(C·h·w) plus the coordinates) instead of every gathered row.
//!
//! A burn backend extension: the CPU (`Flex`) implementation is plain Rust on
//! rayon with SIMD dot products selected at run time (AVX-512 or AVX2+FMA when
//! the CPU has them, portable code otherwise), and `Autodiff` wraps it with
//! its backward. Devices without an implementation (wgpu) use the op composed
//! from burn tensor ops in `correlation.rs`, which stays the reference; tests
//! there compare the two.
//!
//! Semantics (identical to the composed op): corner `(cx, cy)` of `(x, y)` has
//! weight `(1-dy)(1-dx), (1-dy)dx, dy(1-dx), dy dx` for the corners
//! `(0,0), (1,0), (0,1), (1,1)` in (x, y) offsets, summed in that order; a
//! corner outside the map contributes 0; a non-finite position contributes 0.
//! Gradients flow into both feature maps, never into the positions.

// The kernels take their geometry and buffers flat, as the CUDA kernel does.
#![allow(clippy::too_many_arguments)]

use burn::backend::autodiff::{
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;

use crate::tensor::device::on_cpu;
#[cfg(feature = "gpu")]
use crate::tensor::device::on_gpu;
use crate::tensor::flex::{contiguous_f32, slice};

mod cpu;
pub use cpu::*;

/// The forward op, routed by burn to the tensor's backend.
#[backend_extension(Flex, Autodiff)]
pub trait SampledDotBackend: Backend {
    /// `reference` (B, P, C), `neighbour` (B, H2, W2, C), positions `x`, `y`
    /// (B, K, P) in neighbour pixels → (B, K, P).
    fn sampled_dot(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// The forward without autodiff, on every device with a kernel: the CPU
/// and, with the `gpu` feature, wgpu (`sampled_dot_gpu.rs`).
#[backend_extension(Flex, Cube: cfg(feature = "gpu"))]
pub trait SampledDotInference: Backend {
    /// As [`SampledDotBackend::sampled_dot`].
    fn sampled_dot_inference(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

impl SampledDotInference for Flex {
    fn sampled_dot_inference(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        <Flex as SampledDotBackend>::sampled_dot(reference, neighbour, x, y)
    }
}

#[cfg(feature = "gpu")]
impl SampledDotInference for burn_cubecl::CubeBackend {
    fn sampled_dot_inference(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        crate::net::sampled_dot_gpu::sampled_dot_cube(reference, neighbour, x, y)
    }
}

/// The two adjoints, for the backends the forward has a kernel on.
pub trait SampledDotGrads: Backend {
    /// `grad` (B, K, P) → d/d reference (B, P, C).
    fn sampled_dot_grad_reference(
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// `grad` (B, K, P) → d/d neighbour (B, H2, W2, C).
    fn sampled_dot_grad_neighbour(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// Whether [`sampled_dot`] has a kernel for tensors on `device` in `dtype`:
/// f32 on the CPU backend (with or without autodiff) or, without autodiff,
/// on wgpu.
pub fn fused_available(device: &burn::tensor::Device, dtype: DType) -> bool {
    dtype == DType::F32 && (on_cpu(device) || (on_gpu(device) && !device.is_autodiff()))
}

#[cfg(not(feature = "gpu"))]
fn on_gpu(_device: &burn::tensor::Device) -> bool {
    false
}

/// The fused op on high-level tensors; call only where [`fused_available`].
/// Shapes as in [`SampledDotBackend::sampled_dot`]; the positions are detached.
pub fn sampled_dot(
    reference: Tensor<3>,
    neighbour: Tensor<4>,
    x: Tensor<3>,
    y: Tensor<3>,
) -> Tensor<3> {
    let (x, y) = (x.detach().into_dispatch(), y.detach().into_dispatch());
    if reference.device().is_autodiff() {
        Tensor::from_dispatch(<Dispatch as SampledDotBackend>::sampled_dot(
            reference.into_dispatch(),
            neighbour.into_dispatch(),
            x,
            y,
        ))
    } else {
        Tensor::from_dispatch(<Dispatch as SampledDotInference>::sampled_dot_inference(
            reference.into_dispatch(),
            neighbour.into_dispatch(),
            x,
            y,
        ))
    }
}

impl<B: Backend + SampledDotBackend + SampledDotGrads, C: CheckpointStrategy> SampledDotBackend
    for Autodiff<B, C>
{
    fn sampled_dot(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct SampledDotBackward;
        impl<B: Backend + SampledDotGrads> Backward<B, 2> for SampledDotBackward {
            /// Reference, neighbour, x, y.
            type State = (
                FloatTensor<B>,
                FloatTensor<B>,
                FloatTensor<B>,
                FloatTensor<B>,
            );

            fn backward(
                self,
                ops: Ops<Self::State, 2>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node_reference, node_neighbour] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (reference, neighbour, x, y) = ops.state;
                if let Some(node) = node_neighbour {
                    let g = B::sampled_dot_grad_neighbour(
                        reference,
                        neighbour.clone(),
                        x.clone(),
                        y.clone(),
                        grad.clone(),
                    );
                    grads.register::<B>(node.id, g);
                }
                if let Some(node) = node_reference {
                    let g = B::sampled_dot_grad_reference(neighbour, x, y, grad);
                    grads.register::<B>(node.id, g);
                }
            }
        }

        let x = x.into_primitive();
        let y = y.into_primitive();
        match SampledDotBackward
            .prepare::<C>([reference.node(), neighbour.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let out = B::sampled_dot(
                    reference.primitive().clone(),
                    neighbour.primitive().clone(),
                    x.clone(),
                    y.clone(),
                );
                let state = (reference.into_primitive(), neighbour.into_primitive(), x, y);
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::sampled_dot(
                reference.into_primitive(),
                neighbour.into_primitive(),
                x,
                y,
            )),
        }
    }
}
