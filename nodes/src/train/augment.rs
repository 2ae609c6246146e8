//! `train.augment`: the reference training augmentation for any scene
//! source (docs/reproduction.md: random scale
//! `2^U(-0.15, 0.5)`, images bilinear and depth nearest, then a random crop),
//! so DTU / BlendedMVS folders read by `io.mvsnet_scene` train like the
//! published code. Every view of a sample gets the same scale and crop; the
//! intrinsics follow (pixel centres at integers). The draw is a pure
//! function of (seed, step, sample), so a resumed run sees the same crops.

use std::sync::Arc;

use image::RgbImage;
use image::imageops::{FilterType, crop_imm, resize};
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::scene::{Camera, DepthMap, View, ViewSet};

mvsflow_core::node_params! {
    /// Parameters of `train.augment`.
    pub struct AugmentParams {
        /// Scale factor 2^U(min, max): min
        pub min_log2_scale: f64 = -0.15, in [-4.0, 4.0];
        /// Scale factor 2^U(min, max): max
        pub max_log2_scale: f64 = 0.5, in [-4.0, 4.0];
        /// Crop width after scaling (0 = no crop; multiple of 8)
        pub crop_width: usize = 0, in [0.0, 16384.0];
        /// Crop height after scaling (0 = no crop; multiple of 8)
        pub crop_height: usize = 0, in [0.0, 16384.0];
        /// Seed of the draws (with the step and the sample)
        pub seed: i64 = 0;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "train.augment",
            NodeKind::Map,
            "Random scale then random crop of a sample's views and GT depth (reference augmentation)",
        )
        .input(IN_VIEWS.spec())
        .input(IN_DEPTH.spec())
        .output(OUT_VIEWS.spec())
        .output(OUT_DEPTH.spec())
        .params(AugmentParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = AugmentParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(Augment::new(
            (p.min_log2_scale, p.max_log2_scale),
            (p.crop_width, p.crop_height),
            p.seed,
        )?)))
    }
}

/// The reference augmentation: one random scale and crop per sample
/// (`train.augment`, and the training-set sources that augment as they load).
pub(crate) struct Augment {
    log2_scale: (f64, f64),
    /// (0, 0) = no crop.
    crop: (u32, u32),
    seed: u64,
}

impl Augment {
    /// Scale factors `2^U(lo, hi)` for `log2_scale = (lo, hi)`, then a crop
    /// (`(0, 0)` = none; otherwise multiples of 8).
    pub(crate) fn new(
        log2_scale: (f64, f64),
        crop: (usize, usize),
        seed: i64,
    ) -> Result<Self, NodeError> {
        let (lo, hi) = log2_scale;
        if lo > hi {
            return Err(NodeError::msg(format!(
                "min_log2_scale {lo} is above max_log2_scale {hi}"
            )));
        }
        if crop.0 % 8 != 0 || crop.1 % 8 != 0 {
            return Err(NodeError::msg(format!(
                "crop {}x{}: width and height must be multiples of 8 (the network's 1/4-resolution pyramid)",
                crop.0, crop.1
            )));
        }
        Ok(Augment {
            log2_scale,
            crop: (crop.0 as u32, crop.1 as u32),
            seed: seed as u64,
        })
    }

    /// The sample's views and depth scaled and cropped by the draw of `key`
    /// (every view the same window; the depth at the image resolution).
    pub(crate) fn apply(
        &self,
        views: &ViewSet,
        depth: &DepthMap,
        key: u64,
    ) -> Result<(ViewSet, DepthMap), NodeError> {
        let r = &views.reference;
        let (w, h) = (r.image.width(), r.image.height());
        if (depth.width, depth.height) != (w, h) {
            return Err(NodeError::msg(format!(
                "GT depth is {}x{} but image {} is {w}x{h}: augment needs the depth at the image resolution",
                depth.width, depth.height, r.name
            )));
        }
        if let Some(n) = views
            .neighbours
            .iter()
            .find(|n| (n.image.width(), n.image.height()) != (w, h))
        {
            return Err(NodeError::msg(format!(
                "view {} is {}x{} but the reference {} is {w}x{h}: one scale and crop needs views of one size",
                n.name,
                n.image.width(),
                n.image.height(),
                r.name
            )));
        }
        let d = self.draw(w, h, key);
        let out = ViewSet {
            reference: Arc::new(view_for(r, &d)),
            neighbours: views
                .neighbours
                .iter()
                .map(|n| Arc::new(view_for(n, &d)))
                .collect(),
            scale: views.scale,
        };
        Ok((out, depth_for(depth, &d)))
    }
}

