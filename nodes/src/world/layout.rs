//! The kinds of scene the world draws from, each with its geometry,
//! lights and camera rig: objects on a table, a building facade along a
//! street, a furnished room, outdoor terrain with rocks and trees.

use std::f32::consts::PI;

use nalgebra::{Rotation3, Vector3};

use mvsflow_core::rng::{SplitMix64, mix64};

use super::bvh::V3;
use super::material::{Material, noise3};
use super::mesh::{Place, Soup};
use super::rig::{self, Lens, Pose};
use super::{Lamp, Lighting, Sun};
use crate::scene::Camera;

type V = Vector3<f64>;

mvsflow_core::param_enum! {
    /// A kind of scene of the photoreal world.
    pub enum SceneKind {
        /// Objects on a textured surface, seen by an orbit (DTU-like).
        Table = "table",
        /// A building facade with windows, ledges and balconies along a street.
        Facade = "facade",
        /// A furnished room lit by lamps, seen from inside.
        Room = "room",
        /// Hills, rocks, trees and posts under the sky.
        Terrain = "terrain",
    }
}

/// A scene before its BVH is built.
pub(crate) struct Built {
    pub soup: Soup,
    pub materials: Vec<Material>,
    pub lighting: Lighting,
    pub cameras: Vec<Camera>,
}

/// Scene assembly: the soup and its materials.
struct Scene<'a> {
    rng: &'a mut SplitMix64,
    soup: Soup,
    materials: Vec<Material>,
}

impl Scene<'_> {
    fn r(&mut self, lo: f64, hi: f64) -> f32 {
        self.rng.range(lo, hi) as f32
    }

    fn chance(&mut self, p: f64) -> bool {
        self.rng.unit() < p
    }

    /// A new random material for surfaces of about `scale` world units.
    fn material(&mut self, scale: f32) -> u16 {
        let m = Material::random(self.rng, scale as f64);
        self.push(m)
    }

    /// A material whose pattern axes follow the world's (x along, z up).
    fn aligned(&mut self, scale: f32, yaw: f32) -> u16 {
        let frame = Rotation3::from_axis_angle(&V::z_axis(), -yaw as f64);
        let m = Material::aligned(self.rng, scale as f64, frame);
        self.push(m)
    }

    /// A material for a floor or street: the pattern's x along world x and
    /// its z (brick rows) along world y, so bricks and tiles lie flat
    /// rather than turning into stripes.
    fn floor(&mut self, scale: f32) -> u16 {
        let frame = Rotation3::from_axis_angle(&V::x_axis(), -std::f64::consts::FRAC_PI_2);
        let m = Material::aligned(self.rng, scale as f64, frame);
        self.push(m)
    }

    /// A plain, faintly grained material ([`Material::faint`]).
    fn faint(&mut self, scale: f32) -> u16 {
        let m = Material::faint(self.rng, scale as f64, Rotation3::identity());
        self.push(m)
    }

    fn push(&mut self, m: Material) -> u16 {
        self.materials.push(m);
        (self.materials.len() - 1).min(u16::MAX as usize) as u16
    }

    /// A random object of about `size` standing on the point `base`;
    /// returns the height of its top.
    fn object(&mut self, base: V3, size: f32) -> f32 {
        // Some things are plain and smooth (a white vase, a painted box).
        let m = if self.chance(0.12) {
            self.faint(size)
        } else {
            self.material(size)
        };
        let yaw = self.r(0.0, std::f64::consts::TAU);
        let up = V3::z();
        match (self.rng.unit() * 9.0) as u32 {
            0 | 1 => {
                let half = V3::new(self.r(0.25, 0.6), self.r(0.25, 0.6), self.r(0.15, 0.6)) * size;
                let place = Place::rotated(base + V3::new(0.0, 0.0, half.z), up, yaw);
                self.soup.cuboid(half, &place, m);
                let top = 2.0 * half.z;
                if self.chance(0.35) {
                    // Something stacked on top.
                    let s = size * self.r(0.3, 0.6);
                    return top + self.object(base + V3::new(0.0, 0.0, top), s);
                }
                top
            }
            2 => {
                let r = size * self.r(0.25, 0.55);
                let lift = if self.chance(0.25) {
                    self.r(0.0, 0.8) * r
                } else {
                    0.0
                };
                self.soup
                    .sphere(r, 24, &Place::at(base + V3::new(0.0, 0.0, r + lift)), m);
                2.0 * r + lift
            }
            3 | 4 => {
                let (r0, h) = (size * self.r(0.12, 0.4), size * self.r(0.4, 1.3));
                let r1 = if self.chance(0.3) {
                    r0 * self.r(0.0, 0.8)
                } else {
                    r0
                };
                self.soup.frustum(r0, r1, h, 40, &Place::at(base), m);
                h
            }
            5 => {
                let (major, minor) = (size * self.r(0.25, 0.45), size * self.r(0.06, 0.15));
                if self.chance(0.5) {
                    self.soup.torus(
                        major,
                        minor,
                        48,
                        &Place::at(base + V3::new(0.0, 0.0, minor)),
                        m,
                    );
                    2.0 * minor
                } else {
                    let place =
                        Place::rotated(base + V3::new(0.0, 0.0, major + minor), V3::x(), PI / 2.0)
                            .then_rotate(up, yaw);
                    self.soup.torus(major, minor, 48, &place, m);
                    2.0 * (major + minor)
                }
            }
            6 | 7 => {
                let r = size * self.r(0.25, 0.5);
                let seed = self.rng.next_u64();
                let amp = self.r(0.1, 0.35);
                let freq = self.r(1.0, 3.0) as f64;
                let squash = self.r(0.5, 1.0);
                let place = Place {
                    rot: nalgebra::Matrix3::from_diagonal(&V3::new(1.0, 1.0, squash)),
                    pos: base + V3::new(0.0, 0.0, r * squash * 0.8),
                }
                .then_rotate(up, yaw);
                self.soup.blob(r, 20, &place, m, |d| {
                    amp * (noise3(d.cast::<f64>() * freq, seed) as f32 - 0.5) * 2.0
                });
                r * squash * 1.8
            }
            _ => {
                // A thin rod or a post with a cap: thin structures.
                let h = size * self.r(0.8, 2.0);
                let r = size * self.r(0.015, 0.05);
                self.soup.frustum(r, r, h, 12, &Place::at(base), m);
                if self.chance(0.5) {
                    let cap = size * self.r(0.08, 0.2);
                    self.soup.sphere(
                        cap,
                        12,
                        &Place::at(base + V3::new(0.0, 0.0, h + cap * 0.8)),
                        m,
                    );
                }
                h
            }
        }
    }
}

