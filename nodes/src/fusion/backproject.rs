//! `fusion.backproject`: every valid depth pixel of every item lifted to a
//! world point with its reference camera and coloured from the reference
//! image — the unfiltered point cloud, before any consistency check.

use mvsflow_core::{
    BuildCtx, GatherInputs, GatherNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind,
    Outputs, Params, Port, RunCtx,
};
use rayon::prelude::*;

use crate::scene::{DepthMap, PointCloud, View, ViewSet};

const DEPTH: Port<DepthMap> = Port::new("depth", "Depth map of the reference view");
const VIEWS: Port<ViewSet> = Port::new("views", "Reference view (camera and colours)");
const POINTS: Port<PointCloud> =
    Port::new("points", "World points, coloured from the reference images");

/// Back-project each (depth, reference view) pair, taking every `stride`-th
/// pixel in each direction. Depths that are not finite or not > 0 are
/// skipped. Depth is in the units of the camera pose as given (a `ViewSet`'s
/// `scale` is the network's business, not applied here).
pub fn backproject(items: &[(&DepthMap, &View)], stride: usize) -> Result<PointCloud, NodeError> {
    let stride = stride.max(1);
    for (depth, view) in items {
        let cam = &view.camera;
        // Another resolution of the same image (the network predicts at
        // 1/4) is fine: K is scaled to the depth map's pixels below.
        if cam.at_resolution(depth.width, depth.height).is_none() {
            return Err(NodeError::msg(format!(
                "view `{}`: depth map is {}x{} but the camera is {}x{}: not the same image at another resolution",
                view.name, depth.width, depth.height, cam.width, cam.height
            )));
        }
        if depth.data.len() != depth.width as usize * depth.height as usize {
            return Err(NodeError::msg(format!(
                "view `{}`: depth map of {}x{} holds {} values",
                view.name,
                depth.width,
                depth.height,
                depth.data.len()
            )));
        }
        if view.image.dimensions() != (cam.width, cam.height) {
            let (w, h) = view.image.dimensions();
            return Err(NodeError::msg(format!(
                "view `{}`: image is {w}x{h} but the camera is {}x{}",
                view.name, cam.width, cam.height
            )));
        }
    }
    let parts = items
        .par_iter()
        .map(|(depth, view)| {
            // Checked above: the sizes correspond.
            let Some(cam) = view.camera.at_resolution(depth.width, depth.height) else {
                return Err(NodeError::msg(format!(
                    "view `{}`: depth map size",
                    view.name
                )));
            };
            let cam = &cam;
            let world_from_cam = cam.world_from_cam().ok_or_else(|| {
                NodeError::msg(format!(
                    "view `{}`: camera pose is not invertible",
                    view.name
                ))
            })?;
            let (iw, ih) = view.image.dimensions();
            let (sx, sy) = (cam.width as f64 / iw as f64, cam.height as f64 / ih as f64);
            let (sx, sy) = crate::scene::resolution_scale((iw, ih), (cam.width, cam.height))
                .unwrap_or((sx, sy));
            let image_pixel = |col: u32, row: u32| {
                (
                    ((col as f64 / sx).round() as u32).min(iw - 1),
                    ((row as f64 / sy).round() as u32).min(ih - 1),
                )
            };
            let mut part = PointCloud::default();
            for row in (0..depth.height).step_by(stride) {
                for col in (0..depth.width).step_by(stride) {
                    let d = depth.get(col, row);
                    if !(d.is_finite() && d > 0.0) {
                        continue;
                    }
                    let p = cam.backproject(&world_from_cam, col as f64, row as f64, d as f64);
                    part.positions.push([p.x as f32, p.y as f32, p.z as f32]);
                    // The image pixel at the same place (nearest; the
                    // same pixel when the resolutions agree).
                    let (ic, ir) = image_pixel(col, row);
                    part.colors.push(view.image.get_pixel(ic, ir).0);
                }
            }
            Ok(part)
        })
        .collect::<Result<Vec<_>, NodeError>>()?;
    let total = parts.iter().map(PointCloud::len).sum();
    let mut cloud = PointCloud {
        positions: Vec::with_capacity(total),
        colors: Vec::with_capacity(total),
    };
    for part in parts {
        cloud.positions.extend(part.positions);
        cloud.colors.extend(part.colors);
    }
    Ok(cloud)
}

mvsflow_core::node_params! {
    /// Parameters of `fusion.backproject`.
    pub struct BackprojectParams {
        /// Take every stride-th pixel in each direction
        pub stride: usize = 1, in [1.0, 64.0];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "fusion.backproject",
            NodeKind::Gather,
            "Back-project every valid depth pixel of every view into one coloured point cloud",
        )
        .input(DEPTH.spec())
        .input(VIEWS.spec())
        .output(POINTS.spec())
        .params(BackprojectParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = BackprojectParams::from_params(params)?;
        Ok(NodeImpl::Gather(Box::new(Backproject {
            stride: p.stride.max(1),
        })))
    }
}

