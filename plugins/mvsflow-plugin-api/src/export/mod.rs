//! The safe side for plugin authors: describe nodes with ordinary Rust
//! values and functions, and [`export_plugin!`](crate::export_plugin) turns
//! them into the C table. Every call into a node is wrapped in
//! `catch_unwind` here, inside the plugin, because a panic may not unwind
//! across `extern "C"` (Rust aborts the process if it tries).

use std::cell::{Cell, RefCell};
use std::ffi::c_void;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Once, OnceLock};

use crate::{
    ABI_VERSION, Call, NodeDesc, ParamDesc, ParamKind, ParamValue, PluginInfo, PortDesc, Status,
    StrRef, TensorView,
};

mod data;
#[cfg(test)]
mod tests;

use data::owned_str;
pub use data::{Inputs, Outputs, ParamValueRef, Params, Tensor, TensorData, TensorRef};

/// A node's run function: inputs and parameters in, outputs or a message out.
pub type NodeFn = fn(&Inputs, &Params) -> Result<Outputs, String>;

/// A plugin: its name (the namespace of its node types), version, and nodes.
pub struct Plugin {
    name: String,
    version: String,
    doc: String,
    nodes: Vec<Node>,
}

impl Plugin {
    /// `name` becomes the namespace: node `median` is `name.median` in graphs.
    pub fn new(name: &str, version: &str, doc: &str) -> Self {
        Plugin {
            name: name.into(),
            version: version.into(),
            doc: doc.into(),
            nodes: vec![],
        }
    }

    pub fn node(mut self, node: Node) -> Self {
        self.nodes.push(node);
        self
    }
}

/// A port: name, mvsflow port type (`DepthMap`), one-line doc.
pub struct Port {
    pub name: String,
    pub port_type: String,
    pub doc: String,
    /// Outputs: the input whose shape this output has ("" = none).
    pub shape_like: String,
}

/// A default (or required) parameter value.
#[derive(Clone, Debug)]
enum Default {
    Float(f64),
    Int(i64),
    Bool(bool),
    Str(String),
}

/// A node parameter with its type, default, optional range and doc.
pub struct Param {
    name: String,
    doc: String,
    kind: ParamKind,
    /// Unused when `required`, but keeps the kind's zero value.
    default: Default,
    required: bool,
    range: Option<(f64, f64)>,
}

impl Param {
    fn new(name: &str, doc: &str, kind: ParamKind, default: Default) -> Self {
        Param {
            name: name.into(),
            doc: doc.into(),
            kind,
            default,
            required: false,
            range: None,
        }
    }
    pub fn float(name: &str, default: f64, doc: &str) -> Self {
        Self::new(name, doc, ParamKind::FLOAT, Default::Float(default))
    }
    pub fn int(name: &str, default: i64, doc: &str) -> Self {
        Self::new(name, doc, ParamKind::INT, Default::Int(default))
    }
    pub fn bool(name: &str, default: bool, doc: &str) -> Self {
        Self::new(name, doc, ParamKind::BOOL, Default::Bool(default))
    }
    pub fn string(name: &str, default: &str, doc: &str) -> Self {
        Self::new(name, doc, ParamKind::STR, Default::Str(default.into()))
    }
    /// The graph must set this parameter (no default).
    pub fn required(mut self) -> Self {
        self.required = true;
        self
    }
    /// Inclusive bounds for a float or integer parameter (checked by the host).
    pub fn range(mut self, min: f64, max: f64) -> Self {
        self.range = Some((min, max));
        self
    }
}

/// A node type: ports, parameters and the function that runs it once per item.
pub struct Node {
    name: String,
    doc: String,
    inputs: Vec<Port>,
    outputs: Vec<Port>,
    params: Vec<Param>,
    run: NodeFn,
}

impl Node {
    pub fn new(name: &str, doc: &str, run: NodeFn) -> Self {
        Node {
            name: name.into(),
            doc: doc.into(),
            inputs: vec![],
            outputs: vec![],
            params: vec![],
            run,
        }
    }
    fn port(name: &str, port_type: &str, doc: &str, like: &str) -> Port {
        Port {
            name: name.into(),
            port_type: port_type.into(),
            doc: doc.into(),
            shape_like: like.into(),
        }
    }
    pub fn input(mut self, name: &str, port_type: &str, doc: &str) -> Self {
        self.inputs.push(Self::port(name, port_type, doc, ""));
        self
    }
    pub fn output(mut self, name: &str, port_type: &str, doc: &str) -> Self {
        self.outputs.push(Self::port(name, port_type, doc, ""));
        self
    }
    /// An output with the same shape as input `like`; the host checks it.
    pub fn output_like(mut self, name: &str, port_type: &str, doc: &str, like: &str) -> Self {
        self.outputs.push(Self::port(name, port_type, doc, like));
        self
    }
    pub fn param(mut self, p: Param) -> Self {
        self.params.push(p);
        self
    }
}