/// `count` small things (pebbles, blocks, debris) of about `size`
/// scattered on the ground z = 0 within `radius` of `centre`: texture and
/// depth detail where a crop would otherwise see bare ground.
fn clutter(s: &mut Scene, centre: V3, radius: f32, size: f32, count: usize) {
    for _ in 0..count {
        let (a, r) = (s.r(0.0, 6.283), radius * s.r(0.0, 1.0).sqrt());
        let sz = size * s.r(0.3, 1.5);
        s.object(centre + V3::new(r * a.cos(), r * a.sin(), 0.0), sz);
    }
}

/// Sun, sky and ambient of an outdoor scene (clear or overcast).
fn daylight(rng: &mut SplitMix64) -> Lighting {
    let overcast = rng.unit() < 0.3;
    let el = rng.range(15.0, 70.0).to_radians();
    let az = rng.range(0.0, std::f64::consts::TAU);
    let dir = V::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()).cast::<f32>();
    let warm = rng.range(0.0, 0.25) as f32;
    let sun = Sun {
        dir,
        color: V3::new(1.0, 1.0 - 0.3 * warm, 1.0 - 0.6 * warm) * if overcast { 0.4 } else { 3.0 },
        spread: rng.range(0.005, 0.05) as f32,
    };
    let sky = V3::new(0.55, 0.65, 0.85) * if overcast { 1.0 } else { 0.5 };
    Lighting {
        sun: Some(sun),
        lamps: Vec::new(),
        ambient_up: sky,
        ambient_down: V3::new(0.2, 0.19, 0.17) * if overcast { 0.6 } else { 0.4 },
        horizon: V3::new(0.8, 0.85, 0.9) * 1.5,
        zenith: V3::new(0.3, 0.45, 0.8) * 1.2,
    }
}

