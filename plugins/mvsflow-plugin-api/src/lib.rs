//! The C ABI between mvsflow and third-party node plugins, and a safe layer
//! for writing plugins in Rust.
//!
//! A plugin is a `cdylib` that exports one `extern "C"` symbol,
//! [`ENTRY_SYMBOL`], returning a [`PluginInfo`]: the ABI version (always the
//! first field, so any host can read it), the plugin's name (its node
//! namespace) and version, and its node descriptors with a run function
//! each. Tensors cross as [`TensorView`]s. Everything here is `repr(C)` with
//! integer codes instead of Rust enums or `bool`s, so a value written by a
//! plugin built with another compiler is never undefined behaviour to read.
//!
//! Plugin authors normally use only the safe layer: [`Plugin`], [`Node`],
//! [`Inputs`], [`Params`], [`Outputs`], [`Tensor`] and [`export_plugin!`].
//!
//! ```
//! use mvsflow_plugin_api::{Inputs, Node, Outputs, Param, Params, Plugin, Tensor};
//!
//! fn scale(inputs: &Inputs, params: &Params) -> Result<Outputs, String> {
//!     let depth = inputs.tensor("depth")?;
//!     let factor = params.float("factor")? as f32;
//!     let data = depth.to_f32_vec()?.iter().map(|d| d * factor).collect();
//!     Ok(Outputs::new().with("depth", Tensor::f32(depth.shape(), data)?))
//! }
//!
//! fn plugin() -> Plugin {
//!     Plugin::new("myplugin", "0.1.0", "An example").node(
//!         Node::new("scale", "Multiply every depth by a factor", scale)
//!             .input("depth", "DepthMap", "Depth to scale")
//!             .output_like("depth", "DepthMap", "Scaled depth", "depth")
//!             .param(Param::float("factor", 1.0, "Multiplier").range(0.0, 10.0)),
//!     )
//! }
//!
//! mvsflow_plugin_api::export_plugin!(plugin);
//! ```

use std::ffi::c_void;

mod export;

pub use export::{
    __Exported, __export, Inputs, Node, NodeFn, Outputs, Param, ParamValueRef, Params, Plugin,
    Port, Tensor, TensorData, TensorRef,
};

/// The version of this ABI. The host refuses a plugin whose
/// `PluginInfo::abi_version` differs. It is bumped on any change to the
/// layout or meaning of a type in this module; adding a port type name or a
/// dtype code the host may not know is not a change (the host rejects what
/// it does not know, by name, at load time).
pub const ABI_VERSION: u32 = 2;

/// The name of the entry symbol every plugin exports (type [`EntryFn`]).
pub const ENTRY_SYMBOL: &str = "mvsflow_plugin_entry";

/// The entry point: called once, before anything else, from one thread. It
/// returns a table that stays valid and unchanged for the life of the
/// process, or null if the plugin could not describe itself.
pub type EntryFn = unsafe extern "C" fn() -> *const PluginInfo;

/// Run one node on one item. `user_data` is the node descriptor's. The host
/// fills `call`'s inputs and parameters; the plugin fills its outputs (on
/// success) or its error (on failure) and returns a [`Status`].
///
/// Threading: the host may call a run function from any thread, and
/// concurrently for different items; it never runs two calls on one `Call`.
pub type RunFn = unsafe extern "C" fn(user_data: *const c_void, call: *mut Call) -> Status;

/// Frees what a plugin handed to the host. Called exactly once per value,
/// from any thread, when the host is done with it.
pub type ReleaseFn = unsafe extern "C" fn(owner: *mut c_void);

/// Borrowed UTF-8 text, not NUL-terminated. In descriptors it lives as long
/// as the plugin table; in a [`Call`] as long as the call.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct StrRef {
    pub ptr: *const u8,
    pub len: usize,
}

impl StrRef {
    pub const EMPTY: StrRef = StrRef {
        ptr: std::ptr::null(),
        len: 0,
    };

    /// Borrow `s`; the caller keeps `s` alive while the `StrRef` is used.
    pub fn new(s: &str) -> Self {
        StrRef {
            ptr: s.as_ptr(),
            len: s.len(),
        }
    }

    /// The text, checked for UTF-8 (null with length 0 is the empty string).
    ///
    /// # Safety
    /// `ptr` must point to `len` readable bytes that outlive `'a`.
    pub unsafe fn to_str<'a>(self) -> Result<&'a str, String> {
        if self.len == 0 {
            return Ok("");
        }
        if self.ptr.is_null() {
            return Err(format!("null string pointer with length {}", self.len));
        }
        // SAFETY: the caller promises `len` readable bytes at `ptr`.
        let bytes = unsafe { std::slice::from_raw_parts(self.ptr, self.len) };
        std::str::from_utf8(bytes).map_err(|e| format!("string is not UTF-8: {e}"))
    }
}

