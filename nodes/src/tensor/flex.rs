//! Host access to tensors of the flex CPU backend, for the hand-written
//! CPU kernels (correlation sampling, convolution, reprojection).

use burn::backend::flex::FlexTensor;
use burn::tensor::DType;

/// A flex tensor made contiguous f32 (copied only when strided or of another dtype).
pub fn contiguous_f32(t: FlexTensor) -> FlexTensor {
    let t = if t.is_contiguous() {
        t
    } else {
        t.to_contiguous()
    };
    if t.dtype() == DType::F32 {
        t
    } else {
        FlexTensor::from_data(t.into_data().convert::<f32>())
    }
}

/// The values of a tensor made by [`contiguous_f32`].
pub fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().unwrap_or(&[])
}