/// 1-3 lamps inside the box `lo`..`hi` near its top, with weak ambient.
fn lamps(rng: &mut SplitMix64, lo: V3, hi: V3) -> Lighting {
    let n = 1 + (rng.next_u64() % 3) as usize;
    let tint = rng.range(-0.3, 0.3) as f32;
    let lamps = (0..n)
        .map(|_| {
            // The whole ball inside the box: no shadow sample behind a wall.
            let radius = rng.range(0.05, 0.3) as f32;
            let margin = V3::repeat(radius + 0.05);
            let (lo, hi) = (lo + margin, (hi - margin).sup(&(lo + margin)));
            let t = V3::new(
                rng.unit() as f32,
                rng.unit() as f32,
                rng.range(0.8, 1.0) as f32,
            );
            Lamp {
                pos: lo + (hi - lo).component_mul(&t),
                color: V3::new(1.0 + tint, 1.0, 1.0 - tint) * rng.range(2.0, 6.0) as f32,
                radius,
            }
        })
        .collect();
    Lighting {
        sun: None,
        lamps,
        ambient_up: V3::new(0.12, 0.12, 0.12),
        ambient_down: V3::new(0.08, 0.075, 0.07),
        horizon: V3::new(0.5, 0.5, 0.5),
        zenith: V3::new(0.5, 0.5, 0.5),
    }
}

pub(crate) fn build(kind: SceneKind, seed: u64, views: usize, width: u32, height: u32) -> Built {
    let mut rng = SplitMix64::new(mix64(seed ^ 0x0077_6F72_6C64));
    let mut scene = Scene {
        rng: &mut rng,
        soup: Soup::default(),
        materials: Vec::new(),
    };
    let (lighting, poses, shake) = match kind {
        SceneKind::Table => table(&mut scene, views),
        SceneKind::Facade => facade(&mut scene, views),
        SceneKind::Room => room(&mut scene, views),
        SceneKind::Terrain => terrain(&mut scene, views),
    };
    let Scene {
        soup, materials, ..
    } = scene;
    let lens = Lens::random(&mut rng, width, height, shake);
    let cameras = rig::cameras(&mut rng, &poses, &lens, width, height);
    Built {
        soup,
        materials,
        lighting,
        cameras,
    }
}

type Layout = (Lighting, Vec<Pose>, f64);

fn table(s: &mut Scene, views: usize) -> Layout {
    // A third of the tables are sparse: one to three things on an empty
    // floor, more often than not faintly textured (a sculpture on a
    // plinth in a hall), where most of the picture is floor whose depth
    // has to come from its edges and shading.
    let sparse = s.chance(0.3);
    let ground = if sparse && s.chance(0.6) {
        s.faint(1.0)
    } else {
        s.material(1.0)
    };
    s.soup.quad(
        V3::new(-20.0, -20.0, 0.0),
        V3::new(40.0, 0.0, 0.0),
        V3::new(0.0, 40.0, 0.0),
        24,
        ground,
    );
    let radius = s.r(0.4, 1.2);
    if s.chance(0.6) {
        // A corner of walls behind the objects.
        let d = radius + s.r(0.5, 2.5);
        // Plain painted walls in 40 % of the corners.
        let painted = s.chance(0.4);
        let wall = if painted {
            s.faint(1.5)
        } else {
            s.material(1.5)
        };
        let h = s.r(1.5, 4.0);
        s.soup.quad(
            V3::new(-8.0, d, 0.0),
            V3::new(16.0, 0.0, 0.0),
            V3::new(0.0, 0.0, h),
            12,
            wall,
        );
        let side = if painted {
            s.faint(1.5)
        } else {
            s.material(1.5)
        };
        s.soup.quad(
            V3::new(d, -8.0, 0.0),
            V3::new(0.0, 0.0, h),
            V3::new(0.0, 16.0, 0.0),
            12,
            side,
        );
    }
    let n = if sparse {
        1 + (s.rng.next_u64() % 3) as usize
    } else {
        5 + (s.rng.next_u64() % 12) as usize
    };
    // Sparse: larger things, nearer the orbit's centre.
    let (spread, sizes) = if sparse {
        (0.5, (0.5, 1.2))
    } else {
        (1.0, (0.12, 0.5))
    };
    for _ in 0..n {
        let (a, r) = (s.r(0.0, 6.283), spread * radius * s.r(0.0, 1.0).sqrt());
        let size = s.r(sizes.0, sizes.1) * radius.max(0.5);
        s.object(V3::new(r * a.cos(), r * a.sin(), 0.0), size);
    }
    if !sparse {
        let pieces = 10 + (s.rng.next_u64() % 30) as usize;
        clutter(s, V3::zeros(), radius * 2.5, radius * 0.08, pieces);
    }
    let lighting = if s.chance(0.5) {
        daylight(s.rng)
    } else {
        let e = radius as f32 * 4.0;
        lamps(s.rng, V3::new(-e, -e, 1.5), V3::new(e, e, 3.5))
    };
    let focus = V::new(0.0, 0.0, 0.15 * radius as f64);
    let dist = radius as f64 * s.rng.range(1.4, 2.8) + 0.3;
    let (elevation, step) = (s.rng.range(15.0, 55.0), s.rng.range(4.0, 24.0));
    let poses = rig::orbit(s.rng, focus, dist, elevation, step, views);
    (lighting, poses, dist * 0.01)
}

