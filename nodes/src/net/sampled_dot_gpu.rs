//! The fused correlation sampling on wgpu (any CubeCL runtime): one GPU
//! thread per (batch, hypothesis, reference pixel) walks the four bilinear
//! corners and the channels, with the semantics of the CPU kernel in
//! `sampled_dot.rs` (same corner order and weights; outside corners and
//! non-finite positions contribute 0). Inference only: under autodiff the
//! composed op runs on wgpu (a scatter-free backward is future work), and
//! tests compare this kernel with the composed op on the same device.

use burn::backend::tensor::FloatTensor;
use burn::tensor::DType;
use burn_cubecl::CubeBackend;
use burn_cubecl::cubecl;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_dtype;
use burn_cubecl::tensor::CubeTensor;
use cubecl::{calculate_cube_count_elemwise, prelude::*};

#[cube(launch)]
fn sampled_dot_kernel(
    reference: &Tensor<f32>, // (B, P, C)
    neighbour: &Tensor<f32>, // (B, H2, W2, C)
    xs: &Tensor<f32>,        // (B, K, P)
    ys: &Tensor<f32>,        // (B, K, P)
    out: &mut Tensor<f32>,   // (B, K, P)
) {
    let idx = ABSOLUTE_POS;
    if idx >= out.len() {
        terminate!();
    }
    let pixels = reference.shape(1);
    let channels = reference.shape(2);
    let height = neighbour.shape(1);
    let width = neighbour.shape(2);
    let hypotheses = xs.shape(1);
    let p = idx % pixels;
    let b = idx / pixels / hypotheses;
    let x = xs[idx];
    let y = ys[idx];
    let mut total = 0.0f32;
    // NaN fails every comparison, so a non-finite position samples nothing.
    if x > -1.0e30f32 && x < 1.0e30f32 && y > -1.0e30f32 && y < 1.0e30f32 {
        let x0f = x.floor();
        let y0f = y.floor();
        let dx = x - x0f;
        let dy = y - y0f;
        let x0 = i32::cast_from(x0f);
        let y0 = i32::cast_from(y0f);
        let r0 = (b * pixels + p) * channels;
        for corner in 0..4u32 {
            let ix = i32::cast_from(corner % 2);
            let iy = i32::cast_from(corner / 2);
            let cx = x0 + ix;
            let cy = y0 + iy;
            if cx >= 0 && cy >= 0 && cx < i32::cast_from(width) && cy < i32::cast_from(height) {
                // ix, iy are 0 or 1: these select 1 - d or d exactly.
                let fx = f32::cast_from(ix);
                let fy = f32::cast_from(iy);
                let wx = (1.0f32 - fx) * (1.0f32 - dx) + fx * dx;
                let wy = (1.0f32 - fy) * (1.0f32 - dy) + fy * dy;
                let n0 =
                    ((b * height + usize::cast_from(cy)) * width + usize::cast_from(cx)) * channels;
                let mut dot = 0.0f32;
                for c in 0..channels {
                    dot += reference[r0 + c] * neighbour[n0 + c];
                }
                total += dot * (wy * wx);
            }
        }
    }
    out[idx] = total;
}

/// Launches [`sampled_dot_kernel`]; inputs are made contiguous first.
pub fn sampled_dot_cube(
    reference: FloatTensor<CubeBackend>,
    neighbour: FloatTensor<CubeBackend>,
    x: FloatTensor<CubeBackend>,
    y: FloatTensor<CubeBackend>,
) -> FloatTensor<CubeBackend> {
    let [reference, neighbour, x, y]: [CubeTensor; 4] =
        [reference, neighbour, x, y].map(into_contiguous);
    let shape = x.meta.shape().clone();
    let out = empty_device_dtype(
        x.client.clone(),
        x.device.clone(),
        shape.clone(),
        DType::F32,
    );
    let n = shape.num_elements();
    let cube_dim = CubeDim::new(&x.client, n);
    let cube_count = calculate_cube_count_elemwise(&x.client, n, cube_dim);
    sampled_dot_kernel::launch(
        &out.client,
        cube_count,
        cube_dim,
        reference.into_tensor_arg(),
        neighbour.into_tensor_arg(),
        x.into_tensor_arg(),
        y.into_tensor_arg(),
        out.clone().into_tensor_arg(),
    );
    out
}
