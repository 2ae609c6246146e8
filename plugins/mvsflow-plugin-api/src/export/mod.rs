//! The safe side for plugin authors: describe nodes with ordinary Rust
//! values and functions, and [`export_plugin!`](crate::export_plugin) turns
//! them into the C table. Every call into a node is wrapped in
//! `catch_unwind` here, inside the plugin, because a panic may not unwind
//! across `extern "C"` (Rust aborts the process if it tries).

use std::cell::{Cell, RefCell};
use std::ffi::c_void;
use std::marker::PhantomData;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Once, OnceLock};

use crate::{
    ABI_VERSION, Call, DType, MAX_DIMS, NodeDesc, OwnedStr, ParamDesc, ParamKind, ParamValue,
    PluginInfo, PortDesc, Status, StrRef, TensorView,
};

#[cfg(test)]
mod tests;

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

/// A borrowed input tensor, valid during the call.
pub struct TensorRef<'a> {
    dtype: DType,
    shape: Vec<usize>,
    strides: Vec<isize>,
    data: *const c_void,
    _life: PhantomData<&'a ()>,
}

impl<'a> TensorRef<'a> {
    /// # Safety
    /// `v` is a host view of memory valid for `'a`.
    unsafe fn from_view(v: &'a TensorView) -> Result<Self, String> {
        let ndim = v.ndim as usize;
        if ndim > MAX_DIMS {
            return Err(format!(
                "input tensor has {ndim} dimensions (most: {MAX_DIMS})"
            ));
        }
        if v.dtype.size().is_none() {
            return Err(format!("input tensor has {}", v.dtype.name()));
        }
        let shape: Vec<usize> = v.shape[..ndim].iter().map(|&d| d as usize).collect();
        if v.data.is_null() && shape.iter().product::<usize>() > 0 {
            return Err("input tensor has no data".into());
        }
        Ok(TensorRef {
            dtype: v.dtype,
            shape,
            strides: v.strides[..ndim].iter().map(|&s| s as isize).collect(),
            data: v.data,
            _life: PhantomData,
        })
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Dimensions, outermost first (a depth map is `[H, W]`).
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Element strides, outermost first.
    pub fn strides(&self) -> &[isize] {
        &self.strides
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn is_contiguous(&self) -> bool {
        let mut expect = 1isize;
        for (d, s) in self.shape.iter().zip(&self.strides).rev() {
            if *d > 1 && *s != expect {
                return false;
            }
            expect *= *d as isize;
        }
        true
    }

    /// The elements as a slice, when the tensor is `f32` and row-major contiguous
    /// (host inputs always are).
    pub fn as_f32(&self) -> Option<&'a [f32]> {
        if self.dtype != DType::F32 || !self.is_contiguous() {
            return None;
        }
        if self.is_empty() {
            return Some(&[]);
        }
        // SAFETY: the host guarantees `len` contiguous f32 elements at `data`
        // for the duration of the call ('a).
        Some(unsafe { std::slice::from_raw_parts(self.data as *const f32, self.len()) })
    }

    /// The elements in row-major order, whatever the strides (f32 only).
    pub fn to_f32_vec(&self) -> Result<Vec<f32>, String> {
        if self.dtype != DType::F32 {
            return Err(format!("expected an f32 tensor, got {}", self.dtype.name()));
        }
        if let Some(s) = self.as_f32() {
            return Ok(s.to_vec());
        }
        let n = self.len();
        let mut out = Vec::with_capacity(n);
        let mut index = vec![0usize; self.shape.len()];
        let base = self.data as *const f32;
        for _ in 0..n {
            let offset: isize = index
                .iter()
                .zip(&self.strides)
                .map(|(&i, &s)| i as isize * s)
                .sum();
            // SAFETY: every index is inside the shape the host described.
            out.push(unsafe { *base.offset(offset) });
            for d in (0..index.len()).rev() {
                index[d] += 1;
                if index[d] < self.shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        Ok(out)
    }
}

/// A node's inputs, by declared name.
pub struct Inputs<'a> {
    ports: &'a [Port],
    tensors: Vec<TensorRef<'a>>,
}

impl<'a> Inputs<'a> {
    pub fn tensor(&self, name: &str) -> Result<&TensorRef<'a>, String> {
        self.ports
            .iter()
            .position(|p| p.name == name)
            .map(|i| &self.tensors[i])
            .ok_or_else(|| format!("the node declares no input `{name}`"))
    }
}

/// A parameter's value as the node sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ParamValueRef<'a> {
    Float(f64),
    Int(i64),
    Bool(bool),
    Str(&'a str),
}

/// A node's parameters (validated by the host against the declared types
/// and ranges), by name.
pub struct Params<'a> {
    params: &'a [Param],
    values: &'a [ParamValue],
}