fn facade(s: &mut Scene, views: usize) -> Layout {
    let width = s.r(8.0, 25.0);
    let height = s.r(4.0, 14.0);
    let floors = ((height / s.r(2.8, 3.6)).round() as usize).max(1);
    let bays = ((width / s.r(1.8, 3.5)).round() as usize).max(1);
    let (fh, bw) = (height / floors as f32, width / bays as f32);
    let wall = s.aligned(1.0, 0.0);
    let glass = s.material(0.5);
    let trim = s.aligned(0.5, 0.0);
    let x0 = -width / 2.0;
    // The wall's face is y = 0 (facing -y), pierced by windows.
    let (ww, wh) = (bw * s.r(0.35, 0.65), fh * s.r(0.4, 0.65));
    let sill = (fh - wh) * s.r(0.35, 0.6);
    let depth = s.r(0.1, 0.35);
    let face = |s: &mut Scene, x: f32, z: f32, w: f32, h: f32| {
        if w > 1e-3 && h > 1e-3 {
            let n = ((w.max(h) / 1.5).ceil() as u32).max(1);
            s.soup.quad(
                V3::new(x, 0.0, z),
                V3::new(w, 0.0, 0.0),
                V3::new(0.0, 0.0, h),
                n,
                wall,
            );
        }
    };
    for f in 0..floors {
        let z = f as f32 * fh;
        face(s, x0, z, width, sill);
        face(s, x0, z + sill + wh, width, fh - sill - wh);
        for b in 0..bays {
            let xb = x0 + b as f32 * bw;
            let xw = xb + (bw - ww) / 2.0;
            face(s, xb, z + sill, (bw - ww) / 2.0, wh);
            face(s, xw + ww, z + sill, (bw - ww) / 2.0, wh);
            // The reveal (four sides) and the glass at its back.
            let (zw, y) = (z + sill, depth);
            s.soup.quad(
                V3::new(xw, 0.0, zw),
                V3::new(ww, 0.0, 0.0),
                V3::new(0.0, y, 0.0),
                1,
                trim,
            );
            s.soup.quad(
                V3::new(xw, 0.0, zw + wh),
                V3::new(0.0, y, 0.0),
                V3::new(ww, 0.0, 0.0),
                1,
                trim,
            );
            s.soup.quad(
                V3::new(xw, 0.0, zw),
                V3::new(0.0, y, 0.0),
                V3::new(0.0, 0.0, wh),
                1,
                trim,
            );
            s.soup.quad(
                V3::new(xw + ww, 0.0, zw),
                V3::new(0.0, 0.0, wh),
                V3::new(0.0, y, 0.0),
                1,
                trim,
            );
            s.soup.quad(
                V3::new(xw, y, zw),
                V3::new(ww, 0.0, 0.0),
                V3::new(0.0, 0.0, wh),
                2,
                glass,
            );
            if f > 0 && s.chance(0.25) {
                // A balcony: slab and a railing of thin bars.
                let (bd, bl) = (s.r(0.6, 1.2), ww + s.r(0.2, 0.8));
                let cx = xw + ww / 2.0;
                s.soup.cuboid(
                    V3::new(bl / 2.0, bd / 2.0, 0.06),
                    &Place::at(V3::new(cx, -bd / 2.0, zw - 0.06)),
                    trim,
                );
                let bars = (bl / s.r(0.1, 0.2)) as usize;
                for k in 0..=bars {
                    let x = cx - bl / 2.0 + bl * k as f32 / bars.max(1) as f32;
                    s.soup.frustum(
                        0.012,
                        0.012,
                        0.9,
                        8,
                        &Place::at(V3::new(x, -bd + 0.03, zw)),
                        trim,
                    );
                }
                s.soup.cuboid(
                    V3::new(bl / 2.0, 0.03, 0.03),
                    &Place::at(V3::new(cx, -bd + 0.03, zw + 0.93)),
                    trim,
                );
            }
        }
        if f > 0 {
            // A ledge along the whole floor line.
            let (lh, ld) = (s.r(0.05, 0.15), s.r(0.05, 0.25));
            s.soup.cuboid(
                V3::new(width / 2.0, ld / 2.0, lh / 2.0),
                &Place::at(V3::new(0.0, -ld / 2.0, z)),
                trim,
            );
        }
    }
    if s.chance(0.5) {
        for b in 0..=bays {
            let pd = s.r(0.08, 0.25);
            let pw = s.r(0.2, 0.5);
            let x = x0 + b as f32 * bw;
            s.soup.cuboid(
                V3::new(pw / 2.0, pd / 2.0, height / 2.0),
                &Place::at(V3::new(x, -pd / 2.0, height / 2.0)),
                trim,
            );
        }
    }
    s.soup.cuboid(
        V3::new(width / 2.0 + 0.3, 0.3, 0.25),
        &Place::at(V3::new(0.0, -0.2, height + 0.25)),
        trim,
    );
    // The building's ends: a block, not a free-standing wall.
    s.soup.quad(
        V3::new(x0, 0.0, 0.0),
        V3::new(0.0, 0.0, height),
        V3::new(0.0, 30.0, 0.0),
        4,
        wall,
    );
    s.soup.quad(
        V3::new(-x0, 0.0, 0.0),
        V3::new(0.0, 30.0, 0.0),
        V3::new(0.0, 0.0, height),
        4,
        wall,
    );
    let street = s.floor(0.6);
    s.soup.quad(
        V3::new(x0 - 30.0, -40.0, 0.0),
        V3::new(width + 60.0, 0.0, 0.0),
        V3::new(0.0, 40.5, 0.0),
        24,
        street,
    );
    let street_objects = (s.rng.next_u64() % 6) as usize;
    for _ in 0..street_objects {
        let (x, y) = (s.r(x0 as f64, -x0 as f64), s.r(-4.0, -0.8));
        let size = s.r(0.5, 1.5);
        s.object(V3::new(x, y, 0.0), size);
    }
    let lighting = daylight(s.rng);
    let dist = s.rng.range(4.0, 15.0).min(width as f64 * 0.9);
    let eye_z = if s.chance(0.7) {
        s.rng.range(1.4, 2.0)
    } else {
        s.rng.range(2.0, (height as f64 - 1.0).max(2.0))
    };
    let poses = if s.chance(0.65) {
        // Walking along the facade, looking at it.
        let angle = s.rng.range(3.0, 8.0).to_radians();
        let step = dist * angle.tan();
        let yaw = s.rng.range(-30.0, 30.0).to_radians();
        // Look up at most so far that the wall's top stays in the frame.
        let up_to = ((height as f64 - eye_z) / dist)
            .atan()
            .to_degrees()
            .clamp(0.0, 20.0);
        let pitch = s.rng.range(0.0, up_to).to_radians();
        let look = V::new(
            yaw.sin() * pitch.cos(),
            yaw.cos() * pitch.cos(),
            pitch.sin(),
        );
        let start = V::new(-step * (views as f64 - 1.0) / 2.0, -dist, eye_z);
        rig::path(start, V::x(), step, look, dist, views)
    } else {
        // Moving down the street, looking obliquely at the facade.
        let yaw = s.rng.range(25.0, 60.0).to_radians();
        let look = V::new(yaw.cos(), yaw.sin(), s.rng.range(0.0, 0.25));
        // At least ~3 degrees between neighbours at the wall: the view
        // ray meets it dist / sin(yaw) away, and only step * sin(yaw) of
        // each step is across that ray.
        let least = dist * 3f64.to_radians().tan() / yaw.sin().powi(2);
        let step = s.rng.range(0.2, 0.6).max(least).min(3.0);
        let start = V::new(x0 as f64 * 0.8, -dist, eye_z);
        rig::path(start, V::x(), step, look.normalize(), dist, views)
    };
    (lighting, poses, dist * 0.01)
}

