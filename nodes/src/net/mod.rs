//! The CER-MVS depth network (docs/reproduction.md): RAFT-style feature and
//! context encoders, the epipolar correlation volume with its cascade of
//! hypotheses, and the GRU update operator, on burn tensors so the same code
//! runs on the CPU (flex), on wgpu and under autodiff.

pub mod cascade;
pub mod context_encoder;
pub mod conv;
pub mod correlation;
pub mod encoder;
pub mod epipolar_volume;
pub mod feature_encoder;
pub mod forward;
pub mod gru_iterator;
pub mod host_ops;
pub mod inputs;
pub mod model;
pub mod profile;
pub mod sampled_dot;
#[cfg(feature = "gpu")]
pub mod sampled_dot_gpu;
pub mod update;
pub mod values;
pub mod vmath;
pub mod weights;