/// The C table of an exported plugin, built once and never freed. Its
/// pointers point into the heap buffers of the vectors and strings it owns,
/// which never move or change after construction.
#[doc(hidden)]
pub struct __Exported {
    info: PluginInfo,
    _descs: Vec<NodeDesc>,
    _ports: Vec<(Vec<PortDesc>, Vec<PortDesc>)>,
    _params: Vec<Vec<ParamDesc>>,
    _nodes: Vec<Node>,
    _meta: Box<(String, String, String)>,
}

// SAFETY: the table is immutable after construction; the raw pointers in it
// point into data it owns, and node functions are plain `fn`s.
unsafe impl Send for __Exported {}
unsafe impl Sync for __Exported {}

fn param_value(kind: ParamKind, d: &Default) -> ParamValue {
    let mut v = ParamValue {
        kind,
        float: 0.0,
        int: 0,
        boolean: 0,
        string: StrRef::EMPTY,
    };
    match d {
        Default::Float(x) => v.float = *x,
        Default::Int(i) => v.int = *i,
        Default::Bool(b) => v.boolean = u8::from(*b),
        Default::Str(s) => v.string = StrRef::new(s),
    }
    v
}

impl __Exported {
    fn new(plugin: Plugin) -> Self {
        let meta = Box::new((plugin.name, plugin.version, plugin.doc));
        let nodes: Vec<Node> = plugin.nodes;
        let port = |p: &Port| PortDesc {
            name: StrRef::new(&p.name),
            port_type: StrRef::new(&p.port_type),
            doc: StrRef::new(&p.doc),
            shape_like: StrRef::new(&p.shape_like),
        };
        let ports: Vec<(Vec<PortDesc>, Vec<PortDesc>)> = nodes
            .iter()
            .map(|n| {
                (
                    n.inputs.iter().map(port).collect(),
                    n.outputs.iter().map(port).collect(),
                )
            })
            .collect();
        let params: Vec<Vec<ParamDesc>> = nodes
            .iter()
            .map(|n| {
                n.params
                    .iter()
                    .map(|p| {
                        let (min, max) = p.range.unwrap_or((0.0, 0.0));
                        ParamDesc {
                            name: StrRef::new(&p.name),
                            kind: p.kind,
                            doc: StrRef::new(&p.doc),
                            required: u8::from(p.required),
                            default: param_value(p.kind, &p.default),
                            has_range: u8::from(p.range.is_some()),
                            min,
                            max,
                        }
                    })
                    .collect()
            })
            .collect();
        let descs: Vec<NodeDesc> = nodes
            .iter()
            .zip(&ports)
            .zip(&params)
            .map(|((n, (ins, outs)), ps)| NodeDesc {
                name: StrRef::new(&n.name),
                doc: StrRef::new(&n.doc),
                inputs: ins.as_ptr(),
                input_count: ins.len(),
                outputs: outs.as_ptr(),
                output_count: outs.len(),
                params: ps.as_ptr(),
                param_count: ps.len(),
                run: Some(trampoline),
                user_data: (n as *const Node).cast(),
            })
            .collect();
        let info = PluginInfo {
            abi_version: ABI_VERSION,
            name: StrRef::new(&meta.0),
            version: StrRef::new(&meta.1),
            doc: StrRef::new(&meta.2),
            nodes: descs.as_ptr(),
            node_count: descs.len(),
        };
        __Exported {
            info,
            _descs: descs,
            _ports: ports,
            _params: params,
            _nodes: nodes,
            _meta: meta,
        }
    }

    /// The table, for tests and for plugins that build their own entry.
    pub fn info(&self) -> &PluginInfo {
        &self.info
    }
}

/// What [`export_plugin!`](crate::export_plugin) expands to: build the
/// table once; a panic while describing the plugin returns null.
#[doc(hidden)]
pub fn __export(cell: &'static OnceLock<__Exported>, make: fn() -> Plugin) -> *const PluginInfo {
    install_panic_hook();
    catch_unwind(|| cell.get_or_init(|| __Exported::new(make())).info() as *const PluginInfo)
        .unwrap_or(std::ptr::null())
}

thread_local! {
    /// Set while a node function runs on this thread.
    static IN_NODE: Cell<bool> = const { Cell::new(false) };
    /// Where the last panic inside a node happened.
    static PANIC_AT: RefCell<Option<String>> = const { RefCell::new(None) };
}