fn room(s: &mut Scene, views: usize) -> Layout {
    let (lx, ly, lz) = (s.r(3.0, 8.0), s.r(3.0, 8.0), s.r(2.4, 3.5));
    let floor = s.floor(0.8);
    // Painted plaster is what most rooms have: faint walls in 40 % of
    // the rooms, a faint ceiling in 70 %.
    let faint_walls = s.chance(0.4);
    let wall = if faint_walls {
        s.faint(1.0)
    } else {
        s.aligned(1.0, 0.0)
    };
    let ceiling = if s.chance(0.7) {
        s.faint(1.0)
    } else {
        s.material(1.0)
    };
    // Inward-facing box: floor, ceiling, four walls.
    s.soup.quad(
        V3::zeros(),
        V3::new(lx, 0.0, 0.0),
        V3::new(0.0, ly, 0.0),
        8,
        floor,
    );
    s.soup.quad(
        V3::new(0.0, 0.0, lz),
        V3::new(0.0, ly, 0.0),
        V3::new(lx, 0.0, 0.0),
        8,
        ceiling,
    );
    s.soup.quad(
        V3::zeros(),
        V3::new(0.0, 0.0, lz),
        V3::new(lx, 0.0, 0.0),
        8,
        wall,
    );
    s.soup.quad(
        V3::new(0.0, ly, 0.0),
        V3::new(lx, 0.0, 0.0),
        V3::new(0.0, 0.0, lz),
        8,
        wall,
    );
    let other = if faint_walls {
        s.faint(1.0)
    } else {
        s.aligned(1.0, PI / 2.0)
    };
    s.soup.quad(
        V3::zeros(),
        V3::new(0.0, ly, 0.0),
        V3::new(0.0, 0.0, lz),
        8,
        other,
    );
    s.soup.quad(
        V3::new(lx, 0.0, 0.0),
        V3::new(0.0, 0.0, lz),
        V3::new(0.0, ly, 0.0),
        8,
        other,
    );
    let pieces = 2 + (s.rng.next_u64() % 6) as usize;
    for _ in 0..pieces {
        let (x, y) = (s.r(0.6, (lx - 0.6) as f64), s.r(0.6, (ly - 0.6) as f64));
        if s.chance(0.5) {
            // A table with things on it.
            let (tw, td, th) = (s.r(0.5, 1.0), s.r(0.4, 0.8), s.r(0.45, 0.95));
            // Inside the room: `tw` and `td` are half extents.
            let fit = |v: f32, half: f32, len: f32| {
                if len > 2.0 * half + 0.1 {
                    v.clamp(half + 0.05, len - half - 0.05)
                } else {
                    len / 2.0
                }
            };
            let (x, y) = (fit(x, tw, lx), fit(y, td, ly));
            let m = s.material(0.5);
            s.soup
                .cuboid(V3::new(tw, td, 0.025), &Place::at(V3::new(x, y, th)), m);
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                let leg = V3::new(x + sx * (tw - 0.05), y + sy * (td - 0.05), th / 2.0);
                s.soup
                    .cuboid(V3::new(0.025, 0.025, th / 2.0), &Place::at(leg), m);
            }
            for _ in 0..(s.rng.next_u64() % 4) {
                let p = V3::new(x + s.r(-0.7, 0.7) * tw, y + s.r(-0.7, 0.7) * td, th + 0.025);
                let size = s.r(0.1, 0.3);
                s.object(p, size);
            }
        } else {
            let size = s.r(0.4, 1.2);
            s.object(V3::new(x, y, 0.0), size);
        }
    }
    decorate(s, lx, ly, lz);
    let lighting = lamps(
        s.rng,
        V3::new(0.3, 0.3, 0.0),
        V3::new(lx - 0.3, ly - 0.3, lz),
    );
    let centre = V::new(lx as f64 / 2.0, ly as f64 / 2.0, 0.8);
    let poses = if s.chance(0.5) {
        // Around the middle of the room, looking at it.
        let r = (lx.min(ly) as f64 / 2.0 - 0.3).max(0.8);
        let (elevation, step) = (s.rng.range(10.0, 35.0), s.rng.range(5.0, 20.0));
        rig::orbit(s.rng, centre, r, elevation, step, views)
    } else {
        // Walking along one wall, looking across the room.
        let y = s.rng.range(0.4, 1.0);
        let step = s.rng.range(0.1, 0.3);
        let yaw = s.rng.range(-35.0, 35.0).to_radians();
        let look = V::new(yaw.sin(), yaw.cos(), s.rng.range(-0.3, 0.05));
        let start = V::new(
            (lx as f64 - step * views as f64) / 2.0,
            y,
            s.rng.range(1.2, 1.8),
        );
        rig::path(
            start,
            V::x(),
            step,
            look.normalize(),
            ly as f64 / 2.0,
            views,
        )
    };
    (lighting, poses, 0.02)
}

