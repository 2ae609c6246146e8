//! The host on in-process tables (built with the API crate's export
//! layer, as a plugin would): version check, registration, running,
//! output checks. Loading real libraries is tested end to end in the
//! integration tests.

use std::sync::OnceLock;

use mvsflow_plugin_api::{self as api, __Exported, __export};

use super::*;
use crate::device::Placement;
use crate::output::OutputLog;
use crate::value::{PortType, PortValue, Value};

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
    let resources = crate::resources::Resources::new();
    let ctx = BuildCtx {
        node_id: "n",
        weights: None,
        graph_dir: Path::new("."),
        placement: &placement,
        training: false,
        resources: &resources,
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
        resources: &resources,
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
        e.contains("built for plugin ABI version 7, but this mvsflow speaks version 2"),
        "{e}"
    );
    let e = adopt(path, path.into(), std::ptr::null())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("returned no plugin table"), "{e}");
}