/// Text owned by the plugin (error messages): the host copies it, then
/// calls `release(owner)` once.
#[repr(C)]
#[derive(Debug)]
pub struct OwnedStr {
    pub text: StrRef,
    pub owner: *mut c_void,
    pub release: Option<ReleaseFn>,
}

impl OwnedStr {
    pub const NONE: OwnedStr = OwnedStr {
        text: StrRef::EMPTY,
        owner: std::ptr::null_mut(),
        release: None,
    };
}

/// Element type of a tensor. Integer codes, never a Rust enum across the
/// boundary.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct DType(pub u32);

impl DType {
    pub const F32: DType = DType(1);
    pub const F64: DType = DType(2);
    pub const I32: DType = DType(3);
    pub const U8: DType = DType(4);

    /// `f32`, `f64`, `i32`, `u8`, or `unknown dtype code N`.
    pub fn name(self) -> String {
        match self {
            DType::F32 => "f32".into(),
            DType::F64 => "f64".into(),
            DType::I32 => "i32".into(),
            DType::U8 => "u8".into(),
            DType(n) => format!("unknown dtype code {n}"),
        }
    }

    /// Bytes per element; `None` for an unknown code.
    pub fn size(self) -> Option<usize> {
        match self {
            DType::F32 | DType::I32 => Some(4),
            DType::F64 => Some(8),
            DType::U8 => Some(1),
            _ => None,
        }
    }
}

/// Most dimensions a tensor may have.
pub const MAX_DIMS: usize = 8;

/// A strided, typed view of tensor memory.
///
/// Ownership: an input view belongs to the host and is valid only during
/// the call (`owner` null, `release` none); the plugin must not keep it. An
/// output view belongs to the plugin: the host reads `data` and then calls
/// `release(owner)` exactly once, from any thread. Strides count elements,
/// not bytes; the host passes inputs row-major and contiguous.
#[repr(C)]
#[derive(Debug)]
pub struct TensorView {
    pub dtype: DType,
    /// Number of used entries of `shape` and `strides`, at most [`MAX_DIMS`].
    pub ndim: u32,
    pub shape: [u64; MAX_DIMS],
    pub strides: [i64; MAX_DIMS],
    pub data: *const c_void,
    /// Elements readable from `data` on (ABI 2): every offset the shape and
    /// strides reach must lie in `0..len`, which both sides check before
    /// reading, so a view that claims more than its buffer is an error, not
    /// an out-of-bounds read.
    pub len: u64,
    pub owner: *mut c_void,
    pub release: Option<ReleaseFn>,
}

impl TensorView {
    /// No tensor: what the host puts in every output slot before a call.
    pub const EMPTY: TensorView = TensorView {
        dtype: DType(0),
        ndim: 0,
        shape: [0; MAX_DIMS],
        strides: [0; MAX_DIMS],
        data: std::ptr::null(),
        len: 0,
        owner: std::ptr::null_mut(),
        release: None,
    };

    /// Check that every element the shape and strides describe lies inside
    /// the `len` elements at `data` (and that `data` is not null when there
    /// is any). `ndim` must be at most [`MAX_DIMS`].
    pub fn check_extent(&self) -> Result<(), String> {
        let ndim = (self.ndim as usize).min(MAX_DIMS);
        let shape = &self.shape[..ndim];
        if shape.contains(&0) {
            return Ok(());
        }
        if self.data.is_null() {
            return Err("has a null data pointer".into());
        }
        // Lowest and highest element offset reached, in i128 so no shape
        // or stride can overflow the sum.
        let (mut lo, mut hi) = (0i128, 0i128);
        for (&n, &s) in shape.iter().zip(&self.strides[..ndim]) {
            let last = (n as i128 - 1) * s as i128;
            if last < 0 {
                lo += last;
            } else {
                hi += last;
            }
        }
        if lo < 0 || hi >= self.len as i128 {
            return Err(format!(
                "describes elements at offsets {lo}..={hi} but holds {} (its len)",
                self.len
            ));
        }
        Ok(())
    }
}

/// Kind of a node parameter.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamKind(pub u32);

impl ParamKind {
    pub const FLOAT: ParamKind = ParamKind(1);
    pub const INT: ParamKind = ParamKind(2);
    pub const BOOL: ParamKind = ParamKind(3);
    pub const STR: ParamKind = ParamKind(4);
}

