//! The values scene nodes exchange: cameras, views, view sets (a reference
//! view with its neighbours), depth maps and point clouds, with the port
//! types that name them. Conventions (docs/formats.md): x right, y down, z
//! forward; poses are `cam_from_world`; depth is planar z; pixel (col,row)
//! has its centre at integer coordinates (MVSNet/OpenCV).

use std::sync::Arc;

use image::RgbImage;
use mvsflow_core::{PortType, TypedValue};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

/// A pinhole camera: intrinsics in pixels and a world-to-camera pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// K: (fx, 0, cx; 0, fy, cy; 0, 0, 1), pixel centres at integers.
    pub pixel_from_cam: Matrix3<f64>,
    /// The MVSNet "extrinsic".
    pub cam_from_world: Matrix4<f64>,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    pub fn world_from_cam(&self) -> Option<Matrix4<f64>> {
        self.cam_from_world.try_inverse()
    }

    /// Camera centre in world coordinates, `-Rᵀ t`.
    pub fn center(&self) -> Vector3<f64> {
        let r = self.cam_from_world.fixed_view::<3, 3>(0, 0);
        let t = self.cam_from_world.fixed_view::<3, 1>(0, 3);
        -(r.transpose() * t)
    }

    pub fn point_in_cam(&self, point_in_world: &Vector3<f64>) -> Vector3<f64> {
        let p = self.cam_from_world
            * Vector4::new(point_in_world.x, point_in_world.y, point_in_world.z, 1.0);
        Vector3::new(p.x, p.y, p.z)
    }

    /// Pixel (col, row) and depth of a world point; `None` behind the camera.
    pub fn project(&self, point_in_world: &Vector3<f64>) -> Option<(f64, f64, f64)> {
        let pc = self.point_in_cam(point_in_world);
        if pc.z <= 0.0 {
            return None;
        }
        let uv = self.pixel_from_cam * pc;
        Some((uv.x / uv.z, uv.y / uv.z, pc.z))
    }

    /// The world point seen at pixel (col, row) with planar depth `depth`.
    /// `world_from_cam` is passed in so callers invert the pose once.
    pub fn backproject(
        &self,
        world_from_cam: &Matrix4<f64>,
        col: f64,
        row: f64,
        depth: f64,
    ) -> Vector3<f64> {
        let k = &self.pixel_from_cam;
        let x = (col - k[(0, 2)]) / k[(0, 0)] * depth;
        let y = (row - k[(1, 2)]) / k[(1, 1)] * depth;
        let p = world_from_cam * Vector4::new(x, y, depth, 1.0);
        Vector3::new(p.x, p.y, p.z)
    }
}

/// The factors (sx, sy) that take pixel coordinates of an image of size
/// `from` to an image of size `to` showing the same field of view (pixel
/// centres at integers: x_to = sx · x_from, K scaled by the same factors).
/// The network scales K by exact powers of two (rescale · 1/4) whatever the
/// rounding of its map sizes, so a size within a pixel of a power-of-two
/// scaling (1/16 … 4) takes that exact factor; other sizes take the ratio of
/// the sizes when both axes agree within a pixel. `None`: not the same
/// image at another resolution.
pub fn resolution_scale(from: (u32, u32), to: (u32, u32)) -> Option<(f64, f64)> {
    let (fw, fh) = (from.0 as f64, from.1 as f64);
    let (tw, th) = (to.0 as f64, to.1 as f64);
    if fw == 0.0 || fh == 0.0 || tw == 0.0 || th == 0.0 {
        return None;
    }
    for k in -4..=2 {
        let s = 2f64.powi(k);
        if (fw * s - tw).abs() < 1.0 && (fh * s - th).abs() < 1.0 {
            return Some((s, s));
        }
    }
    let (sx, sy) = (tw / fw, th / fh);
    ((sx - sy).abs() * fw.max(fh) <= 1.0 + 1e-9).then_some((sx, sy))
}

