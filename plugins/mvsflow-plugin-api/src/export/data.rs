//! The values a node function sees and returns: borrowed input tensors,
//! parameters, and the owned output tensors handed back to the host.

use std::ffi::c_void;
use std::marker::PhantomData;

use super::{Param, Port};
use crate::{DType, MAX_DIMS, OwnedStr, ParamKind, ParamValue, StrRef, TensorView};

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
    pub(super) unsafe fn from_view(v: &'a TensorView) -> Result<Self, String> {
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
        v.check_extent().map_err(|e| format!("input tensor {e}"))?;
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
    pub(super) ports: &'a [Port],
    pub(super) tensors: Vec<TensorRef<'a>>,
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
    pub(super) params: &'a [Param],
    pub(super) values: &'a [ParamValue],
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
    /// A `len` to hand the host instead of the true one: only for the
    /// host's tests of broken plugins ([`Tensor::__claim_len`]).
    claimed_len: Option<u64>,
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
            claimed_len: None,
        })
    }

    /// Hand the host a view whose `len` is `len` whatever the data holds:
    /// how a broken plugin's test makes a view that claims more elements
    /// than its buffer. Never use it in a real plugin.
    #[doc(hidden)]
    pub fn __claim_len(mut self, len: u64) -> Self {
        self.claimed_len = Some(len);
        self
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
    pub(super) fn into_view(self) -> TensorView {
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
        view.len = self.claimed_len.unwrap_or(self.data.len() as u64);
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

pub(super) fn owned_str(s: String) -> OwnedStr {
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
    pub(super) items: Vec<(String, Tensor)>,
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