/// A parameter value: the field named by `kind` is meaningful.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ParamValue {
    pub kind: ParamKind,
    pub float: f64,
    pub int: i64,
    /// 0 = false, anything else = true.
    pub boolean: u8,
    pub string: StrRef,
}

/// A port of a node.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct PortDesc {
    pub name: StrRef,
    /// An mvsflow port type name the host maps to tensors (`DepthMap`).
    pub port_type: StrRef,
    pub doc: StrRef,
    /// Outputs only: the name of an input whose shape this output has
    /// (the host checks it), or empty for no constraint beyond the type's.
    pub shape_like: StrRef,
}

/// A parameter of a node.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ParamDesc {
    pub name: StrRef,
    pub kind: ParamKind,
    pub doc: StrRef,
    /// 1: the graph must set it; 0: `default` applies.
    pub required: u8,
    pub default: ParamValue,
    /// 1: `min ..= max` bounds a FLOAT or INT parameter.
    pub has_range: u8,
    pub min: f64,
    pub max: f64,
}

/// A node type. The host registers it as `<plugin name>.<name>`; it runs
/// once per item (a per-item map node).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct NodeDesc {
    pub name: StrRef,
    pub doc: StrRef,
    pub inputs: *const PortDesc,
    pub input_count: usize,
    pub outputs: *const PortDesc,
    pub output_count: usize,
    pub params: *const ParamDesc,
    pub param_count: usize,
    pub run: Option<RunFn>,
    pub user_data: *const c_void,
}

/// Result of a run function.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status(pub i32);

impl Status {
    pub const OK: Status = Status(0);
    /// The node failed; `Call::error` says why.
    pub const ERROR: Status = Status(1);
    /// The node panicked and the plugin caught it; `Call::error` has the message.
    pub const PANIC: Status = Status(2);
}

/// One call of a run function.
#[repr(C)]
#[derive(Debug)]
pub struct Call {
    /// One view per declared input, in declaration order.
    pub inputs: *const TensorView,
    pub input_count: usize,
    /// One value per declared parameter, in declaration order.
    pub params: *const ParamValue,
    pub param_count: usize,
    /// One slot per declared output, in declaration order, each
    /// [`TensorView::EMPTY`] on entry; the plugin fills every slot on success.
    pub outputs: *mut TensorView,
    pub output_count: usize,
    /// Set by the plugin when it returns an error or panic status.
    pub error: OwnedStr,
}

/// What the entry symbol returns. `abi_version` is the first field in every
/// version of this ABI, so a host can read it from any plugin.
#[repr(C)]
#[derive(Debug)]
pub struct PluginInfo {
    pub abi_version: u32,
    /// The plugin's name: the namespace of its node types (`myplugin`).
    pub name: StrRef,
    pub version: StrRef,
    pub doc: StrRef,
    pub nodes: *const NodeDesc,
    pub node_count: usize,
}

#[cfg(test)]
mod extent_tests {
    use super::*;

    fn view(shape: &[u64], strides: &[i64], len: u64, data: *const c_void) -> TensorView {
        let mut v = TensorView::EMPTY;
        v.ndim = shape.len() as u32;
        v.shape[..shape.len()].copy_from_slice(shape);
        v.strides[..strides.len()].copy_from_slice(strides);
        v.len = len;
        v.data = data;
        v
    }

    #[test]
    fn the_extent_of_a_view_is_checked_against_its_length() {
        let buf = [0f32; 12];
        let p = buf.as_ptr().cast::<c_void>();
        assert!(view(&[3, 4], &[4, 1], 12, p).check_extent().is_ok());
        let e = view(&[3, 4], &[4, 1], 11, p).check_extent().unwrap_err();
        assert!(e.contains("offsets 0..=11 but holds 11"), "{e}");
        // Column-major and padded rows are fine while they stay inside.
        assert!(view(&[3, 4], &[1, 3], 12, p).check_extent().is_ok());
        assert!(view(&[2, 4], &[6, 1], 10, p).check_extent().is_ok());
        // A negative stride from the start reads before the buffer.
        assert!(view(&[3], &[-1], 12, p).check_extent().is_err());
        // Huge shapes and strides do not overflow the check.
        assert!(
            view(&[u64::MAX, 2], &[i64::MAX, 1], u64::MAX, p)
                .check_extent()
                .is_err()
        );
        // Null data is refused unless the view is empty.
        assert!(
            view(&[3, 4], &[4, 1], 12, std::ptr::null())
                .check_extent()
                .is_err()
        );
        assert!(
            view(&[0, 4], &[4, 1], 0, std::ptr::null())
                .check_extent()
                .is_ok()
        );
    }
}
