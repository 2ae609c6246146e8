//! `io.pfm_writer`: writes each item's depth map as `{dir}/{item}.pfm`
//! (MVSNet layout: `Pf`, little-endian, rows bottom-to-top; see `io::pfm`).

use std::path::{Path, PathBuf};

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::io::pfm::write_pfm;
use crate::scene::{DEPTH_MAP, DepthMap};

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.pfm_writer",
            NodeKind::Map,
            "Write depth maps as PFM files, one per item",
        )
        .input(PortSpec::new("depth", DEPTH_MAP, "Depth map to write"))
        .param(ParamSpec::output_path(
            "dir",
            "depth",
            "Output directory; files are `{item}.pfm` (`depth.pfm` for a scene-level run)",
        ))
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Map(Box::new(PfmWriter {
            dir: params.path("dir")?.to_path_buf(),
        })))
    }
}

struct PfmWriter {
    dir: PathBuf,
}

/// `{dir}/{item}.pfm`, relative to the run's output directory.
fn rel_path(dir: &Path, ctx: &RunCtx) -> PathBuf {
    super::item_file(dir, ctx, "depth", "pfm")
}

impl MapNode for PfmWriter {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let depth = inputs.get::<DepthMap>("depth")?;
        ctx.write_atomic(&rel_path(&self.dir, ctx), |w| write_pfm(w, depth))?;
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&rel_path(&self.dir, ctx)).exists()
    }
}
