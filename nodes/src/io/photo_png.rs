//! `io.photo_png`: each reference view's photo as a PNG, `{dir}/{item}.png`,
//! optionally shrunk to at most `max_width` pixels wide — the input next to
//! the depth previews (and in the run's report).

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::formats::colormap::write_png;
use crate::scene::ViewSet;

const VIEWS: Port<ViewSet> = Port::new("views", "Reference view (its photo is written)");

mvsflow_core::node_params! {
    /// Parameters of `io.photo_png`.
    pub struct PhotoPngParams {
        /// Output directory; files are `{item}.png`
        pub dir: OutputPath = "photo";
        /// Shrink wider photos to this width, keeping the aspect (0 = as they are)
        pub max_width: usize = 0;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.photo_png",
            NodeKind::Map,
            "Write each reference view's photo as a PNG",
        )
        .input(VIEWS.spec())
        .params(PhotoPngParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = PhotoPngParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(PhotoPng {
            dir: p.dir.path().to_path_buf(),
            max_width: p.max_width as u32,
        })))
    }
}

struct PhotoPng {
    dir: PathBuf,
    max_width: u32,
}

fn rel_path(dir: &Path, ctx: &RunCtx) -> PathBuf {
    super::item_file(dir, ctx, "photo", "png")
}

impl MapNode for PhotoPng {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let image = &inputs.get(VIEWS)?.reference.image;
        let (w, h) = image.dimensions();
        let path = rel_path(&self.dir, ctx);
        if self.max_width > 0 && w > self.max_width {
            let nh = ((h as u64 * self.max_width as u64) / w as u64).max(1) as u32;
            let small = image::imageops::resize(&**image, self.max_width, nh, FilterType::Triangle);
            ctx.write_atomic(&path, |out| write_png(out, &small))?;
        } else {
            ctx.write_atomic(&path, |out| write_png(out, image))?;
        }
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&rel_path(&self.dir, ctx)).exists()
    }
}
