//! The tensor layer's helpers shared by `net`, `fusion` and `train`: from a
//! node's placement to a burn device (and the process GPU that burn
//! creates), host copies of tensors, flex host access for hand-written CPU
//! kernels, and the reader of the published code's parity vectors (tests
//! and the `parity` feature only).

pub mod device;
pub mod flex;
#[cfg(any(test, feature = "parity"))]
pub mod parity;

/// The largest absolute difference between two f32 tensors of one shape
/// (tests comparing a fast path with its reference).
#[cfg(test)]
pub(crate) fn max_abs_difference(
    a: &burn::tensor::TensorData,
    b: &burn::tensor::TensorData,
) -> f32 {
    assert_eq!(a.shape(), b.shape());
    let (a, b) = (
        a.try_to_vec::<f32>().expect("f32"),
        b.try_to_vec::<f32>().expect("f32"),
    );
    a.iter()
        .zip(&b)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}
