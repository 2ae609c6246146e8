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
use crate::scene::{Camera, DepthMap, View, ViewSet};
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
        let crop = check_crop((w, h), (p.crop_width, p.crop_height), p.augment)?;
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
        let window = ScaleCrop::draw(
            &mut rng,
            (self.base.width, self.base.height),
            self.crop,
            self.augment,
        );
        let render = |i: usize| -> Result<Arc<View>, NodeError> {
            scene
                .render_with(i, window.apply(&scene.cameras[i]))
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

/// The crop of a stream whose images are `size` (0 = the whole image),
/// checked: it must fit at the smallest random scale and be a multiple of
/// 8 (the network's 1/4-resolution pyramid).
pub(crate) fn check_crop(
    size: (u32, u32),
    crop: (u32, u32),
    augment: bool,
) -> Result<(u32, u32), NodeError> {
    let (w, h) = size;
    // The whole image: the random scale never goes below it (ScaleCrop).
    let whole = crop.0 == 0 && crop.1 == 0;
    let crop = (
        if crop.0 == 0 { w } else { crop.0 },
        if crop.1 == 0 { h } else { crop.1 },
    );
    let min_scale = if augment && !whole {
        2f64.powf(MIN_SCALE_LOG2)
    } else {
        1.0
    };
    if (crop.0 as f64) > w as f64 * min_scale || (crop.1 as f64) > h as f64 * min_scale {
        return Err(NodeError::msg(format!(
            "crop {}x{} does not fit the {w}x{h} images{}; make width/height larger or the crop smaller",
            crop.0,
            crop.1,
            if augment {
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
    Ok(crop)
}

/// log2 of the reference augmentation's scale range, 2^U(-0.15, 0.5).
const MIN_SCALE_LOG2: f64 = -0.15;
const MAX_SCALE_LOG2: f64 = 0.5;

/// One sample's augmentation, as the reference augments DTU: every view
/// scaled by `f` (never below the crop) and cropped to the same window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct ScaleCrop {
    f: f64,
    x0: f64,
    y0: f64,
    crop: (u32, u32),
}

impl ScaleCrop {
    pub fn draw(rng: &mut SplitMix64, size: (u32, u32), crop: (u32, u32), augment: bool) -> Self {
        let (w, h) = (size.0 as f64, size.1 as f64);
        let (cw, ch) = (crop.0 as f64, crop.1 as f64);
        let smallest = (cw / w).max(ch / h);
        let f = if augment {
            2f64.powf(rng.range(MIN_SCALE_LOG2, MAX_SCALE_LOG2))
                .max(smallest)
        } else {
            1.0f64.max(smallest)
        };
        let (sw, sh) = ((w * f).floor(), (h * f).floor());
        let x0 = (rng.unit() * (sw - cw + 1.0)).floor().clamp(0.0, sw - cw);
        let y0 = (rng.unit() * (sh - ch + 1.0)).floor().clamp(0.0, sh - ch);
        ScaleCrop { f, x0, y0, crop }
    }

    /// `camera` scaled about pixel centres (0.5 offsets), then cropped.
    pub fn apply(&self, camera: &Camera) -> Camera {
        let mut cam = camera.clone();
        let m = &mut cam.pixel_from_cam;
        m[(0, 0)] *= self.f;
        m[(1, 1)] *= self.f;
        m[(0, 2)] = (m[(0, 2)] + 0.5) * self.f - 0.5 - self.x0;
        m[(1, 2)] = (m[(1, 2)] + 0.5) * self.f - 0.5 - self.y0;
        cam.width = self.crop.0;
        cam.height = self.crop.1;
        cam
    }
}
