//! Triangle meshes of the world's shapes — boxes, spheres, cylinders and
//! frusta, tori, height fields and displaced blobs — placed by a rigid
//! transform and gathered into one triangle soup with per-corner shading
//! normals and a material per triangle.

use std::f32::consts::PI;

use nalgebra::{Matrix3, Rotation3, Unit};

use super::bvh::V3;

/// Where a shape goes: `world = rot * (scale ∘ local) + pos`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Place {
    pub rot: Matrix3<f32>,
    pub pos: V3,
}

impl Place {
    pub fn at(pos: V3) -> Self {
        Place {
            rot: Matrix3::identity(),
            pos,
        }
    }

    /// Rotated by `angle` radians about the world axis `axis`, then placed.
    pub fn rotated(pos: V3, axis: V3, angle: f32) -> Self {
        Place {
            rot: *Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle).matrix(),
            pos,
        }
    }

    pub fn then_rotate(mut self, axis: V3, angle: f32) -> Self {
        self.rot =
            Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle).matrix() * self.rot;
        self
    }

    fn point(&self, p: V3) -> V3 {
        self.rot * p + self.pos
    }
}

/// The triangle soup of a world under construction.
#[derive(Default)]
pub(crate) struct Soup {
    pub positions: Vec<[V3; 3]>,
    pub normals: Vec<[V3; 3]>,
    pub materials: Vec<u16>,
}

impl Soup {
    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Add an indexed mesh; `smooth` interpolates area-weighted vertex
    /// normals, otherwise every triangle is flat.
    fn add(&mut self, verts: &[V3], tris: &[[u32; 3]], place: &Place, material: u16, smooth: bool) {
        let world: Vec<V3> = verts.iter().map(|&v| place.point(v)).collect();
        let mut vn = vec![V3::zeros(); if smooth { world.len() } else { 0 }];
        if smooth {
            for t in tris {
                let [a, b, c] = t.map(|i| world[i as usize]);
                let n = (b - a).cross(&(c - a));
                t.iter().for_each(|&i| vn[i as usize] += n);
            }
        }
        for t in tris {
            let [a, b, c] = t.map(|i| world[i as usize]);
            let face = (b - a).cross(&(c - a));
            if face.norm_squared() <= 1e-20 {
                continue; // degenerate (the pole of a sphere)
            }
            let flat = face.normalize();
            let n = if smooth {
                t.map(|i| {
                    let v = vn[i as usize];
                    if v.norm_squared() > 0.0 {
                        v.normalize()
                    } else {
                        flat
                    }
                })
            } else {
                [flat; 3]
            };
            self.positions.push([a, b, c]);
            self.normals.push(n);
            self.materials.push(material);
        }
    }

