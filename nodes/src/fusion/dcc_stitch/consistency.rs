//! The dynamic consistency check: thresholds per level at an exponent, a pixel's reprojections into its sources, the keep rule, the fused depth and the first failing exponent of a pixel.

use super::*;

/// The reference's thresholds at exponent e: `i / (10^e · 4)` and
/// `i / (10^e · 1300)` for i = 2..=10, computed in the same order.
#[derive(Clone, Copy, Debug)]
pub(super) struct Thresholds {
    pub(super) dist: [f64; LEVELS],
    pub(super) rel: [f64; LEVELS],
}

impl Thresholds {
    pub(super) fn at(exponent: f64) -> Self {
        let m = 10f64.powf(exponent);
        let (t1, t2) = (m * DIST_SCALE, m * REL_SCALE);
        let mut t = Thresholds {
            dist: [0.0; LEVELS],
            rel: [0.0; LEVELS],
        };
        for l in 0..LEVELS {
            let i = (l + 2) as f64;
            t.dist[l] = i / t1;
            t.rel[l] = i / t2;
        }
        t
    }

    /// Source passes level `l + 2`.
    #[inline]
    pub(super) fn passes(&self, l: usize, dist: f64, rel: f64) -> bool {
        dist < self.dist[l] && rel < self.rel[l]
    }
}

/// One source view's reprojection of a reference pixel.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Reprojection {
    pub(super) dist: f64,
    pub(super) rel: f64,
    pub(super) depth: f64,
}

/// Whether a pixel with these per-source reprojections is kept: for some
/// level i in 2..=min(n_src, 10), at least i sources pass level i. Levels
/// are nested (thresholds grow with i), so each source counts from the
/// first level it passes.
#[inline]
pub(super) fn kept(reprojections: &[Reprojection], t: &Thresholds) -> bool {
    let top = reprojections.len().min(LEVELS + 1);
    if top < 2 {
        return false;
    }
    let mut first_pass = [0u32; LEVELS];
    for r in reprojections {
        // The first level whose distance threshold exceeds `dist`, and the
        // same for `rel`: both threshold lists grow with the level, so the
        // first level passed is the later of the two (NaN passes none).
        // Counted rather than binary-searched: nine branch-free compares
        // (the thresholds ascend, so the count is the partition point).
        #[allow(clippy::neg_cmp_op_on_partial_ord)] // NaN must fail every level
        let by_dist: usize = t.dist.iter().map(|&x| !(r.dist < x) as usize).sum();
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        let by_rel: usize = t.rel.iter().map(|&x| !(r.rel < x) as usize).sum();
        let l = by_dist.max(by_rel);
        if l < top - 1 {
            first_pass[l] += 1;
        }
    }
    let mut passing = 0;
    for (l, n) in first_pass.iter().enumerate().take(top - 1) {
        passing += n;
        if passing as usize >= l + 2 {
            return true;
        }
    }
    false
}

/// Mean of the own depth and the reprojected depths passing level 10.
#[inline]
pub(super) fn fused_depth(depth: f64, reprojections: &[Reprojection], t: &Thresholds) -> f32 {
    let (mut sum, mut n) = (0.0, 0.0);
    for r in reprojections {
        if t.passes(LEVELS - 1, r.dist, r.rel) {
            sum += r.depth;
            n += 1.0;
        }
    }
    ((sum + depth) / (n + 1.0)) as f32
}

/// The first grid index in `1..grid` at which a pixel with these
/// reprojections is no longer kept (`grid` when kept everywhere): what a
/// binary search with [`kept`] over `tables` finds, mostly without calling
/// [`kept`] at all (instead of `log2(grid)` times).
///
/// Source s passes level i at m = 10^e exactly when `m · u_s < i` with
/// `u_s = max(4·dist, 1300·rel)` (up to the rounding of the reference's
/// thresholds), so with the `u` sorted ascending, the pixel is kept while
/// `m < max_i i / u_(i)`. That bound gives the index up to rounding; near a
/// grid exponent the exact comparisons of [`kept`] at the guess and its
/// neighbour settle it.
/// `u` is a scratch buffer.
pub(super) fn first_failing(
    reprojections: &[Reprojection],
    tables: &[Thresholds],
    grid: usize,
    u: &mut Vec<f64>,
) -> usize {
    let top = reprojections.len().min(LEVELS + 1);
    if top < 2 {
        return 1;
    }
    u.clear();
    u.extend(reprojections.iter().map(|r| {
        let v = (DIST_SCALE * r.dist).max(REL_SCALE * r.rel);
        // NaN fails every level.
        if r.dist.is_nan() || r.rel.is_nan() {
            f64::INFINITY
        } else {
            v
        }
    }));
    u.sort_unstable_by(f64::total_cmp);
    let bound = (2..=top)
        .map(|i| i as f64 / u[i - 1])
        .fold(0.0f64, f64::max);
    let span = EXPONENT_HIGH - EXPONENT_LOW;
    let guess = if bound.is_nan() || bound <= 0.0 {
        1.0
    } else {
        ((bound.log10() - EXPONENT_LOW) / span * grid as f64).ceil()
    };
    let mut c = if guess.is_nan() {
        1
    } else {
        guess.clamp(1.0, grid as f64) as usize
    };
    // Far from both neighbouring grid exponents, the exact comparisons
    // cannot decide otherwise: the reference's thresholds and `u` carry a
    // relative rounding error of a few 1e-16, a margin of 1e-9 in log10
    // is 2e-9 relative. (At the margin, and for an infinite or zero bound,
    // `kept` decides.)
    const MARGIN: f64 = 1e-9;
    let le = bound.log10();
    if le.is_finite() {
        let below = c == 1 || le - grid_exponent(c - 1, grid) > MARGIN;
        let above = c == grid || grid_exponent(c, grid) - le > MARGIN;
        if below && above {
            return c;
        }
    }
    // Invariant wanted: kept below c (from index 1), not kept at c.
    while c > 1 && !kept(reprojections, &tables[c - 1]) {
        c -= 1;
    }
    while c < grid && kept(reprojections, &tables[c]) {
        c += 1;
    }
    c
}

