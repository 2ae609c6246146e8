//! Procedural scenes with exact ground-truth depth — textured ground, back
//! wall, boxes and spheres seen by pinhole cameras on an arc, ray cast per
//! pixel. Deterministic from a seed; the test fixture of house style
//! ("fixtures are generated in code") and the training world of
//! `io.synthetic_stream`.

mod geometry;
pub(crate) mod texture;

use std::f64::consts::PI;
use std::sync::Arc;

use image::RgbImage;
use nalgebra::{Matrix3, Matrix4, Vector3};
use rayon::prelude::*;

use mvsflow_core::rng::{GOLDEN_GAMMA as GOLDEN, SplitMix64, mix64, unit_f64 as unit_from_hash};

use crate::scene::{Camera, DepthMap, View};
use geometry::{Shape, Surface, light_dir};
use texture::Texture;

/// What the scene looks like; every field is a node parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneParams {
    pub width: u32,
    pub height: u32,
    pub views: usize,
    /// Neighbours per reference view (at most `views - 1`).
    pub neighbours: usize,
    pub seed: u64,
    /// Standard deviation of the image noise, in 8-bit levels.
    pub noise: f64,
    /// Boxes and spheres placed on the ground.
    pub objects: usize,
    /// Camera distance to the scene, relative to the default (~4.5 units).
    pub distance: f64,
    /// Angle between neighbouring cameras on the arc, degrees.
    pub baseline_deg: f64,
}

impl Default for SceneParams {
    fn default() -> Self {
        SceneParams {
            width: 160,
            height: 120,
            views: 5,
            neighbours: 4,
            seed: 0,
            noise: 0.0,
            objects: 4,
            distance: 1.0,
            baseline_deg: 12.0,
        }
    }
}

/// The scene's geometry, textures and cameras; rendering is on demand.
#[derive(Clone, Debug)]
pub struct SyntheticScene {
    pub params: SceneParams,
    surfaces: Vec<Surface>,
    pub cameras: Vec<Camera>,
    /// Per view: the other views, nearest viewing direction first.
    pub neighbours: Vec<Vec<usize>>,
}

/// Where the cameras look; the scene is built around it.
const TARGET: [f64; 3] = [0.0, 0.3, 0.35];
const WALL_Y: f64 = 2.2;

impl SyntheticScene {
    pub fn new(mut params: SceneParams) -> Self {
        // The node's ranges keep these far from zero; direct callers get an
        // image of at least one pixel rather than a panic in the renderer.
        params.width = params.width.max(1);
        params.height = params.height.max(1);
        params.views = params.views.max(1);
        let mut rng = SplitMix64::new(mix64(params.seed ^ 0x006D_7673_666C_6F77));
        let mut surfaces = vec![
            Surface {
                shape: Shape::Plane {
                    normal: Vector3::new(0.0, 0.0, 1.0),
                    offset: 0.0,
                },
                texture: Texture::random(&mut rng),
            },
            Surface {
                shape: Shape::Plane {
                    normal: Vector3::new(0.0, -1.0, 0.0),
                    offset: -WALL_Y,
                },
                texture: Texture::random(&mut rng),
            },
        ];
        for _ in 0..params.objects {
            let x = rng.range(-1.6, 1.6);
            let y = rng.range(-1.0, 1.4);
            let shape = if rng.unit() < 0.5 {
                let radius = rng.range(0.18, 0.45);
                let lift = if rng.unit() < 0.3 {
                    rng.range(0.05, 0.35)
                } else {
                    0.0
                };
                Shape::Sphere {
                    center: Vector3::new(x, y, radius + lift),
                    radius,
                }
            } else {
                let half = Vector3::new(
                    rng.range(0.12, 0.4),
                    rng.range(0.12, 0.4),
                    rng.range(0.1, 0.45),
                );
                let yaw = rng.range(0.0, PI);
                Shape::Cuboid {
                    center: Vector3::new(x, y, half.z),
                    half,
                    cos_yaw: yaw.cos(),
                    sin_yaw: yaw.sin(),
                }
            };
            surfaces.push(Surface {
                shape,
                texture: Texture::random(&mut rng),
            });
        }

        let views = params.views;
        // 12° between neighbours (a DTU-like baseline), spread over at most
        // 100° so the back wall still fills every frame.
        let span = (params.baseline_deg * (views as f64 - 1.0))
            .min(100.0)
            .to_radians();
        let hfov = 55f64.to_radians();
        let fx = params.width as f64 / 2.0 / (hfov / 2.0).tan();
        let pixel_from_cam = Matrix3::new(
            fx,
            0.0,
            (params.width as f64 - 1.0) / 2.0,
            0.0,
            fx,
            (params.height as f64 - 1.0) / 2.0,
            0.0,
            0.0,
            1.0,
        );
        let target = Vector3::from(TARGET);
        let cameras: Vec<Camera> = (0..views)
            .map(|i| {
                let t = if views == 1 {
                    0.5
                } else {
                    i as f64 / (views as f64 - 1.0)
                };
                let azimuth = -span / 2.0 + span * t + rng.range(-0.01, 0.01);
                let elevation = rng.range(26.0, 34.0).to_radians();
                let radius = rng.range(4.3, 4.7) * params.distance;
                let center = target
                    + radius
                        * Vector3::new(
                            elevation.cos() * azimuth.sin(),
                            -elevation.cos() * azimuth.cos(),
                            elevation.sin(),
                        );
                let aim = target
                    + Vector3::new(
                        rng.range(-0.1, 0.1),
                        rng.range(-0.1, 0.1),
                        rng.range(-0.05, 0.05),
                    );
                Camera {
                    pixel_from_cam,
                    cam_from_world: look_at(&center, &aim),
                    width: params.width,
                    height: params.height,
                }
            })
            .collect();

        let forward = |c: &Camera| {
            Vector3::new(
                c.cam_from_world[(2, 0)],
                c.cam_from_world[(2, 1)],
                c.cam_from_world[(2, 2)],
            )
        };
        let keep = params.neighbours.min(views - 1);
        let neighbours = (0..views)
            .map(|i| {
                let fi = forward(&cameras[i]);
                let mut others: Vec<(f64, usize)> = (0..views)
                    .filter(|&j| j != i)
                    .map(|j| (fi.dot(&forward(&cameras[j])).clamp(-1.0, 1.0).acos(), j))
                    .collect();
                others.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                others.into_iter().take(keep).map(|(_, j)| j).collect()
            })
            .collect();

        SyntheticScene {
            params,
            surfaces,
            cameras,
            neighbours,
        }
    }

