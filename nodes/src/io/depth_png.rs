//! `io.depth_png`: a colour-mapped PNG preview of each depth map, `{dir}/{item}.png`.
//! Turbo colormap (Mikhailov 2019, polynomial fit by Ruofei Du), near = blue,
//! far = red, stretched over the valid depths of each map (1st to 99th
//! percentile: the rare far-off pixel takes an end colour); no depth = black.

use std::path::{Path, PathBuf};

use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::formats::colormap::{colorize_depth, write_png};
use crate::scene::DepthMap;

const DEPTH: Port<DepthMap> = Port::new("depth", "Depth map to preview");

mvsflow_core::node_params! {
    /// Parameters of `io.depth_png`.
    pub struct DepthPngParams {
        /// Output directory; files are `{item}.png` (`depth.png` for a scene-level run)
        pub dir: OutputPath = "depth_png";
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.depth_png",
            NodeKind::Map,
            "Write colour-mapped PNG previews of depth maps",
        )
        .input(DEPTH.spec())
        .params(DepthPngParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = DepthPngParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(DepthPng {
            dir: p.dir.path().to_path_buf(),
        })))
    }
}

struct DepthPng {
    dir: PathBuf,
}

fn rel_path(dir: &Path, ctx: &RunCtx) -> PathBuf {
    super::item_file(dir, ctx, "depth", "png")
}

impl MapNode for DepthPng {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let depth = inputs.get(DEPTH)?;
        if depth.width == 0
            || depth.height == 0
            || depth.data.len() != depth.width as usize * depth.height as usize
        {
            return Err(NodeError::msg(format!(
                "depth map is {}x{} with {} values; cannot write a PNG",
                depth.width,
                depth.height,
                depth.data.len()
            )));
        }
        let img = colorize_depth(depth);
        ctx.write_atomic(&rel_path(&self.dir, ctx), |w| write_png(w, &img))?;
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&rel_path(&self.dir, ctx)).exists()
    }
}
