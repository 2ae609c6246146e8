//! The plugin host: loads shared libraries built against
//! `mvsflow-plugin-api`, checks their ABI version before any other call,
//! registers their nodes as `<plugin>.<node>`, and runs them with inputs
//! and outputs crossing as tensor views. A plugin is a trust boundary:
//! everything it returns is checked, every call is wrapped in
//! `catch_unwind`, and a library is never unloaded.
//!
//! Which port types cross as tensors is decided by the node crates
//! ([`TensorPort`]), so core stays free of any one domain.

use std::collections::HashSet;
use std::ffi::c_void;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use mvsflow_plugin_api as abi;
use mvsflow_plugin_api::{MAX_DIMS, ParamKind, Status, StrRef, TensorView};

use crate::graph::load::RESERVED_NODE_KEYS;
use crate::node::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, PortSpec, RunCtx,
};
use crate::param::{ParamType, ParamValue, Params};
use crate::registry::Registry;
use crate::value::{PortType, Value};

pub use mvsflow_plugin_api::{ABI_VERSION, DType};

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

/// Why a plugin could not be loaded or registered. Every message names the
/// plugin file, and the node where one is at fault.
#[derive(Debug, thiserror::Error)]
pub enum PluginError {
    #[error("plugin `{}` does not exist", path.display())]
    NotFound { path: PathBuf },
    #[error("cannot load plugin `{}`: {reason}", path.display())]
    Open { path: PathBuf, reason: String },
    #[error("`{}` is not an mvsflow plugin: it exports no `{symbol}` symbol (a plugin calls `mvsflow_plugin_api::export_plugin!`)", path.display(), symbol = abi::ENTRY_SYMBOL)]
    NoEntry { path: PathBuf },
    #[error("plugin `{}` was built for plugin ABI version {found}, but this mvsflow speaks version {expected}: rebuild the plugin against a mvsflow-plugin-api with ABI_VERSION = {expected}", path.display())]
    AbiMismatch {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("plugin `{}`{}: {message}", path.display(), node.as_ref().map(|n| format!(", node `{n}`")).unwrap_or_default())]
    Invalid {
        path: PathBuf,
        node: Option<String>,
        message: String,
    },
    #[error("plugin `{}`: node type `{name}` is already registered {by}", path.display())]
    Duplicate {
        path: PathBuf,
        name: String,
        by: String,
    },
}

/// A loaded library and its validated table. Libraries are leaked on
/// purpose: unloading code whose values or callbacks may still be alive is
/// the classic plugin crash.
struct Library {
    /// Canonical path: the identity of the library.
    canonical: PathBuf,
    name: String,
    version: String,
    info: &'static abi::PluginInfo,
}

// SAFETY: the plugin table is immutable and lives for the process (ABI
// contract: "stays valid and unchanged for the life of the process"), and
// its run functions may be called from any thread.
unsafe impl Send for Library {}
unsafe impl Sync for Library {}

/// Every library opened by this process, so opening one twice calls its
/// entry once.
fn libraries() -> &'static Mutex<Vec<Arc<Library>>> {
    static L: std::sync::OnceLock<Mutex<Vec<Arc<Library>>>> = std::sync::OnceLock::new();
    L.get_or_init(Default::default)
}

/// What loading a plugin added.
#[derive(Clone, Debug)]
pub struct Loaded {
    pub name: String,
    pub version: String,
    pub path: PathBuf,
    /// Registry names of its node types.
    pub nodes: Vec<String>,
}

/// Load the plugin at `path` and register its node types in `registry`.
/// Loading a library whose nodes are already registered from the same file
/// is a no-op; a name registered by anything else is an error.
pub fn load_plugin(registry: &mut Registry, path: &Path) -> Result<Loaded, PluginError> {
    let lib = open(path)?;
    register(registry, &lib, path)
}

