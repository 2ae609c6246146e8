//! What a node type declares about itself: its kind, ports, parameters (with types, defaults, ranges and docs), GPU support and weights.

use super::*;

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

pub(super) fn ser_port_type<S: serde::Serializer>(t: &PortType, s: S) -> Result<S::Ok, S::Error> {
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
    pub(super) fn new(name: &str, ty: ParamType, default: Option<ParamValue>, doc: &str) -> Self {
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
    /// Every parameter of a [`node_params!`](crate::node_params) struct.
    pub fn params(mut self, specs: Vec<ParamSpec>) -> Self {
        self.params.extend(specs);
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