impl Camera {
    /// This camera for an image of `width` x `height` showing the same
    /// field of view (a depth map at another resolution), K scaled by
    /// [`resolution_scale`]; `None` when the sizes do not correspond.
    pub fn at_resolution(&self, width: u32, height: u32) -> Option<Camera> {
        let (sx, sy) = resolution_scale((self.width, self.height), (width, height))?;
        let mut cam = self.clone();
        let k = &mut cam.pixel_from_cam;
        k[(0, 0)] *= sx;
        k[(0, 1)] *= sx;
        k[(0, 2)] *= sx;
        k[(1, 1)] *= sy;
        k[(1, 2)] *= sy;
        cam.width = width;
        cam.height = height;
        Some(cam)
    }
}

/// One calibrated image of a scene.
#[derive(Clone, Debug)]
pub struct View {
    /// Index of the view in its scene (MVSNet id, or COLMAP order).
    pub index: usize,
    /// Stable name for output files (`00000003`, or the COLMAP image stem).
    pub name: String,
    /// 8-bit RGB, true channel order.
    pub image: Arc<RgbImage>,
    pub camera: Camera,
    /// Depth range (min, max) from the scene description, when known.
    pub depth_range: Option<(f64, f64)>,
    /// Exact or measured ground-truth depth, when the scene has it.
    pub gt_depth: Option<Arc<DepthMap>>,
}

/// A reference view and its neighbours (pair.txt order): the item of the stream.
#[derive(Clone, Debug)]
pub struct ViewSet {
    pub reference: Arc<View>,
    pub neighbours: Vec<Arc<View>>,
    /// Scene scale `s` (docs/reproduction.md): pose
    /// translations are multiplied by it before the network runs.
    pub scale: f64,
}

impl View {
    /// The image's identity in the run's per-image store (a hash of its
    /// pixels: the same image decoded again is the same image).
    pub fn image_id(&self) -> mvsflow_core::image_store::ImageId {
        mvsflow_core::image_store::ImageId::of_pixels(
            self.image.width(),
            self.image.height(),
            self.image.as_raw(),
        )
    }
}

impl ViewSet {
    /// The reference view, then the neighbours in pair order.
    pub fn all(&self) -> impl Iterator<Item = &View> {
        std::iter::once(&*self.reference).chain(self.neighbours.iter().map(|v| &**v))
    }
}

impl TypedValue for ViewSet {
    const PORT_TYPE: PortType = PortType("ViewSet");
    fn bytes(&self) -> usize {
        // Neighbour images are shared with other items (Arc), so only the
        // reference view is counted as this item's memory.
        view_bytes(&self.reference)
    }
}

fn view_bytes(v: &View) -> usize {
    v.image.as_raw().len() + v.gt_depth.as_ref().map_or(0, |d| d.data.len() * 4)
}

/// A dense depth map, row-major, top row first. `0` marks no depth.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl DepthMap {
    pub fn new(width: u32, height: u32) -> Self {
        DepthMap {
            width,
            height,
            data: vec![0.0; width as usize * height as usize],
        }
    }
    pub fn get(&self, col: u32, row: u32) -> f32 {
        self.data[row as usize * self.width as usize + col as usize]
    }
    pub fn set(&mut self, col: u32, row: u32, v: f32) {
        let w = self.width as usize;
        self.data[row as usize * w + col as usize] = v;
    }
    /// The valid depths (finite, > 0), in pixel order.
    pub fn valid_values(&self) -> impl Iterator<Item = f32> + '_ {
        self.data
            .iter()
            .copied()
            .filter(|d| d.is_finite() && *d > 0.0)
    }

    /// (min, max) over valid (finite, > 0) pixels.
    pub fn valid_range(&self) -> Option<(f32, f32)> {
        let mut it = self.valid_values();
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), d| (lo.min(d), hi.max(d))))
    }
}

