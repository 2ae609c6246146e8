//! A bounding-volume hierarchy over the world's triangles: binned
//! surface-area-heuristic build, closest-hit and any-hit traversal
//! (Möller–Trumbore), all in f32. `Bvh::brute_force` is the plain
//! reference the tests compare it with.

use nalgebra::Vector3;

pub(crate) type V3 = Vector3<f32>;

/// A ray with its precomputed reciprocal direction.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Ray {
    pub origin: V3,
    pub dir: V3,
    inv: V3,
}

impl Ray {
    pub fn new(origin: V3, dir: V3) -> Self {
        // A zero component gets a huge finite reciprocal, not infinity: an
        // origin on a box's plane would otherwise give 0 * inf = NaN.
        let inv = |c: f32| {
            1.0 / if c.abs() < 1e-30 {
                1e-30f32.copysign(c)
            } else {
                c
            }
        };
        Ray {
            origin,
            dir,
            inv: V3::new(inv(dir.x), inv(dir.y), inv(dir.z)),
        }
    }
}

/// The nearest intersection: ray parameter, triangle and barycentrics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Hit {
    pub t: f32,
    pub triangle: u32,
    pub u: f32,
    pub v: f32,
}

#[derive(Clone, Copy, Debug)]
struct Aabb {
    lo: V3,
    hi: V3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb {
        lo: V3::new(f32::INFINITY, f32::INFINITY, f32::INFINITY),
        hi: V3::new(f32::NEG_INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY),
    };

    fn grow(&mut self, p: &V3) {
        self.lo = self.lo.inf(p);
        self.hi = self.hi.sup(p);
    }

    fn merge(&mut self, o: &Aabb) {
        self.lo = self.lo.inf(&o.lo);
        self.hi = self.hi.sup(&o.hi);
    }

    fn area(&self) -> f32 {
        let d = self.hi - self.lo;
        if d.x < 0.0 {
            return 0.0;
        }
        2.0 * (d.x * d.y + d.y * d.z + d.z * d.x)
    }

    /// Entry distance of the ray into the box when it enters before `t_max`.
    #[inline]
    fn enter(&self, ray: &Ray, t_max: f32) -> Option<f32> {
        let t0 = (self.lo - ray.origin).component_mul(&ray.inv);
        let t1 = (self.hi - ray.origin).component_mul(&ray.inv);
        let near = t0.inf(&t1).max().max(0.0);
        let far = t0.sup(&t1).min().min(t_max);
        (near <= far).then_some(near)
    }
}

/// Flattened node: an inner node's children are `first` and `first + 1`
/// (`count == 0`); a leaf holds `count` triangles from `first` in `order`.
#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Aabb,
    first: u32,
    count: u32,
}

pub(crate) struct Bvh {
    nodes: Vec<Node>,
    /// Triangle indices in leaf order.
    order: Vec<u32>,
    /// Per triangle: vertex a and the edges b - a, c - a.
    tris: Vec<[V3; 3]>,
}

const LEAF: usize = 4;
const BINS: usize = 12;

impl Bvh {
    /// Build over `triangles` (vertex positions).
    pub fn new(triangles: &[[V3; 3]]) -> Self {
        let tris: Vec<[V3; 3]> = triangles
            .iter()
            .map(|[a, b, c]| [*a, b - a, c - a])
            .collect();
        let mut bounds = Vec::with_capacity(triangles.len());
        let mut centres = Vec::with_capacity(triangles.len());
        for t in triangles {
            let mut b = Aabb::EMPTY;
            t.iter().for_each(|p| b.grow(p));
            bounds.push(b);
            centres.push((t[0] + t[1] + t[2]) / 3.0);
        }
        let mut bvh = Bvh {
            nodes: Vec::with_capacity(2 * triangles.len() / LEAF + 1),
            order: (0..triangles.len() as u32).collect(),
            tris,
        };
        bvh.nodes.push(Node {
            bounds: Aabb::EMPTY,
            first: 0,
            count: triangles.len() as u32,
        });
        bvh.split(0, &bounds, &centres);
        bvh
    }

    pub fn triangles(&self) -> usize {
        self.tris.len()
    }

    /// Unit normal of triangle `tri` (winding order: (b - a) x (c - a)).
    pub fn geometric_normal(&self, tri: u32) -> V3 {
        let [_, e1, e2] = &self.tris[tri as usize];
        e1.cross(e2).normalize()
    }