    /// Axis-aligned box of half extents `half` centred at the origin of `place`.
    pub fn cuboid(&mut self, half: V3, place: &Place, material: u16) {
        let mut verts = Vec::with_capacity(24);
        let mut tris = Vec::with_capacity(12);
        for axis in 0..3 {
            for sign in [-1.0f32, 1.0] {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                let base = verts.len() as u32;
                for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    let mut p = V3::zeros();
                    p[axis] = sign * half[axis];
                    p[u] = su * half[u];
                    p[v] = sv * half[v];
                    verts.push(p);
                }
                // Outward winding.
                if sign > 0.0 {
                    tris.push([base, base + 1, base + 2]);
                    tris.push([base, base + 2, base + 3]);
                } else {
                    tris.push([base, base + 2, base + 1]);
                    tris.push([base, base + 3, base + 2]);
                }
            }
        }
        self.add(&verts, &tris, place, material, false);
    }

    /// Sphere of `radius`, `rings` latitude bands.
    pub fn sphere(&mut self, radius: f32, rings: u32, place: &Place, material: u16) {
        self.blob(radius, rings, place, material, |_| 0.0);
    }

    /// Sphere whose radius is displaced by `bump(unit direction)` (rocks,
    /// pebbles, organic shapes), smooth-shaded.
    pub fn blob(
        &mut self,
        radius: f32,
        rings: u32,
        place: &Place,
        material: u16,
        bump: impl Fn(V3) -> f32,
    ) {
        let rings = rings.max(4);
        let segs = 2 * rings;
        let mut verts = Vec::new();
        for i in 0..=rings {
            let theta = PI * i as f32 / rings as f32;
            for j in 0..segs {
                let phi = 2.0 * PI * j as f32 / segs as f32;
                let d = V3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                verts.push(d * radius * (1.0 + bump(d)));
            }
        }
        let tris = quads(rings, segs, |i, j| i * segs + j % segs);
        self.add(&verts, &tris, place, material, true);
    }

    /// Frustum along local z from 0 to `height` (radius `r0` at the bottom,
    /// `r1` at the top: a cylinder when equal, a cone at `r1 = 0`), capped.
    pub fn frustum(
        &mut self,
        r0: f32,
        r1: f32,
        height: f32,
        segs: u32,
        place: &Place,
        material: u16,
    ) {
        let segs = segs.max(3);
        let ring = |r: f32, z: f32| -> Vec<V3> {
            (0..segs)
                .map(|j| {
                    let phi = 2.0 * PI * j as f32 / segs as f32;
                    V3::new(r * phi.cos(), r * phi.sin(), z)
                })
                .collect()
        };
        // The side, smooth around.
        let mut verts = ring(r0, 0.0);
        verts.extend(ring(r1.max(1e-4), height));
        let mut tris = Vec::new();
        for j in 0..segs {
            let k = (j + 1) % segs;
            tris.push([j, k, segs + k]);
            tris.push([j, segs + k, segs + j]);
        }
        self.add(&verts, &tris, place, material, true);
        // Flat caps.
        for (r, z, up) in [(r0, 0.0, false), (r1, height, true)] {
            if r <= 1e-4 {
                continue;
            }
            let mut verts = vec![V3::new(0.0, 0.0, z)];
            verts.extend(ring(r, z));
            let tris: Vec<[u32; 3]> = (0..segs)
                .map(|j| {
                    let (a, b) = (1 + j, 1 + (j + 1) % segs);
                    if up { [0, a, b] } else { [0, b, a] }
                })
                .collect();
            self.add(&verts, &tris, place, material, false);
        }
    }

    /// Torus about local z: ring radius `major`, tube radius `minor`.
    pub fn torus(&mut self, major: f32, minor: f32, segs: u32, place: &Place, material: u16) {
        let (nu, nv) = (segs.max(8), (segs / 2).max(6));
        let mut verts = Vec::new();
        for i in 0..nu {
            let u = 2.0 * PI * i as f32 / nu as f32;
            for j in 0..nv {
                let v = 2.0 * PI * j as f32 / nv as f32;
                let r = major + minor * v.cos();
                verts.push(V3::new(r * u.cos(), r * u.sin(), minor * v.sin()));
            }
        }
        let tris = quads(nu, nv, |i, j| (i % nu) * nv + j % nv);
        self.add(&verts, &tris, place, material, true);
    }

    /// Height field over local x in [0, size_x], y in [0, size_y]: `z =
    /// height(x, y)` on an `nx` x `ny` grid of quads. `smooth` = false keeps
    /// steps sharp (facade relief), true rounds them (terrain).
    #[allow(clippy::too_many_arguments)]
    pub fn height_field(
        &mut self,
        size_x: f32,
        size_y: f32,
        nx: u32,
        ny: u32,
        place: &Place,
        material: u16,
        smooth: bool,
        height: impl Fn(f32, f32) -> f32,
    ) {
        let (nx, ny) = (nx.max(1), ny.max(1));
        let mut verts = Vec::with_capacity(((nx + 1) * (ny + 1)) as usize);
        for j in 0..=ny {
            for i in 0..=nx {
                let (x, y) = (size_x * i as f32 / nx as f32, size_y * j as f32 / ny as f32);
                verts.push(V3::new(x, y, height(x, y)));
            }
        }
        let tris = quads(nx, ny, |i, j| j * (nx + 1) + i);
        self.add(&verts, &tris, place, material, smooth);
    }

    /// Quad with corners `origin`, `origin + u`, `origin + u + v`,
    /// `origin + v` (normal u x v), split into `n` x `n` cells so large
    /// planes do not make huge BVH leaves.
    pub fn quad(&mut self, origin: V3, u: V3, v: V3, n: u32, material: u16) {
        let place = Place {
            rot: Matrix3::from_columns(&[u, v, u.cross(&v).normalize()]),
            pos: origin,
        };
        self.height_field(1.0, 1.0, n, n, &place, material, false, |_, _| 0.0);
    }
}