/// What furnishes a room's walls and floor: pictures, shelves of books,
/// rugs.
fn decorate(s: &mut Scene, lx: f32, ly: f32, lz: f32) {
    // Wall i: origin, unit direction along it, inward normal, length.
    let walls = [
        (V3::zeros(), V3::x(), V3::y(), lx),
        (V3::new(lx, ly, 0.0), -V3::x(), -V3::y(), lx),
        (V3::new(0.0, ly, 0.0), -V3::y(), V3::x(), ly),
        (V3::new(lx, 0.0, 0.0), V3::y(), -V3::x(), ly),
    ];
    for (origin, along, inward, len) in walls {
        let yaw = along.y.atan2(along.x);
        // Pictures never overlap (coplanar faces would z-fight).
        let mut placed: Vec<(f32, f32, f32, f32)> = Vec::new();
        for _ in 0..(s.rng.next_u64() % 4) {
            let (w, h) = (s.r(0.3, 1.4), s.r(0.3, 1.0));
            let t = s.r(0.1, 0.9) * (len - w).max(0.0) + w / 2.0;
            let z = s.r(0.9, (lz - h / 2.0 - 0.1).max(1.0) as f64);
            let rect = (t - w / 2.0, t + w / 2.0, z - h / 2.0, z + h / 2.0);
            if placed
                .iter()
                .any(|r| rect.0 < r.1 && r.0 < rect.1 && rect.2 < r.3 && r.2 < rect.3)
            {
                continue;
            }
            placed.push(rect);
            let m = s.material(w.min(h));
            let centre = origin + along * t + inward * 0.02 + V3::new(0.0, 0.0, z);
            s.soup.cuboid(
                V3::new(w / 2.0, 0.02, h / 2.0),
                &Place::rotated(centre, V3::z(), yaw),
                m,
            );
        }
        if s.chance(0.35) {
            // A shelf of books: many thin boxes side by side.
            let width = s.r(0.8, 2.0).min(len * 0.8);
            let t0 = s.r(0.05, 0.95) * (len - width).max(0.0);
            let board = s.material(0.5);
            let spacing = s.r(0.33, 0.42);
            for level in 0..(2 + s.rng.next_u64() % 3) {
                let z = 0.3 + level as f32 * spacing;
                let c = origin + along * (t0 + width / 2.0) + inward * 0.15 + V3::new(0.0, 0.0, z);
                s.soup.cuboid(
                    V3::new(width / 2.0, 0.15, 0.015),
                    &Place::rotated(c, V3::z(), yaw),
                    board,
                );
                let mut x = 0.02;
                while x < width - 0.05 {
                    let (bw, bh) = (s.r(0.015, 0.05), s.r(0.15, 0.28));
                    let m = s.material(0.1);
                    let c = origin
                        + along * (t0 + x + bw / 2.0)
                        + inward * s.r(0.1, 0.16)
                        + V3::new(0.0, 0.0, z + 0.015 + bh / 2.0);
                    s.soup.cuboid(
                        V3::new(bw / 2.0, 0.1, bh / 2.0),
                        &Place::rotated(c, V3::z(), yaw),
                        m,
                    );
                    x += bw + s.r(0.0, 0.01);
                }
            }
        }
    }
    if s.chance(0.6) {
        let (w, d) = (s.r(1.0, 3.0).min(lx * 0.8), s.r(0.8, 2.0).min(ly * 0.8));
        let m = s.material(0.5);
        let rug = Place::rotated(V3::new(lx / 2.0, ly / 2.0, 0.005), V3::z(), s.r(-0.3, 0.3));
        s.soup.cuboid(V3::new(w / 2.0, d / 2.0, 0.005), &rug, m);
    }
}