    fn split(&mut self, node: usize, bounds: &[Aabb], centres: &[V3]) {
        let (first, count) = (
            self.nodes[node].first as usize,
            self.nodes[node].count as usize,
        );
        let items = &mut self.order[first..first + count];
        let mut b = Aabb::EMPTY;
        let mut cb = Aabb::EMPTY;
        for &i in items.iter() {
            b.merge(&bounds[i as usize]);
            cb.grow(&centres[i as usize]);
        }
        self.nodes[node].bounds = b;
        if count <= LEAF {
            return;
        }
        // Binned SAH over the longest axis of the centres' box.
        let ext = cb.hi - cb.lo;
        let axis = if ext.x >= ext.y && ext.x >= ext.z {
            0
        } else if ext.y >= ext.z {
            1
        } else {
            2
        };
        if ext[axis] <= 0.0 {
            return; // all centres coincide: a leaf, however large
        }
        let bin_of =
            |c: &V3| (((c[axis] - cb.lo[axis]) / ext[axis] * BINS as f32) as usize).min(BINS - 1);
        let mut bin_box = [Aabb::EMPTY; BINS];
        let mut bin_n = [0usize; BINS];
        for &i in items.iter() {
            let k = bin_of(&centres[i as usize]);
            bin_box[k].merge(&bounds[i as usize]);
            bin_n[k] += 1;
        }
        let mut best = (f32::INFINITY, 0usize);
        for cut in 1..BINS {
            let (mut l, mut r) = (Aabb::EMPTY, Aabb::EMPTY);
            let (nl, nr): (usize, usize) = (bin_n[..cut].iter().sum(), bin_n[cut..].iter().sum());
            if nl == 0 || nr == 0 {
                continue;
            }
            bin_box[..cut].iter().for_each(|x| l.merge(x));
            bin_box[cut..].iter().for_each(|x| r.merge(x));
            let cost = l.area() * nl as f32 + r.area() * nr as f32;
            if cost < best.0 {
                best = (cost, cut);
            }
        }
        if !best.0.is_finite() || best.0 >= b.area() * count as f32 && count <= 16 {
            return;
        }
        let mut mid = 0;
        for j in 0..items.len() {
            if bin_of(&centres[items[j] as usize]) < best.1 {
                items.swap(j, mid);
                mid += 1;
            }
        }
        let left = self.nodes.len();
        self.nodes.push(Node {
            bounds: Aabb::EMPTY,
            first: first as u32,
            count: mid as u32,
        });
        self.nodes.push(Node {
            bounds: Aabb::EMPTY,
            first: (first + mid) as u32,
            count: (count - mid) as u32,
        });
        self.nodes[node].first = left as u32;
        self.nodes[node].count = 0;
        self.split(left, bounds, centres);
        self.split(left + 1, bounds, centres);
    }

    /// Möller–Trumbore, both faces; `None` outside (0, t_max).
    #[inline]
    fn intersect(&self, ray: &Ray, tri: u32, t_max: f32) -> Option<Hit> {
        let [a, e1, e2] = &self.tris[tri as usize];
        let p = ray.dir.cross(e2);
        let det = e1.dot(&p);
        if det.abs() < 1e-12 {
            return None;
        }
        let inv = 1.0 / det;
        let s = ray.origin - a;
        let u = s.dot(&p) * inv;
        if !(0.0..=1.0).contains(&u) {
            return None;
        }
        let q = s.cross(e1);
        let v = ray.dir.dot(&q) * inv;
        if v < 0.0 || u + v > 1.0 {
            return None;
        }
        let t = e2.dot(&q) * inv;
        (t > 1e-6 && t < t_max).then_some(Hit {
            t,
            triangle: tri,
            u,
            v,
        })
    }

    /// Nearest hit before `t_max`.
    pub fn closest(&self, ray: &Ray, t_max: f32) -> Option<Hit> {
        self.traverse(ray, t_max, false)
    }

    /// Whether anything lies on the ray before `t_max` (shadow rays).
    pub fn occluded(&self, ray: &Ray, t_max: f32) -> bool {
        self.traverse(ray, t_max, true).is_some()
    }