/// A panic inside a node becomes that node's error message (with its
/// location), not a line on the host's stderr; panics elsewhere in the
/// plugin go to the hook that was there before.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if IN_NODE.with(Cell::get) {
                let at = info.location().map(|l| l.to_string());
                PANIC_AT.with(|p| *p.borrow_mut() = at);
            } else {
                previous(info);
            }
        }));
    });
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic with a non-text payload".into()
    }
}

unsafe extern "C" fn trampoline(user_data: *const c_void, call: *mut Call) -> Status {
    if user_data.is_null() || call.is_null() {
        return Status::ERROR;
    }
    // SAFETY: `user_data` is the `Node` this table put there, alive
    // forever; the host passes a valid, exclusive `Call`.
    let node = unsafe { &*user_data.cast::<Node>() };
    let call = unsafe { &mut *call };
    IN_NODE.with(|f| f.set(true));
    // SAFETY: the host upholds the `Call` contract (counts match the arrays).
    let result = catch_unwind(AssertUnwindSafe(|| unsafe { run_node(node, call) }));
    IN_NODE.with(|f| f.set(false));
    match result {
        Ok(Ok(())) => Status::OK,
        Ok(Err(message)) => {
            call.error = owned_str(message);
            Status::ERROR
        }
        Err(payload) => {
            let mut message = panic_text(payload.as_ref());
            if let Some(at) = PANIC_AT.with(|p| p.borrow_mut().take()) {
                message = format!("{message} (at {at})");
            }
            call.error = owned_str(message);
            Status::PANIC
        }
    }
}

/// # Safety
/// `call`'s arrays hold the counts it states, valid during the call.
unsafe fn run_node(node: &Node, call: &mut Call) -> Result<(), String> {
    let counts = (call.input_count, call.param_count, call.output_count);
    let declared = (node.inputs.len(), node.params.len(), node.outputs.len());
    if counts != declared {
        return Err(format!(
            "host passed (inputs, params, outputs) = {counts:?}, the node declares {declared:?}"
        ));
    }
    // SAFETY (all three): the host passes arrays of the stated lengths.
    let views: &[TensorView] = if call.input_count == 0 {
        &[]
    } else {
        unsafe { std::slice::from_raw_parts(call.inputs, call.input_count) }
    };
    let values: &[ParamValue] = if call.param_count == 0 {
        &[]
    } else {
        unsafe { std::slice::from_raw_parts(call.params, call.param_count) }
    };
    let slots: &mut [TensorView] = if call.output_count == 0 {
        &mut []
    } else {
        unsafe { std::slice::from_raw_parts_mut(call.outputs, call.output_count) }
    };
    let tensors = views
        .iter()
        .zip(&node.inputs)
        // SAFETY: host input views are valid during the call.
        .map(|(v, p)| {
            unsafe { TensorRef::from_view(v) }.map_err(|e| format!("input `{}`: {e}", p.name))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let inputs = Inputs {
        ports: &node.inputs,
        tensors,
    };
    let params = Params {
        params: &node.params,
        values,
    };
    let produced = (node.run)(&inputs, &params)?;
    let mut by_slot: Vec<Option<Tensor>> = (0..node.outputs.len()).map(|_| None).collect();
    for (name, t) in produced.items {
        let Some(i) = node.outputs.iter().position(|p| p.name == name) else {
            return Err(format!(
                "the node returned output `{name}`, which it does not declare"
            ));
        };
        if by_slot[i].replace(t).is_some() {
            return Err(format!("the node returned output `{name}` twice"));
        }
    }
    if let Some(i) = by_slot.iter().position(Option::is_none) {
        return Err(format!(
            "the node did not return its output `{}`",
            node.outputs[i].name
        ));
    }
    for (slot, t) in slots.iter_mut().zip(by_slot) {
        if let Some(t) = t {
            *slot = t.into_view();
        }
    }
    Ok(())
}

/// Export a plugin from a function returning its [`Plugin`](crate::Plugin)
/// description: defines the entry symbol `mvsflow_plugin_entry`. Use it once
/// per `cdylib`.
#[macro_export]
macro_rules! export_plugin {
    ($make:path) => {
        /// The mvsflow plugin entry point (generated by `export_plugin!`).
        #[unsafe(no_mangle)]
        pub extern "C" fn mvsflow_plugin_entry() -> *const $crate::PluginInfo {
            static EXPORTED: ::std::sync::OnceLock<$crate::__Exported> =
                ::std::sync::OnceLock::new();
            $crate::__export(&EXPORTED, $make)
        }
    };
}
