use super::*;
use crate::{DType, OwnedStr};

fn double(inputs: &Inputs, params: &Params) -> Result<Outputs, String> {
    let t = inputs.tensor("x")?;
    let k = params.float("k")? as f32;
    if params.bool("fail")? {
        return Err("asked to fail".into());
    }
    if params.str("mode")? == "panic" {
        panic!("asked to panic");
    }
    let data = t.to_f32_vec()?.iter().map(|v| v * k).collect();
    Ok(Outputs::new().with("y", Tensor::f32(t.shape(), data)?))
}

fn plugin() -> Plugin {
    Plugin::new("t", "1", "test").node(
        Node::new("double", "doc", double)
            .input("x", "DepthMap", "in")
            .output_like("y", "DepthMap", "out", "x")
            .param(Param::float("k", 2.0, "factor"))
            .param(Param::bool("fail", false, "fail"))
            .param(Param::string("mode", "", "mode")),
    )
}

crate::export_plugin!(plugin);

fn call_with(
    data: &[f32],
    strides: [i64; 2],
    k: f64,
    fail: bool,
    mode: &str,
) -> (Status, Vec<f32>, String) {
    let info = unsafe { &*mvsflow_plugin_entry() };
    assert_eq!(info.abi_version, ABI_VERSION);
    assert_eq!(unsafe { info.name.to_str() }.unwrap(), "t");
    let desc = unsafe { &*info.nodes };
    let mut input = TensorView::EMPTY;
    input.dtype = DType::F32;
    input.ndim = 2;
    input.shape[..2].copy_from_slice(&[2, 3]);
    input.strides[..2].copy_from_slice(&strides);
    input.data = data.as_ptr().cast();
    input.len = data.len() as u64;
    let pv = |kind| ParamValue {
        kind,
        float: k,
        int: 0,
        boolean: u8::from(fail),
        string: StrRef::new(mode),
    };
    let params = [
        pv(ParamKind::FLOAT),
        pv(ParamKind::BOOL),
        pv(ParamKind::STR),
    ];
    let mut out = [TensorView::EMPTY];
    let mut call = Call {
        inputs: &input,
        input_count: 1,
        params: params.as_ptr(),
        param_count: 3,
        outputs: out.as_mut_ptr(),
        output_count: 1,
        error: OwnedStr::NONE,
    };
    let status = unsafe { (desc.run.unwrap())(desc.user_data, &mut call) };
    let mut values = vec![];
    if status == Status::OK {
        let o = &out[0];
        assert_eq!(&o.shape[..2], &[2, 3]);
        values = unsafe { std::slice::from_raw_parts(o.data.cast::<f32>(), 6) }.to_vec();
        unsafe { (o.release.unwrap())(o.owner) };
    }
    let err = unsafe { call.error.text.to_str() }.unwrap().to_string();
    if let Some(r) = call.error.release {
        unsafe { r(call.error.owner) };
    }
    (status, values, err)
}

#[test]
fn runs_contiguous_and_strided_inputs() {
    let data = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let (s, v, _) = call_with(&data, [3, 1], 2.0, false, "");
    assert_eq!(s, Status::OK);
    assert_eq!(v, vec![2.0, 4.0, 6.0, 8.0, 10.0, 12.0]);
    // The same memory read column-major: element (r, c) at c * 2 + r.
    let (s, v, _) = call_with(&data, [1, 2], 1.0, false, "");
    assert_eq!(s, Status::OK);
    assert_eq!(v, vec![1.0, 3.0, 5.0, 2.0, 4.0, 6.0]);
}

#[test]
fn errors_and_panics_become_messages() {
    let data = [0.0; 6];
    let (s, _, e) = call_with(&data, [3, 1], 1.0, true, "");
    assert_eq!((s, e.as_str()), (Status::ERROR, "asked to fail"));
    let (s, _, e) = call_with(&data, [3, 1], 1.0, false, "panic");
    assert_eq!(s, Status::PANIC);
    assert!(e.starts_with("asked to panic (at "), "{e}");
    assert!(e.contains("export/tests.rs"), "{e}");
}

#[test]
fn tensor_checks_element_count() {
    assert!(Tensor::f32(&[2, 2], vec![0.0; 3]).is_err());
    assert!(Tensor::f32(&[2, 2], vec![0.0; 4]).is_ok());
}
