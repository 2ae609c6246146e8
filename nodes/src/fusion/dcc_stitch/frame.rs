//! A view at stitching resolution: the reference's resize, crop and scaled camera, its depth and colours there.

use super::*;

/// A view's camera at stitching resolution: the reference resizes the image
/// by one factor so that it covers the depth map, crops the excess
/// symmetrically and scales K to match (`fusion.py` `modify_camera_parameters`).
#[derive(Clone, Debug)]
pub(super) struct Frame {
    pub(super) width: usize,
    pub(super) height: usize,
    /// K at stitching resolution.
    pub(super) pixel_from_cam: Matrix3<f64>,
    pub(super) cam_from_world: Matrix4<f64>,
    /// Image scale factor and crop (columns when `crop_cols`, else rows).
    pub(super) scale: f64,
    pub(super) crop: usize,
    pub(super) crop_cols: bool,
}

pub(super) fn frame(view: &View, depth: &DepthMap, rescale: f64) -> Result<Frame, StitchError> {
    let cam = &view.camera;
    if view.image.dimensions() != (cam.width, cam.height) {
        let (w, h) = view.image.dimensions();
        return Err(format!(
            "image is {w}x{h} but the camera is {}x{}",
            cam.width, cam.height
        )
        .into());
    }
    if depth.width == 0
        || depth.height == 0
        || depth.data.len() != depth.width as usize * depth.height as usize
    {
        return Err(format!(
            "depth map of {}x{} holds {} values",
            depth.width,
            depth.height,
            depth.data.len()
        )
        .into());
    }
    // Python `int(w * rescale)`.
    let width = (depth.width as f64 * rescale) as usize;
    let height = (depth.height as f64 * rescale) as usize;
    if width == 0 || height == 0 {
        return Err(format!(
            "depth map of {}x{} rescaled by {rescale} is empty",
            depth.width, depth.height
        )
        .into());
    }
    let (iw, ih) = (cam.width as f64, cam.height as f64);
    let mut scale = height as f64 / ih;
    let mut crop_cols = true;
    if width as f64 / iw > scale {
        scale = width as f64 / iw;
        crop_cols = false;
    }
    // OpenCV's destination size for fx = fy = scale: rounded.
    let rw = (iw * scale).round_ties_even() as usize;
    let rh = (ih * scale).round_ties_even() as usize;
    let (excess, total) = if crop_cols {
        (rw as f64 - width as f64, rw as f64)
    } else {
        (rh as f64 - height as f64, rh as f64)
    };
    // The reference crops the network's rounding of odd sizes; a larger
    // difference means the map is not of this camera.
    if excess < 0.0 || excess > 0.05 * total {
        return Err(format!(
            "depth map is {}x{} (stitched at {width}x{height}) but the camera is {}x{}: \
             the aspect ratios differ",
            depth.width, depth.height, cam.width, cam.height
        )
        .into());
    }
    let crop = (excess / 2.0).ceil() as usize;
    let mut k = cam.pixel_from_cam;
    for c in 0..3 {
        k[(0, c)] *= scale;
        k[(1, c)] *= scale;
    }
    if crop_cols {
        k[(0, 2)] -= crop as f64;
    } else {
        k[(1, 2)] -= crop as f64;
    }
    Ok(Frame {
        width,
        height,
        pixel_from_cam: k,
        cam_from_world: cam.cam_from_world,
        scale,
        crop,
        crop_cols,
    })
}

/// The depth map of a view at stitching resolution (resized with OpenCV's
/// INTER_LINEAR like the reference; borrowed when no resize is needed).
pub(super) fn stitch_depth<'a>(depth: &'a DepthMap, f: &Frame) -> Cow<'a, [f32]> {
    if (depth.width as usize, depth.height as usize) == (f.width, f.height) {
        Cow::Borrowed(&depth.data)
    } else {
        Cow::Owned(resize_linear(
            &depth.data,
            depth.width as usize,
            depth.height as usize,
            f.width,
            f.height,
        ))
    }
}

/// The reference image's colours at stitching resolution, row-major RGB:
/// the reference scales the 8-bit image to [0, 1] in f32, resizes it (OpenCV
/// INTER_LINEAR, fx = fy = scale), crops, and writes `uint8(value * 255)`
/// (truncating, in f64).
pub(super) fn stitch_colours(image: &RgbImage, f: &Frame) -> Vec<[u8; 3]> {
    let (iw, ih) = (image.width() as usize, image.height() as usize);
    let unit: Vec<f32> = image.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
    let (rw, rh) = (
        (iw as f64 * f.scale).round_ties_even() as usize,
        (ih as f64 * f.scale).round_ties_even() as usize,
    );
    let resized = if (rw, rh) == (iw, ih) {
        unit
    } else {
        resize_linear_channels(&unit, iw, ih, 3, rw, rh, 1.0 / f.scale, 1.0 / f.scale)
    };
    let (c0, r0) = if f.crop_cols {
        (f.crop, 0)
    } else {
        (0, f.crop)
    };
    let byte = |v: f32| (v as f64 * 255.0) as u8;
    let mut out = Vec::with_capacity(f.width * f.height);
    for row in 0..f.height {
        for col in 0..f.width {
            let i = ((row + r0).min(rh - 1) * rw + (col + c0).min(rw - 1)) * 3;
            out.push([byte(resized[i]), byte(resized[i + 1]), byte(resized[i + 2])]);
        }
    }
    out
}

pub(super) fn invert(m: &Matrix4<f64>, name: &str) -> Result<Matrix4<f64>, StitchError> {
    m.try_inverse()
        .ok_or_else(|| format!("view `{name}`: camera pose is not invertible").into())
}