fn terrain(s: &mut Scene, views: usize) -> Layout {
    let size = 60.0f32;
    let amp = s.r(0.5, 5.0);
    let freq = s.r(0.02, 0.08) as f64;
    let seed = s.rng.next_u64();
    let height = move |x: f32, y: f32| {
        let p = V::new(x as f64 * freq, y as f64 * freq, 0.5);
        let h =
            noise3(p, seed) + 0.5 * noise3(p * 2.1, seed ^ 1) + 0.25 * noise3(p * 4.3, seed ^ 2);
        amp * (h as f32 - 0.875)
    };
    let ground = s.material(2.0);
    let h0 = height;
    s.soup.height_field(
        size,
        size,
        96,
        96,
        &Place::at(V3::new(-size / 2.0, -size / 2.0, 0.0)),
        ground,
        true,
        move |x, y| h0(x - size / 2.0, y - size / 2.0),
    );
    let at = |x: f32, y: f32| V3::new(x, y, height(x, y) - 0.05);
    let eye = |x: f64, y: f64, up: f64| V::new(x, y, height(x as f32, y as f32) as f64 + up);
    let (poses, roi) = if s.chance(0.5) {
        // Walking forward, looking ahead and down.
        let a = s.rng.range(0.0, std::f64::consts::TAU);
        let dir = V::new(a.cos(), a.sin(), 0.0);
        let step = s.rng.range(0.3, 1.0);
        let pitch = -s.rng.range(0.1, 0.4);
        let look = (dir + V::new(0.0, 0.0, pitch)).normalize();
        let poses = (0..views)
            .map(|i| {
                let p = dir * (i as f64 - views as f64 / 2.0) * step;
                let e = eye(p.x, p.y, 1.6);
                Pose {
                    eye: e,
                    target: e + look * 10.0,
                }
            })
            .collect();
        // Ahead of the walk: where the ground fills the frames.
        let ahead = dir * (step * views as f64 / 2.0 + 7.0);
        (poses, (V3::new(ahead.x as f32, ahead.y as f32, 0.0), 7.0))
    } else {
        let focus = at(s.r(-5.0, 5.0), s.r(-5.0, 5.0)).cast::<f64>() + V::new(0.0, 0.0, 0.5);
        let r = s.rng.range(4.0, 12.0);
        let (elevation, step) = (s.rng.range(10.0, 40.0), s.rng.range(3.0, 16.0));
        let mut poses = rig::orbit(s.rng, focus, r, elevation, step, views);
        for p in &mut poses {
            let ground = height(p.eye.x as f32, p.eye.y as f32) as f64 + 1.0;
            p.eye.z = p.eye.z.max(ground);
        }
        (poses, (focus.cast::<f32>(), r as f32 * 0.7))
    };
    // Rocks and debris where the cameras look, then trees and a fence.
    let (centre, spread) = roi;
    for _ in 0..(10 + s.rng.next_u64() % 30) {
        let (a, r) = (s.r(0.0, 6.283), spread * s.r(0.0, 1.0).sqrt());
        let (x, y) = (centre.x + r * a.cos(), centre.y + r * a.sin());
        let size = s.r(0.1, 1.5);
        s.object(at(x, y), size);
    }
    for _ in 0..(s.rng.next_u64() % 8) {
        // A tree: trunk and crown.
        let (x, y) = (s.r(-20.0, 20.0), s.r(-20.0, 20.0));
        let (r, h) = (s.r(0.08, 0.3), s.r(2.0, 5.0));
        let bark = s.material(0.5);
        s.soup
            .frustum(r, r * 0.6, h, 16, &Place::at(at(x, y)), bark);
        let leaves = s.material(1.0);
        let cr = s.r(0.8, 2.0);
        let cseed = s.rng.next_u64();
        s.soup.blob(
            cr,
            16,
            &Place::at(at(x, y) + V3::new(0.0, 0.0, h + cr * 0.6)),
            leaves,
            |d| 0.25 * (noise3(d.cast::<f64>() * 2.5, cseed) as f32 - 0.5),
        );
    }
    if s.chance(0.5) {
        // A fence of posts: thin and repeated.
        let (x, y, a) = (s.r(-10.0, 10.0), s.r(-10.0, 10.0), s.r(0.0, 3.14));
        let post = s.material(0.3);
        for k in 0..(10 + s.rng.next_u64() % 20) {
            let d = k as f32 * 0.6;
            let p = at(x + d * a.cos(), y + d * a.sin());
            s.soup.cuboid(
                V3::new(0.03, 0.03, 0.6),
                &Place::rotated(p + V3::new(0.0, 0.0, 0.6), V3::z(), a),
                post,
            );
        }
    }
    let lighting = daylight(s.rng);
    (lighting, poses, 0.05)
}