fn register(
    registry: &mut Registry,
    lib: &Arc<Library>,
    path: &Path,
) -> Result<Loaded, PluginError> {
    let origin = lib.canonical.display().to_string();
    let factories = describe(lib, path, registry)?;
    let mut names = Vec::new();
    let mut fresh = Vec::new();
    for f in factories {
        let name = f.ty.descriptor.name.clone();
        if let Some(existing) = registry.get(&name) {
            match &existing.descriptor.origin {
                Some(o) if *o == origin => {}
                Some(o) => {
                    return Err(PluginError::Duplicate {
                        path: path.into(),
                        name,
                        by: format!("by plugin `{o}`"),
                    });
                }
                None => {
                    return Err(PluginError::Duplicate {
                        path: path.into(),
                        name,
                        by: "as a built-in node".into(),
                    });
                }
            }
        } else {
            fresh.push(f);
        }
        names.push(name);
    }
    for f in fresh {
        registry.register(Arc::new(f));
    }
    tracing::info!(plugin = %lib.name, version = %lib.version, path = %path.display(), "loaded plugin");
    Ok(Loaded {
        name: lib.name.clone(),
        version: lib.version.clone(),
        path: lib.canonical.clone(),
        nodes: names,
    })
}

fn open(path: &Path) -> Result<Arc<Library>, PluginError> {
    let canonical = path
        .canonicalize()
        .map_err(|_| PluginError::NotFound { path: path.into() })?;
    if !canonical.is_file() {
        return Err(PluginError::Open {
            path: path.into(),
            reason: "not a file".into(),
        });
    }
    let mut libs = libraries()
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(lib) = libs.iter().find(|l| l.canonical == canonical) {
        return Ok(lib.clone());
    }
    let invalid = |message: String| PluginError::Invalid {
        path: path.into(),
        node: None,
        message,
    };
    // SAFETY: loading a library runs its initialisers; that is what loading
    // a plugin means, and the user named this file as one.
    let lib = unsafe { libloading::Library::new(&canonical) }.map_err(|e| PluginError::Open {
        path: path.into(),
        reason: e.to_string(),
    })?;
    // Never unloaded (see `Library`).
    let lib: &'static libloading::Library = Box::leak(Box::new(lib));
    // SAFETY: the symbol's type is fixed by the ABI; a library exporting the
    // name with another type breaks the contract it claims to follow.
    let entry: abi::EntryFn = unsafe {
        *lib.get::<abi::EntryFn>(abi::ENTRY_SYMBOL.as_bytes())
            .map_err(|_| PluginError::NoEntry { path: path.into() })?
    };
    // SAFETY: the entry takes no arguments; a panic cannot unwind out of an
    // `extern "C"` function, but host-side unwinding is still caught.
    let info = catch_unwind(|| unsafe { entry() })
        .map_err(|_| invalid("its entry point panicked".into()))?;
    let lib = adopt(path, canonical, info)?;
    libs.push(lib.clone());
    Ok(lib)
}

/// Check the table an entry point returned: the ABI version first, then
/// the plugin's name and version.
fn adopt(
    path: &Path,
    canonical: PathBuf,
    info: *const abi::PluginInfo,
) -> Result<Arc<Library>, PluginError> {
    let invalid = |message: String| PluginError::Invalid {
        path: path.into(),
        node: None,
        message,
    };
    if info.is_null() {
        return Err(invalid(format!(
            "its entry point `{}` returned no plugin table (did describing the plugin panic?)",
            abi::ENTRY_SYMBOL
        )));
    }
    // SAFETY: non-null and, by the ABI, a static table whose first field is
    // the ABI version in every version; nothing else is read before it is checked.
    let found = unsafe { std::ptr::addr_of!((*info).abi_version).read() };
    if found != abi::ABI_VERSION {
        return Err(PluginError::AbiMismatch {
            path: path.into(),
            found,
            expected: abi::ABI_VERSION,
        });
    }
    // SAFETY: same version, so the layout is this crate's `PluginInfo`.
    let info: &'static abi::PluginInfo = unsafe { &*info };
    let name = text(info.name).map_err(|e| invalid(format!("plugin name: {e}")))?;
    if !is_identifier(&name) {
        return Err(invalid(format!(
            "plugin name `{name}` is not a valid namespace (lowercase letters, digits and `_`, starting with a letter)"
        )));
    }
    let version = text(info.version).map_err(|e| invalid(format!("plugin version: {e}")))?;
    Ok(Arc::new(Library {
        canonical,
        name,
        version,
        info,
    }))
}

/// Copy a plugin string (valid for the life of the table).
fn text(s: StrRef) -> Result<String, String> {
    // SAFETY: descriptor strings live as long as the plugin table.
    unsafe { s.to_str() }.map(str::to_string)
}

