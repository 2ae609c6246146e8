//! mvsflow-core: the graph language, the type system of ports, the node
//! contract, the registry and the executor. Nothing here knows about
//! multi-view stereo; every MVS concept lives in `mvsflow-nodes`.

pub mod codec;
pub mod device;
pub mod diag;
pub mod executor;
pub mod graph;
pub mod image_store;
pub mod node;
pub mod output;
pub mod param;
pub mod plugin;
pub mod port;
pub mod process;
pub mod registry;
pub mod resources;
pub mod rng;
pub mod shard;
pub mod tensor;
pub mod train;
pub mod value;

pub use device::{DeviceChoice, GpuContext, GpuError, Placement};
pub use diag::{Diagnostic, Diagnostics, SourceMap};
pub use executor::{ExecError, ExecOptions, RunFailure, RunReport};
pub use graph::{Graph, Loaded, WeightsRef};
pub use shard::Shard;

pub use node::{
    BuildCtx, GatherInputs, GatherNode, Inputs, ItemKey, MapNode, NodeDescriptor, NodeError,
    NodeFactory, NodeImpl, NodeKind, Outputs, ParamSpec, PortSpec, Problem, RunCtx, SourceNode,
    Upstream, ValidateCtx,
};
pub use param::{ParamType, ParamValue, Params, PathKind};
pub use port::{Port, TypedValue};
pub use registry::Registry;
pub use resources::Resources;
pub use train::{TrainLoop, TrainProgress, Trainer, TrainerSpec};
pub use value::{PortType, PortValue, Value};
#[cfg(test)]
mod tests;
