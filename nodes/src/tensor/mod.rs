//! The tensor layer's helpers shared by `net`, `fusion` and `train`: from a
//! node's placement to a burn device (and the process GPU that burn
//! creates), host copies of tensors, flex host access for hand-written CPU
//! kernels, and the reader of the published code's parity vectors (tests
//! and the `parity` feature only).

pub mod device;
pub mod flex;
#[cfg(any(test, feature = "parity"))]
pub mod parity;
