//! `io.ply_writer`: writes a point cloud as a binary little-endian PLY with
//! true-RGB colours (docs/formats.md "PLY"; see `formats::ply`), usually once per scene.

use std::path::{Path, PathBuf};

use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::formats::ply::write_ply;
use crate::scene::PointCloud;

const POINTS: Port<PointCloud> = Port::new("points", "Point cloud to write");

mvsflow_core::node_params! {
    /// Parameters of `io.ply_writer`.
    pub struct PlyWriterParams {
        /// Output file; per-item runs write `{stem}_{item}.{ext}` beside it
        pub file: OutputPath = "points.ply";
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.ply_writer",
            NodeKind::Map,
            "Write a point cloud as a binary PLY file",
        )
        .input(POINTS.spec())
        .params(PlyWriterParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = PlyWriterParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(PlyWriter {
            file: p.file.path().to_path_buf(),
        })))
    }
}

struct PlyWriter {
    file: PathBuf,
}

/// The file for this run: `file` itself for a scene-level run; per item the
/// item name is added to the stem so items do not overwrite each other.
fn rel_path(file: &Path, ctx: &RunCtx) -> PathBuf {
    match ctx.item {
        None => file.to_path_buf(),
        Some(item) => {
            let stem = file
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "points".into());
            let ext = file
                .extension()
                .map(|e| e.to_string_lossy().into_owned())
                .unwrap_or_else(|| "ply".into());
            file.with_file_name(format!("{stem}_{}.{ext}", item.name))
        }
    }
}

impl MapNode for PlyWriter {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let cloud = inputs.get(POINTS)?;
        let path = ctx.write_atomic(&rel_path(&self.file, ctx), |w| write_ply(w, cloud))?;
        tracing::info!(node = ctx.node_id, points = cloud.len(), path = %path.display(), "wrote point cloud");
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&rel_path(&self.file, ctx)).exists()
    }
}