    /// Nearest surface hit along the ray: (t, surface index, normal).
    fn trace(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
    ) -> Option<(f64, usize, Vector3<f64>)> {
        let mut best: Option<(f64, usize, Vector3<f64>)> = None;
        for (i, s) in self.surfaces.iter().enumerate() {
            if let Some((t, n)) = s.shape.intersect(origin, dir)
                && best.is_none_or(|b| t < b.0)
            {
                best = Some((t, i, n));
            }
        }
        best
    }

    /// Ray of pixel (col, row): origin and direction with camera-frame z = 1,
    /// so the ray parameter of a hit is its planar depth.
    pub(crate) fn pixel_ray(
        camera: &Camera,
        world_from_cam: &Matrix4<f64>,
        col: f64,
        row: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let k = &camera.pixel_from_cam;
        let dir_cam = Vector3::new(
            (col - k[(0, 2)]) / k[(0, 0)],
            (row - k[(1, 2)]) / k[(1, 1)],
            1.0,
        );
        let r = world_from_cam.fixed_view::<3, 3>(0, 0);
        let origin = Vector3::new(
            world_from_cam[(0, 3)],
            world_from_cam[(1, 3)],
            world_from_cam[(2, 3)],
        );
        (origin, r * dir_cam)
    }

    /// Exact planar depth seen at (sub-)pixel (col, row) of `camera`.
    pub fn cast_depth(&self, camera: &Camera, col: f64, row: f64) -> Option<f64> {
        let world_from_cam = camera.world_from_cam()?;
        let (o, d) = Self::pixel_ray(camera, &world_from_cam, col, row);
        self.trace(&o, &d).map(|h| h.0)
    }

    /// Render view `index`: image (with noise, if any) and exact depth.
    /// `None` when `index` is out of range.
    pub fn render(&self, index: usize) -> Option<View> {
        self.render_with(index, self.cameras.get(index)?.clone())
    }

