//! mvsflow-nodes: every built-in node, grouped by concern (`io`: scene
//! loaders and writers; `net`: the CER-MVS network; `fusion`: depth maps to
//! point clouds; `eval`: metrics against ground truth).

use std::sync::Arc;

use mvsflow_core::Registry;

pub mod codecs;
pub mod eval;
pub mod formats;
pub mod fusion;
pub mod io;
pub mod net;
pub mod report;
pub mod scene;
pub mod synthetic;
pub mod tensor;
pub mod tensor_ports;
pub mod train;
pub mod world;

/// Add every built-in node type to `registry`.
pub fn register_builtin(registry: &mut Registry) {
    registry.set_gpu_provider(Arc::new(tensor::device::BurnGpu));
    registry.set_trainer(train::trainer::trainer_spec());
    tensor_ports::register(registry);
    codecs::register(registry);
    registry.register(Arc::new(io::synthetic_scene::Factory));
    registry.register(Arc::new(io::synthetic_stream::Factory));
    registry.register(Arc::new(io::world_stream::Factory));
    registry.register(Arc::new(io::training_set::Factory));
    registry.register(Arc::new(io::mvsnet_scene::Factory));
    registry.register(Arc::new(io::colmap_scene::Factory));
    registry.register(Arc::new(io::pfm_writer::Factory));
    registry.register(Arc::new(io::depth_png::Factory));
    registry.register(Arc::new(io::photo_png::Factory));
    registry.register(Arc::new(io::ply_writer::Factory));
    registry.register(Arc::new(io::colmap_workspace::Factory));
    registry.register(Arc::new(io::error_png::Factory));
    registry.register(Arc::new(io::metrics_png::Factory));
    registry.register(Arc::new(net::feature_encoder::Factory));
    registry.register(Arc::new(net::context_encoder::Factory));
    registry.register(Arc::new(net::cascade::Factory));
    registry.register(Arc::new(net::epipolar_volume::Factory));
    registry.register(Arc::new(net::gru_iterator::Factory));
    registry.register(Arc::new(fusion::backproject::Factory));
    registry.register(Arc::new(eval::depth::Factory));
    registry.register(Arc::new(eval::depth_summary::Factory));
    registry.register(Arc::new(eval::pointcloud::Factory));
    registry.register(Arc::new(fusion::multires::Factory));
    registry.register(Arc::new(fusion::dcc_stitch::Factory));
    registry.register(Arc::new(train::loss_node::Factory));
    registry.register(Arc::new(train::augment::Factory));
}

/// A registry holding the built-in nodes.
pub fn builtin_registry() -> Registry {
    let mut r = Registry::new();
    register_builtin(&mut r);
    r
}
