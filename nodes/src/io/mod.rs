//! Scene loaders (MVSNet folder, COLMAP model, synthetic scene), file
//! readers and writers (PFM, PLY, depth previews).

pub mod colmap_model;
pub mod colmap_scene;
pub mod colmap_workspace;
pub mod depth_png;
pub mod error_png;
pub mod figure;
pub mod metrics_png;
pub mod mvsnet_scene;
pub mod pfm;
pub mod pfm_writer;
pub mod ply;
pub mod ply_writer;
pub mod synthetic_scene;
pub mod view_select;