/// A (reference, source) pair with its projections folded into two
/// homographies and offsets: source pixel `p = d·A[x y 1] + a`, reprojected
/// reference pixel `q = ds·B[xs ys 1] + b`, reprojected depth
/// `ds·(c·[xs ys 1]) + c0`.
pub(super) struct Pair<'a> {
    pub(super) a: Matrix3<f64>,
    pub(super) a0: Vector3<f64>,
    pub(super) b: Matrix3<f64>,
    pub(super) b0: Vector3<f64>,
    pub(super) c: Vector3<f64>,
    pub(super) c0: f64,
    pub(super) map: &'a [f32],
    pub(super) width: usize,
    pub(super) height: usize,
}

impl<'a> Pair<'a> {
    pub(super) fn new(
        r: &Frame,
        s: &Frame,
        map: &'a [f32],
        names: (&str, &str),
    ) -> Result<Self, StitchError> {
        let kr_inv = r
            .pixel_from_cam
            .try_inverse()
            .ok_or_else(|| format!("view `{}`: intrinsics are not invertible", names.0))?;
        let ks_inv = s
            .pixel_from_cam
            .try_inverse()
            .ok_or_else(|| format!("view `{}`: intrinsics are not invertible", names.1))?;
        let src_from_ref = s.cam_from_world * invert(&r.cam_from_world, names.0)?;
        let ref_from_src = r.cam_from_world * invert(&s.cam_from_world, names.1)?;
        let rot = |m: &Matrix4<f64>| m.fixed_view::<3, 3>(0, 0).into_owned();
        let tr = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let back = rot(&ref_from_src) * ks_inv;
        Ok(Pair {
            a: s.pixel_from_cam * rot(&src_from_ref) * kr_inv,
            a0: s.pixel_from_cam * tr(&src_from_ref),
            b: r.pixel_from_cam * back,
            b0: r.pixel_from_cam * tr(&ref_from_src),
            c: back.row(2).transpose(),
            c0: ref_from_src[(2, 3)],
            map,
            width: s.width,
            height: s.height,
        })
    }

    /// The pair as the f32 numbers of the reprojection kernel
    /// (`reproject.rs`: A row-major, a, B, b, c, c0).
    pub(super) fn coefficients(&self) -> [f32; COEFFICIENTS] {
        let mut k = [0.0f32; COEFFICIENTS];
        for r in 0..3 {
            for c in 0..3 {
                k[r * 3 + c] = self.a[(r, c)] as f32;
                k[12 + r * 3 + c] = self.b[(r, c)] as f32;
            }
            k[9 + r] = self.a0[r] as f32;
            k[21 + r] = self.b0[r] as f32;
            k[24 + r] = self.c[r] as f32;
        }
        k[27] = self.c0 as f32;
        k
    }

    #[inline]
    pub(super) fn reproject(&self, x: f64, y: f64, depth: f64) -> Reprojection {
        let v = Vector3::new(x, y, 1.0);
        let p = self.a * v * depth + self.a0;
        let (xs, ys) = (p.x / p.z, p.y / p.z);
        let ds = sample_bilinear_zero(self.map, self.width, self.height, xs, ys);
        let w = Vector3::new(xs, ys, 1.0);
        let q = self.b * w * ds + self.b0;
        let depth_rep = self.c.dot(&w) * ds + self.c0;
        let (xr, yr) = (q.x / q.z, q.y / q.z);
        Reprojection {
            dist: ((xr - x).powi(2) + (yr - y).powi(2)).sqrt(),
            rel: (depth_rep - depth).abs() / depth,
            depth: depth_rep,
        }
    }
}
