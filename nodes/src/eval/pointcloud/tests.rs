use super::*;

/// An n x n x n grid with unit spacing.
fn grid(n: usize) -> PointCloud {
    let mut c = PointCloud::default();
    for x in 0..n {
        for y in 0..n {
            for z in 0..n {
                c.positions.push([x as f32, y as f32, z as f32]);
                c.colors.push([0; 3]);
            }
        }
    }
    c
}

fn shifted(c: &PointCloud, d: [f32; 3]) -> PointCloud {
    let mut s = c.clone();
    for p in &mut s.positions {
        for k in 0..3 {
            p[k] += d[k];
        }
    }
    s
}

fn no_decimation() -> CloudEvalParams {
    CloudEvalParams {
        spacing: 0.0,
        ..Default::default()
    }
}

#[test]
fn cloud_against_itself_shifted_by_a_known_offset() {
    let gt = grid(6);
    // |d| = 0.3, less than half the grid spacing: each point's nearest
    // neighbour is its own shifted twin.
    let pred = shifted(&gt, [0.1, 0.2, -0.2]);
    let m = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
    assert!((m.accuracy - 0.3).abs() < 1e-6, "{}", m.accuracy);
    assert!((m.completeness - 0.3).abs() < 1e-6, "{}", m.completeness);
    assert!((m.overall - 0.3).abs() < 1e-6);
    assert_eq!((m.precision, m.recall, m.fscore), (1.0, 1.0, 1.0));
    let strict = CloudEvalParams {
        tau: 0.29,
        ..no_decimation()
    };
    let m = evaluate_clouds(&pred, &gt, &strict).unwrap();
    assert_eq!((m.precision, m.recall, m.fscore), (0.0, 0.0, 0.0));
    let same = evaluate_clouds(&gt, &gt, &no_decimation()).unwrap();
    assert_eq!((same.accuracy, same.completeness), (0.0, 0.0));
}

#[test]
fn partial_prediction_exact_precision_recall_and_outliers() {
    // GT: the 216-point grid. Prediction: its 36 points with x = 0, plus
    // 12 far points (at x = 50). Accuracy (outliers excluded) = 0;
    // completeness: GT points at x = k are k away.
    let gt = grid(6);
    let mut pred = PointCloud::default();
    for p in gt.positions.iter().filter(|p| p[0] == 0.0) {
        pred.positions.push(*p);
    }
    for i in 0..12 {
        pred.positions.push([50.0, i as f32, 0.0]);
    }
    pred.colors = vec![[0; 3]; pred.positions.len()];
    let m = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
    assert_eq!(m.accuracy, 0.0);
    assert_eq!(m.accuracy_outliers, 12.0 / 48.0);
    // x = 0..5 each 36 points: mean distance (0+1+2+3+4+5)/6 = 2.5.
    assert!((m.completeness - 2.5).abs() < 1e-12);
    assert_eq!(m.completeness_outliers, 0.0);
    // tau = 1: precision 36/48; recall: only x = 0 (distance 0 < 1).
    assert_eq!(m.precision, 0.75);
    assert!((m.recall - 1.0 / 6.0).abs() < 1e-12);
    let f = 2.0 * 0.75 * (1.0 / 6.0) / (0.75 + 1.0 / 6.0);
    assert!((m.fscore - f).abs() < 1e-12);

    // Clamped at max_dist = 3: completeness (0+1+2+3+3+3)/6 = 2.
    let clamp = CloudEvalParams {
        max_dist: 3.0,
        outliers: Outliers::Clamp,
        ..no_decimation()
    };
    let m = evaluate_clouds(&pred, &gt, &clamp).unwrap();
    assert!((m.completeness - 2.0).abs() < 1e-12);
    assert_eq!(m.completeness_outliers, 0.5);
    assert!((m.accuracy - 12.0 * 3.0 / 48.0).abs() < 1e-12);
    // Excluded at max_dist = 3: (0+1+2)/3 = 1.
    let excl = CloudEvalParams {
        max_dist: 3.0,
        ..no_decimation()
    };
    let m = evaluate_clouds(&pred, &gt, &excl).unwrap();
    assert!((m.completeness - 1.0).abs() < 1e-12);
}

