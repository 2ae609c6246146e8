//! Host tensors: how values of a port type are seen as, and made from,
//! plain row-major tensors. Plugins exchange values with the host this way
//! (the C ABI's tensor views), and the shard store encodes such ports
//! through it; the node crates decide which port types qualify.

use crate::value::{PortType, Value};

pub use mvsflow_plugin_api::DType;

/// Row-major elements borrowed from a host value.
#[derive(Clone, Copy, Debug)]
pub enum HostData<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
    I32(&'a [i32]),
    U8(&'a [u8]),
}

/// A host value seen as a tensor: shape (outermost first) and elements.
#[derive(Clone, Debug)]
pub struct HostTensor<'a> {
    pub shape: Vec<usize>,
    pub data: HostData<'a>,
}

/// Row-major elements owned by the host (a copy of a plugin's output).
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I32(Vec<i32>),
    U8(Vec<u8>),
}

/// A tensor a plugin returned, copied out of the plugin's memory, with the
/// dtype and rank its port type declares.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorBuf {
    pub shape: Vec<usize>,
    pub data: TensorData,
}

/// How values of one port type cross the plugin boundary as tensors. Node
/// crates implement it for their types (a depth map is H×W f32) and
/// register it with [`Registry::register_tensor_port`].
pub trait TensorPort: Send + Sync {
    fn port_type(&self) -> PortType;
    fn dtype(&self) -> DType;
    /// Dimension names, outermost first (`["H", "W"]`); their count is the rank.
    fn dims(&self) -> &'static [&'static str];
    /// Borrow `v`'s elements, row-major.
    fn view<'a>(&self, v: &'a Value) -> Result<HostTensor<'a>, String>;
    /// Make a value from a tensor of this port's dtype and rank.
    fn value(&self, t: TensorBuf) -> Result<Value, String>;
}