fn is_identifier(s: &str) -> bool {
    let mut chars = s.chars();
    chars.next().is_some_and(|c| c.is_ascii_lowercase())
        && chars.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

/// A plugin array as a slice (empty for count 0).
///
/// # Safety
/// `ptr` points to `count` elements that live as long as the plugin table.
unsafe fn array<'a, T>(ptr: *const T, count: usize, what: &str) -> Result<&'a [T], String> {
    if count == 0 {
        return Ok(&[]);
    }
    if ptr.is_null() {
        return Err(format!("{what}: null array with {count} entries"));
    }
    // SAFETY: by the caller's promise.
    Ok(unsafe { std::slice::from_raw_parts(ptr, count) })
}

/// Validate every node descriptor of `lib` and turn it into a factory.
fn describe(
    lib: &Arc<Library>,
    path: &Path,
    registry: &Registry,
) -> Result<Vec<PluginFactory>, PluginError> {
    let invalid = |node: Option<&str>, message: String| PluginError::Invalid {
        path: path.into(),
        node: node.map(String::from),
        message,
    };
    if let Some(builtin) = registry
        .descriptors()
        .find(|d| d.origin.is_none() && d.name.split('.').next() == Some(lib.name.as_str()))
    {
        return Err(invalid(
            None,
            format!(
                "its namespace `{}` is used by built-in nodes (`{}`); rename the plugin",
                lib.name, builtin.name
            ),
        ));
    }
    // SAFETY: the table's arrays live as long as the table.
    let descs = unsafe { array(lib.info.nodes, lib.info.node_count, "node list") }
        .map_err(|e| invalid(None, e))?;
    if descs.is_empty() {
        return Err(invalid(None, "it declares no nodes".into()));
    }
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    for (i, d) in descs.iter().enumerate() {
        let local = text(d.name).map_err(|e| invalid(None, format!("node {i}: name: {e}")))?;
        if !is_identifier(&local) {
            return Err(invalid(
                None,
                format!(
                    "node {i}: `{local}` is not a valid node name (lowercase letters, digits and `_`)"
                ),
            ));
        }
        let full = format!("{}.{local}", lib.name);
        if !seen.insert(full.clone()) {
            return Err(invalid(Some(&full), "declared twice".into()));
        }
        let f = node_factory(lib, d, &full, registry).map_err(|e| invalid(Some(&full), e))?;
        out.push(f);
    }
    Ok(out)
}

struct PortInfo {
    name: String,
    port: Arc<dyn TensorPort>,
    /// Outputs: index of the input whose shape this output has.
    like: Option<usize>,
}

struct ParamInfo {
    name: String,
    kind: ParamKind,
}

/// One plugin node type, ready to build instances.
struct PluginFactory {
    ty: Arc<NodeType>,
}

/// What a plugin node type's instances share.
struct NodeType {
    lib: Arc<Library>,
    descriptor: NodeDescriptor,
    run: abi::RunFn,
    user_data: *const c_void,
    inputs: Vec<PortInfo>,
    outputs: Vec<PortInfo>,
    params: Vec<ParamInfo>,
}

// SAFETY: `user_data` is the plugin's, handed back on every call; the ABI
// lets the host call run functions from any thread, concurrently.
unsafe impl Send for NodeType {}
unsafe impl Sync for NodeType {}

fn node_factory(
    lib: &Arc<Library>,
    d: &abi::NodeDesc,
    full: &str,
    registry: &Registry,
) -> Result<PluginFactory, String> {
    let run = d.run.ok_or("it has no run function")?;
    let doc = text(d.doc).map_err(|e| format!("doc: {e}"))?;
    let mut descriptor = NodeDescriptor::new(full, NodeKind::Map, &doc);
    descriptor.origin = Some(lib.canonical.display().to_string());
    // SAFETY (ports and params): arrays of the table, alive as long as it.
    let ins = unsafe { array(d.inputs, d.input_count, "inputs")? };
    let outs = unsafe { array(d.outputs, d.output_count, "outputs")? };
    let mut inputs = Vec::new();
    let mut outputs = Vec::new();
    for (what, list, target) in [("input", ins, &mut inputs), ("output", outs, &mut outputs)] {
        let mut names = HashSet::new();
        for p in list {
            let name = text(p.name).map_err(|e| format!("{what} name: {e}"))?;
            if name.is_empty() || !names.insert(name.clone()) {
                return Err(format!("{what} `{name}` is empty or declared twice"));
            }
            let ty = text(p.port_type).map_err(|e| format!("{what} `{name}`: type: {e}"))?;
            let port = registry.tensor_port(&ty).ok_or_else(|| {
                let known: Vec<&str> = registry.tensor_port_names().collect();
                format!(
                    "{what} `{name}` has port type `{ty}`, which does not cross the plugin boundary (types that do: {})",
                    if known.is_empty() { "none".to_string() } else { known.join(", ") }
                )
            })?;
            let pdoc = text(p.doc).map_err(|e| format!("{what} `{name}`: doc: {e}"))?;
            let like_name = text(p.shape_like).map_err(|e| format!("{what} `{name}`: {e}"))?;
            target.push((name, port, pdoc, like_name));
        }
    }
    let mut in_infos = Vec::new();
    for (name, port, pdoc, _) in inputs {
        descriptor = descriptor.input(PortSpec::new(&name, port.port_type(), &pdoc));
        in_infos.push(PortInfo {
            name,
            port,
            like: None,
        });
    }
    let mut out_infos = Vec::new();
    for (name, port, pdoc, like_name) in outputs {
        let like = if like_name.is_empty() {
            None
        } else {
            let i = in_infos
                .iter()
                .position(|p| p.name == like_name)
                .ok_or_else(|| {
                    format!("output `{name}` takes the shape of input `{like_name}`, which does not exist")
                })?;
            if in_infos[i].port.dims().len() != port.dims().len() {
                return Err(format!(
                    "output `{name}` ({}) cannot take the shape of input `{like_name}` ({}): their ranks differ",
                    port.port_type(),
                    in_infos[i].port.port_type()
                ));
            }
            Some(i)
        };
        descriptor = descriptor.output(PortSpec::new(&name, port.port_type(), &pdoc));
        out_infos.push(PortInfo { name, port, like });
    }
    // SAFETY: as above.
    let pdescs = unsafe { array(d.params, d.param_count, "params")? };
    let mut params = Vec::new();
    for p in pdescs {
        let (spec, info) = param_spec(p)?;
        if descriptor.param_spec(&spec.name).is_some() {
            return Err(format!("parameter `{}` declared twice", spec.name));
        }
        descriptor = descriptor.param(spec);
        params.push(info);
    }
    Ok(PluginFactory {
        ty: Arc::new(NodeType {
            lib: lib.clone(),
            descriptor,
            run,
            user_data: d.user_data,
            inputs: in_infos,
            outputs: out_infos,
            params,
        }),
    })
}

fn param_spec(p: &abi::ParamDesc) -> Result<(ParamSpec, ParamInfo), String> {
    let name = text(p.name).map_err(|e| format!("parameter name: {e}"))?;
    if !is_identifier(&name) || RESERVED_NODE_KEYS.contains(&name.as_str()) {
        return Err(format!(
            "parameter `{name}` is not a valid parameter name (or is one of the reserved keys {})",
            RESERVED_NODE_KEYS.join(", ")
        ));
    }
    let doc = text(p.doc).map_err(|e| format!("parameter `{name}`: doc: {e}"))?;
    let d = &p.default;
    let (ty, default) = match p.kind {
        ParamKind::FLOAT => (ParamType::Float, ParamValue::Float(d.float)),
        ParamKind::INT => (ParamType::Int, ParamValue::Int(d.int)),
        ParamKind::BOOL => (ParamType::Bool, ParamValue::Bool(d.boolean != 0)),
        ParamKind::STR => (
            ParamType::Str,
            ParamValue::Str(text(d.string).map_err(|e| format!("parameter `{name}`: {e}"))?),
        ),
        ParamKind(k) => return Err(format!("parameter `{name}` has unknown kind code {k}")),
    };
    let range = if p.has_range != 0 {
        // False for NaN bounds too.
        let ordered = p.min <= p.max;
        if !matches!(p.kind, ParamKind::FLOAT | ParamKind::INT) || !ordered {
            return Err(format!(
                "parameter `{name}`: a range needs a float or integer parameter and min <= max"
            ));
        }
        Some((p.min, p.max))
    } else {
        None
    };
    let required = p.required != 0;
    if let (false, Some((lo, hi))) = (required, range) {
        let x = match default {
            ParamValue::Float(x) => x,
            ParamValue::Int(i) => i as f64,
            _ => lo,
        };
        if !(lo..=hi).contains(&x) {
            return Err(format!(
                "parameter `{name}`: default {x} is outside its range [{lo}, {hi}]"
            ));
        }
    }
    let spec = ParamSpec {
        name: name.clone(),
        ty,
        default: (!required).then_some(default),
        range,
        doc,
    };
    Ok((spec, ParamInfo { name, kind: p.kind }))
}

impl NodeFactory for PluginFactory {
    fn descriptor(&self) -> NodeDescriptor {
        self.ty.descriptor.clone()
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let values = self
            .ty
            .params
            .iter()
            .map(|p| {
                Ok(match p.kind {
                    ParamKind::FLOAT => Owned::Float(params.float(&p.name)?),
                    ParamKind::INT => Owned::Int(params.int(&p.name)?),
                    ParamKind::BOOL => Owned::Bool(params.bool(&p.name)?),
                    _ => Owned::Str(params.str(&p.name)?.to_string()),
                })
            })
            .collect::<Result<Vec<_>, NodeError>>()?;
        Ok(NodeImpl::Map(Box::new(PluginNode {
            ty: self.ty.clone(),
            params: values,
        })))
    }
}

/// A parameter value owned by the host for the life of a node instance.
enum Owned {
    Float(f64),
    Int(i64),
    Bool(bool),
    Str(String),
}

impl Owned {
    fn to_abi(&self) -> abi::ParamValue {
        let mut v = abi::ParamValue {
            kind: ParamKind::FLOAT,
            float: 0.0,
            int: 0,
            boolean: 0,
            string: StrRef::EMPTY,
        };
        match self {
            Owned::Float(x) => v.float = *x,
            Owned::Int(i) => {
                v.kind = ParamKind::INT;
                v.int = *i;
            }
            Owned::Bool(b) => {
                v.kind = ParamKind::BOOL;
                v.boolean = u8::from(*b);
            }
            Owned::Str(s) => {
                v.kind = ParamKind::STR;
                v.string = StrRef::new(s);
            }
        }
        v
    }
}

/// An instance of a plugin node: its type and its parameter values.
struct PluginNode {
    ty: Arc<NodeType>,
    params: Vec<Owned>,
}

/// A view the plugin handed over; released exactly once, when dropped.
struct Handed(TensorView);

impl Drop for Handed {
    fn drop(&mut self) {
        if let Some(release) = self.0.release {
            // SAFETY: the ABI: the host calls `release(owner)` once per
            // output view, from any thread.
            unsafe { release(self.0.owner) };
        }
    }
}

/// Copy and release a plugin's error string.
fn take_error(e: &mut abi::OwnedStr) -> String {
    // SAFETY: the plugin's string is valid until released.
    let s = unsafe { e.text.to_str() }
        .map(str::to_string)
        .unwrap_or_else(|err| format!("(unreadable error message: {err})"));
    if let Some(release) = e.release.take() {
        // SAFETY: released once, as the ABI says.
        unsafe { release(e.owner) };
    }
    s
}

fn shape_text(shape: &[usize]) -> String {
    if shape.is_empty() {
        return "a scalar".into();
    }
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    dims.join("×")
}

fn input_view(t: &HostTensor) -> TensorView {
    let mut v = TensorView::EMPTY;
    let (dtype, data) = match t.data {
        HostData::F32(d) => (DType::F32, d.as_ptr().cast::<c_void>()),
        HostData::F64(d) => (DType::F64, d.as_ptr().cast()),
        HostData::I32(d) => (DType::I32, d.as_ptr().cast()),
        HostData::U8(d) => (DType::U8, d.as_ptr().cast()),
    };
    v.dtype = dtype;
    v.ndim = t.shape.len() as u32;
    let mut stride = 1i64;
    for d in (0..t.shape.len()).rev() {
        v.shape[d] = t.shape[d] as u64;
        v.strides[d] = stride;
        stride *= t.shape[d] as i64;
    }
    v.data = data;
    v
}

/// Copy `count` elements of type `T` from a strided plugin view.
///
/// # Safety
/// `v.data` holds elements of type `T` at every offset the shape and
/// strides describe (the plugin's promise).
unsafe fn gather<T: Copy>(v: &TensorView, shape: &[usize], count: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(count);
    let base = v.data.cast::<T>();
    let strides = &v.strides[..shape.len()];
    let mut index = vec![0usize; shape.len()];
    for _ in 0..count {
        let offset: isize = index
            .iter()
            .zip(strides)
            .map(|(&i, &s)| i as isize * s as isize)
            .sum();
        // SAFETY: by the caller's promise.
        out.push(unsafe { base.offset(offset).read_unaligned() });
        for d in (0..index.len()).rev() {
            index[d] += 1;
            if index[d] < shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    out
}

/// Check an output view against its port and copy it out of the plugin.
fn read_output(
    v: &TensorView,
    port: &PortInfo,
    input_ports: &[PortInfo],
    inputs: &[HostTensor],
) -> Result<TensorBuf, String> {
    let ty = port.port.port_type();
    let dims = port.port.dims();
    let dtype = port.port.dtype();
    if v.dtype == DType(0) && v.data.is_null() {
        return Err("was not returned".into());
    }
    if v.dtype != dtype {
        return Err(format!(
            "returned a tensor of {}, but {ty} takes {}",
            v.dtype.name(),
            dtype.name()
        ));
    }
    let ndim = v.ndim as usize;
    if ndim > MAX_DIMS {
        return Err(format!(
            "returned a tensor with {ndim} dimensions (most: {MAX_DIMS})"
        ));
    }
    let shape: Vec<usize> = v.shape[..ndim].iter().map(|&d| d as usize).collect();
    if ndim != dims.len() {
        return Err(format!(
            "returned a tensor of shape {}, but {ty} is {} ({} dimensions)",
            shape_text(&shape),
            dims.join("×"),
            dims.len()
        ));
    }
    if let Some(i) = port.like
        && inputs[i].shape != shape
    {
        return Err(format!(
            "returned a tensor of shape {}, but the port declares the shape of input `{}`, {}",
            shape_text(&shape),
            input_ports[i].name,
            shape_text(&inputs[i].shape)
        ));
    }
    let count = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .filter(|&n| n < (1usize << 40))
        .ok_or_else(|| {
            format!(
                "returned a tensor of impossible shape {}",
                shape_text(&shape)
            )
        })?;
    if count > 0 && v.data.is_null() {
        return Err(format!(
            "returned a tensor of shape {} without data",
            shape_text(&shape)
        ));
    }
    // SAFETY: the plugin declared this dtype, shape and strides for `data`.
    let data = unsafe {
        match dtype {
            DType::F32 => TensorData::F32(gather(v, &shape, count)),
            DType::F64 => TensorData::F64(gather(v, &shape, count)),
            DType::I32 => TensorData::I32(gather(v, &shape, count)),
            DType::U8 => TensorData::U8(gather(v, &shape, count)),
            other => {
                return Err(format!(
                    "{ty} uses {}, which the host cannot read",
                    other.name()
                ));
            }
        }
    };
    Ok(TensorBuf { shape, data })
}

impl MapNode for PluginNode {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let ty = &self.ty;
        let fail = |m: String| {
            NodeError::msg(format!(
                "plugin node `{}` ({}): {m}",
                ty.descriptor.name,
                ty.lib.canonical.display()
            ))
        };
        let mut host = Vec::with_capacity(ty.inputs.len());
        for p in &ty.inputs {
            let v = inputs
                .value(&p.name)
                .ok_or_else(|| fail(format!("input `{}` is not connected", p.name)))?;
            host.push(
                p.port
                    .view(v)
                    .map_err(|e| fail(format!("input `{}`: {e}", p.name)))?,
            );
        }
        let views: Vec<TensorView> = host.iter().map(input_view).collect();
        let params: Vec<abi::ParamValue> = self.params.iter().map(Owned::to_abi).collect();
        let mut slots: Vec<TensorView> = (0..ty.outputs.len()).map(|_| TensorView::EMPTY).collect();
        let mut call = abi::Call {
            inputs: views.as_ptr(),
            input_count: views.len(),
            params: params.as_ptr(),
            param_count: params.len(),
            outputs: slots.as_mut_ptr(),
            output_count: slots.len(),
            error: abi::OwnedStr::NONE,
        };
        let run = ty.run;
        let user_data = ty.user_data;
        // SAFETY: `call` points at arrays of the declared lengths that live
        // across the call; the plugin may not keep them. A panic cannot
        // unwind out of an `extern "C"` function (the plugin catches its
        // own), so `catch_unwind` guards the host side of the call.
        let status = catch_unwind(AssertUnwindSafe(|| unsafe { run(user_data, &mut call) }));
        // Whatever happened, take ownership of what the plugin handed over
        // so it is released exactly once.
        let message = take_error(&mut call.error);
        let handed: Vec<Handed> = slots.into_iter().map(Handed).collect();
        let status = status.map_err(|_| fail("the call panicked in the host".into()))?;
        match status {
            Status::OK => {}
            Status::ERROR if message.is_empty() => {
                return Err(fail("failed without a message".into()));
            }
            Status::ERROR => return Err(fail(message)),
            Status::PANIC => return Err(fail(format!("panicked: {message}"))),
            Status(code) => return Err(fail(format!("returned unknown status {code}"))),
        }
        let mut out = Outputs::new();
        for (p, h) in ty.outputs.iter().zip(&handed) {
            let buf = read_output(&h.0, p, &ty.inputs, &host)
                .map_err(|e| fail(format!("output `{}` {e}", p.name)))?;
            let value = p
                .port
                .value(buf)
                .map_err(|e| fail(format!("output `{}`: {e}", p.name)))?;
            out = out.with_value(&p.name, value);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    //! The host on in-process tables (built with the API crate's export
    //! layer, as a plugin would): version check, registration, running,
    //! output checks. Loading real libraries is tested end to end in the
    //! integration tests.

    use std::sync::OnceLock;

    use mvsflow_plugin_api::{self as api, __Exported, __export};

    use super::*;
    use crate::device::Placement;
    use crate::output::OutputLog;
    use crate::value::PortValue;

    /// A test tensor type: an H×W grid of f32.
    #[derive(Clone, Debug, PartialEq)]
    struct Grid {
        h: usize,
        w: usize,
        data: Vec<f32>,
    }
    impl PortValue for Grid {
        fn port_type(&self) -> PortType {
            PortType("Grid")
        }
        fn bytes(&self) -> usize {
            self.data.len() * 4
        }
    }
    struct GridPort;
    impl TensorPort for GridPort {
        fn port_type(&self) -> PortType {
            PortType("Grid")
        }
        fn dtype(&self) -> DType {
            DType::F32
        }
        fn dims(&self) -> &'static [&'static str] {
            &["H", "W"]
        }
        fn view<'a>(&self, v: &'a Value) -> Result<HostTensor<'a>, String> {
            let g = v.downcast_ref::<Grid>().ok_or("not a grid")?;
            Ok(HostTensor {
                shape: vec![g.h, g.w],
                data: HostData::F32(&g.data),
            })
        }
        fn value(&self, t: TensorBuf) -> Result<Value, String> {
            let TensorData::F32(data) = t.data else {
                return Err("f32".into());
            };
            Ok(Value::new(Grid {
                h: t.shape[0],
                w: t.shape[1],
                data,
            }))
        }
    }

    fn add(inputs: &api::Inputs, params: &api::Params) -> Result<api::Outputs, String> {
        let x = inputs.tensor("x")?;
        let k = params.float("k")? as f32;
        let mut shape = x.shape().to_vec();
        if params.bool("grow")? {
            shape[1] += 1;
        }
        let n = shape.iter().product();
        let data: Vec<f32> = x
            .to_f32_vec()?
            .iter()
            .map(|v| v + k)
            .chain(std::iter::repeat(0.0))
            .take(n)
            .collect();
        Ok(api::Outputs::new().with("y", api::Tensor::f32(&shape, data)?))
    }

    fn plugin() -> api::Plugin {
        api::Plugin::new("intest", "1.2.3", "test").node(
            api::Node::new("add", "Add k", add)
                .input("x", "Grid", "in")
                .output_like("y", "Grid", "out", "x")
                .param(api::Param::float("k", 1.0, "added").range(-10.0, 10.0))
                .param(api::Param::bool("grow", false, "return a wrong shape")),
        )
    }

    fn table() -> *const api::PluginInfo {
        static T: OnceLock<__Exported> = OnceLock::new();
        __export(&T, plugin)
    }

    fn registry() -> Registry {
        let mut r = crate::tests::kit::registry();
        r.register_tensor_port(Arc::new(GridPort));
        r
    }

    fn load(r: &mut Registry, file: &str) -> Result<Loaded, PluginError> {
        let path = Path::new(file);
        let lib = adopt(path, path.to_path_buf(), table())?;
        register(r, &lib, path)
    }

    fn run(r: &Registry, k: f64, grow: bool) -> Result<Grid, NodeError> {
        let node = r.get("intest.add").expect("registered");
        let mut params = Params::new();
        params.insert("k", ParamValue::Float(k));
        params.insert("grow", ParamValue::Bool(grow));
        let placement = Placement::Cpu;
        let ctx = BuildCtx {
            node_id: "n",
            weights: None,
            graph_dir: Path::new("."),
            placement: &placement,
            training: None,
        };
        let NodeImpl::Map(m) = node.factory.build(&params, &ctx)? else {
            panic!("plugin nodes are map nodes");
        };
        let mut inputs = Inputs::new();
        inputs.insert(
            "x",
            Value::new(Grid {
                h: 2,
                w: 2,
                data: vec![1.0, 2.0, 3.0, 4.0],
            }),
        );
        let log = OutputLog::default();
        let ctx = RunCtx {
            node_id: "n",
            item: None,
            placement: &placement,
            out_dir: Path::new("."),
            outputs: &log,
            train: None,
        };
        let out = m.run(&ctx, &inputs)?;
        Ok(out.values[0].1.downcast_ref::<Grid>().unwrap().clone())
    }

    #[test]
    fn registers_under_the_namespace_and_runs() {
        let mut r = registry();
        let loaded = load(&mut r, "/in-process/libintest.so").unwrap();
        assert_eq!(
            (loaded.name.as_str(), loaded.version.as_str()),
            ("intest", "1.2.3")
        );
        assert_eq!(loaded.nodes, vec!["intest.add".to_string()]);
        let d = &r.get("intest.add").unwrap().descriptor;
        assert_eq!(d.origin.as_deref(), Some("/in-process/libintest.so"));
        assert_eq!(d.kind, NodeKind::Map);
        assert_eq!(d.params[0].range, Some((-10.0, 10.0)));
        let y = run(&r, 0.5, false).unwrap();
        assert_eq!(y.data, vec![1.5, 2.5, 3.5, 4.5]);
        // The same file again is a no-op.
        load(&mut r, "/in-process/libintest.so").unwrap();
    }

    #[test]
    fn a_wrong_output_shape_names_plugin_node_and_port() {
        let mut r = registry();
        load(&mut r, "/in-process/libintest.so").unwrap();
        let e = run(&r, 0.0, true).unwrap_err().to_string();
        assert_eq!(
            e,
            "plugin node `intest.add` (/in-process/libintest.so): output `y` returned a tensor of shape 2×3, but the port declares the shape of input `x`, 2×2"
        );
    }

    #[test]
    fn duplicates_and_unknown_port_types_are_refused() {
        let mut r = registry();
        load(&mut r, "/in-process/a.so").unwrap();
        let e = load(&mut r, "/in-process/b.so").unwrap_err().to_string();
        assert_eq!(
            e,
            "plugin `/in-process/b.so`: node type `intest.add` is already registered by plugin `/in-process/a.so`"
        );
        let mut bare = crate::tests::kit::registry();
        let e = load(&mut bare, "/in-process/a.so").unwrap_err().to_string();
        assert_eq!(
            e,
            "plugin `/in-process/a.so`, node `intest.add`: input `x` has port type `Grid`, which does not cross the plugin boundary (types that do: none)"
        );
    }

    #[test]
    fn the_version_is_checked_before_anything_else() {
        #[repr(C)]
        struct Future {
            abi_version: u32,
        }
        static F: Future = Future { abi_version: 7 };
        let path = Path::new("/in-process/future.so");
        let e = adopt(path, path.into(), (&F as *const Future).cast())
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("built for plugin ABI version 7, but this mvsflow speaks version 1"),
            "{e}"
        );
        let e = adopt(path, path.into(), std::ptr::null())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("returned no plugin table"), "{e}");
    }
}
