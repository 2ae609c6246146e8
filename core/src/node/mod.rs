//! The node contract: what a node type declares (its descriptor) and the
//! three shapes of node the executor runs — sources that emit one item per
//! reference view, per-item maps, and gathers that wait for every item.

use std::collections::BTreeMap;
use std::fmt;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;

use crate::device::Placement;
use crate::output::OutputLog;
use crate::param::{ParamType, ParamValue, Params, PathKind};
use crate::port::{Port, TypedValue};
use crate::resources::Resources;
use crate::value::{PortType, PortValue, Value};

mod descriptor;
mod error;
pub use descriptor::*;
pub use error::*;

/// The key of one item of the stream: a reference view.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ItemKey {
    /// Position in the source's order (0-based); decides processing order.
    pub index: usize,
    /// Stable name used in output file names (e.g. `00000003`).
    pub name: String,
}

impl ItemKey {
    pub fn new(index: usize, name: impl Into<String>) -> Self {
        ItemKey {
            index,
            name: name.into(),
        }
    }
}

impl fmt::Display for ItemKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name)
    }
}

/// The values on a node's connected input ports for one item.
#[derive(Clone, Debug, Default)]
pub struct Inputs {
    values: BTreeMap<String, Value>,
}

impl Inputs {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn insert(&mut self, port: impl Into<String>, v: Value) {
        self.values.insert(port.into(), v);
    }
    pub fn value(&self, port: &str) -> Option<&Value> {
        self.values.get(port)
    }
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Value)> {
        self.values.iter()
    }
    pub fn has(&self, port: &str) -> bool {
        self.values.contains_key(port)
    }
    /// The input `port`. Link-time type checks make a mismatch a
    /// programming error; it is still reported, never a panic.
    pub fn get<T: TypedValue>(&self, port: Port<T>) -> Result<&T, NodeError> {
        self.get_named(port.name())
    }

    /// The input `port`, shared.
    pub fn get_arc<T: TypedValue>(&self, port: Port<T>) -> Result<Arc<T>, NodeError> {
        self.get_arc_named(port.name())
    }

    /// The input `port` if it is connected (an optional input).
    pub fn get_opt<T: TypedValue>(&self, port: Port<T>) -> Result<Option<&T>, NodeError> {
        if self.has(port.name()) {
            self.get(port).map(Some)
        } else {
            Ok(None)
        }
    }

    /// The input named `port` as `T`, for ports known only at run time
    /// (plugins, generic sinks).
    pub fn get_named<T: PortValue>(&self, port: &str) -> Result<&T, NodeError> {
        let v = self
            .values
            .get(port)
            .ok_or_else(|| NodeError::msg(format!("input `{port}` is not connected")))?;
        v.downcast_ref::<T>()
            .ok_or_else(|| wrong_type::<T>(port, v))
    }

    pub fn get_arc_named<T: PortValue>(&self, port: &str) -> Result<Arc<T>, NodeError> {
        let v = self
            .values
            .get(port)
            .ok_or_else(|| NodeError::msg(format!("input `{port}` is not connected")))?;
        v.downcast_arc::<T>()
            .ok_or_else(|| wrong_type::<T>(port, v))
    }
    pub fn bytes(&self) -> usize {
        self.values.values().map(Value::bytes).sum()
    }
}

fn wrong_type<T>(port: &str, v: &Value) -> NodeError {
    let want = std::any::type_name::<T>();
    let want = want.rsplit("::").next().unwrap_or(want);
    NodeError::msg(format!(
        "input `{port}` holds a {}, not a {want}",
        v.port_type()
    ))
}

/// The inputs of a gather node: every item's inputs, in item order.
#[derive(Clone, Debug, Default)]
pub struct GatherInputs {
    pub items: Vec<(ItemKey, Inputs)>,
}

/// The values a node produced, by output port.
#[derive(Clone, Debug, Default)]
pub struct Outputs {
    pub values: Vec<(String, Value)>,
}

impl Outputs {
    pub fn new() -> Self {
        Self::default()
    }
    /// Set output `port` to `v`.
    pub fn with<T: TypedValue>(mut self, port: Port<T>, v: T) -> Self {
        self.values.push((port.name().into(), Value::new(v)));
        self
    }
    /// Set output `port` to a value shared with others.
    pub fn with_arc<T: TypedValue>(mut self, port: Port<T>, v: Arc<T>) -> Self {
        self.values.push((port.name().into(), Value::from_arc(v)));
        self
    }
    /// Set the output named `port` (ports known only at run time).
    pub fn with_named(mut self, port: &str, v: impl PortValue) -> Self {
        self.values.push((port.into(), Value::new(v)));
        self
    }
    pub fn with_value(mut self, port: &str, v: Value) -> Self {
        self.values.push((port.into(), v));
        self
    }
}

