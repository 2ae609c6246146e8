//! Nodes that read scenes (MVSNet folder, COLMAP model, synthetic scene)
//! and write results (PFM, PLY, previews, COLMAP workspace); the file
//! formats themselves live in `crate::formats`.

pub mod colmap_scene;
pub mod colmap_workspace;
pub mod depth_png;
pub mod error_png;
pub mod metrics_png;
pub mod mvsnet_scene;
pub mod pfm_writer;
pub mod photo_png;
pub mod ply_writer;
pub mod synthetic_scene;
pub mod synthetic_stream;
pub mod training_set;
pub mod view_select;
pub mod world_stream;

/// Where a per-item writer puts an item's file: `dir/<item name>.<ext>`, or
/// `dir/<fallback>.<ext>` when the node runs once (no item).
pub fn item_file(
    dir: &std::path::Path,
    ctx: &mvsflow_core::RunCtx,
    fallback: &str,
    ext: &str,
) -> std::path::PathBuf {
    let stem = ctx.item.map_or(fallback, |k| k.name.as_str());
    dir.join(format!("{stem}.{ext}"))
}
