//! Camera rigs like real captures: an orbit around an object, a line along
//! a facade, forward motion down a path, each with hand-held jitter of
//! position and orientation; pinhole intrinsics with a random field of view
//! and principal point.

use std::f64::consts::PI;

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

use mvsflow_core::rng::SplitMix64;

use crate::scene::Camera;
use crate::synthetic::look_at;

type V = Vector3<f64>;

/// Where one camera is and what it looks at.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Pose {
    pub eye: V,
    pub target: V,
}

/// The shared intrinsics and shake of a rig.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Lens {
    pub hfov_deg: f64,
    /// Principal-point offset from the centre, pixels.
    pub pp: (f64, f64),
    /// Hand-held shake: position std (world units) and rotation std (degrees).
    pub shake: (f64, f64),
}

impl Lens {
    pub fn random(rng: &mut SplitMix64, width: u32, height: u32, shake_pos: f64) -> Self {
        let handheld = rng.unit() < 0.6;
        Lens {
            hfov_deg: rng.range(45.0, 75.0),
            pp: (
                rng.range(-0.015, 0.015) * width as f64,
                rng.range(-0.015, 0.015) * height as f64,
            ),
            shake: if handheld {
                (shake_pos * rng.range(0.0, 1.0), rng.range(0.2, 1.5))
            } else {
                (0.0, 0.0)
            },
        }
    }
}

/// Cameras at `poses` with `lens` and its shake (drawn from `rng`).
pub(crate) fn cameras(
    rng: &mut SplitMix64,
    poses: &[Pose],
    lens: &Lens,
    width: u32,
    height: u32,
) -> Vec<Camera> {
    let fx = width as f64 / 2.0 / (lens.hfov_deg.to_radians() / 2.0).tan();
    let pixel_from_cam = Matrix3::new(
        fx,
        0.0,
        (width as f64 - 1.0) / 2.0 + lens.pp.0,
        0.0,
        fx,
        (height as f64 - 1.0) / 2.0 + lens.pp.1,
        0.0,
        0.0,
        1.0,
    );
    let (pos_std, rot_std) = lens.shake;
    poses
        .iter()
        .map(|pose| {
            let g = |rng: &mut SplitMix64| rng.range(-1.0, 1.0) * 1.7;
            let eye = pose.eye + V::new(g(rng), g(rng), g(rng)) * pos_std;
            let mut m = look_at(&eye, &pose.target);
            if rot_std > 0.0 {
                // Shake about the camera's own axes (roll is about z).
                let r = Rotation3::from_euler_angles(
                    (g(rng) * rot_std).to_radians(),
                    (g(rng) * rot_std).to_radians(),
                    (g(rng) * rot_std * 1.5).to_radians(),
                );
                let mut shake = Matrix4::identity();
                shake.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
                m = shake * m;
            }
            Camera {
                pixel_from_cam,
                cam_from_world: m,
                width,
                height,
            }
        })
        .collect()
}

/// An arc around `focus` at `radius`, `elevation_deg` above it, `step_deg`
/// between neighbouring cameras, starting at a random azimuth.
pub(crate) fn orbit(
    rng: &mut SplitMix64,
    focus: V,
    radius: f64,
    elevation_deg: f64,
    step_deg: f64,
    views: usize,
) -> Vec<Pose> {
    let start = rng.range(0.0, 2.0 * PI);
    let el = elevation_deg.to_radians();
    (0..views)
        .map(|i| {
            let az = start + (i as f64 * step_deg).to_radians();
            let wobble = rng.range(-0.1, 0.1) * radius;
            Pose {
                eye: focus
                    + (radius + wobble)
                        * V::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
                target: focus,
            }
        })
        .collect()
}

/// A straight path from `start` along `dir` (unit) in `step`s, every
/// camera looking along `look` (unit; aimed `look_dist` ahead). A line
/// along a facade looks sideways; forward motion looks along `dir`.
pub(crate) fn path(
    start: V,
    dir: V,
    step: f64,
    look: V,
    look_dist: f64,
    views: usize,
) -> Vec<Pose> {
    (0..views)
        .map(|i| {
            let eye = start + dir * step * i as f64;
            Pose {
                eye,
                target: eye + look * look_dist,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orbit_cameras_look_at_the_focus_with_the_requested_step() {
        let mut rng = SplitMix64::new(1);
        let focus = V::new(1.0, 2.0, 0.5);
        let poses = orbit(&mut rng, focus, 3.0, 30.0, 10.0, 5);
        let lens = Lens {
            hfov_deg: 60.0,
            pp: (0.0, 0.0),
            shake: (0.0, 0.0),
        };
        let cams = cameras(&mut rng, &poses, &lens, 64, 48);
        for c in &cams {
            let (col, row, depth) = c.project(&focus).unwrap();
            assert!((col - 31.5).abs() < 1e-6 && (row - 23.5).abs() < 1e-6);
            assert!((2.6..3.4).contains(&depth));
        }
        let dir = |c: &Camera| (c.center() - focus).normalize();
        for w in cams.windows(2) {
            let a = dir(&w[0]).dot(&dir(&w[1])).acos().to_degrees();
            assert!((7.0..10.5).contains(&a), "angle between neighbours {a}");
        }
    }

    #[test]
    fn path_steps_along_its_direction() {
        let poses = path(V::zeros(), V::x(), 0.5, V::y(), 4.0, 4);
        assert!((poses[3].eye - V::new(1.5, 0.0, 0.0)).norm() < 1e-12);
        assert!((poses[3].target - V::new(1.5, 4.0, 0.0)).norm() < 1e-12);
    }
}
