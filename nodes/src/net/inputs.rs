//! Network inputs from a view set (docs/reproduction.md): images as BGR in [-1, 1], optionally resized by the
//! multi-resolution `rescale`; poses with translations times the scene
//! scale; intrinsics scaled by `rescale` and divided by 4 for the 1/4
//! resolution feature maps.

use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::{Matrix3, Matrix4};

use mvsflow_core::NodeError;

use crate::scene::{View, ViewSet};

/// The network works at 1/4 of the input resolution.
pub const FEATURE_STRIDE: f64 = 4.0;

/// What the encoders and the volume consume, for one reference view and
/// its neighbours (view 0 = reference).
#[derive(Clone, Debug)]
pub struct NetInput {
    /// (V, 3, H, W), BGR, `2 * (x / 255) - 1`.
    pub images: Tensor<4>,
    pub cameras: Cameras,
}

/// The cameras of a view set as the network sees them.
#[derive(Clone, Debug)]
pub struct Cameras {
    /// World-to-camera poses with translation multiplied by `scale`, in the
    /// f32 precision the reference computes them in.
    pub poses: Vec<Matrix4<f32>>,
    /// Intrinsics of the 1/4-resolution feature maps.
    pub intrinsics_quarter: Vec<Matrix3<f32>>,
    /// Scene scale `s`: the predicted disparity is multiplied by it.
    pub scale: f64,
    /// Input size after rescaling (H, W).
    pub size: (usize, usize),
}

/// Build the network input of `views` on `device`, resized by `rescale`.
/// Every view must have the reference's image size (the views are stacked
/// into one tensor, as the reference implementation does).
pub fn prepare(views: &ViewSet, rescale: f64, device: &Device) -> Result<NetInput, NodeError> {
    let cameras = cameras(views, rescale)?;
    let all: Vec<&View> = views.all().collect();
    Ok(NetInput {
        images: images(&all, rescale, device),
        cameras,
    })
}

/// The images of `views` (all of one size) as one (V, 3, H, W) tensor on
/// `device`, resized by `rescale` and normalised. Each image is converted
/// and resized on its own, so any subset gives the same values per image.
pub fn images(views: &[&View], rescale: f64, device: &Device) -> Tensor<4> {
    let (w, h) = views.first().map_or((0, 0), |v| {
        (v.image.width() as usize, v.image.height() as usize)
    });
    let mut data = Vec::with_capacity(views.len() * 3 * h * w);
    for v in views {
        let raw = v.image.as_raw();
        // OpenCV order: the reference read images as BGR.
        for c in [2usize, 1, 0] {
            data.extend(raw.iter().skip(c).step_by(3).map(|&x| x as f32));
        }
    }
    let mut images = Tensor::<4>::from_data(TensorData::new(data, [views.len(), 3, h, w]), device);
    let (oh, ow) = rescaled((h, w), rescale);
    if (oh, ow) != (h, w) {
        let opts = InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(true)
            .with_output_size([oh, ow]);
        images = interpolate(images, opts);
    }
    crate::net::encoder::normalize_images(images)
}

/// (H, W) times `rescale`, rounded.
fn rescaled((h, w): (usize, usize), rescale: f64) -> (usize, usize) {
    if (rescale - 1.0).abs() > f64::EPSILON {
        (
            (h as f64 * rescale).round() as usize,
            (w as f64 * rescale).round() as usize,
        )
    } else {
        (h, w)
    }
}

/// The cameras of `views` for input resized by `rescale`; an error names a
/// neighbour whose image size differs from the reference's.
pub fn cameras(views: &ViewSet, rescale: f64) -> Result<Cameras, NodeError> {
    let all: Vec<&View> = views.all().collect();
    let (w, h) = (
        views.reference.image.width() as usize,
        views.reference.image.height() as usize,
    );
    if let Some(odd) = all
        .iter()
        .find(|v| (v.image.width() as usize, v.image.height() as usize) != (w, h))
    {
        return Err(NodeError::msg(format!(
            "neighbour view `{}` is {}x{} but reference view `{}` is {w}x{h}: every view of a set must have one size (undistort or resize them to one size first)",
            odd.name,
            odd.image.width(),
            odd.image.height(),
            views.reference.name
        )));
    }
    let scale32 = views.scale;
    let poses = all
        .iter()
        .map(|v| {
            let mut p: Matrix4<f32> = v.camera.cam_from_world.cast::<f32>();
            for r in 0..3 {
                // torch multiplies the f32 pose by the f64 scale and stores f32.
                p[(r, 3)] = (p[(r, 3)] as f64 * scale32) as f32;
            }
            p
        })
        .collect();
    let intrinsics_quarter = all
        .iter()
        .map(|v| {
            let mut k: Matrix3<f32> = v.camera.pixel_from_cam.cast::<f32>();
            for r in 0..2 {
                for c in 0..3 {
                    k[(r, c)] = (k[(r, c)] as f64 * rescale) as f32 / FEATURE_STRIDE as f32;
                }
            }
            k
        })
        .collect();
    Ok(Cameras {
        poses,
        intrinsics_quarter,
        scale: views.scale,
        size: rescaled((h, w), rescale),
    })
}

impl Cameras {
    /// The cameras as (1, V, 4, 4) world-to-camera and (1, V, 3, 3)
    /// quarter-resolution intrinsics tensors, row-major, on `device`.
    pub fn camera_tensors(&self, device: &Device) -> (Tensor<4>, Tensor<4>) {
        let v = self.poses.len();
        // nalgebra is column-major: the transpose iterates in row order.
        let poses: Vec<f32> = self
            .poses
            .iter()
            .flat_map(|p| p.transpose().iter().copied().collect::<Vec<_>>())
            .collect();
        let ks: Vec<f32> = self
            .intrinsics_quarter
            .iter()
            .flat_map(|k| k.transpose().iter().copied().collect::<Vec<_>>())
            .collect();
        (
            Tensor::from_data(TensorData::new(poses, [1, v, 4, 4]), device),
            Tensor::from_data(TensorData::new(ks, [1, v, 3, 3]), device),
        )
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::synthetic::{SceneParams, SyntheticScene};

    #[test]
    fn views_of_different_sizes_are_an_error_naming_both() {
        let scene = SyntheticScene::new(SceneParams {
            width: 32,
            height: 24,
            views: 2,
            ..SceneParams::default()
        });
        let reference = Arc::new(scene.render(0).expect("view 0"));
        let mut small = scene.render(1).expect("view 1");
        small.image = Arc::new(image::RgbImage::new(16, 24));
        let views = ViewSet {
            reference,
            neighbours: vec![Arc::new(small)],
            scale: 1.0,
        };
        let err = prepare(&views, 1.0, &Device::flex())
            .expect_err("sizes differ")
            .to_string();
        assert!(
            err.contains("`00000001` is 16x24") && err.contains("`00000000` is 32x24"),
            "{err}"
        );
    }
}