/// The draw key of a sample at a training step (a resumed run draws the same).
pub(crate) fn sample_key(ctx: &RunCtx) -> u64 {
    let item = ctx.item.map_or(0, |i| i.index as u64);
    let step = ctx.train.map_or(0, |t| t.step as u64);
    item ^ mix(step.wrapping_add(0x6175_6700))
}

use mvsflow_core::rng::{splitmix64 as mix, unit_f64};

const IN_VIEWS: Port<ViewSet> = Port::new("views", "Reference view and neighbours");
const IN_DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "GT depth of the reference view, at its image resolution",
);
const OUT_VIEWS: Port<ViewSet> = Port::new("views", "The scaled, cropped views");
const OUT_DEPTH: Port<DepthMap> = Port::new("depth", "The scaled (nearest), cropped GT depth");

fn unit(state: &mut u64) -> f64 {
    *state = mix(*state);
    unit_f64(*state)
}

/// One sample's draw: the scaled size and the crop window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Draw {
    pub scaled: (u32, u32),
    pub origin: (u32, u32),
    pub size: (u32, u32),
}

impl Augment {
    fn draw(&self, width: u32, height: u32, key: u64) -> Draw {
        let mut state = mix(self.seed ^ mix(key));
        let (lo, hi) = self.log2_scale;
        let f = 2f64.powf(lo + (hi - lo) * unit(&mut state));
        let size = if self.crop == (0, 0) {
            None
        } else {
            Some(self.crop)
        };
        // Never smaller than the crop.
        let f = match size {
            Some((cw, ch)) => f
                .max(cw as f64 / width as f64)
                .max(ch as f64 / height as f64),
            None => f,
        };
        let scaled = (
            ((width as f64 * f).round() as u32).max(size.map_or(1, |s| s.0)),
            ((height as f64 * f).round() as u32).max(size.map_or(1, |s| s.1)),
        );
        let size = size.unwrap_or(scaled);
        let x0 = (unit(&mut state) * (scaled.0 - size.0 + 1) as f64) as u32;
        let y0 = (unit(&mut state) * (scaled.1 - size.1 + 1) as f64) as u32;
        Draw {
            scaled,
            origin: (x0.min(scaled.0 - size.0), y0.min(scaled.1 - size.1)),
            size,
        }
    }
}

/// `camera` for its image scaled to `d.scaled` then cropped to `d`.
pub fn camera_for(camera: &Camera, d: &Draw) -> Camera {
    let sx = d.scaled.0 as f64 / camera.width as f64;
    let sy = d.scaled.1 as f64 / camera.height as f64;
    let mut c = camera.clone();
    let k = &mut c.pixel_from_cam;
    k[(0, 0)] *= sx;
    k[(0, 1)] *= sx;
    k[(1, 1)] *= sy;
    k[(0, 2)] = (k[(0, 2)] + 0.5) * sx - 0.5 - d.origin.0 as f64;
    k[(1, 2)] = (k[(1, 2)] + 0.5) * sy - 0.5 - d.origin.1 as f64;
    c.width = d.size.0;
    c.height = d.size.1;
    c
}

fn image_for(image: &RgbImage, d: &Draw) -> RgbImage {
    let scaled = if (image.width(), image.height()) == d.scaled {
        image.clone()
    } else {
        resize(image, d.scaled.0, d.scaled.1, FilterType::Triangle)
    };
    crop_imm(&scaled, d.origin.0, d.origin.1, d.size.0, d.size.1).to_image()
}