    fn traverse(&self, ray: &Ray, mut t_max: f32, any: bool) -> Option<Hit> {
        if self.tris.is_empty() || self.nodes[0].bounds.enter(ray, t_max).is_none() {
            return None;
        }
        let mut best = None;
        let mut stack = [0u32; 64];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if node.count > 0 {
                let start = node.first as usize;
                for &tri in &self.order[start..start + node.count as usize] {
                    if let Some(h) = self.intersect(ray, tri, t_max) {
                        if any {
                            return Some(h);
                        }
                        t_max = h.t;
                        best = Some(h);
                    }
                }
                continue;
            }
            let (l, r) = (node.first, node.first + 1);
            let tl = self.nodes[l as usize].bounds.enter(ray, t_max);
            let tr = self.nodes[r as usize].bounds.enter(ray, t_max);
            // Push the farther child first so the nearer one is visited next.
            match (tl, tr) {
                (Some(a), Some(b)) => {
                    let (near, far) = if a <= b { (l, r) } else { (r, l) };
                    if top + 2 > stack.len() {
                        // Deeper than any SAH tree of a sane scene; finish exactly.
                        return self.brute_force(ray, t_max, any).or(best);
                    }
                    stack[top] = far;
                    stack[top + 1] = near;
                    top += 2;
                }
                (Some(_), None) => {
                    stack[top] = l;
                    top += 1;
                }
                (None, Some(_)) => {
                    stack[top] = r;
                    top += 1;
                }
                (None, None) => {}
            }
        }
        best
    }

    /// Every triangle in turn: the reference for the tree's traversal.
    pub fn brute_force(&self, ray: &Ray, mut t_max: f32, any: bool) -> Option<Hit> {
        let mut best = None;
        for tri in 0..self.tris.len() as u32 {
            if let Some(h) = self.intersect(ray, tri, t_max) {
                if any {
                    return Some(h);
                }
                t_max = h.t;
                best = Some(h);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mvsflow_core::rng::SplitMix64;

    fn random_soup(n: usize, seed: u64) -> Vec<[V3; 3]> {
        let mut rng = SplitMix64::new(seed);
        let mut r = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
        (0..n)
            .map(|_| {
                let c = V3::new(r(-5.0, 5.0), r(-5.0, 5.0), r(-5.0, 5.0));
                let s = r(0.05, 0.8);
                let mut v = || c + V3::new(r(-1.0, 1.0), r(-1.0, 1.0), r(-1.0, 1.0)) * s;
                [v(), v(), v()]
            })
            .collect()
    }

    #[test]
    fn traversal_equals_brute_force() {
        let soup = random_soup(2000, 7);
        let bvh = Bvh::new(&soup);
        let mut rng = SplitMix64::new(11);
        let mut hits = 0;
        for _ in 0..3000 {
            let o = V3::new(
                rng.range(-8.0, 8.0) as f32,
                rng.range(-8.0, 8.0) as f32,
                -9.0,
            );
            let target = V3::new(
                rng.range(-4.0, 4.0) as f32,
                rng.range(-4.0, 4.0) as f32,
                rng.range(-4.0, 4.0) as f32,
            );
            let ray = Ray::new(o, (target - o).normalize());
            let fast = bvh.closest(&ray, f32::INFINITY);
            let slow = bvh.brute_force(&ray, f32::INFINITY, false);
            assert_eq!(fast.map(|h| h.triangle), slow.map(|h| h.triangle));
            assert_eq!(
                bvh.occluded(&ray, 12.0),
                bvh.brute_force(&ray, 12.0, true).is_some()
            );
            hits += fast.is_some() as usize;
        }
        assert!(hits > 1000, "the test rays should mostly hit: {hits}");
    }

    /// Shadow rays start inside the scene, often along an axis (walls,
    /// floors): the same hits, at the same distance, as brute force.
    #[test]
    fn rays_from_inside_and_along_axes_equal_brute_force() {
        let soup = random_soup(1500, 3);
        let bvh = Bvh::new(&soup);
        let mut rng = SplitMix64::new(5);
        let axes = [V3::x(), -V3::x(), V3::y(), -V3::y(), V3::z(), -V3::z()];
        for k in 0..3000 {
            let o = V3::new(
                rng.range(-5.0, 5.0) as f32,
                rng.range(-5.0, 5.0) as f32,
                rng.range(-5.0, 5.0) as f32,
            );
            let dir = if k % 2 == 0 {
                axes[k / 2 % 6]
            } else {
                V3::new(
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(-1.0, 1.0) as f32,
                )
                .normalize()
            };
            let ray = Ray::new(o, dir);
            let (fast, slow) = (bvh.closest(&ray, 7.0), bvh.brute_force(&ray, 7.0, false));
            assert_eq!(fast.map(|h| h.triangle), slow.map(|h| h.triangle));
            assert_eq!(fast.map(|h| h.t), slow.map(|h| h.t));
            assert_eq!(
                bvh.occluded(&ray, 3.0),
                bvh.brute_force(&ray, 3.0, true).is_some()
            );
        }
    }

    #[test]
    fn hit_distance_and_barycentrics() {
        let tri = [
            V3::new(0.0, 0.0, 5.0),
            V3::new(2.0, 0.0, 5.0),
            V3::new(0.0, 2.0, 5.0),
        ];
        let bvh = Bvh::new(&[tri]);
        let h = bvh
            .closest(&Ray::new(V3::new(0.5, 0.25, 0.0), V3::z()), f32::INFINITY)
            .unwrap();
        assert!((h.t - 5.0).abs() < 1e-6);
        assert!((h.u - 0.25).abs() < 1e-6 && (h.v - 0.125).abs() < 1e-6);
        assert!(
            bvh.closest(&Ray::new(V3::new(0.5, 0.25, 0.0), V3::z()), 4.0)
                .is_none()
        );
        assert!(
            bvh.closest(&Ray::new(V3::new(1.5, 1.5, 0.0), V3::z()), 9.0)
                .is_none()
        );
    }
}
