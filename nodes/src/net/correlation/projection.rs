//! Projections from reference pixels with a disparity to neighbour pixels (`P = K4_nbr T_nbr inv(T_ref) inv(K4_ref)`), per view pair.

use super::*;

/// `P = K4_nbr * T_nbr * inv(T_ref) * inv(K4_ref)`: maps the homogeneous reference
/// pixel `[x, y, 1, disparity]` to the neighbour's (before the division by the
/// third component). `K` is 3x3 pixel intrinsics at the resolution of the
/// feature maps, `T` is a 4x4 world-to-camera pose with scaled translation.
/// `None` when a matrix is singular.
pub fn pixel_projection(
    ref_pixel_from_cam: &Matrix3<f64>,
    ref_cam_from_world: &Matrix4<f64>,
    nbr_pixel_from_cam: &Matrix3<f64>,
    nbr_cam_from_world: &Matrix4<f64>,
) -> Option<Matrix4<f64>> {
    let pad = |k: &Matrix3<f64>| {
        let mut k4 = Matrix4::identity();
        k4.fixed_view_mut::<3, 3>(0, 0).copy_from(k);
        k4
    };
    let ref_cam_from_pixel = pad(ref_pixel_from_cam).try_inverse()?;
    let world_from_ref_cam = ref_cam_from_world.try_inverse()?;
    Some(pad(nbr_pixel_from_cam) * nbr_cam_from_world * world_from_ref_cam * ref_cam_from_pixel)
}

/// The pixel projection from the reference view into one neighbour, one 4x4
/// matrix per batch element (see [`pixel_projection`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Projection {
    pub nbr_pixel_from_ref_pixel: Vec<Matrix4<f64>>,
}

impl Projection {
    /// Neighbour pixel coordinates `(x, y)`, each (B, K, h, w), of the reference
    /// pixel grid at the disparities `disparity` (B, K, h, w), clamped to ±1e4.
    pub fn pixels(&self, disparity: Tensor<4>) -> Result<(Tensor<4>, Tensor<4>), CorrelationError> {
        let [batch, _, height, width] = disparity.dims();
        PixelMap::new(self, batch, height, width, &disparity.device()).map(|m| m.project(disparity))
    }
}

pub(super) fn host_values(t: Tensor<4>, what: &str) -> Result<Vec<f64>, CorrelationError> {
    t.try_into_data()
        .map_err(|e| CorrelationError::Read(format!("{what}: {e:?}")))?
        .try_into_vec_as::<f64>()
        .map_err(|e| CorrelationError::Read(format!("{what}: {e}")))
}

/// One [`Projection`] per neighbour (views 1..V, view 0 is the reference) from
/// `cam_from_world` (B, V, 4, 4; translation already times the scene scale) and
/// `pixel_from_cam` (B, V, 3, 3; already at feature resolution, i.e. divided by 4).
/// The matrices are read to the host and composed in f64.
pub fn pair_projections(
    cam_from_world: Tensor<4>,
    pixel_from_cam: Tensor<4>,
) -> Result<Vec<Projection>, CorrelationError> {
    let [batch, views, r4, c4] = cam_from_world.dims();
    let [kb, kv, r3, c3] = pixel_from_cam.dims();
    if [r4, c4] != [4, 4] || [r3, c3] != [3, 3] || [kb, kv] != [batch, views] {
        return Err(CorrelationError::Shape(format!(
            "cam_from_world {:?} must be (B, V, 4, 4) and pixel_from_cam {:?} (B, V, 3, 3) with the same B, V",
            [batch, views, r4, c4],
            [kb, kv, r3, c3]
        )));
    }
    let poses = host_values(cam_from_world, "cam_from_world")?;
    let ks = host_values(pixel_from_cam, "pixel_from_cam")?;
    let pose = |b: usize, v: usize| Matrix4::from_row_slice(&poses[(b * views + v) * 16..][..16]);
    let k = |b: usize, v: usize| Matrix3::from_row_slice(&ks[(b * views + v) * 9..][..9]);
    (1..views)
        .map(|j| {
            let matrices = (0..batch)
                .map(|b| {
                    // Only the reference's K and pose are inverted, so a failure is view 0's.
                    pixel_projection(&k(b, 0), &pose(b, 0), &k(b, j), &pose(b, j))
                        .ok_or(CorrelationError::SingularCamera { batch: b, view: 0 })
                })
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Projection {
                nbr_pixel_from_ref_pixel: matrices,
            })
        })
        .collect()
}
