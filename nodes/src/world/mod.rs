//! The photoreal training world: random scenes of several kinds (objects
//! on a table, building facades, rooms, outdoor terrain) built from
//! triangle meshes, lit by a sun, lamps and the sky with soft shadows and
//! specular highlights, seen by camera rigs like real captures, ray traced
//! with supersampling and developed by a camera model (exposure, white
//! balance, vignetting, blur, sensor noise, JPEG). Exact depth per pixel;
//! deterministic from a seed. `io.world_stream` streams it for training.
//!
//! The toy world of [`crate::synthetic`] stays the test fixture; this one
//! is what a model must learn from to work on photos.

mod bvh;
mod layout;
mod material;
mod mesh;
mod rig;
mod sensor;
#[cfg(test)]
mod tests;

use nalgebra::{Matrix4, Vector3};
use rayon::prelude::*;

use mvsflow_core::rng::{GOLDEN_GAMMA as GOLDEN, mix64, unit_f64};

use crate::io::view_select::triangulation_weight;
use crate::scene::{Camera, View};
use crate::synthetic::{SyntheticScene, rendered_view};
use bvh::{Bvh, Ray, V3};
pub use layout::SceneKind;
use material::{Footprint, Material};
pub use sensor::Sensor;

/// The sun: direction towards it, radiance and angular radius (soft shadows).
#[derive(Clone, Debug)]
struct Sun {
    dir: V3,
    color: V3,
    spread: f32,
}

/// A spherical lamp: centre, intensity at distance 1 and radius.
#[derive(Clone, Debug)]
struct Lamp {
    pos: V3,
    color: V3,
    radius: f32,
}

/// Everything that lights the scene, and what a ray that leaves it sees.
#[derive(Clone, Debug)]
struct Lighting {
    sun: Option<Sun>,
    lamps: Vec<Lamp>,
    /// Ambient light from above and from below (sky and ground bounce).
    ambient_up: V3,
    ambient_down: V3,
    /// Radiance of the background at the horizon and the zenith.
    horizon: V3,
    zenith: V3,
}

/// One random scene: geometry, materials, lights and a rig of cameras.
pub struct World {
    pub kind: SceneKind,
    pub seed: u64,
    pub cameras: Vec<Camera>,
    bvh: Bvh,
    normals: Vec<[V3; 3]>,
    material_of: Vec<u16>,
    materials: Vec<Material>,
    lighting: Lighting,
}

/// What a render saw, for rejecting degenerate samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderStats {
    /// Share of pixels with a surface (the rest is sky).
    pub valid: f64,
    /// Share of pixels whose surface faces away from the camera (the camera
    /// is inside or under something).
    pub back_facing: f64,
}

impl World {
    /// The scene of `kind` from `seed`, with `views` cameras rendering
    /// `width` x `height` images.
    pub fn generate(kind: SceneKind, seed: u64, views: usize, width: u32, height: u32) -> World {
        let built = layout::build(kind, seed, views.max(1), width.max(1), height.max(1));
        let bvh = Bvh::new(&built.soup.positions);
        World {
            kind,
            seed,
            cameras: built.cameras,
            bvh,
            normals: built.soup.normals,
            material_of: built.soup.materials,
            materials: built.materials,
            lighting: built.lighting,
        }
    }

    pub fn triangles(&self) -> usize {
        self.bvh.triangles()
    }

    /// Ray through (sub-)pixel (col, row) with camera-frame z = 1, so the
    /// hit's ray parameter is its planar depth (the toy world's, in f32).
    fn pixel_ray(camera: &Camera, world_from_cam: &Matrix4<f64>, col: f64, row: f64) -> Ray {
        let (o, d) = SyntheticScene::pixel_ray(camera, world_from_cam, col, row);
        Ray::new(o.cast::<f32>(), d.cast::<f32>())
    }

    /// Background radiance along a direction.
    fn sky(&self, dir: &V3) -> V3 {
        let up = (dir.z / dir.norm()).max(0.0).sqrt();
        self.lighting.horizon.lerp(&self.lighting.zenith, up)
    }

    /// Radiance leaving the hit towards the camera. Everything but the
    /// specular lobe depends on the surface point alone, never on the view
    /// or the pixel: soft shadows average a fixed, scene-wide set of
    /// samples on each light, so a point is lit alike in every view.
    /// `across` = the pixel's size at the hit, world units across the ray.
    fn shade(&self, ray: &Ray, hit: &bvh::Hit, across: f64) -> V3 {
        self.shade_over(ray, hit, &self.footprint(ray, hit, across))
    }

