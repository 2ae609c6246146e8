//! Tanks and Temples evaluation inputs: the alignment of a reconstruction
//! to the ground truth (`<scene>_trans.txt`, a 4x4 matrix in text) and the
//! crop volume (`<scene>.json`, an Open3D `SelectionPolygonVolume`: a
//! polygon in two axes, a range along the orthogonal one). As the T&T
//! script does, the prediction is aligned first, then both clouds are
//! cropped, before decimation and distances. [`refine_alignment`] is the
//! script's ICP refinement of the alignment (`run.py`, three passes), used
//! when asked for (`refine = true`, `mvsflow eval --refine`).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use mvsflow_core::NodeError;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::eval::cloud::{Decimation, Point, decimate};
use crate::formats::tnt::{Alignment, CropVolume};

pub fn apply(t: &Alignment, p: &Point) -> Point {
    let mut q = [0.0; 3];
    for (r, out) in q.iter_mut().enumerate() {
        *out = t[r][0] * p[0] + t[r][1] * p[1] + t[r][2] * p[2] + t[r][3];
    }
    q
}

/// `a · b` (both applied as `T · [x y z 1]`: `b` first).
pub fn compose(a: &Alignment, b: &Alignment) -> Alignment {
    let mut t = [[0.0; 4]; 4];
    for (r, row) in t.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    t
}

pub const IDENTITY: Alignment = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// The similarity (rotation, uniform scale, translation) taking `source`
/// onto `target` in the least-squares sense (Umeyama 1991, as Eigen's
/// `umeyama` with scaling, which Open3D's point-to-point estimation calls).
/// `None` for fewer than three pairs or a degenerate source.
pub fn umeyama(source: &[Point], target: &[Point]) -> Option<Alignment> {
    let n = source.len().min(target.len());
    if n < 3 {
        return None;
    }
    let v = |p: &Point| Vector3::new(p[0], p[1], p[2]);
    let mean = |ps: &[Point]| ps[..n].iter().map(v).sum::<Vector3<f64>>() / n as f64;
    let (mx, my) = (mean(source), mean(target));
    let mut cov = Matrix3::zeros();
    let mut var = 0.0;
    for (x, y) in source[..n].iter().zip(&target[..n]) {
        let (dx, dy) = (v(x) - mx, v(y) - my);
        cov += dy * dx.transpose();
        var += dx.norm_squared();
    }
    cov /= n as f64;
    var /= n as f64;
    // NaN counts as no spread.
    if var.is_nan() || var <= 0.0 {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut s = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    let d = svd.singular_values;
    let scale = (d[0] * s[(0, 0)] + d[1] * s[(1, 1)] + d[2] * s[(2, 2)]) / var;
    let t = my - scale * r * mx;
    let mut out = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = scale * r[(i, j)];
        }
        out[i][3] = t[i];
    }
    out.iter().flatten().all(|x| x.is_finite()).then_some(out)
}

