//! The CER-MVS depth network (cer-mvs-reference.md): RAFT-style feature and
//! context encoders, the epipolar correlation volume with its cascade of
//! hypotheses, and the GRU update operator, on burn tensors so the same code
//! runs on the CPU (flex), on wgpu and under autodiff.

pub mod correlation;
pub mod encoder;
pub mod forward;
pub mod inputs;
pub mod model;
pub mod update;
pub mod weights;

#[cfg(test)]
pub(crate) mod parity;