/// Nearest-neighbour scale of `depth` to `d.scaled`, then the crop.
pub fn depth_for(depth: &DepthMap, d: &Draw) -> DepthMap {
    let (sx, sy) = (
        depth.width as f64 / d.scaled.0 as f64,
        depth.height as f64 / d.scaled.1 as f64,
    );
    let mut out = DepthMap::new(d.size.0, d.size.1);
    for y in 0..d.size.1 {
        let src_y = (((y + d.origin.1) as f64 + 0.5) * sy).floor() as u32;
        let src_y = src_y.min(depth.height - 1);
        for x in 0..d.size.0 {
            let src_x = (((x + d.origin.0) as f64 + 0.5) * sx).floor() as u32;
            out.set(x, y, depth.get(src_x.min(depth.width - 1), src_y));
        }
    }
    out
}

fn view_for(v: &View, d: &Draw) -> View {
    View {
        image: Arc::new(image_for(&v.image, d)),
        camera: camera_for(&v.camera, d),
        gt_depth: v.gt_depth.as_ref().map(|g| Arc::new(depth_for(g, d))),
        ..v.clone()
    }
}

impl MapNode for Augment {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let (views, depth) = self.apply(
            inputs.get(IN_VIEWS)?,
            inputs.get(IN_DEPTH)?,
            sample_key(ctx),
        )?;
        Ok(Outputs::new().with(OUT_VIEWS, views).with(OUT_DEPTH, depth))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneParams, SyntheticScene};

    fn aug(lo: f64, hi: f64, crop: (u32, u32)) -> Augment {
        Augment {
            log2_scale: (lo, hi),
            crop,
            seed: 1,
        }
    }

    /// Scale 2 then crop equals rendering the scene through the scaled,
    /// cropped camera (depth exactly where the nearest source pixel is the
    /// rendered pixel's parent; images close).
    #[test]
    fn cameras_follow_the_scale_and_crop() {
        let scene = SyntheticScene::new(SceneParams {
            width: 32,
            height: 24,
            views: 2,
            neighbours: 1,
            ..SceneParams::default()
        });
        let view = scene.render(0).expect("view");
        let a = aug(1.0, 1.0, (40, 32));
        let d = a.draw(32, 24, 5);
        assert_eq!(d.scaled, (64, 48));
        assert_eq!(d.size, (40, 32));
        let cam = camera_for(&view.camera, &d);
        let exact = scene.render_with(0, cam.clone()).expect("render");
        let depth = depth_for(view.gt_depth.as_ref().expect("depth"), &d);
        // Every output pixel of a x2 nearest upsample has its source pixel
        // centre within half a source pixel: compare at those centres.
        let mut close = 0;
        for y in 0..32 {
            for x in 0..40 {
                let (gx, gy) = (x + d.origin.0, y + d.origin.1);
                let src = view.gt_depth.as_ref().unwrap().get(gx / 2, gy / 2);
                assert_eq!(depth.get(x, y), src);
                let e = exact.gt_depth.as_ref().unwrap().get(x, y);
                if (e - src).abs() < 0.05 * src {
                    close += 1;
                }
            }
        }
        assert!(close > 32 * 40 * 8 / 10, "{close}");
        // The crop window lies inside the scaled image; draws are repeatable.
        assert!(d.origin.0 + 40 <= 64 && d.origin.1 + 32 <= 48);
        assert_eq!(a.draw(32, 24, 5), d);
        assert_ne!(a.draw(32, 24, 6), d);
        // No crop, no scale: the identity.
        let id = aug(0.0, 0.0, (0, 0)).draw(32, 24, 1);
        assert_eq!(
            (id.scaled, id.origin, id.size),
            ((32, 24), (0, 0), (32, 24))
        );
        let same = camera_for(&view.camera, &id);
        assert!((same.pixel_from_cam - view.camera.pixel_from_cam).norm() < 1e-12);
    }

    #[test]
    fn crop_larger_than_the_image_scales_up_to_fit() {
        let d = aug(-0.15, -0.15, (48, 40)).draw(32, 24, 0);
        assert!(d.scaled.0 >= 48 && d.scaled.1 >= 40, "{d:?}");
    }
}
