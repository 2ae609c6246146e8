//! Geometry of the synthetic scenes: planes, spheres and boxes with
//! ray intersection, the surfaces that carry a texture, and the light.

use nalgebra::Vector3;

use super::texture::Texture;

#[derive(Clone, Debug)]
pub(crate) enum Shape {
    /// Points with `normal · p = offset`; `normal` faces the cameras.
    Plane {
        normal: Vector3<f64>,
        offset: f64,
    },
    Sphere {
        center: Vector3<f64>,
        radius: f64,
    },
    /// A box rotated by `yaw` about the world z axis.
    Cuboid {
        center: Vector3<f64>,
        half: Vector3<f64>,
        cos_yaw: f64,
        sin_yaw: f64,
    },
}

pub(crate) const T_MIN: f64 = 1e-6;

impl Shape {
    /// Nearest hit of the ray `origin + t·dir` with t > T_MIN: (t, outward normal).
    pub(crate) fn intersect(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)> {
        match self {
            Shape::Plane { normal, offset } => {
                let denom = normal.dot(dir);
                if denom.abs() < 1e-12 {
                    return None;
                }
                let t = (offset - normal.dot(origin)) / denom;
                (t > T_MIN).then_some((t, *normal))
            }
            Shape::Sphere { center, radius } => {
                let oc = origin - center;
                let a = dir.norm_squared();
                let b = oc.dot(dir);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t = [(-b - sq) / a, (-b + sq) / a]
                    .into_iter()
                    .find(|t| *t > T_MIN)?;
                Some((t, (origin + dir * t - center) / *radius))
            }
            Shape::Cuboid {
                center,
                half,
                cos_yaw,
                sin_yaw,
            } => {
                // Into the box frame: rotate by -yaw about z.
                let to_local = |v: Vector3<f64>| {
                    Vector3::new(
                        cos_yaw * v.x + sin_yaw * v.y,
                        -sin_yaw * v.x + cos_yaw * v.y,
                        v.z,
                    )
                };
                let o = to_local(origin - center);
                let d = to_local(*dir);
                let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
                let mut axis_near = 0usize;
                let mut axis_far = 0usize;
                for a in 0..3 {
                    if d[a].abs() < 1e-15 {
                        if o[a].abs() > half[a] {
                            return None;
                        }
                        continue;
                    }
                    let t1 = (-half[a] - o[a]) / d[a];
                    let t2 = (half[a] - o[a]) / d[a];
                    let (lo, hi) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
                    if lo > t_near {
                        t_near = lo;
                        axis_near = a;
                    }
                    if hi < t_far {
                        t_far = hi;
                        axis_far = a;
                    }
                }
                if t_near > t_far {
                    return None;
                }
                let (t, axis) = if t_near > T_MIN {
                    (t_near, axis_near)
                } else if t_far > T_MIN {
                    (t_far, axis_far)
                } else {
                    return None;
                };
                let mut n_local = Vector3::zeros();
                n_local[axis] = (o[axis] + d[axis] * t).signum();
                let n = Vector3::new(
                    cos_yaw * n_local.x - sin_yaw * n_local.y,
                    sin_yaw * n_local.x + cos_yaw * n_local.y,
                    n_local.z,
                );
                Some((t, n))
            }
        }
    }
}

#[derive(Clone, Debug)]
pub(crate) struct Surface {
    pub(crate) shape: Shape,
    pub(crate) texture: Texture,
}

/// A fixed light from above and in front of the wall: Lambert shading is
/// view-independent, so every view sees the same radiance at a point.
pub(crate) fn light_dir() -> Vector3<f64> {
    Vector3::new(0.35, -0.55, 0.76).normalize()
}