    /// [`Self::shade`] with the textures averaged over `footprint`.
    fn shade_over(&self, ray: &Ray, hit: &bvh::Hit, footprint: &Footprint) -> V3 {
        let point = ray.origin + ray.dir * hit.t;
        let view = -ray.dir.normalize();
        let (geo_normal, normal) = self.normals_at(hit, &view);
        let material = &self.materials[self.material_of[hit.triangle as usize] as usize];
        let albedo = material.albedo_over(footprint).cast::<f32>();
        let l = &self.lighting;
        let up = 0.5 + 0.5 * normal.z;
        let mut radiance = albedo.component_mul(&(l.ambient_up * up + l.ambient_down * (1.0 - up)));
        let origin = point + geo_normal * (1e-4 * hit.t + 1e-4);
        // Direct light from `dir` (unit, towards the light's centre) times
        // the share of the light's samples `target(s)` (a direction and
        // its distance) that the point sees.
        let mut light = |dir: V3, color: V3, target: &dyn Fn(usize) -> (V3, f32)| {
            let cos = normal.dot(&dir);
            if cos <= 0.0 || geo_normal.dot(&dir) <= 0.0 {
                return;
            }
            let seen = |s: usize| {
                let (d, dist) = target(s);
                !self.bvh.occluded(&Ray::new(origin, d), dist)
            };
            // A few samples first: when they agree (fully lit or fully in
            // shadow, most points) the rest would too.
            let first = (0..FIRST_LIGHT_SAMPLES).filter(|&s| seen(s)).count();
            let lit = if first == 0 || first == FIRST_LIGHT_SAMPLES {
                first as f32 / FIRST_LIGHT_SAMPLES as f32
            } else {
                let rest = (FIRST_LIGHT_SAMPLES..LIGHT_SAMPLES)
                    .filter(|&s| seen(s))
                    .count();
                (first + rest) as f32 / LIGHT_SAMPLES as f32
            };
            if lit == 0.0 {
                return;
            }
            let h = (dir + view).normalize();
            let spec = material.specular * normal.dot(&h).max(0.0).powf(material.shininess);
            radiance += (albedo * cos + V3::repeat(spec * cos.sqrt())).component_mul(&color) * lit;
        };
        if let Some(sun) = &l.sun {
            let target = |s: usize| {
                let d = (sun.dir + self.light_sample(0, s) * sun.spread).normalize();
                (d, f32::INFINITY)
            };
            light(sun.dir, sun.color, &target);
        }
        for (i, lamp) in l.lamps.iter().enumerate() {
            let to = lamp.pos - point;
            let d2 = to.norm_squared().max(lamp.radius * lamp.radius);
            let target = |s: usize| {
                let to = lamp.pos + self.light_sample(i as u64 + 1, s) * lamp.radius - point;
                let dist = to.norm();
                (to / dist, dist * 0.999)
            };
            light(to.normalize(), lamp.color / d2, &target);
        }
        radiance
    }

    /// The geometric normal (facing `view`) and the interpolated shading
    /// normal at a hit.
    fn normals_at(&self, hit: &bvh::Hit, view: &V3) -> (V3, V3) {
        let mut geo_normal = self.bvh.geometric_normal(hit.triangle);
        if geo_normal.dot(view) < 0.0 {
            geo_normal = -geo_normal;
        }
        let [n0, n1, n2] = self.normals[hit.triangle as usize];
        let normal = (n0 * (1.0 - hit.u - hit.v) + n1 * hit.u + n2 * hit.v).normalize();
        if normal.dot(&geo_normal) < 0.0 || !normal.x.is_finite() {
            return (geo_normal, geo_normal);
        }
        (geo_normal, normal)
    }

    /// A pixel's footprint on the surface `ray` hits: `across` world units
    /// wide across the ray, stretched by the viewing angle.
    fn footprint(&self, ray: &Ray, hit: &bvh::Hit, across: f64) -> Footprint {
        let view = -ray.dir.normalize();
        let (_, normal) = self.normals_at(hit, &view);
        Footprint::new(
            (ray.origin + ray.dir * hit.t).cast::<f64>(),
            &normal.cast::<f64>(),
            &view.cast::<f64>(),
            across,
        )
    }

    /// Sample `s` of light `light`'s fixed set: a point in the unit ball,
    /// the same for every pixel of every view.
    fn light_sample(&self, light: u64, s: usize) -> V3 {
        jitter(mix64(
            self.seed ^ light.wrapping_mul(GOLDEN) ^ (s as u64 + 1).wrapping_mul(0x5EED),
        ))
    }

