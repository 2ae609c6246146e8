//! `io.synthetic_scene`: a procedural scene with exact ground-truth depth —
//! textured ground, back wall, boxes and spheres seen by pinhole cameras on
//! an arc, ray cast per pixel. Deterministic from a seed; the test fixture of
//! house style ("fixtures are generated in code").

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::{Arc, Mutex, Weak};

use image::RgbImage;
use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx, SourceNode, Value,
};
use nalgebra::{Matrix3, Matrix4, Vector3};
use rayon::prelude::*;

use crate::scene::{Camera, DEPTH_MAP, DepthMap, VIEW_SET, View, ViewSet};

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

// ---------------------------------------------------------------- PRNG

/// splitmix64's finaliser: a good 64-bit mix, used both as the PRNG step and
/// as the lattice hash of the value noise.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// splitmix64 (Steele, Lea, Flood 2014): tiny, deterministic, plenty for
/// placing objects.
struct SplitMix64(u64);

impl SplitMix64 {
    fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GOLDEN);
        mix64(self.0)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

fn unit_from_hash(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

// ---------------------------------------------------------------- textures

/// Value noise on the integer lattice, smooth-step interpolated, in [0, 1].
fn value_noise(p: Vector3<f64>, seed: u64) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let fade = |t: f64| t * t * (3.0 - 2.0 * t);
    let (ux, uy, uz) = (fade(p.x - fx), fade(p.y - fy), fade(p.z - fz));
    let lattice = |dx: i64, dy: i64, dz: i64| {
        let h = seed
            ^ ((ix + dx) as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7)
            ^ ((iy + dy) as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
            ^ ((iz + dz) as u64).wrapping_mul(0xA076_1D64_78BD_642F);
        unit_from_hash(mix64(h))
    };
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(lattice(0, 0, 0), lattice(1, 0, 0), ux);
    let x10 = lerp(lattice(0, 1, 0), lattice(1, 1, 0), ux);
    let x01 = lerp(lattice(0, 0, 1), lattice(1, 0, 1), ux);
    let x11 = lerp(lattice(0, 1, 1), lattice(1, 1, 1), ux);
    lerp(lerp(x00, x10, uy), lerp(x01, x11, uy), uz)
}

/// Multi-scale value noise, contrast-stretched to [0, 1]. Octaves whose
/// wavelength is under ~2 pixels (`footprint` = world size of one pixel)
/// fade out: unresolvable detail would alias differently in each view and
/// break the photo-consistency stereo relies on.
fn fbm(p: Vector3<f64>, base_freq: f64, seed: u64, footprint: f64) -> f64 {
    const OCTAVES: u32 = 7;
    let (mut sum, mut norm, mut freq, mut amp) = (0.0, 0.0, base_freq, 1.0);
    for o in 0..OCTAVES {
        let pixels_per_wave = 1.0 / (freq * footprint.max(1e-12));
        let w = ((pixels_per_wave - 2.0) / 2.0).clamp(0.0, 1.0);
        norm += amp;
        if w <= 0.0 {
            break;
        }
        sum += amp
            * w
            * (value_noise(p * freq, seed.wrapping_add((o as u64).wrapping_mul(GOLDEN))) - 0.5);
        freq *= 2.03;
        amp *= 0.55;
    }
    (0.5 + 2.2 * sum / norm).clamp(0.0, 1.0)
}

#[derive(Clone, Debug)]
struct Texture {
    colors: [Vector3<f64>; 3],
    /// Random shift of the texture coordinates, so cell boundaries of the
    /// checker never fall exactly on a face (z = 0 would flicker).
    offset: Vector3<f64>,
    noise_seed: u64,
    noise_freq: f64,
    checker_size: f64,
    stripe_dir: Vector3<f64>,
    stripe_freq: f64,
}

impl Texture {
    fn random(rng: &mut SplitMix64) -> Self {
        let color = |rng: &mut SplitMix64| {
            // Saturated but not extreme colours: hue around the wheel.
            let h = rng.unit() * 2.0 * PI;
            let v = rng.range(0.35, 0.95);
            Vector3::new(
                v * (0.55 + 0.45 * h.cos()),
                v * (0.55 + 0.45 * (h - 2.0 * PI / 3.0).cos()),
                v * (0.55 + 0.45 * (h + 2.0 * PI / 3.0).cos()),
            )
        };
        let colors = [color(rng), color(rng), color(rng)];
        let offset = Vector3::new(
            rng.range(0.0, 17.0),
            rng.range(0.0, 17.0),
            rng.range(0.0, 17.0),
        );
        let noise_seed = rng.next_u64();
        let noise_freq = rng.range(1.5, 3.0);
        let checker_size = rng.range(0.2, 0.45);
        let theta = rng.range(0.0, PI);
        let phi = rng.range(0.0, 2.0 * PI);
        let stripe_dir = Vector3::new(
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        );
        let stripe_freq = rng.range(4.0, 9.0);
        Texture {
            colors,
            offset,
            noise_seed,
            noise_freq,
            checker_size,
            stripe_dir,
            stripe_freq,
        }
    }

    /// Albedo at a world point, in [0, 1] per channel.
    fn albedo(&self, point_in_world: &Vector3<f64>, footprint: f64) -> Vector3<f64> {
        let p = point_in_world + self.offset;
        let n1 = fbm(p, self.noise_freq, self.noise_seed, footprint);
        let n2 = fbm(
            p,
            self.noise_freq * 1.7,
            self.noise_seed ^ 0x5555,
            footprint,
        );
        let mut c = self.colors[0].lerp(&self.colors[1], n1);
        let blotch = ((n2 - 0.45) / 0.2).clamp(0.0, 1.0);
        c = c.lerp(&self.colors[2], blotch);
        let s = self.checker_size;
        let cell = (p.x / s).floor() as i64 + (p.y / s).floor() as i64 + (p.z / s).floor() as i64;
        if cell.rem_euclid(2) == 1 {
            c *= 0.72;
        }
        // Stripes only where they are resolved (same reasoning as `fbm`).
        let stripe_px = 1.0 / (self.stripe_freq * footprint.max(1e-12));
        let stripe_w = ((stripe_px - 3.0) / 3.0).clamp(0.0, 1.0);
        let stripe = (2.0 * PI * self.stripe_freq * p.dot(&self.stripe_dir)).sin();
        c * (1.0 + 0.18 * stripe_w * stripe)
    }
}

// ---------------------------------------------------------------- geometry

#[derive(Clone, Debug)]
enum Shape {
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

const T_MIN: f64 = 1e-6;

impl Shape {
    /// Nearest hit of the ray `origin + t·dir` with t > T_MIN: (t, outward normal).
    fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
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
struct Surface {
    shape: Shape,
    texture: Texture,
}

/// A fixed light from above and in front of the wall: Lambert shading is
/// view-independent, so every view sees the same radiance at a point.
fn light_dir() -> Vector3<f64> {
    Vector3::new(0.35, -0.55, 0.76).normalize()
}

// ---------------------------------------------------------------- scene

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
    fn pixel_ray(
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
        let depth = DepthMap {
            width: camera.width,
            height: camera.height,
            data: depth,
        };
        let depth_range = depth.valid_range().map(|(lo, hi)| (lo as f64, hi as f64));
        // Buffer length is exactly w*h*3 by construction.
        let image = RgbImage::from_raw(camera.width, camera.height, pixels)?;
        Some(View {
            index,
            name: view_name(index),
            image: Arc::new(image),
            camera,
            depth_range,
            gt_depth: Some(Arc::new(depth)),
        })
    }
}

pub fn view_name(index: usize) -> String {
    format!("{index:08}")
}

/// Three independent N(0, std²) samples from a hash (Box–Muller), so noise
/// depends only on (seed, view, pixel), never on thread scheduling.
fn gaussian3(key: u64, std: f64) -> (f64, f64, f64) {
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
/// x right, y down, z forward (formats.md).
fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Matrix4<f64> {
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

// ---------------------------------------------------------------- node

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.synthetic_scene",
            NodeKind::Source,
            "Procedural textured scene with exact ground-truth depth (test fixture)",
        )
        .output(PortSpec::new(
            "views",
            VIEW_SET,
            "Reference view and its neighbours (scene scale per `scale`)",
        ))
        .output(PortSpec::new(
            "depth",
            DEPTH_MAP,
            "Exact ground-truth depth of the reference view",
        ))
        .param(ParamSpec::int("width", 160, "Image width in pixels").range(16.0, 4096.0))
        .param(ParamSpec::int("height", 120, "Image height in pixels").range(16.0, 4096.0))
        .param(ParamSpec::int("views", 5, "Number of cameras on the arc").range(2.0, 256.0))
        .param(
            ParamSpec::int(
                "neighbours",
                4,
                "Neighbours per reference view, nearest by viewing angle",
            )
            .range(1.0, 255.0),
        )
        .param(ParamSpec::int(
            "seed",
            0,
            "Seed of object placement, textures and noise",
        ))
        .param(
            ParamSpec::float("noise", 0.0, "Gaussian image noise, std in 8-bit levels")
                .range(0.0, 64.0),
        )
        .param(ParamSpec::int("objects", 4, "Boxes and spheres on the ground").range(0.0, 32.0))
        .param(ParamSpec::choice(
            "scale",
            &["auto", "unit"],
            "auto",
            "Scene scale s: auto = 425 / nearest depth of the reference view (the network sees depths >= 400 like DTU's mm); unit = 1",
        ))
        .param(ParamSpec::choice(
            "mode",
            &["scene", "stream"],
            "scene",
            "scene: one scene, one item per view; stream: a deterministic stream of `samples` random scenes (objects, distances, baselines, textures), one random reference view each (training, held-out evaluation)",
        ))
        .param(
            ParamSpec::int("samples", 100_000, "stream: length of the sample stream")
                .range(1.0, 1e9),
        )
        .param(
            ParamSpec::int(
                "crop_width",
                0,
                "stream: crop width after the random scale (0 = the whole image)",
            )
            .range(0.0, 4096.0),
        )
        .param(
            ParamSpec::int(
                "crop_height",
                0,
                "stream: crop height after the random scale (0 = the whole image)",
            )
            .range(0.0, 4096.0),
        )
        .param(ParamSpec::bool(
            "augment",
            true,
            "stream: random scale 2^U(-0.15, 0.5) of every sample before the crop (reference augmentation)",
        ))
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let dim = |name: &str| -> Result<u32, NodeError> {
            let v = params.usize(name)?;
            u32::try_from(v)
                .map_err(|_| NodeError::msg(format!("parameter `{name}` is too large: {v}")))
        };
        let scene_params = SceneParams {
            width: dim("width")?,
            height: dim("height")?,
            views: params.usize("views")?.max(1),
            neighbours: params.usize("neighbours")?,
            // Any integer is a valid seed; negative ones wrap.
            seed: params.int("seed")? as u64,
            noise: params.float("noise")?.max(0.0),
            objects: params.usize("objects")?,
            ..SceneParams::default()
        };
        let unit_scale = params.str("scale")? == "unit";
        if params.str("mode")? == "stream" {
            let crop = (params.usize("crop_width")?, params.usize("crop_height")?);
            let (w, h) = (scene_params.width as usize, scene_params.height as usize);
            let crop = (
                if crop.0 == 0 { w } else { crop.0 },
                if crop.1 == 0 { h } else { crop.1 },
            );
            let augment = params.bool("augment")?;
            let min_scale = if augment { 2f64.powf(-0.15) } else { 1.0 };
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
            let samples = params.usize("samples")?;
            return Ok(NodeImpl::Source(Box::new(TrainStream {
                base: scene_params,
                crop: (crop.0 as u32, crop.1 as u32),
                augment,
                unit_scale,
                items: (0..samples)
                    .map(|k| ItemKey::new(k, format!("sample{k:06}")))
                    .collect(),
            })));
        }
        let scene = SyntheticScene::new(scene_params);
        let items = (0..scene.cameras.len())
            .map(|i| ItemKey::new(i, view_name(i)))
            .collect();
        Ok(NodeImpl::Source(Box::new(SyntheticSource {
            scene,
            items,
            cache: Mutex::new(HashMap::new()),
            unit_scale,
        })))
    }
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

/// The training stream: sample k is a new random scene from (seed, k),
/// seen by a random reference view and its neighbours, randomly scaled and
/// cropped (the same scale and crop for every view of the sample).
struct TrainStream {
    base: SceneParams,
    crop: (u32, u32),
    augment: bool,
    unit_scale: bool,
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
        let (w, h) = (self.base.width as f64, self.base.height as f64);
        let (cw, ch) = (self.crop.0 as f64, self.crop.1 as f64);
        // Never smaller than the crop.
        let smallest = (cw / w).max(ch / h);
        let f = if self.augment {
            2f64.powf(rng.range(-0.15, 0.5)).max(smallest)
        } else {
            1.0f64.max(smallest)
        };
        let (sw, sh) = ((w * f).floor(), (h * f).floor());
        let x0 = (rng.unit() * (sw - cw + 1.0)).floor().clamp(0.0, sw - cw);
        let y0 = (rng.unit() * (sh - ch + 1.0)).floor().clamp(0.0, sh - ch);
        let render = |i: usize| -> Result<Arc<View>, NodeError> {
            let mut cam = scene.cameras[i].clone();
            let m = &mut cam.pixel_from_cam;
            // Scale about pixel centres (0.5 offsets), then crop.
            m[(0, 0)] *= f;
            m[(1, 1)] *= f;
            m[(0, 2)] = (m[(0, 2)] + 0.5) * f - 0.5 - x0;
            m[(1, 2)] = (m[(1, 2)] + 0.5) * f - 0.5 - y0;
            cam.width = self.crop.0;
            cam.height = self.crop.1;
            scene
                .render_with(i, cam)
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
        let scale = if self.unit_scale {
            1.0
        } else {
            auto_scale(&ref_view)
        };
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
        Ok(Outputs::new()
            .with("views", views)
            .with_value("depth", Value::from_arc(depth)))
    }
}

struct SyntheticSource {
    scene: SyntheticScene,
    items: Vec<ItemKey>,
    /// Each view is rendered once while any item still holds it; a view is
    /// the reference of one item and the neighbour of several.
    cache: Mutex<HashMap<usize, Weak<View>>>,
    unit_scale: bool,
}

impl SyntheticSource {
    fn view(&self, index: usize) -> Result<Arc<View>, NodeError> {
        // A poisoned lock only means a panic elsewhere; the map stays valid.
        let cached = {
            let cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
            cache.get(&index).and_then(Weak::upgrade)
        };
        if let Some(v) = cached {
            return Ok(v);
        }
        // Render outside the lock so items render their views in parallel;
        // two items racing for one view render it twice, identically, and
        // the first one stored wins so all items share it.
        let view = Arc::new(
            self.scene
                .render(index)
                .ok_or_else(|| NodeError::msg(format!("synthetic scene has no view {index}")))?,
        );
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(existing) = cache.get(&index).and_then(Weak::upgrade) {
            return Ok(existing);
        }
        cache.insert(index, Arc::downgrade(&view));
        Ok(view)
    }
}

impl SourceNode for SyntheticSource {
    fn items(&self) -> &[ItemKey] {
        &self.items
    }

    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        let neighbour_ids =
            self.scene.neighbours.get(item.index).ok_or_else(|| {
                NodeError::msg(format!("synthetic scene has no view {}", item.index))
            })?;
        let reference = self.view(item.index)?;
        let neighbours = neighbour_ids
            .iter()
            .map(|&j| self.view(j))
            .collect::<Result<Vec<_>, _>>()?;
        let depth = reference
            .gt_depth
            .clone()
            .ok_or_else(|| NodeError::msg("synthetic view without depth (implementation error)"))?;
        let scale = if self.unit_scale {
            1.0
        } else {
            auto_scale(&reference)
        };
        Ok(Outputs::new()
            .with(
                "views",
                ViewSet {
                    reference,
                    neighbours,
                    scale,
                },
            )
            .with_value("depth", Value::from_arc(depth)))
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