/// Correspondences of `source` points with their nearest point of the
/// target cloud in `tree` within `max_dist` (index pairs): pairs, fitness (share of source points paired) and
/// inlier RMSE (Open3D `GetRegistrationResultAndCorrespondences`).
fn correspondences(
    tree: &ImmutableKdTree<f64, 3>,
    source: &[Point],
    max_dist: f64,
) -> (Vec<(usize, usize)>, f64, f64) {
    let found: Vec<Option<(usize, f64)>> = source
        .par_iter()
        .map(|q| {
            let nn = tree
                .query(q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute();
            (nn.distance <= max_dist * max_dist).then_some((nn.item as usize, nn.distance))
        })
        .collect();
    let mut pairs = Vec::new();
    let mut sq = 0.0;
    for (i, f) in found.into_iter().enumerate() {
        if let Some((j, d)) = f {
            pairs.push((i, j));
            sq += d;
        }
    }
    if pairs.is_empty() {
        return (pairs, 0.0, 0.0);
    }
    let fitness = pairs.len() as f64 / source.len() as f64;
    let rmse = (sq / pairs.len() as f64).sqrt();
    (pairs, fitness, rmse)
}

/// Point-to-point ICP with scaling (Open3D `registration_icp` with
/// `TransformationEstimationPointToPoint(True)`), from the identity: each
/// iteration pairs every source point with its nearest target point within
/// `max_dist`, takes their [`umeyama`] similarity and applies it; it stops
/// after `max_iterations` or once fitness and RMSE change by less than the
/// given amounts. Returns the accumulated transform (identity when there
/// is nothing to pair).
pub fn icp(
    source: &[Point],
    target: &[Point],
    max_dist: f64,
    relative_fitness: f64,
    relative_rmse: f64,
    max_iterations: usize,
) -> Result<Alignment, NodeError> {
    if source.is_empty() || target.is_empty() {
        return Ok(IDENTITY);
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(target)
        .map_err(|e| NodeError::msg(format!("cannot build the KD-tree: {e:?}")))?;
    let mut moved = source.to_vec();
    let mut total = IDENTITY;
    let (mut pairs, mut fitness, mut rmse) = correspondences(&tree, &moved, max_dist);
    for _ in 0..max_iterations {
        let (xs, ys): (Vec<Point>, Vec<Point>) =
            pairs.iter().map(|&(i, j)| (moved[i], target[j])).unzip();
        let Some(update) = umeyama(&xs, &ys) else {
            break;
        };
        for p in &mut moved {
            *p = apply(&update, p);
        }
        total = compose(&update, &total);
        let before = (fitness, rmse);
        (pairs, fitness, rmse) = correspondences(&tree, &moved, max_dist);
        if (before.0 - fitness).abs() < relative_fitness && (before.1 - rmse).abs() < relative_rmse
        {
            break;
        }
    }
    Ok(total)
}

/// The T&T script's point budget of its last, "uniform" pass
/// (`registration.py` `MAX_POINT_NUMBER`).
const MAX_POINT_NUMBER: f64 = 4e6;

/// Every k-th point (Open3D `uniform_down_sample`) so that about
/// `MAX_POINT_NUMBER` remain, as the script's `crop_and_downsample`.
fn uniform(points: Vec<Point>) -> Vec<Point> {
    if points.len() as f64 <= MAX_POINT_NUMBER {
        return points;
    }
    let k = ((points.len() as f64 / MAX_POINT_NUMBER).round() as usize).max(1);
    points.into_iter().step_by(k).collect()
}

/// The T&T script's refinement of `init` (`run.py`): three ICP passes of
/// `prediction` (transformed by the current alignment, cropped) onto the
/// cropped GT — voxel-downsampled at τ with pairs within 80τ, at τ/2
/// within 20τ, then (uniformly thinned) within 2τ — each composed onto the
/// alignment. The script passes `ICPConvergenceCriteria(1e-6, 20)`, whose
/// second positional argument is the RMSE tolerance, so each pass runs
/// Open3D's default 30 iterations at most and stops when the fitness
/// changes by less than 1e-6; reproduced as such.
pub fn refine_alignment(
    prediction: &[Point],
    gt: &[Point],
    init: &Alignment,
    crop: Option<&CropVolume>,
    tau: f64,
) -> Result<Alignment, NodeError> {
    let inside = |p: &Point| crop.is_none_or(|c| c.contains(p));
    let target: Vec<Point> = gt.iter().copied().filter(inside).collect();
    let mut t = *init;
    for (voxel, max_dist) in [
        (Some(tau), 80.0 * tau),
        (Some(tau / 2.0), 20.0 * tau),
        (None, 2.0 * tau),
    ] {
        let source: Vec<Point> = prediction
            .iter()
            .map(|p| apply(&t, p))
            .filter(inside)
            .collect();
        let (source, target) = match voxel {
            Some(v) => (
                decimate(&source, v, Decimation::Voxel),
                decimate(&target, v, Decimation::Voxel),
            ),
            None => (uniform(source), uniform(target.clone())),
        };
        let update = icp(&source, &target, max_dist, 1e-6, 20.0, 30)?;
        t = compose(&update, &t);
    }
    Ok(t)
}

/// The T&T script's registration of a reconstruction's camera trajectory
/// to the GT's (`trajectory_alignment` in `registration.py`): the camera
/// centres of `ours` paired by index with those of the GT's COLMAP SfM
/// trajectory `theirs` mapped by `gt_trans`, and the similarity (with
/// scale) between them found by RANSAC over 6-pair samples with inliers
/// within `threshold` (the script: 0.2, `RANSACConvergenceCriteria(100000,
/// 100000)`); here 20 000 seeded samples, the best (most inliers, then the
/// lowest inlier RMSE) refitted on its inliers. The result takes the
/// reconstruction into the GT's frame, the start of [`refine_alignment`].
/// None when fewer than 3 pairs agree.
pub fn register_trajectory(
    ours: &[Point],
    theirs: &[Point],
    gt_trans: &Alignment,
    threshold: f64,
    seed: u64,
) -> Option<Alignment> {
    let n = ours.len().min(theirs.len());
    let target: Vec<Point> = theirs[..n].iter().map(|p| apply(gt_trans, p)).collect();
    let source = &ours[..n];
    if n < 3 {
        return None;
    }
    let inliers = |t: &Alignment| -> (Vec<usize>, f64) {
        let mut idx = Vec::new();
        let mut sq = 0.0;
        for (i, (s, d)) in source.iter().zip(&target).enumerate() {
            let q = apply(t, s);
            let e: f64 = (0..3).map(|a| (q[a] - d[a]).powi(2)).sum();
            if e <= threshold * threshold {
                idx.push(i);
                sq += e;
            }
        }
        let rmse = if idx.is_empty() {
            f64::INFINITY
        } else {
            (sq / idx.len() as f64).sqrt()
        };
        (idx, rmse)
    };
    let pick = |idx: &[usize]| -> Option<Alignment> {
        let a: Vec<Point> = idx.iter().map(|&i| source[i]).collect();
        let b: Vec<Point> = idx.iter().map(|&i| target[i]).collect();
        umeyama(&a, &b)
    };
    let better = |a: &(Vec<usize>, f64), b: &(Vec<usize>, f64)| {
        a.0.len() > b.0.len() || (a.0.len() == b.0.len() && a.1 < b.1)
    };
    // splitmix64: a seeded, portable sample order.
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let sample = n.min(6);
    let mut best: Option<(Alignment, (Vec<usize>, f64))> = None;
    for _ in 0..20_000 {
        let mut idx: Vec<usize> = Vec::with_capacity(sample);
        while idx.len() < sample {
            let i = (next() % n as u64) as usize;
            if !idx.contains(&i) {
                idx.push(i);
            }
        }
        let Some(t) = pick(&idx) else { continue };
        let score = inliers(&t);
        if best.as_ref().is_none_or(|(_, b)| better(&score, b)) {
            best = Some((t, score));
        }
        if best.as_ref().is_some_and(|(_, b)| b.0.len() == n) {
            break;
        }
    }
    let (t, (idx, _)) = best?;
    if idx.len() < 3 {
        return None;
    }
    // Refit on every inlier; keep it if it agrees at least as well.
    match pick(&idx) {
        Some(r) if inliers(&r).0.len() >= idx.len() => Some(r),
        _ => Some(t),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::tnt::read_alignment;

    #[test]
    fn a_trajectory_registers_to_the_gt_despite_wrong_cameras() {
        // GT COLMAP centres on a helix; ours = the same cameras in another
        // frame (rotated, scaled by 0.5, moved), 5 of 40 of them wrong.
        let theirs: Vec<Point> = (0..40)
            .map(|i| {
                let a = i as f64 * 0.3;
                [3.0 * a.cos(), 3.0 * a.sin(), 0.1 * i as f64]
            })
            .collect();
        let gt_trans = [
            [0.0, -2.0, 0.0, 1.0],
            [2.0, 0.0, 0.0, -4.0],
            [0.0, 0.0, 2.0, 0.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let ours_from_theirs = [
            [0.5, 0.0, 0.0, 7.0],
            [0.0, 0.0, -0.5, 1.0],
            [0.0, 0.5, 0.0, -2.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut ours: Vec<Point> = theirs.iter().map(|p| apply(&ours_from_theirs, p)).collect();
        for k in [3, 11, 20, 28, 35] {
            ours[k] = [ours[k][0] + 5.0, ours[k][1] - 3.0, ours[k][2] + 1.0];
        }
        let t = register_trajectory(&ours, &theirs, &gt_trans, 0.2, 7).unwrap();
        // It takes our cameras where gt_trans takes theirs.
        for (i, p) in theirs.iter().enumerate() {
            if [3, 11, 20, 28, 35].contains(&i) {
                continue;
            }
            let (a, b) = (apply(&t, &ours[i]), apply(&gt_trans, p));
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-9, "camera {i}: {a:?} vs {b:?}");
            }
        }
        assert_eq!(
            register_trajectory(&ours[..2], &theirs[..2], &gt_trans, 0.2, 7),
            None
        );
    }

    #[test]
    fn alignment_files_are_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("Barn_trans.txt");
        std::fs::write(&p, "0 -1 0 1\n1 0 0 2\n0 0 1 3\n0 0 0 1\n").unwrap();
        let t = read_alignment(&p).unwrap();
        assert_eq!(apply(&t, &[1.0, 0.0, 0.0]), [1.0, 3.0, 3.0]);
        std::fs::write(&p, "1 0 0 0\n0 1 0 0\n0 0 1 0\n").unwrap();
        let e = read_alignment(&p).unwrap_err().to_string();
        assert!(
            e.contains("Barn_trans.txt") && e.contains("16 numbers), found 12"),
            "{e}"
        );
        std::fs::write(&p, "1 0 0 0\n0 1 x 0\n0 0 1 0\n0 0 0 1\n").unwrap();
        let e = read_alignment(&p).unwrap_err().to_string();
        assert!(
            e.contains("Barn_trans.txt:2") && e.contains("`x` is not a number"),
            "{e}"
        );
        std::fs::write(&p, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n").unwrap();
        assert!(
            read_alignment(&p)
                .unwrap_err()
                .to_string()
                .contains("last row")
        );
    }

    /// A similarity a few degrees and a few per cent off.
    fn offset() -> Alignment {
        let (a, s) = (0.05f64, 1.02);
        [
            [s * a.cos(), -s * a.sin(), 0.0, 0.03],
            [s * a.sin(), s * a.cos(), 0.0, -0.02],
            [0.0, 0.0, s, 0.01],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// A closed, asymmetric bumpy blob (an ellipsoid with ripples) sampled
    /// on an `n_theta` x `2 n_theta` grid shifted by `shift` of a cell
    /// (n_theta = 60: about 0.01 between samples).
    fn surface(n_theta: usize, shift: f64) -> Vec<Point> {
        let mut pts = Vec::new();
        let n_phi = 2 * n_theta;
        for i in 0..n_theta {
            let theta = std::f64::consts::PI * (i as f64 + 0.5) / n_theta as f64;
            for j in 0..n_phi {
                let phi = 2.0 * std::f64::consts::PI * (j as f64 + shift) / n_phi as f64;
                let r = 1.0 + 0.1 * (3.0 * phi).sin() * (2.0 * theta).cos();
                pts.push([
                    0.3 * r * theta.sin() * phi.cos(),
                    0.2 * r * theta.sin() * phi.sin(),
                    0.15 * r * theta.cos(),
                ]);
            }
        }
        pts
    }

    fn max_error(t: &Alignment, reference: &Alignment, pts: &[Point]) -> f64 {
        pts.iter()
            .map(|p| {
                let (a, b) = (apply(t, p), apply(reference, p));
                ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn umeyama_recovers_a_similarity() {
        let src = surface(60, 0.0);
        let t = offset();
        let dst: Vec<Point> = src.iter().map(|p| apply(&t, p)).collect();
        let est = umeyama(&src, &dst).unwrap();
        assert!(max_error(&est, &t, &src) < 1e-9);
        assert!(umeyama(&src[..2], &dst[..2]).is_none());
        assert!(
            umeyama(&[[1.0; 3]; 5], &[[2.0; 3]; 5]).is_none(),
            "no spread"
        );
    }

    /// A prediction (its own sampling of the GT surface) misaligned by a
    /// small similarity: ICP and the script's refinement undo it (the
    /// refined alignment maps the prediction onto the GT).
    #[test]
    fn refinement_undoes_a_small_misalignment() {
        // GT every ~0.005, the prediction every ~0.01 on other samples.
        let gt = surface(120, 0.0);
        let off = offset();
        // The prediction is the GT moved by the inverse of `off`, so `off`
        // is the true alignment; start from the identity.
        let inv = {
            let m = nalgebra::Matrix4::from_fn(|r, c| off[r][c])
                .try_inverse()
                .unwrap();
            let mut a = IDENTITY;
            for (r, row) in a.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = m[(r, c)];
                }
            }
            a
        };
        let pred: Vec<Point> = surface(60, 0.37).iter().map(|p| apply(&inv, p)).collect();
        let before = max_error(&IDENTITY, &off, &pred);
        // ICP itself, run to convergence.
        let t = icp(&pred, &gt, 0.2, 1e-12, 1e-12, 100).unwrap();
        let converged = max_error(&t, &off, &pred);
        // The script's three passes, with its stopping rule.
        let refined = refine_alignment(&pred, &gt, &IDENTITY, None, 0.01).unwrap();
        let after = max_error(&refined, &off, &pred);
        eprintln!("before {before}, icp {converged}, refined {after}");
        assert!(before > 0.02, "{before}");
        // Point-to-point ICP ends within about a GT sample spacing.
        assert!(converged < 0.006, "{before} -> {converged}");
        assert!(after < 0.5 * before, "{before} -> {after}");
        // Nothing to pair: the alignment stays.
        let far: Vec<Point> = pred.iter().map(|p| [p[0] + 100.0, p[1], p[2]]).collect();
        assert_eq!(
            refine_alignment(&far, &gt, &IDENTITY, None, 0.01).unwrap(),
            IDENTITY
        );
    }

    #[test]
    fn crop_volume_selects_inside_the_polygon_and_range() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("Barn.json");
        // An L-shaped polygon in x/y, z in [0, 1].
        std::fs::write(
            &p,
            r#"{"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z",
                "axis_min": 0.0, "axis_max": 1.0, "version_major": 1, "version_minor": 0,
                "bounding_polygon": [[0,0,0],[2,0,0],[2,1,0],[1,1,0],[1,2,0],[0,2,0]]}"#,
        )
        .unwrap();
        let c = CropVolume::read(&p).unwrap();
        assert!(c.contains(&[0.5, 0.5, 0.5]));
        assert!(c.contains(&[1.5, 0.5, 1.0]));
        assert!(c.contains(&[0.5, 1.5, 0.0]));
        assert!(!c.contains(&[1.5, 1.5, 0.5]), "the notch of the L");
        assert!(!c.contains(&[0.5, 0.5, 1.5]), "above the range");
        assert!(!c.contains(&[-0.1, 0.5, 0.5]));
        assert!(!c.contains(&[f64::NAN, 0.5, 0.5]));

        std::fs::write(
            &p,
            r#"{"orthogonal_axis": "Z", "axis_min": 0, "axis_max": 1}"#,
        )
        .unwrap();
        let e = CropVolume::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("Barn.json") && e.contains("`bounding_polygon`"),
            "{e}"
        );
        std::fs::write(&p, "{").unwrap();
        assert!(
            CropVolume::read(&p)
                .unwrap_err()
                .to_string()
                .contains("not JSON")
        );
    }
}