/// What a node sees while it runs.
pub struct RunCtx<'a> {
    pub node_id: &'a str,
    /// The item being processed; `None` for scene-level runs.
    pub item: Option<&'a ItemKey>,
    pub placement: &'a Placement,
    pub out_dir: &'a Path,
    pub(crate) outputs: &'a OutputLog,
    /// Set while training: the step the sample belongs to.
    pub train: Option<crate::train::TrainProgress>,
    /// The run's shared resources (see [`Resources`]).
    pub resources: &'a Resources,
}

impl RunCtx<'_> {
    /// Where `rel` lands inside the run's output directory.
    pub fn output_path(&self, rel: &Path) -> PathBuf {
        self.out_dir.join(rel)
    }

    /// Write `rel` (relative to the output directory) atomically: the
    /// content goes to a temporary file beside it, which is renamed over the
    /// target only when `write` succeeded. A failed or interrupted write
    /// never leaves a half-written file under the final name.
    pub fn write_atomic(
        &self,
        rel: &Path,
        write: impl FnOnce(&mut dyn io::Write) -> io::Result<()>,
    ) -> Result<PathBuf, NodeError> {
        let path = self.output_path(rel);
        crate::output::write_atomic(&path, write).map_err(|e| NodeError::io(&path, e))?;
        self.outputs.record(&path);
        Ok(path)
    }
}

/// What a node sees while it is built from its parameters.
pub struct BuildCtx<'a> {
    pub node_id: &'a str,
    /// The checkpoint this node borrows parameters from, if any.
    pub weights: Option<&'a crate::graph::WeightsRef>,
    /// Directory of the graph file that declared the node.
    pub graph_dir: &'a Path,
    pub placement: &'a Placement,
    /// Whether the node is built for training: learnable parameters go on
    /// an autodiff device and register with the run's training session (a
    /// resource the trainer reads).
    pub training: bool,
    /// The run's shared resources (see [`Resources`]): loaded checkpoints,
    /// the training session, caches. Validation builds nodes with
    /// resources of its own, dropped when it ends.
    pub resources: &'a Resources,
}

pub trait SourceNode: Send + Sync {
    /// The items this source emits, in processing order. Known up front so
    /// progress, sharding and resume can plan.
    fn items(&self) -> &[ItemKey];
    /// Produce the outputs of one item (called on the worker pool).
    fn load(&self, ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError>;
}

pub trait MapNode: Send + Sync {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError>;
    /// Writers: whether every file this node would write for `ctx.item`
    /// already exists, so `--resume` can skip it.
    fn outputs_exist(&self, _ctx: &RunCtx) -> bool {
        false
    }
    /// The working memory `run` will need for these inputs, in bytes, when
    /// the node can tell beforehand (the network: from the image size and
    /// the neighbour count). With `--memory-budget`, an item whose need is
    /// more than the budget leaves for the items in flight is refused
    /// before this node runs, with the budget it would need.
    fn working_memory(&self, _inputs: &Inputs) -> Option<u64> {
        None
    }
}

pub trait GatherNode: Send + Sync {
    fn run(&self, ctx: &RunCtx, inputs: &GatherInputs) -> Result<Outputs, NodeError>;
}

/// A built node instance.
pub enum NodeImpl {
    Source(Box<dyn SourceNode>),
    Map(Box<dyn MapNode>),
    Gather(Box<dyn GatherNode>),
}

/// A problem a node type finds in its parameters, or in how they fit the
/// nodes that feed it; `mvsflow validate` reports it at the parameter's
/// value (or at the node when `param` is `None`).
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    pub param: Option<String>,
    pub message: String,
    pub help: Option<String>,
}

impl Problem {
    /// A problem with the value of parameter `param`.
    pub fn param(param: &str, message: impl Into<String>) -> Self {
        Problem {
            param: Some(param.into()),
            message: message.into(),
            help: None,
        }
    }
    pub fn help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }
}

/// A node that feeds an input of the node being validated.
pub struct Upstream<'a> {
    /// The input port it feeds.
    pub port: &'a str,
    pub node_id: &'a str,
    pub type_name: &'a str,
    pub params: &'a Params,
}

/// What [`NodeFactory::validate`] sees besides the node's own parameters.
pub struct ValidateCtx<'a> {
    pub node_id: &'a str,
    pub upstream: Vec<Upstream<'a>>,
}

impl ValidateCtx<'_> {
    /// The node feeding input `port`, if it is connected.
    pub fn upstream(&self, port: &str) -> Option<&Upstream<'_>> {
        self.upstream.iter().find(|u| u.port == port)
    }
}

/// A node type in the registry.
pub trait NodeFactory: Send + Sync {
    fn descriptor(&self) -> NodeDescriptor;
    /// Rules of this node type beyond each parameter's type and range,
    /// checked before anything runs (`mvsflow validate`).
    fn validate(&self, _params: &Params, _ctx: &ValidateCtx) -> Vec<Problem> {
        Vec::new()
    }
    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError>;
}