/// Two triangles per cell of an `ni` x `nj` grid of vertices `idx(i, j)`
/// (i, j up to and including ni, nj), wound (i, j) -> (i+1, j) -> (i+1, j+1).
fn quads(ni: u32, nj: u32, idx: impl Fn(u32, u32) -> u32) -> Vec<[u32; 3]> {
    let mut tris = Vec::with_capacity((2 * ni * nj) as usize);
    for i in 0..ni {
        for j in 0..nj {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            tris.push([a, b, c]);
            tris.push([a, c, d]);
        }
    }
    tris
}

#[cfg(test)]
mod tests {
    use super::*;

    fn area(s: &Soup) -> f32 {
        s.positions
            .iter()
            .map(|[a, b, c]| (b - a).cross(&(c - a)).norm() / 2.0)
            .sum()
    }

    #[test]
    fn shapes_have_their_surface_area_and_outward_normals() {
        let mut s = Soup::default();
        s.cuboid(
            V3::new(1.0, 2.0, 3.0),
            &Place::at(V3::new(5.0, 0.0, 0.0)),
            0,
        );
        assert!((area(&s) - 8.0 * (2.0 + 6.0 + 3.0)).abs() < 1e-3);
        for (p, n) in s.positions.iter().zip(&s.normals) {
            let c = (p[0] + p[1] + p[2]) / 3.0 - V3::new(5.0, 0.0, 0.0);
            assert!(c.dot(&n[0]) > 0.0, "box normals point outward");
        }
        let mut s = Soup::default();
        s.sphere(2.0, 32, &Place::at(V3::zeros()), 1);
        let rel = area(&s) / (4.0 * PI * 4.0);
        assert!((0.98..1.0).contains(&rel), "sphere area {rel}");
        for (p, n) in s.positions.iter().zip(&s.normals) {
            assert!(n[0].dot(&p[0]) > 0.0, "smooth sphere normals point outward");
            assert!(n.iter().all(|v| (v.norm() - 1.0).abs() < 1e-4));
        }
        let mut s = Soup::default();
        s.torus(2.0, 0.5, 64, &Place::at(V3::zeros()), 2);
        let rel = area(&s) / (4.0 * PI * PI * 2.0 * 0.5);
        assert!((0.97..1.0).contains(&rel), "torus area {rel}");
        let mut s = Soup::default();
        s.frustum(1.0, 1.0, 2.0, 64, &Place::at(V3::zeros()), 3);
        let rel = area(&s) / (2.0 * PI * 2.0 + 2.0 * PI);
        assert!((0.99..1.0).contains(&rel), "cylinder area {rel}");
        assert!(s.materials.iter().all(|&m| m == 3));
    }

    #[test]
    fn height_field_and_quad_follow_their_placement() {
        let mut s = Soup::default();
        s.quad(
            V3::new(0.0, 0.0, 1.0),
            V3::new(2.0, 0.0, 0.0),
            V3::new(0.0, 3.0, 0.0),
            4,
            0,
        );
        assert_eq!(s.len(), 32);
        assert!((area(&s) - 6.0).abs() < 1e-4);
        assert!(
            s.positions
                .iter()
                .flatten()
                .all(|p| (p.z - 1.0).abs() < 1e-6)
        );
        assert!(s.normals.iter().flatten().all(|n| (n.z - 1.0).abs() < 1e-6));
        let mut s = Soup::default();
        let place = Place::rotated(V3::zeros(), V3::x(), PI / 2.0);
        s.height_field(1.0, 1.0, 2, 2, &place, 0, true, |x, _| x);
        // Local z (the height) is world -y after a quarter turn about x.
        for p in s.positions.iter().flatten() {
            assert!((p.y + p.x).abs() < 1e-5);
        }
    }
}
