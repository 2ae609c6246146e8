//! `io.pfm_writer`: writes each item's depth map as `{dir}/{item}.pfm`
//! (MVSNet layout: `Pf`, little-endian, rows bottom-to-top; see `formats::pfm`).

use std::path::{Path, PathBuf};

use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::formats::pfm::write_pfm;
use crate::scene::DepthMap;

const DEPTH: Port<DepthMap> = Port::new("depth", "Depth map to write");

mvsflow_core::node_params! {
    /// Parameters of `io.pfm_writer`.
    pub struct PfmWriterParams {
        /// Output directory; files are `{item}.pfm` (`depth.pfm` for a scene-level run)
        pub dir: OutputPath = "depth";
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.pfm_writer",
            NodeKind::Map,
            "Write depth maps as PFM files, one per item",
        )
        .input(DEPTH.spec())
        .params(PfmWriterParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = PfmWriterParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(PfmWriter {
            dir: p.dir.path().to_path_buf(),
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
        let depth = inputs.get(DEPTH)?;
        ctx.write_atomic(&rel_path(&self.dir, ctx), |w| write_pfm(w, depth))?;
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&rel_path(&self.dir, ctx)).exists()
    }
}
