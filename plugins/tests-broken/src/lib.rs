//! Deliberately broken plugins for the host's error tests, in one library
//! so the workspace builds one small crate: `MVSFLOW_BROKEN` chooses what
//! the entry point returns (`abi`: a table from a future ABI version;
//! `null`: no table; `port`: a node with a port type the host does not
//! map; unset: the `broken` plugin, whose nodes misbehave when run).

use std::sync::OnceLock;

use mvsflow_plugin_api::{
    __Exported, __export, Inputs, Node, Outputs, Param, Params, Plugin, PluginInfo, Tensor,
    TensorData,
};

fn depth_shape(inputs: &Inputs) -> Result<(usize, usize), String> {
    match inputs.tensor("depth")?.shape() {
        &[h, w] => Ok((h, w)),
        other => Err(format!("not a depth map: {other:?}")),
    }
}

fn panics(inputs: &Inputs, _: &Params) -> Result<Outputs, String> {
    let (h, w) = depth_shape(inputs)?;
    panic!("broken.panics always panics ({h}×{w} input)");
}

fn wrong_shape(inputs: &Inputs, _: &Params) -> Result<Outputs, String> {
    let (h, w) = depth_shape(inputs)?;
    let t = Tensor::f32(&[h, w + 1], vec![1.0; h * (w + 1)])?;
    Ok(Outputs::new().with("depth", t))
}

fn short(inputs: &Inputs, _: &Params) -> Result<Outputs, String> {
    let (h, w) = depth_shape(inputs)?;
    // The right shape, but a view that says it holds one row less.
    let t = Tensor::f32(&[h, w], vec![1.0; h * w])?.__claim_len(((h - 1) * w) as u64);
    Ok(Outputs::new().with("depth", t))
}

fn wrong_rank(inputs: &Inputs, _: &Params) -> Result<Outputs, String> {
    let (h, w) = depth_shape(inputs)?;
    Ok(Outputs::new().with("depth", Tensor::f32(&[h * w], vec![1.0; h * w])?))
}

fn wrong_dtype(inputs: &Inputs, _: &Params) -> Result<Outputs, String> {
    let (h, w) = depth_shape(inputs)?;
    let t = Tensor::new(&[h, w], TensorData::I32(vec![1; h * w]))?;
    Ok(Outputs::new().with("depth", t))
}

fn fails(_: &Inputs, params: &Params) -> Result<Outputs, String> {
    Err(format!("refusing to run: {}", params.str("reason")?))
}

fn plugin() -> Plugin {
    let node = |name, doc, run| {
        Node::new(name, doc, run)
            .input("depth", "DepthMap", "any depth map")
            .output_like("depth", "DepthMap", "misbehaves", "depth")
    };
    Plugin::new("broken", "0.0.1", "Misbehaving nodes")
        .node(node("panics", "Panics", panics))
        .node(node("wrong_shape", "Returns H×(W+1)", wrong_shape))
        .node(node(
            "short",
            "Returns a view claiming fewer elements than its shape",
            short,
        ))
        .node(node("wrong_rank", "Returns a flat H·W vector", wrong_rank))
        .node(node("wrong_dtype", "Returns i32", wrong_dtype))
        .node(
            node("fails", "Returns an error", fails).param(Param::string(
                "reason",
                "no reason",
                "the error text",
            )),
        )
}

fn unknown_port() -> Plugin {
    Plugin::new("broken", "0.0.1", "A node with a port type no host maps")
        .node(Node::new("mesher", "Makes meshes", fails).output("mesh", "TriangleMesh", "a mesh"))
}

/// What a plugin from a later ABI might return: only the version field is
/// guaranteed to be where the host reads it.
#[repr(C)]
struct FutureInfo {
    abi_version: u32,
}

static FUTURE: FutureInfo = FutureInfo { abi_version: 999 };

/// The entry point, by hand instead of `export_plugin!`, to misbehave.
#[unsafe(no_mangle)]
pub extern "C" fn mvsflow_plugin_entry() -> *const PluginInfo {
    static BROKEN: OnceLock<__Exported> = OnceLock::new();
    static PORT: OnceLock<__Exported> = OnceLock::new();
    match std::env::var("MVSFLOW_BROKEN").as_deref() {
        Ok("abi") => (&FUTURE as *const FutureInfo).cast(),
        Ok("null") => std::ptr::null(),
        Ok("port") => __export(&PORT, unknown_port),
        _ => __export(&BROKEN, plugin),
    }
}