    /// Render view `index` through `camera` (its pose with other
    /// intrinsics or image size: a rescaled, cropped view).
    pub fn render_with(&self, index: usize, camera: Camera) -> Option<View> {
        // A look-at pose is a rigid transform, always invertible.
        let world_from_cam = camera.world_from_cam()?;
        let (w, h) = (camera.width as usize, camera.height as usize);
        let fx = camera.pixel_from_cam[(0, 0)];
        let light = light_dir();
        let noise = self.params.noise;
        let noise_seed = mix64(self.params.seed ^ mix64(index as u64 + 1));
        let mut pixels = vec![0u8; w * h * 3];
        let mut depth = vec![0f32; w * h];
        pixels
            .par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .enumerate()
            .for_each(|(row, (img_row, d_row))| {
                for col in 0..w {
                    let (o, d) = Self::pixel_ray(&camera, &world_from_cam, col as f64, row as f64);
                    let Some((t, surface, normal)) = self.trace(&o, &d) else {
                        continue;
                    };
                    d_row[col] = t as f32;
                    let point = o + d * t;
                    let albedo = self.surfaces[surface].texture.albedo(&point, t / fx);
                    let shade = 0.35 + 0.65 * normal.dot(&light).max(0.0);
                    let rgb = albedo * shade * 255.0;
                    let (n0, n1, n2) = if noise > 0.0 {
                        gaussian3(
                            noise_seed ^ ((row * w + col) as u64).wrapping_mul(GOLDEN),
                            noise,
                        )
                    } else {
                        (0.0, 0.0, 0.0)
                    };
                    for (c, (v, n)) in [(rgb.x, n0), (rgb.y, n1), (rgb.z, n2)]
                        .into_iter()
                        .enumerate()
                    {
                        img_row[col * 3 + c] = (v + n).round().clamp(0.0, 255.0) as u8;
                    }
                }
            });
        // Buffer length is exactly w*h*3 by construction.
        let image = RgbImage::from_raw(camera.width, camera.height, pixels)?;
        Some(rendered_view(index, camera, image, depth))
    }
}

/// View `index` rendered through `camera`: its image and exact planar
/// depth (w*h, 0 = nothing), the depth range its valid pixels span.
pub(crate) fn rendered_view(
    index: usize,
    camera: Camera,
    image: RgbImage,
    depth: Vec<f32>,
) -> View {
    let depth = DepthMap {
        width: camera.width,
        height: camera.height,
        data: depth,
    };
    let depth_range = depth.valid_range().map(|(lo, hi)| (lo as f64, hi as f64));
    View {
        index,
        name: view_name(index),
        image: Arc::new(image),
        camera,
        depth_range,
        gt_depth: Some(Arc::new(depth)),
    }
}

pub fn view_name(index: usize) -> String {
    format!("{index:08}")
}

/// Three independent N(0, std²) samples from a hash (Box–Muller), so noise
/// depends only on (seed, view, pixel), never on thread scheduling.
pub(crate) fn gaussian3(key: u64, std: f64) -> (f64, f64, f64) {
    let h1 = mix64(key);
    let h2 = mix64(h1 ^ GOLDEN);
    let u1 = unit_from_hash(h1).max(1e-300);
    let u2 = unit_from_hash(h2);
    let u3 = unit_from_hash(mix64(h2 ^ GOLDEN)).max(1e-300);
    let u4 = unit_from_hash(mix64(h1 ^ h2));
    let r1 = (-2.0 * u1.ln()).sqrt();
    let r2 = (-2.0 * u3.ln()).sqrt();
    (
        std * r1 * (2.0 * PI * u2).cos(),
        std * r1 * (2.0 * PI * u2).sin(),
        std * r2 * (2.0 * PI * u4).cos(),
    )
}

/// `cam_from_world` of a camera at `eye` looking at `target`, world z up:
/// x right, y down, z forward (docs/formats.md).
pub(crate) fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Matrix4<f64> {
    let forward = (target - eye).normalize();
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
    let t = -(r * eye);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    m
}

