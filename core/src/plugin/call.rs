//! Running a plugin node: parameters and input tensors handed over as
//! views, outputs copied back and checked against their declared ports.

use std::ffi::c_void;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;

use mvsflow_plugin_api as abi;
use mvsflow_plugin_api::{MAX_DIMS, ParamKind, Status, StrRef, TensorView};

use super::*;

/// A parameter value owned by the host for the life of a node instance.
pub(super) enum Owned {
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
pub(super) struct PluginNode {
    pub(super) ty: Arc<NodeType>,
    pub(super) params: Vec<Owned>,
}

/// A view the plugin handed over; released exactly once, when dropped.
pub(super) struct Handed(TensorView);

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
pub(super) fn take_error(e: &mut abi::OwnedStr) -> String {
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

pub(super) fn shape_text(shape: &[usize]) -> String {
    if shape.is_empty() {
        return "a scalar".into();
    }
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    dims.join("×")
}

pub(super) fn input_view(t: &HostTensor) -> TensorView {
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
    v.len = match t.data {
        HostData::F32(d) => d.len(),
        HostData::F64(d) => d.len(),
        HostData::I32(d) => d.len(),
        HostData::U8(d) => d.len(),
    } as u64;
    v
}

/// Copy `count` elements of type `T` from a strided plugin view.
///
/// # Safety
/// `v.data` holds elements of type `T` at every offset the shape and
/// strides describe (the plugin's promise).
pub(super) unsafe fn gather<T: Copy>(v: &TensorView, shape: &[usize], count: usize) -> Vec<T> {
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
pub(super) fn read_output(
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
    // Never read past what the plugin says it holds.
    v.check_extent()
        .map_err(|e| format!("returned a tensor of shape {} that {e}", shape_text(&shape)))?;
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