impl TypedValue for DepthMap {
    const PORT_TYPE: PortType = PortType("DepthMap");
    fn bytes(&self) -> usize {
        self.data.len() * 4
    }
}

/// A coloured point cloud in world coordinates.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<[f32; 3]>,
    /// True RGB order.
    pub colors: Vec<[u8; 3]>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.positions.len()
    }
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
}

impl TypedValue for PointCloud {
    const PORT_TYPE: PortType = PortType("PointCloud");
    fn bytes(&self) -> usize {
        self.positions.len() * 15
    }
}

mvsflow_core::param_enum! {
    /// How a scene loader chooses the scene scale `s` of an item
    /// (docs/reproduction.md): 1, or Tanks and Temples'
    /// `400 / depth_min` of the reference view.
    pub enum ScaleRule {
        Unit = "unit",
        TanksAndTemples = "tnt",
    }
}

/// An axis-aligned box written as `[xmin, ymin, zmin, xmax, ymax, zmax]`
/// (a `bbox` or `mask_box` parameter): `None` for `[]`, else (min, max),
/// each minimum at most its maximum.
pub fn axis_box(list: &[f64]) -> Result<Option<([f64; 3], [f64; 3])>, String> {
    match *list {
        [] => Ok(None),
        [x0, y0, z0, x1, y1, z1] => {
            let (lo, hi) = ([x0, y0, z0], [x1, y1, z1]);
            if (0..3).any(|a| lo[a].is_nan() || hi[a].is_nan() || lo[a] > hi[a]) {
                Err(format!("a minimum exceeds its maximum in {list:?}"))
            } else {
                Ok(Some((lo, hi)))
            }
        }
        _ => Err(format!(
            "needs 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {}",
            list.len()
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_backproject_round_trip() {
        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let mut pose = Matrix4::identity();
        pose[(0, 3)] = 0.3;
        pose[(2, 3)] = 2.0;
        let cam = Camera {
            pixel_from_cam: k,
            cam_from_world: pose,
            width: 640,
            height: 480,
        };
        let p = Vector3::new(0.1, -0.2, 1.5);
        let (c, r, d) = cam.project(&p).unwrap();
        let back = cam.backproject(&cam.world_from_cam().unwrap(), c, r, d);
        assert!((back - p).norm() < 1e-9);
        assert!((cam.center() - Vector3::new(-0.3, 0.0, -2.0)).norm() < 1e-12);
    }

    #[test]
    fn resolution_scale_prefers_the_networks_exact_factors() {
        // 1/4 of 1599x1199 is 400x300 (rounded up) or 399x299: exactly 1/4.
        assert_eq!(
            resolution_scale((1599, 1199), (400, 300)),
            Some((0.25, 0.25))
        );
        assert_eq!(
            resolution_scale((1599, 1199), (399, 299)),
            Some((0.25, 0.25))
        );
        assert_eq!(resolution_scale((64, 48), (64, 48)), Some((1.0, 1.0)));
        assert_eq!(resolution_scale((16, 12), (64, 48)), Some((4.0, 4.0)));
        // Not a power of two: the ratio of the sizes.
        assert_eq!(
            resolution_scale((300, 200), (200, 133)).map(|s| s.0),
            Some(2.0 / 3.0)
        );
        assert_eq!(resolution_scale((160, 120), (80, 20)), None);
        assert_eq!(resolution_scale((160, 120), (0, 20)), None);
        let k = Matrix3::new(400.0, 0.0, 200.0, 0.0, 400.0, 150.0, 0.0, 0.0, 1.0);
        let cam = Camera {
            pixel_from_cam: k,
            cam_from_world: Matrix4::identity(),
            width: 400,
            height: 300,
        };
        let q = cam.at_resolution(100, 75).unwrap();
        assert_eq!(q.pixel_from_cam[(0, 2)], 50.0);
        assert_eq!((q.width, q.height), (100, 75));
        assert!(cam.at_resolution(100, 20).is_none());
    }
}