struct Backproject {
    stride: usize,
}

impl GatherNode for Backproject {
    fn run(&self, ctx: &RunCtx, inputs: &GatherInputs) -> Result<Outputs, NodeError> {
        let mut pairs = Vec::with_capacity(inputs.items.len());
        for (_key, item) in &inputs.items {
            let depth = item.get(DEPTH)?;
            let views = item.get(VIEWS)?;
            pairs.push((depth, views.reference.as_ref()));
        }
        let cloud = backproject(&pairs, self.stride)?;
        tracing::info!(
            node = ctx.node_id,
            points = cloud.len(),
            views = pairs.len(),
            "back-projected"
        );
        Ok(Outputs::new().with(POINTS, cloud))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneParams, SyntheticScene};

    #[test]
    fn synthetic_gt_reprojects_consistently() {
        let scene = SyntheticScene::new(SceneParams::default());
        let v0 = scene.render(0).unwrap();
        let v1 = scene.render(1).unwrap();
        let d0 = v0.gt_depth.clone().unwrap();
        let cloud = backproject(&[(&d0, &v0)], 1).unwrap();
        let valid = d0.data.iter().filter(|d| **d > 0.0).count();
        assert_eq!(cloud.len(), valid);
        assert_eq!(cloud.colors[0], v0.image.get_pixel(0, 0).0);

        let d1 = v1.gt_depth.as_ref().unwrap();
        let (mut in_frame, mut agree) = (0usize, 0usize);
        for p in &cloud.positions {
            let p = nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let Some((u, v, z)) = v1.camera.project(&p) else {
                continue;
            };
            let Some(z1) = scene.cast_depth(&v1.camera, u, v) else {
                continue;
            };
            if u < -0.5 || v < -0.5 || u > d1.width as f64 - 0.5 || v > d1.height as f64 - 0.5 {
                continue;
            }
            in_frame += 1;
            // f32 positions: relative agreement to ~1e-5 unless occluded.
            if ((z1 - z) / z).abs() < 1e-4 {
                agree += 1;
            }
        }
        assert!(in_frame > 10_000, "{in_frame}");
        assert!(
            agree as f64 > 0.85 * in_frame as f64,
            "{agree} of {in_frame}"
        );
    }

    #[test]
    fn stride_and_invalid_pixels() {
        let scene = SyntheticScene::new(SceneParams::default());
        let v0 = scene.render(0).unwrap();
        let mut d = (*v0.gt_depth.clone().unwrap()).clone();
        d.set(0, 0, f32::NAN);
        d.set(2, 0, f32::INFINITY);
        d.set(4, 0, -1.0);
        let full = backproject(&[(&d, &v0)], 1).unwrap();
        let valid = d.data.iter().filter(|x| x.is_finite() && **x > 0.0).count();
        assert_eq!(full.len(), valid);
        let strided = backproject(&[(&d, &v0)], 4).unwrap();
        // 160x120 at stride 4 = 40x30 samples, 3 of them invalid at most.
        assert!(
            strided.len() <= 1200 && strided.len() >= 1197 - 120,
            "{}",
            strided.len()
        );
        let two = backproject(&[(&d, &v0), (&d, &v0)], 4).unwrap();
        assert_eq!(two.len(), 2 * strided.len());
    }

    #[test]
    fn size_mismatch_names_the_view() {
        let scene = SyntheticScene::new(SceneParams::default());
        let v0 = scene.render(0).unwrap();
        let d = DepthMap::new(80, 20);
        let err = backproject(&[(&d, &v0)], 1).unwrap_err().to_string();
        assert!(
            err.contains("view `00000000`") && err.contains("80x20") && err.contains("160x120"),
            "{err}"
        );
    }

    #[test]
    fn lower_resolution_depth_lands_on_the_same_points() {
        // Half resolution: depth pixel (c, r) is image pixel (2c, 2r).
        let scene = SyntheticScene::new(SceneParams::default());
        let v0 = scene.render(0).unwrap();
        let full = v0.gt_depth.clone().unwrap();
        let mut half = DepthMap::new(80, 60);
        for r in 0..60 {
            for c in 0..80 {
                half.set(c, r, full.get(2 * c, 2 * r));
            }
        }
        let a = backproject(&[(&half, &v0)], 1).unwrap();
        let b = backproject(&[(&full, &v0)], 2).unwrap();
        assert_eq!(a.len(), b.len());
        for (p, q) in a.positions.iter().zip(&b.positions) {
            let d = (0..3).map(|k| (p[k] - q[k]).abs()).fold(0f32, f32::max);
            assert!(d < 1e-5, "{p:?} {q:?}");
        }
        assert_eq!(a.colors, b.colors);
    }
}