    /// The ray through (sub-)pixel (col, row) of `camera`: what it hits and
    /// the radiance it brings back, textures band-limited to a footprint of
    /// `footprint_px` pixels (1 = the whole pixel).
    fn trace(
        &self,
        camera: &Camera,
        world_from_cam: &Matrix4<f64>,
        col: f64,
        row: f64,
        footprint_px: f64,
    ) -> (Ray, Option<bvh::Hit>, V3) {
        let ray = Self::pixel_ray(camera, world_from_cam, col, row);
        let hit = self.bvh.closest(&ray, f32::INFINITY);
        let radiance = match &hit {
            Some(hit) => {
                let fx = camera.pixel_from_cam[(0, 0)];
                self.shade(&ray, hit, hit.t as f64 / fx * footprint_px)
            }
            None => self.sky(&ray.dir),
        };
        (ray, hit, radiance)
    }

    /// Render view `index` through `camera` (the rig's camera or a rescaled,
    /// cropped copy of it), developed by `sensor`: one ray per pixel, and
    /// `supersample`² more on the pixels at silhouettes and material
    /// edges (adaptive anti-aliasing). Depth is exact at pixel centres.
    pub fn render(
        &self,
        index: usize,
        camera: Camera,
        sensor: &Sensor,
        supersample: u32,
    ) -> Option<(View, RenderStats)> {
        let world_from_cam = camera.world_from_cam()?;
        let (w, h) = (camera.width as usize, camera.height as usize);
        let s = supersample.max(1) as usize;
        let mut rgb = vec![0f32; w * h * 3];
        let mut depth = vec![0f32; w * h];
        // The surface each pixel centre sees (material, u16::MAX = sky),
        // to find the edges that need more rays.
        let mut surface = vec![u16::MAX; w * h];
        let seed = mix64(self.seed ^ mix64(index as u64 + 0x5EED));
        // Pass 1: one ray through every pixel centre (textures are band-
        // limited to the pixel footprint, so inside a surface that is the
        // pixel's average already).
        let counts: (usize, usize) = rgb
            .par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .zip(surface.par_chunks_mut(w))
            .enumerate()
            .map(|(row, ((rgb_row, d_row), s_row))| {
                let (mut valid, mut back) = (0, 0);
                for col in 0..w {
                    let (centre, hit, px) =
                        self.trace(&camera, &world_from_cam, col as f64, row as f64, 1.0);
                    if let Some(hit) = hit {
                        d_row[col] = hit.t;
                        s_row[col] = self.material_of[hit.triangle as usize];
                        valid += 1;
                        back += (self.bvh.geometric_normal(hit.triangle).dot(&centre.dir) > 0.0)
                            as usize;
                    }
                    rgb_row[col * 3..col * 3 + 3].copy_from_slice(px.as_slice());
                }
                (valid, back)
            })
            .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
        // Pass 2: pixels on an edge (another surface or a depth step next
        // to them) get `s`² stratified, jittered rays, as a lens integrates
        // over the pixel.
        if s > 1 {
            let edge = |col: usize, row: usize| {
                let i = row * w + col;
                let (m, d) = (surface[i], depth[i]);
                let lo = |v: usize| v.saturating_sub(1);
                (lo(row)..(row + 2).min(h)).any(|r| {
                    (lo(col)..(col + 2).min(w)).any(|c| {
                        let j = r * w + c;
                        surface[j] != m || (depth[j] - d).abs() > 0.02 * d.max(depth[j])
                    })
                })
            };
            rgb.par_chunks_mut(w * 3)
                .enumerate()
                .for_each(|(row, rgb_row)| {
                    for col in (0..w).filter(|&c| edge(c, row)) {
                        let mut acc = V3::zeros();
                        for sy in 0..s {
                            for sx in 0..s {
                                let key = seed
                                    ^ ((((row * w + col) * s * s + sy * s + sx) as u64) << 1 | 1)
                                        .wrapping_mul(GOLDEN);
                                let jx = (sx as f64 + unit_f64(mix64(key))) / s as f64 - 0.5;
                                let jy = (sy as f64 + unit_f64(mix64(key ^ 1))) / s as f64 - 0.5;
                                acc += self
                                    .trace(
                                        &camera,
                                        &world_from_cam,
                                        col as f64 + jx,
                                        row as f64 + jy,
                                        1.0 / s as f64,
                                    )
                                    .2;
                            }
                        }
                        let px = acc / (s * s) as f32;
                        rgb_row[col * 3..col * 3 + 3].copy_from_slice(px.as_slice());
                    }
                });
        }
        let k = &camera.pixel_from_cam;
        let image = sensor.develop(
            &mut rgb,
            w,
            h,
            (k[(0, 2)] as f32, k[(1, 2)] as f32, k[(0, 0)] as f32),
        );
        let n = (w * h).max(1) as f64;
        let stats = RenderStats {
            valid: counts.0 as f64 / n,
            back_facing: counts.1 as f64 / n,
        };
        Some((rendered_view(index, camera, image, depth), stats))
    }