#[test]
fn mask_limits_scored_prediction_points() {
    let gt = grid(4);
    let mut pred = shifted(&gt, [0.25, 0.0, 0.0]);
    pred.positions.push([100.0, 0.0, 0.0]);
    pred.colors.push([0; 3]);
    let mut p = no_decimation();
    p.mask.bounds = Some(([-1.0; 3], [10.0; 3]));
    let m = evaluate_clouds(&pred, &gt, &p).unwrap();
    assert_eq!(m.pred_points_scored, 64);
    assert!((m.accuracy - 0.25).abs() < 1e-6);
    assert_eq!(m.precision, 1.0);
    // A voxel mask built from the GT itself (voxel 1) also drops it.
    let (gt_pts, _) = finite_points(&gt);
    let mut p = no_decimation();
    p.mask.voxels = Some(VoxelSet::from_points(&gt_pts, 1.0));
    let m = evaluate_clouds(&pred, &gt, &p).unwrap();
    assert_eq!(m.pred_points_scored, 64);
}

/// T&T: a prediction in its own frame, aligned by the matrix and cropped
/// with the GT, scores as the GT itself.
#[test]
fn tnt_alignment_then_crop() {
    let gt = grid(4);
    // pred = T^-1 · gt with T a quarter turn about z plus a shift.
    let t = [
        [0.0, -1.0, 0.0, 1.0],
        [1.0, 0.0, 0.0, 2.0],
        [0.0, 0.0, 1.0, 3.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let mut pred = gt.clone();
    for p in &mut pred.positions {
        let (x, y, z) = (p[0] as f64 - 1.0, p[1] as f64 - 2.0, p[2] as f64 - 3.0);
        *p = [y as f32, -x as f32, z as f32];
    }
    let unaligned = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
    assert!(unaligned.accuracy > 0.5);
    let aligned = CloudEvalParams {
        alignment: Some(t),
        ..no_decimation()
    };
    let m = evaluate_clouds(&pred, &gt, &aligned).unwrap();
    assert!(m.accuracy < 1e-5 && m.completeness < 1e-5, "{m:?}");
    // Crop to x < 1.5 (z any): half of the 4x4x4 grid, both clouds.
    let cropped = CloudEvalParams {
        crop: Some(crate::formats::tnt::CropVolume {
            axis: 2,
            axis_min: -10.0,
            axis_max: 10.0,
            polygon: vec![[-10.0, -10.0], [1.5, -10.0], [1.5, 10.0], [-10.0, 10.0]],
        }),
        ..aligned
    };
    let m = evaluate_clouds(&pred, &gt, &cropped).unwrap();
    assert_eq!(
        (m.pred_points_scored, m.gt_points_scored),
        (32, 32),
        "{m:?}"
    );
    assert_eq!(m.fscore, 1.0);
}

/// A DTU ObsMask file written in code (compressed, as MATLAB -v7 saves
/// it): indexed `round((p - BB(1,:)) / Res)` column-major, half away
/// from zero; it masks the scored points.
#[test]
fn dtu_obs_mask_mat_file() {
    use crate::formats::matlab::write::{compressed, doubles, file, matrix};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ObsMask1_10.mat");
    // 3 x 2 x 2 voxels of side 2 from (10, 20, 30); true at (1, 0, 0)
    // and (2, 1, 1).
    let mut occ = vec![0u8; 12];
    occ[1] = 1;
    occ[2 + 3 * (1 + 2)] = 1;
    let bb = [10.0, 16.0, 20.0, 24.0, 30.0, 34.0]; // BB column-major: [min; max]
    let bytes = file(&[
        compressed(&matrix("BB", &[2, 3], 6, false, 9, &doubles(&bb))),
        compressed(&matrix("Res", &[1, 1], 6, false, 9, &doubles(&[2.0]))),
        compressed(&matrix("ObsMask", &[3, 2, 2], 9, true, 2, &occ)),
    ]);
    std::fs::write(&path, bytes).unwrap();
    let g = ObsGrid::from_mat(&path).unwrap();
    assert_eq!(g.dims, [3, 2, 2]);
    assert!(g.contains(&[12.0, 20.0, 30.0]));
    assert!(
        g.contains(&[12.999, 20.9, 30.9]),
        "rounds to voxel (1, 0, 0)"
    );
    assert!(
        !g.contains(&[13.0, 20.0, 30.0]),
        "1.5 rounds away from zero: voxel 2"
    );
    assert!(g.contains(&[14.0, 22.0, 32.0]));
    assert!(!g.contains(&[10.0, 20.0, 30.0]));
    assert!(!g.contains(&[8.9, 20.0, 30.0]), "index -1 is outside");
    assert!(!g.contains(&[16.0, 22.0, 32.0]), "index 3 is outside");
    assert!(!g.contains(&[f64::NAN, 20.0, 30.0]));

    let gt = grid(4);
    let pred = shifted(&gt, [0.0; 3]);
    let mut p = no_decimation();
    let here = [
        gt.positions[5][0] as f64,
        gt.positions[5][1] as f64,
        gt.positions[5][2] as f64,
    ];
    p.mask.grid = Some(ObsGrid {
        dims: [1, 1, 1],
        origin: here,
        res: 0.5,
        occupied: vec![true],
    });
    let m = evaluate_clouds(&pred, &gt, &p).unwrap();
    assert_eq!(m.pred_points_scored, 1, "only the point in the one voxel");

    // A file without the variables, and a malformed BB, say so.
    std::fs::write(
        &path,
        file(&[matrix("Res", &[1, 1], 6, false, 9, &doubles(&[2.0]))]),
    )
    .unwrap();
    let e = ObsGrid::from_mat(&path).unwrap_err().to_string();
    assert!(
        e.contains("ObsMask1_10.mat") && e.contains("no numeric variable `ObsMask`"),
        "{e}"
    );
    assert!(e.contains("found: Res"), "{e}");
    std::fs::write(
        &path,
        file(&[
            matrix("BB", &[1, 3], 6, false, 9, &doubles(&[0.0; 3])),
            matrix("Res", &[1, 1], 6, false, 9, &doubles(&[2.0])),
            matrix("ObsMask", &[3, 2, 2], 9, true, 2, &occ),
        ]),
    )
    .unwrap();
    let e = ObsGrid::from_mat(&path).unwrap_err().to_string();
    assert!(e.contains("`BB` is [1, 3], expected 2x3"), "{e}");
}

/// DTU's table plane from a MAT file: GT points below it leave
/// completeness and recall, not accuracy.
#[test]
fn dtu_plane_mat_file() {
    use crate::formats::matlab::write::{compressed, doubles, file, matrix};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("Plane1.mat");
    // z > 1.5: the two upper layers of a 4x4x4 grid (z = 2, 3).
    let plane = [0.0, 0.0, 2.0, -3.0];
    std::fs::write(
        &path,
        file(&[compressed(&matrix(
            "P",
            &[4, 1],
            6,
            false,
            9,
            &doubles(&plane),
        ))]),
    )
    .unwrap();
    let gp = GroundPlane::from_mat(&path).unwrap();
    assert_eq!(gp, GroundPlane(plane));
    assert!(gp.above(&[0.0, 0.0, 2.0]) && !gp.above(&[0.0, 0.0, 1.5]));

    // The prediction covers only the upper half: complete above the
    // plane, incomplete without it; accuracy is the same either way.
    let gt = grid(4);
    let mut pred = PointCloud::default();
    for (p, c) in gt.positions.iter().zip(&gt.colors) {
        if p[2] >= 2.0 {
            pred.positions.push(*p);
            pred.colors.push(*c);
        }
    }
    let without = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
    assert!(without.completeness > 0.4 && without.recall < 0.6);
    let p = CloudEvalParams {
        plane: Some(gp),
        ..no_decimation()
    };
    let with = evaluate_clouds(&pred, &gt, &p).unwrap();
    assert_eq!(with.completeness, 0.0);
    assert_eq!(with.recall, 1.0);
    assert_eq!(with.gt_points_scored, 32);
    assert_eq!(with.accuracy, without.accuracy);

    // Wrong files say what they hold.
    std::fs::write(
        &path,
        file(&[matrix("Q", &[1, 1], 6, false, 9, &doubles(&[2.0]))]),
    )
    .unwrap();
    let e = GroundPlane::from_mat(&path).unwrap_err().to_string();
    assert!(
        e.contains("Plane1.mat") && e.contains("no numeric variable `P`") && e.contains("found: Q"),
        "{e}"
    );
    std::fs::write(
        &path,
        file(&[matrix(
            "P",
            &[3, 1],
            6,
            false,
            9,
            &doubles(&[0.0, 0.0, 1.0]),
        )]),
    )
    .unwrap();
    let e = GroundPlane::from_mat(&path).unwrap_err().to_string();
    assert!(e.contains("expected 4 numbers"), "{e}");
}

#[test]
fn decimation_radius_and_voxel() {
    // Points 0.1 apart on a line: radius 0.25 keeps every third (0, 0.3, 0.6, 0.9).
    let line: Vec<Point> = (0..10).map(|i| [i as f64 * 0.1, 0.0, 0.0]).collect();
    let kept = decimate(&line, 0.25, Decimation::Radius);
    let xs: Vec<f64> = kept.iter().map(|p| (p[0] * 10.0).round() / 10.0).collect();
    assert_eq!(xs, vec![0.0, 0.3, 0.6, 0.9]);
    // No two kept points closer than the spacing, on a dense random-ish cloud.
    let dense: Vec<Point> = (0..2000)
        .map(|i| {
            let t = i as f64;
            [
                (t * 0.618).fract(),
                (t * 0.414).fract(),
                (t * 0.732).fract(),
            ]
        })
        .collect();
    let kept = decimate(&dense, 0.1, Decimation::Radius);
    for (i, a) in kept.iter().enumerate() {
        for b in &kept[i + 1..] {
            let d = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
            assert!(d >= 0.1, "{a:?} {b:?} {d}");
        }
    }
    // Voxel: 10 points in [0, 1) with side 0.5 -> 2 means.
    let v = decimate(&line, 0.5, Decimation::Voxel);
    assert_eq!(v.len(), 2);
    assert!(
        (v[0][0] - 0.2).abs() < 1e-12 && (v[1][0] - 0.7).abs() < 1e-12,
        "{v:?}"
    );
    assert_eq!(decimate(&line, 0.0, Decimation::Radius).len(), 10);
}

#[test]
fn nearest_distances_match_brute_force() {
    let reference: Vec<Point> = (0..500)
        .map(|i| {
            let t = i as f64;
            [
                (t * 0.37).sin() * 3.0,
                (t * 0.11).cos() * 2.0,
                (t * 0.05).fract(),
            ]
        })
        .collect();
    let queries: Vec<Point> = (0..200)
        .map(|i| {
            let t = i as f64 + 0.5;
            [
                (t * 0.21).cos() * 3.0,
                (t * 0.3).sin() * 2.0,
                (t * 0.07).fract(),
            ]
        })
        .collect();
    let fast = nearest_distances(&queries, &reference).unwrap();
    for (q, d) in queries.iter().zip(&fast) {
        let brute = reference
            .iter()
            .map(|r| (0..3).map(|k| (q[k] - r[k]).powi(2)).sum::<f64>().sqrt())
            .fold(f64::INFINITY, f64::min);
        assert!((brute - d).abs() < 1e-12, "{brute} {d}");
    }
}

#[test]
fn empty_and_non_finite_clouds() {
    let gt = grid(3);
    let m = evaluate_clouds(&PointCloud::default(), &gt, &no_decimation()).unwrap();
    assert!(m.accuracy.is_nan() && m.precision.is_nan());
    assert_eq!(
        (m.recall, m.fscore, m.completeness_outliers),
        (0.0, 0.0, 1.0)
    );
    let err = evaluate_clouds(&gt, &PointCloud::default(), &no_decimation())
        .unwrap_err()
        .to_string();
    assert!(err.contains("ground-truth cloud has no"), "{err}");
    let mut pred = gt.clone();
    pred.positions.push([f32::NAN, 0.0, 0.0]);
    pred.colors.push([0; 3]);
    let m = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
    assert_eq!(m.non_finite_points, (1, 0));
    assert_eq!(m.accuracy, 0.0);
}
