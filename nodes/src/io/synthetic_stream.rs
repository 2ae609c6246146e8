//! `io.synthetic_stream`: a deterministic stream of random procedural
//! scenes (`crate::synthetic`), one random reference view each, randomly
//! scaled and cropped as the reference augments DTU: the training world and
//! the held-out synthetic evaluation.

use std::sync::Arc;

use mvsflow_core::rng::{SplitMix64, mix64};
use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs, Params,
    Port, RunCtx, SourceNode,
};

use crate::io::synthetic_scene::{SceneScale, item_scale};
use crate::scene::{DepthMap, View, ViewSet};
use crate::synthetic::{SceneParams, SyntheticScene};

const VIEWS: Port<ViewSet> = Port::new(
    "views",
    "Reference view and its neighbours (scene scale per `scale`)",
);
const DEPTH: Port<DepthMap> = Port::new("depth", "Exact ground-truth depth of the reference view");

mvsflow_core::node_params! {
    /// Parameters of `io.synthetic_stream`.
    pub struct SyntheticStreamParams {
        /// Rendered image width in pixels, before the random scale and crop
        pub width: u32 = 160, in [16, 4096];
        /// Rendered image height in pixels, before the random scale and crop
        pub height: u32 = 120, in [16, 4096];
        /// Cameras on the arc of each sample's scene
        pub views: usize = 5, in [2, 256];
        /// Neighbours per reference view, nearest by viewing angle
        pub neighbours: usize = 4, in [1, 255];
        /// Seed of the stream (negative seeds wrap)
        pub seed: i64 = 0;
        /// Gaussian image noise, std in 8-bit levels
        pub noise: f64 = 0.0, in [0.0, 64.0];
        /// Scene scale s: auto = 425 / nearest depth of the reference view; unit = 1
        pub scale: SceneScale = SceneScale::Auto;
        /// Length of the sample stream
        pub samples: usize = 100_000, in [1, 1e9];
        /// Crop width after the random scale (0 = the whole image)
        pub crop_width: u32 = 0, in [0, 4096];
        /// Crop height after the random scale (0 = the whole image)
        pub crop_height: u32 = 0, in [0, 4096];
        /// Random scale 2^U(-0.15, 0.5) of every sample before the crop (reference augmentation)
        pub augment: bool = true;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.synthetic_stream",
            NodeKind::Source,
            "Deterministic stream of random procedural scenes (objects, distances, baselines, textures), one random reference view each (training, held-out evaluation)",
        )
        .output(VIEWS.spec())
        .output(DEPTH.spec())
        .params(SyntheticStreamParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = SyntheticStreamParams::from_params(params)?;
        let (w, h) = (p.width, p.height);
        let crop = (
            if p.crop_width == 0 { w } else { p.crop_width },
            if p.crop_height == 0 { h } else { p.crop_height },
        );
        let min_scale = if p.augment { 2f64.powf(-0.15) } else { 1.0 };
        if (crop.0 as f64) > w as f64 * min_scale || (crop.1 as f64) > h as f64 * min_scale {
            return Err(NodeError::msg(format!(
                "crop {}x{} does not fit the {w}x{h} images{}; make width/height larger or the crop smaller",
                crop.0,
                crop.1,
                if p.augment {
                    " at the smallest random scale (x0.90)"
                } else {
                    ""
                }
            )));
        }
        if crop.0 % 8 != 0 || crop.1 % 8 != 0 {
            return Err(NodeError::msg(format!(
                "crop {}x{}: width and height must be multiples of 8 (the network's 1/4-resolution pyramid)",
                crop.0, crop.1
            )));
        }
        Ok(NodeImpl::Source(Box::new(TrainStream {
            base: SceneParams {
                width: w,
                height: h,
                views: p.views.max(1),
                neighbours: p.neighbours,
                seed: p.seed as u64,
                noise: p.noise.max(0.0),
                ..SceneParams::default()
            },
            crop,
            augment: p.augment,
            scale: p.scale,
            items: (0..p.samples)
                .map(|k| ItemKey::new(k, format!("sample{k:06}")))
                .collect(),
        })))
    }
}

/// The training stream: sample k is a new random scene from (seed, k),
/// seen by a random reference view and its neighbours, randomly scaled and
/// cropped (the same scale and crop for every view of the sample).
struct TrainStream {
    base: SceneParams,
    crop: (u32, u32),
    augment: bool,
    scale: SceneScale,
    items: Vec<ItemKey>,
}

impl TrainStream {
    fn sample(&self, k: usize) -> Result<(ViewSet, Arc<DepthMap>), NodeError> {
        let mut rng = SplitMix64::new(mix64(self.base.seed ^ mix64(k as u64 ^ 0x0074_7261_696e)));
        let params = SceneParams {
            seed: rng.next_u64(),
            objects: 2 + (rng.next_u64() % 9) as usize,
            distance: rng.range(0.75, 1.4),
            baseline_deg: rng.range(7.0, 15.0),
            ..self.base.clone()
        };
        let scene = SyntheticScene::new(params);
        let reference = (rng.next_u64() % scene.cameras.len() as u64) as usize;
        let (w, h) = (self.base.width as f64, self.base.height as f64);
        let (cw, ch) = (self.crop.0 as f64, self.crop.1 as f64);
        // Never smaller than the crop.
        let smallest = (cw / w).max(ch / h);
        let f = if self.augment {
            2f64.powf(rng.range(-0.15, 0.5)).max(smallest)
        } else {
            1.0f64.max(smallest)
        };
        let (sw, sh) = ((w * f).floor(), (h * f).floor());
        let x0 = (rng.unit() * (sw - cw + 1.0)).floor().clamp(0.0, sw - cw);
        let y0 = (rng.unit() * (sh - ch + 1.0)).floor().clamp(0.0, sh - ch);
        let render = |i: usize| -> Result<Arc<View>, NodeError> {
            let mut cam = scene.cameras[i].clone();
            let m = &mut cam.pixel_from_cam;
            // Scale about pixel centres (0.5 offsets), then crop.
            m[(0, 0)] *= f;
            m[(1, 1)] *= f;
            m[(0, 2)] = (m[(0, 2)] + 0.5) * f - 0.5 - x0;
            m[(1, 2)] = (m[(1, 2)] + 0.5) * f - 0.5 - y0;
            cam.width = self.crop.0;
            cam.height = self.crop.1;
            scene
                .render_with(i, cam)
                .map(Arc::new)
                .ok_or_else(|| NodeError::msg(format!("synthetic sample {k} has no view {i}")))
        };
        let ref_view = render(reference)?;
        let neighbours = scene.neighbours[reference]
            .iter()
            .map(|&j| render(j))
            .collect::<Result<Vec<_>, _>>()?;
        let depth = ref_view
            .gt_depth
            .clone()
            .ok_or_else(|| NodeError::msg("synthetic view without depth (implementation error)"))?;
        let scale = item_scale(self.scale, &ref_view);
        Ok((
            ViewSet {
                reference: ref_view,
                neighbours,
                scale,
            },
            depth,
        ))
    }
}

impl SourceNode for TrainStream {
    fn items(&self) -> &[ItemKey] {
        &self.items
    }

    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        let (views, depth) = self.sample(item.index)?;
        Ok(Outputs::new().with(VIEWS, views).with_arc(DEPTH, depth))
    }
}