    /// Linear gain that puts the median radiance seen by `camera` at
    /// middle grey (auto-exposure metering on a coarse grid).
    pub fn exposure(&self, camera: &Camera) -> f32 {
        let Some(world_from_cam) = camera.world_from_cam() else {
            return 1.0;
        };
        let mut lum: Vec<f32> = grid(camera, 24, 18)
            .map(|(col, row)| {
                let c = self.trace(camera, &world_from_cam, col, row, 1.0).2;
                0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
            })
            .collect();
        lum.sort_by(f32::total_cmp);
        let median = lum[lum.len() / 2].max(1e-4);
        0.18 / median
    }

    /// Pair scores of the views against `reference`, as the MVSNet
    /// converter scores SfM points: for points seen by the reference (a
    /// coarse grid of its pixels) and also visible from view j, the sum of
    /// the triangulation-angle prior. Views with a score of under 5 % of
    /// the points' count are left out (no usable overlap). `cameras` are
    /// the rig's cameras as the sample sees them (scaled and cropped, so a
    /// neighbour must overlap the reference's crop in its own).
    pub fn neighbour_scores(&self, cameras: &[Camera], reference: usize) -> Vec<(usize, f64)> {
        let cam = &cameras[reference];
        let Some(world_from_cam) = cam.world_from_cam() else {
            return Vec::new();
        };
        let points: Vec<Vector3<f64>> = grid(cam, 32, 24)
            .filter_map(|(col, row)| {
                let ray = Self::pixel_ray(cam, &world_from_cam, col, row);
                let h = self.bvh.closest(&ray, f32::INFINITY)?;
                Some((ray.origin + ray.dir * h.t).cast::<f64>())
            })
            .collect();
        let c_ref = cam.center();
        let mut scores: Vec<(usize, f64)> = (0..cameras.len())
            .filter(|&j| j != reference)
            .map(|j| {
                let other = &cameras[j];
                let c = other.center();
                let score: f64 = points
                    .iter()
                    .filter(|p| self.visible(other, &c, p))
                    .map(|p| {
                        let (a, b) = ((c_ref - p).normalize(), (c - p).normalize());
                        triangulation_weight(a.dot(&b).clamp(-1.0, 1.0).acos().to_degrees())
                    })
                    .sum();
                (j, score)
            })
            .filter(|&(_, s)| s > 0.05 * points.len() as f64)
            .collect();
        scores.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        scores
    }

    /// Whether world point `p` is inside `camera`'s image and unoccluded.
    fn visible(&self, camera: &Camera, centre: &Vector3<f64>, p: &Vector3<f64>) -> bool {
        let Some((col, row, _)) = camera.project(p) else {
            return false;
        };
        if col < -0.5
            || row < -0.5
            || col > camera.width as f64 - 0.5
            || row > camera.height as f64 - 0.5
        {
            return false;
        }
        let to = (p - centre).cast::<f32>();
        let dist = to.norm();
        !self
            .bvh
            .occluded(&Ray::new(centre.cast::<f32>(), to / dist), dist * 0.999)
    }
}

/// A `nx` x `ny` grid of pixel centres spread over the camera's image.
fn grid(camera: &Camera, nx: usize, ny: usize) -> impl Iterator<Item = (f64, f64)> + '_ {
    (0..ny).flat_map(move |j| {
        (0..nx).map(move |i| {
            (
                (i as f64 + 0.5) / nx as f64 * camera.width as f64 - 0.5,
                (j as f64 + 0.5) / ny as f64 * camera.height as f64 - 0.5,
            )
        })
    })
}

/// Shadow samples per light, and how many are tried first.
const LIGHT_SAMPLES: usize = 12;
const FIRST_LIGHT_SAMPLES: usize = 4;

/// A point in the unit ball from a hash (soft-shadow sample).
fn jitter(key: u64) -> V3 {
    let h = mix64(key ^ 0x0053_4841_444F_5753);
    let (a, b, c) = (unit_f64(h), unit_f64(mix64(h ^ 1)), unit_f64(mix64(h ^ 2)));
    let z = 2.0 * a - 1.0;
    let phi = 2.0 * std::f64::consts::PI * b;
    let r = (1.0 - z * z).max(0.0).sqrt();
    V3::new((r * phi.cos()) as f32, (r * phi.sin()) as f32, z as f32) * c.cbrt() as f32
}
