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
use crate::value::{PortType, PortValue, Value};

/// How a node relates to the stream of items.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeKind {
    /// Emits one item per reference view (scene loaders).
    Source,
    /// Runs once per item (or once in all, when every input is scene-level).
    Map,
    /// Waits for all items of the scene, then runs once.
    Gather,
}

impl fmt::Display for NodeKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            NodeKind::Source => "source",
            NodeKind::Map => "per-item",
            NodeKind::Gather => "gather",
        })
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PortSpec {
    pub name: String,
    #[serde(serialize_with = "ser_port_type")]
    pub ty: PortType,
    pub doc: String,
    /// An optional input may be left unconnected.
    pub optional: bool,
}

fn ser_port_type<S: serde::Serializer>(t: &PortType, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(t.0)
}

impl PortSpec {
    pub fn new(name: &str, ty: PortType, doc: &str) -> Self {
        PortSpec {
            name: name.into(),
            ty,
            doc: doc.into(),
            optional: false,
        }
    }
    pub fn optional(mut self) -> Self {
        self.optional = true;
        self
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct ParamSpec {
    pub name: String,
    #[serde(rename = "type")]
    pub ty: ParamType,
    /// `None`: the parameter is required.
    pub default: Option<ParamValue>,
    /// Inclusive numeric range, for Int and Float parameters.
    pub range: Option<(f64, f64)>,
    pub doc: String,
}

impl ParamSpec {
    fn new(name: &str, ty: ParamType, default: Option<ParamValue>, doc: &str) -> Self {
        ParamSpec {
            name: name.into(),
            ty,
            default,
            range: None,
            doc: doc.into(),
        }
    }
    pub fn bool(name: &str, default: bool, doc: &str) -> Self {
        Self::new(name, ParamType::Bool, Some(ParamValue::Bool(default)), doc)
    }
    pub fn int(name: &str, default: i64, doc: &str) -> Self {
        Self::new(name, ParamType::Int, Some(ParamValue::Int(default)), doc)
    }
    pub fn required_int(name: &str, doc: &str) -> Self {
        Self::new(name, ParamType::Int, None, doc)
    }
    pub fn float(name: &str, default: f64, doc: &str) -> Self {
        Self::new(
            name,
            ParamType::Float,
            Some(ParamValue::Float(default)),
            doc,
        )
    }
    pub fn string(name: &str, default: &str, doc: &str) -> Self {
        Self::new(
            name,
            ParamType::Str,
            Some(ParamValue::Str(default.into())),
            doc,
        )
    }
    pub fn choice(name: &str, choices: &[&str], default: &str, doc: &str) -> Self {
        let choices = choices.iter().map(|c| c.to_string()).collect();
        Self::new(
            name,
            ParamType::Enum { choices },
            Some(ParamValue::Str(default.into())),
            doc,
        )
    }
    pub fn str_list(name: &str, choices: Option<&[&str]>, default: &[&str], doc: &str) -> Self {
        let choices = choices.map(|c| c.iter().map(|s| s.to_string()).collect());
        let default = default.iter().map(|s| s.to_string()).collect();
        Self::new(
            name,
            ParamType::StrList { choices },
            Some(ParamValue::StrList(default)),
            doc,
        )
    }
    pub fn float_list(name: &str, default: &[f64], doc: &str) -> Self {
        Self::new(
            name,
            ParamType::FloatList,
            Some(ParamValue::FloatList(default.to_vec())),
            doc,
        )
    }
    /// A required path to an existing file or directory (relative to the graph file).
    pub fn input_path(name: &str, kind: PathKind, doc: &str) -> Self {
        Self::new(name, ParamType::Path { path: kind }, None, doc)
    }
    /// An optional input path; empty string = not given.
    pub fn optional_input_path(name: &str, kind: PathKind, doc: &str) -> Self {
        Self::new(
            name,
            ParamType::Path { path: kind },
            Some(ParamValue::Path(PathBuf::new())),
            doc,
        )
    }
    /// An output path relative to the run's output directory.
    pub fn output_path(name: &str, default: &str, doc: &str) -> Self {
        Self::new(
            name,
            ParamType::Path {
                path: PathKind::Output,
            },
            Some(ParamValue::Path(default.into())),
            doc,
        )
    }
    pub fn range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }
}

/// A parameter range for people: `[0, 1e12]`, `>= 0` when there is no
/// upper bound worth printing (f64::MAX, inf), `<= 1` likewise below.
pub fn describe_range(lo: f64, hi: f64) -> String {
    let open = |x: f64| x.abs() >= 1e300;
    match (open(lo), open(hi)) {
        (false, true) => format!(">= {}", compact_number(lo)),
        (true, false) => format!("<= {}", compact_number(hi)),
        (true, true) => "any".into(),
        (false, false) => format!("[{}, {}]", compact_number(lo), compact_number(hi)),
    }
}

/// `1e12` rather than thirteen digits; plain below a million.
pub fn compact_number(x: f64) -> String {
    if x != 0.0 && (x.abs() >= 1e6 || x.abs() < 1e-4) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// Everything a node type declares about itself. `mvsflow nodes`, the
/// README tables and validation all read this.
#[derive(Clone, Debug, Serialize)]
pub struct NodeDescriptor {
    /// Registry name, `<group>.<node>`.
    pub name: String,
    /// One-line description.
    pub doc: String,
    pub kind: NodeKind,
    pub inputs: Vec<PortSpec>,
    pub outputs: Vec<PortSpec>,
    pub params: Vec<ParamSpec>,
    /// Whether the node has a GPU implementation (`device = "gpu"` allowed).
    pub gpu: bool,
    /// Whether the node borrows learnable parameters (`weights = "res:prefix"`).
    pub weights: bool,
    /// The plugin file the node type comes from; `None` for built-in nodes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub origin: Option<String>,
}

impl NodeDescriptor {
    pub fn new(name: &str, kind: NodeKind, doc: &str) -> Self {
        NodeDescriptor {
            name: name.into(),
            doc: doc.into(),
            kind,
            inputs: vec![],
            outputs: vec![],
            params: vec![],
            gpu: false,
            weights: false,
            origin: None,
        }
    }
    pub fn input(mut self, p: PortSpec) -> Self {
        self.inputs.push(p);
        self
    }
    pub fn output(mut self, p: PortSpec) -> Self {
        self.outputs.push(p);
        self
    }
    pub fn param(mut self, p: ParamSpec) -> Self {
        self.params.push(p);
        self
    }
    pub fn with_gpu(mut self) -> Self {
        self.gpu = true;
        self
    }
    pub fn with_weights(mut self) -> Self {
        self.weights = true;
        self
    }
    pub fn input_spec(&self, name: &str) -> Option<&PortSpec> {
        self.inputs.iter().find(|p| p.name == name)
    }
    pub fn output_spec(&self, name: &str) -> Option<&PortSpec> {
        self.outputs.iter().find(|p| p.name == name)
    }
    pub fn param_spec(&self, name: &str) -> Option<&ParamSpec> {
        self.params.iter().find(|p| p.name == name)
    }
}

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

/// An error raised by a node while building or running. The executor adds
/// the node id and item; the error itself names the file and line.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("{0}")]
    Msg(String),
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    File {
        path: PathBuf,
        line: Option<usize>,
        message: String,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
}

impl NodeError {
    pub fn msg(m: impl Into<String>) -> Self {
        NodeError::Msg(m.into())
    }
    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        NodeError::File {
            path: path.into(),
            line: None,
            message: message.into(),
        }
    }
    pub fn at_line(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        NodeError::File {
            path: path.into(),
            line: Some(line),
            message: message.into(),
        }
    }
    pub fn io(path: impl Into<PathBuf>, source: io::Error) -> Self {
        NodeError::Io {
            path: path.into(),
            source,
        }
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
    /// The input `port` as `T`. Link-time type checks make a mismatch a
    /// programming error; it is still reported, never a panic.
    pub fn get<T: PortValue>(&self, port: &str) -> Result<&T, NodeError> {
        let v = self
            .values
            .get(port)
            .ok_or_else(|| NodeError::msg(format!("input `{port}` is not connected")))?;
        v.downcast_ref::<T>().ok_or_else(|| {
            NodeError::msg(format!(
                "input `{port}` holds a {}, not the expected type",
                v.port_type()
            ))
        })
    }
    pub fn get_arc<T: PortValue>(&self, port: &str) -> Result<Arc<T>, NodeError> {
        let v = self
            .values
            .get(port)
            .ok_or_else(|| NodeError::msg(format!("input `{port}` is not connected")))?;
        v.downcast_arc::<T>().ok_or_else(|| {
            NodeError::msg(format!(
                "input `{port}` holds a {}, not the expected type",
                v.port_type()
            ))
        })
    }
    pub fn bytes(&self) -> usize {
        self.values.values().map(Value::bytes).sum()
    }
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
    pub fn with(mut self, port: &str, v: impl PortValue) -> Self {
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
    /// `Some(session)` when the node is built for training: learnable
    /// parameters go on an autodiff device and register with the session.
    pub training: Option<u64>,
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

/// A node type in the registry.
pub trait NodeFactory: Send + Sync {
    fn descriptor(&self) -> NodeDescriptor;
    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError>;
}