impl<'a> Params<'a> {
    pub fn get(&self, name: &str) -> Result<ParamValueRef<'a>, String> {
        let i = self
            .params
            .iter()
            .position(|p| p.name == name)
            .ok_or_else(|| format!("the node declares no parameter `{name}`"))?;
        let v = &self.values[i];
        Ok(match v.kind {
            ParamKind::FLOAT => ParamValueRef::Float(v.float),
            ParamKind::INT => ParamValueRef::Int(v.int),
            ParamKind::BOOL => ParamValueRef::Bool(v.boolean != 0),
            ParamKind::STR => {
                // SAFETY: the host keeps parameter strings alive during the call.
                ParamValueRef::Str(unsafe { v.string.to_str()? })
            }
            ParamKind(k) => return Err(format!("parameter `{name}` has unknown kind {k}")),
        })
    }
    pub fn float(&self, name: &str) -> Result<f64, String> {
        match self.get(name)? {
            ParamValueRef::Float(x) => Ok(x),
            ParamValueRef::Int(i) => Ok(i as f64),
            other => Err(format!("parameter `{name}` is not a float: {other:?}")),
        }
    }
    pub fn int(&self, name: &str) -> Result<i64, String> {
        match self.get(name)? {
            ParamValueRef::Int(i) => Ok(i),
            other => Err(format!("parameter `{name}` is not an integer: {other:?}")),
        }
    }
    pub fn bool(&self, name: &str) -> Result<bool, String> {
        match self.get(name)? {
            ParamValueRef::Bool(b) => Ok(b),
            other => Err(format!("parameter `{name}` is not a bool: {other:?}")),
        }
    }
    pub fn str(&self, name: &str) -> Result<&'a str, String> {
        match self.get(name)? {
            ParamValueRef::Str(s) => Ok(s),
            other => Err(format!("parameter `{name}` is not a string: {other:?}")),
        }
    }
}

/// Tensor elements owned by the plugin.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I32(Vec<i32>),
    U8(Vec<u8>),
}

impl TensorData {
    fn len(&self) -> usize {
        match self {
            TensorData::F32(v) => v.len(),
            TensorData::F64(v) => v.len(),
            TensorData::I32(v) => v.len(),
            TensorData::U8(v) => v.len(),
        }
    }
    fn dtype_and_ptr(&self) -> (DType, *const c_void) {
        match self {
            TensorData::F32(v) => (DType::F32, v.as_ptr().cast()),
            TensorData::F64(v) => (DType::F64, v.as_ptr().cast()),
            TensorData::I32(v) => (DType::I32, v.as_ptr().cast()),
            TensorData::U8(v) => (DType::U8, v.as_ptr().cast()),
        }
    }
}

/// An output tensor: row-major elements and their shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: TensorData,
}

impl Tensor {
    /// A tensor of `shape` holding `data` row-major; the element count must match.
    pub fn new(shape: &[usize], data: TensorData) -> Result<Self, String> {
        let n: usize = shape.iter().product();
        if shape.len() > MAX_DIMS {
            return Err(format!(
                "a tensor has at most {MAX_DIMS} dimensions, not {}",
                shape.len()
            ));
        }
        if n != data.len() {
            return Err(format!(
                "shape {shape:?} holds {n} elements, but {} were given",
                data.len()
            ));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            data,
        })
    }

    pub fn f32(shape: &[usize], data: Vec<f32>) -> Result<Self, String> {
        Self::new(shape, TensorData::F32(data))
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn data(&self) -> &TensorData {
        &self.data
    }

    /// Hand the tensor to the host: the view owns it until `release`.
    fn into_view(self) -> TensorView {
        let mut view = TensorView::EMPTY;
        let (dtype, data) = self.data.dtype_and_ptr();
        view.dtype = dtype;
        view.ndim = self.shape.len() as u32;
        let mut stride = 1i64;
        for d in (0..self.shape.len()).rev() {
            view.shape[d] = self.shape[d] as u64;
            view.strides[d] = stride;
            stride *= self.shape[d] as i64;
        }
        view.data = data;
        // The Vec's buffer does not move when the Tensor is boxed.
        view.owner = Box::into_raw(Box::new(self)).cast();
        view.release = Some(release_tensor);
        view
    }
}

unsafe extern "C" fn release_tensor(owner: *mut c_void) {
    if !owner.is_null() {
        // SAFETY: `owner` came from `Box::into_raw` in `into_view`, and the
        // host releases each view once.
        drop(unsafe { Box::from_raw(owner.cast::<Tensor>()) });
    }
}

unsafe extern "C" fn release_string(owner: *mut c_void) {
    if !owner.is_null() {
        // SAFETY: from `Box::into_raw` in `owned_str`, released once.
        drop(unsafe { Box::from_raw(owner.cast::<String>()) });
    }
}

fn owned_str(s: String) -> OwnedStr {
    let b = Box::new(s);
    let text = StrRef::new(&b);
    OwnedStr {
        text,
        owner: Box::into_raw(b).cast(),
        release: Some(release_string),
    }
}

/// A node's outputs, by declared name.
#[derive(Default)]
pub struct Outputs {
    items: Vec<(String, Tensor)>,
}

impl Outputs {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn with(mut self, name: &str, t: Tensor) -> Self {
        self.items.push((name.into(), t));
        self
    }
    pub fn set(&mut self, name: &str, t: Tensor) {
        self.items.push((name.into(), t));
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