/// Scene scale `s = 425 / nearest depth` of `reference` (1 without depth):
/// the nearest surface lands at 425 scaled units, inside the network's
/// first-stage range (depth >= 400), as DTU's nearest surfaces do in mm.
pub fn auto_scale(reference: &View) -> f64 {
    match reference.gt_depth.as_ref().and_then(|d| d.valid_range()) {
        Some((near, _)) if near > 0.0 => 425.0 / near as f64,
        _ => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(seed: u64) -> SyntheticScene {
        SyntheticScene::new(SceneParams {
            seed,
            ..SceneParams::default()
        })
    }

    #[test]
    fn deterministic_from_seed() {
        let a = small(7).render(2).unwrap();
        let b = small(7).render(2).unwrap();
        let c = small(8).render(2).unwrap();
        assert_eq!(a.image.as_raw(), b.image.as_raw());
        assert_eq!(a.gt_depth, b.gt_depth);
        assert_ne!(a.image.as_raw(), c.image.as_raw());

        let noisy = |s| {
            SyntheticScene::new(SceneParams {
                seed: s,
                noise: 3.0,
                ..SceneParams::default()
            })
        };
        assert_eq!(
            noisy(7).render(1).unwrap().image.as_raw(),
            noisy(7).render(1).unwrap().image.as_raw()
        );
        assert_ne!(
            noisy(7).render(1).unwrap().image.as_raw(),
            small(7).render(1).unwrap().image.as_raw()
        );
    }

    #[test]
    fn depth_is_consistent_across_views() {
        for seed in [0, 3] {
            let scene = small(seed);
            let (v0, v1) = (scene.render(0).unwrap(), scene.render(1).unwrap());
            let (d0, d1) = (v0.gt_depth.as_ref().unwrap(), v1.gt_depth.as_ref().unwrap());
            let wfc0 = v0.camera.world_from_cam().unwrap();
            let (mut in_frame, mut exact, mut near) = (0usize, 0usize, 0usize);
            for row in 0..d0.height {
                for col in 0..d0.width {
                    let d = d0.get(col, row) as f64;
                    if d <= 0.0 {
                        continue;
                    }
                    let p = v0.camera.backproject(&wfc0, col as f64, row as f64, d);
                    let Some((u, v, z)) = v1.camera.project(&p) else {
                        continue;
                    };
                    let (cu, cv) = (u.round(), v.round());
                    if cu < 0.0 || cv < 0.0 || cu >= d1.width as f64 || cv >= d1.height as f64 {
                        continue;
                    }
                    in_frame += 1;
                    // Sub-pixel: the ray cast at the projection must meet the
                    // same point unless it is occluded in view 1.
                    if let Some(z1) = scene.cast_depth(&v1.camera, u, v)
                        && ((z1 - z) / z).abs() < 1e-5
                    {
                        exact += 1;
                    }
                    // Stored map at the nearest pixel: within the depth
                    // change across half a pixel.
                    let z1 = d1.get(cu as u32, cv as u32) as f64;
                    if ((z1 - z) / z).abs() < 0.02 {
                        near += 1;
                    }
                }
            }
            assert!(in_frame > 10_000, "{in_frame}");
            let (fe, fn_) = (
                exact as f64 / in_frame as f64,
                near as f64 / in_frame as f64,
            );
            assert!(fe > 0.85, "seed {seed}: exact {fe}");
            assert!(fn_ > 0.8, "seed {seed}: nearest pixel {fn_}");
        }
    }

    #[test]
    fn coverage_and_depth_range() {
        let scene = SyntheticScene::new(SceneParams {
            views: 9,
            objects: 8,
            ..SceneParams::default()
        });
        for i in [0, 4, 8] {
            let v = scene.render(i).unwrap();
            let d = v.gt_depth.as_ref().unwrap();
            let valid = d.data.iter().filter(|x| **x > 0.0).count();
            assert!(
                valid as f64 > 0.9 * d.data.len() as f64,
                "view {i}: {valid}"
            );
            let (lo, hi) = v.depth_range.unwrap();
            assert!(lo > 0.5 && hi < 30.0 && lo < hi, "{lo} {hi}");
        }
    }

    #[test]
    fn texture_is_rich() {
        let v = small(1).render(0).unwrap();
        let lum: Vec<f64> = v
            .image
            .pixels()
            .map(|p| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64)
            .collect();
        let mean = lum.iter().sum::<f64>() / lum.len() as f64;
        let std = (lum.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lum.len() as f64).sqrt();
        assert!(std > 20.0, "luminance std {std}");
        // Local texture, not just a few big flat regions: mean horizontal gradient.
        let w = v.image.width() as usize;
        let grad = lum
            .chunks(w)
            .flat_map(|r| r.windows(2).map(|p| (p[1] - p[0]).abs()))
            .sum::<f64>()
            / (lum.len() - lum.len() / w) as f64;
        assert!(grad > 4.0, "mean gradient {grad}");
    }

    #[test]
    fn neighbours_are_nearest_by_angle() {
        let scene = SyntheticScene::new(SceneParams {
            views: 7,
            neighbours: 2,
            ..SceneParams::default()
        });
        assert_eq!(scene.neighbours[0], vec![1, 2]);
        assert_eq!(scene.neighbours[3].len(), 2);
        assert!(scene.neighbours[3].contains(&2) && scene.neighbours[3].contains(&4));
        let many = SyntheticScene::new(SceneParams {
            views: 3,
            neighbours: 10,
            ..SceneParams::default()
        });
        assert_eq!(many.neighbours[1].len(), 2);
    }

    #[test]
    fn cameras_look_at_the_scene() {
        let scene = small(0);
        let target = Vector3::from(TARGET);
        for c in &scene.cameras {
            let (u, v, z) = c.project(&target).unwrap();
            assert!(z > 3.0);
            assert!(
                (u - 79.5).abs() < 20.0 && (v - 59.5).abs() < 20.0,
                "{u} {v}"
            );
        }
    }
}
