use std::sync::Arc;

use super::*;
use crate::synthetic::{SceneParams, SyntheticScene};

/// A small synthetic scene: views, exact depth with deterministic noise
/// (relative `noise`), an outlier patch on even views, and the pair lists.
fn scene(width: u32, height: u32, noise: f32) -> (Vec<View>, Vec<DepthMap>, Vec<Vec<usize>>) {
    let s = SyntheticScene::new(SceneParams {
        width,
        height,
        views: 5,
        neighbours: 4,
        seed: 11,
        ..Default::default()
    });
    let views: Vec<View> = (0..5).map(|i| s.render(i).unwrap()).collect();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut rand = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
    };
    let depths = views
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let mut d = (*v.gt_depth.clone().unwrap()).clone();
            for (p, x) in d.data.iter_mut().enumerate() {
                *x *= 1.0 + noise * rand();
                let (col, row) = (p as u32 % width, p as u32 / width);
                if i % 2 == 0 && col < width / 4 && row < height / 4 {
                    *x *= 1.1;
                }
            }
            d
        })
        .collect();
    (views, depths, s.neighbours.clone())
}

fn inputs<'a>(
    views: &'a [View],
    depths: &'a [DepthMap],
    pairs: &[Vec<usize>],
) -> Vec<StitchInput<'a>> {
    views
        .iter()
        .zip(depths)
        .zip(pairs)
        .map(|((view, depth), p)| StitchInput {
            view,
            depth,
            sources: p.clone(),
        })
        .collect()
}

fn assert_same(fast: &Stitched, plain: &Stitched) {
    assert_eq!(fast.steps, plain.steps);
    assert_eq!(fast.exponent, plain.exponent);
    assert_eq!(fast.fractions, plain.fractions);
    let (a, b) = (fast.maps.as_ref().unwrap(), plain.maps.as_ref().unwrap());
    for (r, (ma, mb)) in a.iter().zip(b).enumerate() {
        assert_eq!(ma.mask, mb.mask, "view {r}: masks differ");
        for (i, (da, db)) in ma.depth.iter().zip(&mb.depth).enumerate() {
            if ma.mask[i] {
                assert!(
                    (da - db).abs() <= 1e-5 * db.abs(),
                    "view {r} pixel {i}: {da} vs {db}"
                );
            }
        }
    }
    assert_eq!(fast.cloud.colors, plain.cloud.colors);
    for (p, q) in fast.cloud.positions.iter().zip(&plain.cloud.positions) {
        for a in 0..3 {
            assert!(
                (p[a] - q[a]).abs() <= 1e-4 * q[a].abs().max(1.0),
                "{p:?} vs {q:?}"
            );
        }
    }
}

/// `first_failing` finds what a binary search with `kept` finds, on
/// random reprojections near the thresholds, with NaN, zero and huge
/// errors, for every source count and several grids.
#[test]
fn first_failing_equals_the_binary_search() {
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut rand = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut scratch = Vec::new();
    for steps in [1, 4, 10, 16] {
        let grid = 1usize << steps;
        let tables: Vec<Thresholds> = (0..grid)
            .map(|j| Thresholds::at(grid_exponent(j, grid)))
            .collect();
        for case in 0..4000 {
            let n = 1 + case % 12;
            let reps: Vec<Reprojection> = (0..n)
                .map(|_| {
                    // Errors spanning the thresholds at e in [-2, 2]:
                    // dist in ~[5e-3, 500], rel in ~[1.5e-5, 1.5].
                    let pick = |lo: f64, hi: f64, r: f64| 10f64.powf(lo + (hi - lo) * r);
                    let special = rand();
                    let dist = if special < 0.03 {
                        f64::NAN
                    } else if special < 0.06 {
                        0.0
                    } else {
                        pick(-2.5, 2.8, rand())
                    };
                    let rel = if special > 0.97 {
                        f64::INFINITY
                    } else {
                        pick(-5.0, 0.3, rand())
                    };
                    Reprojection {
                        dist,
                        rel,
                        depth: 1.0,
                    }
                })
                .collect();
            let mut reps = reps;
            if case % 3 == 0 {
                // Put sources exactly on, and one ulp beside, a grid
                // threshold: where rounding decides.
                let j = 1 + (rand() * (grid - 1) as f64) as usize;
                let l = (rand() * LEVELS as f64) as usize;
                for (k, r) in reps.iter_mut().enumerate() {
                    let ulp = [0i64, 1, -1][k % 3];
                    let t = tables[j.min(grid - 1)];
                    if k % 2 == 0 {
                        r.dist = f64::from_bits((t.dist[l].to_bits() as i64 + ulp) as u64);
                        r.rel = t.rel[l] * 0.5;
                    } else {
                        r.rel = f64::from_bits((t.rel[l].to_bits() as i64 + ulp) as u64);
                        r.dist = t.dist[l] * 0.5;
                    }
                }
            }
            let (mut lo, mut hi) = (1, grid);
            while lo < hi {
                let mid = (lo + hi) / 2;
                if kept(&reps, &tables[mid]) {
                    lo = mid + 1;
                } else {
                    hi = mid;
                }
            }
            assert_eq!(
                first_failing(&reps, &tables, grid, &mut scratch),
                lo,
                "grid {grid}, {reps:?}"
            );
        }
    }
}

/// The optimised stitch (grid histograms, two passes) makes exactly the
/// reference transcription's decisions, at native and at 2x rescale,
/// with and without bisection.
#[test]
fn optimised_equals_plain_reference() {
    let (views, depths, pairs) = scene(64, 48, 0.004);
    let inp = inputs(&views, &depths, &pairs);
    let params = StitchParams {
        keep_maps: true,
        ..StitchParams::default()
    };
    let fast = dcc_stitch(&inp, &params).unwrap();
    let plain = dcc_stitch_reference(&inp, &params).unwrap();
    assert_eq!(fast.steps.len(), 10);
    assert!(!fast.cloud.is_empty());
    assert_same(&fast, &plain);

    // Half-resolution maps stitched at 2x; fewer sources for view 0.
    let half: Vec<DepthMap> = depths
        .iter()
        .map(|d| DepthMap {
            width: 32,
            height: 24,
            data: resize_linear(&d.data, 64, 48, 32, 24),
        })
        .collect();
    let mut pairs3 = pairs.clone();
    pairs3[0].truncate(3);
    let inp = inputs(&views, &half, &pairs3);
    let params = StitchParams {
        rescale: 2.0,
        keep_fraction: 0.4,
        keep_maps: true,
        ..StitchParams::default()
    };
    let fast = dcc_stitch(&inp, &params).unwrap();
    assert_eq!(fast.maps.as_ref().unwrap()[0].width, 64);
    assert_same(&fast, &dcc_stitch_reference(&inp, &params).unwrap());

    let fixed = StitchParams {
        fixed_exponent: Some(0.3),
        keep_maps: true,
        ..StitchParams::default()
    };
    let fast = dcc_stitch(&inp, &fixed).unwrap();
    assert!(fast.steps.is_empty());
    assert_eq!(fast.exponent, 0.3);
    assert_same(&fast, &dcc_stitch_reference(&inp, &fixed).unwrap());
}

/// Exact depth: nearly every pixel that the sources see is kept, the
/// bisection tightens the threshold, and the points lie on the surface.
#[test]
fn exact_depth_is_consistent_and_lands_on_the_surface() {
    let (views, depths, pairs) = scene(64, 48, 0.0);
    let inp = inputs(&views, &depths, &pairs);
    let out = dcc_stitch(&inp, &StitchParams::default()).unwrap();
    // Loose first step keeps well over p; the bisection raises e.
    assert!(
        out.steps[0].mean > 0.5 && out.steps[0].raised,
        "{:?}",
        out.steps[0]
    );
    assert!(out.exponent > 0.0, "{}", out.exponent);
    let frac = mean_fraction(&out.fractions);
    assert!((frac - 0.25).abs() < 0.05, "{frac}");
    // Every point projects into view 1 at its exact depth or is hidden there.
    let s = SyntheticScene::new(SceneParams {
        width: 64,
        height: 48,
        views: 5,
        neighbours: 4,
        seed: 11,
        ..Default::default()
    });
    let mut on_surface = 0;
    for p in &out.cloud.positions {
        let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let (u, v, z) = views[0].camera.project(&p).unwrap();
        let z0 = s.cast_depth(&views[0].camera, u, v).unwrap();
        if ((z - z0) / z0).abs() < 1e-3 {
            on_surface += 1;
        }
    }
    assert!(on_surface as f64 > 0.99 * out.cloud.len() as f64);
}

#[test]
fn bbox_crops_points_only() {
    let (views, depths, pairs) = scene(64, 48, 0.004);
    let inp = inputs(&views, &depths, &pairs);
    let all = dcc_stitch(&inp, &StitchParams::default()).unwrap();
    let z: Vec<f32> = all.cloud.positions.iter().map(|p| p[2]).collect();
    let mid = (z.iter().cloned().fold(f32::INFINITY, f32::min)
        + z.iter().cloned().fold(f32::NEG_INFINITY, f32::max))
        / 2.0;
    let b = [-1e9, -1e9, -1e9, 1e9, 1e9, mid as f64];
    let cropped = dcc_stitch(
        &inp,
        &StitchParams {
            bbox: Some(b),
            ..StitchParams::default()
        },
    )
    .unwrap();
    assert_eq!(cropped.exponent, all.exponent);
    let expect = z.iter().filter(|&&z| z as f64 <= mid as f64).count();
    assert_eq!(cropped.cloud.len(), expect);
    assert!(expect > 0 && expect < all.cloud.len());
}

fn sets(views: &[View], pairs: &[Vec<usize>]) -> Vec<ViewSet> {
    let arcs: Vec<Arc<View>> = views.iter().cloned().map(Arc::new).collect();
    pairs
        .iter()
        .enumerate()
        .map(|(i, p)| ViewSet {
            reference: arcs[i].clone(),
            neighbours: p.iter().map(|&j| arcs[j].clone()).collect(),
            scale: 1.0,
        })
        .collect()
}

fn run(sets: &[ViewSet], depths: &[DepthMap]) -> Result<(Stitched, Vec<String>), NodeError> {
    let s: Vec<&ViewSet> = sets.iter().collect();
    let d: Vec<&DepthMap> = depths.iter().collect();
    stitch_views(
        "stitch",
        &s,
        &d,
        10,
        &StitchParams::default(),
        Geometry::Exact,
    )
}

#[test]
fn bad_depth_values_are_no_depth_with_a_warning() {
    let (views, mut depths, pairs) = scene(64, 48, 0.004);
    let clean = run(&sets(&views, &pairs), &depths).unwrap().0;
    depths[2].data[0] = f32::NAN;
    depths[2].data[1] = f32::INFINITY;
    depths[2].data[2] = -3.0;
    let (out, warnings) = run(&sets(&views, &pairs), &depths).unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("stitch: view `00000002`: 3 depth values are NaN")),
        "{warnings:?}"
    );
    assert!(out.cloud.positions.iter().flatten().all(|x| x.is_finite()));
    assert!(
        (out.cloud.len() as f64 - clean.cloud.len() as f64).abs() < 0.02 * clean.cloud.len() as f64
    );
}

#[test]
fn empty_pair_list_and_single_source_warn() {
    let (views, depths, mut pairs) = scene(64, 48, 0.004);
    pairs[1].clear();
    pairs[3].truncate(1);
    let (out, warnings) = run(&sets(&views, &pairs), &depths).unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("view `00000001` has an empty pair list")),
        "{warnings:?}"
    );
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("view `00000003` has one source view")),
        "{warnings:?}"
    );
    assert_eq!(out.fractions[1], None);
    assert_eq!(out.fractions[3], Some(0.0));
    assert!(!out.cloud.is_empty());
}

#[test]
fn pair_list_naming_a_missing_view_is_an_error() {
    let (views, depths, pairs) = scene(64, 48, 0.004);
    // Stitch views 0..4 only; view 0's pair list names 00000004.
    let all = sets(&views, &pairs);
    let err = run(&all[..4], &depths[..4]).unwrap_err().to_string();
    assert!(
        err.contains("stitch: view `00000000`: its pair list names view `00000004`, which is not among the 4 stitched views"),
        "{err}"
    );
}

#[test]
fn mismatched_map_and_camera_sizes_are_errors() {
    let (views, mut depths, pairs) = scene(64, 48, 0.004);
    depths[3] = DepthMap::new(64, 20);
    let err = run(&sets(&views, &pairs), &depths).unwrap_err().to_string();
    assert!(
        err.contains("stitch: view `00000003`: depth map is 64x20")
            && err.contains("camera is 64x48"),
        "{err}"
    );
    let (views, mut depths, pairs) = scene(64, 48, 0.004);
    depths[1].data.pop();
    let err = run(&sets(&views, &pairs), &depths).unwrap_err().to_string();
    assert!(
        err.contains("view `00000001`: depth map of 64x48 holds 3071 values"),
        "{err}"
    );
    let (mut views, depths, pairs) = scene(64, 48, 0.004);
    views[2].image = Arc::new(RgbImage::new(10, 10));
    let err = run(&sets(&views, &pairs), &depths).unwrap_err().to_string();
    assert!(
        err.contains("view `00000002`: image is 10x10 but the camera is 64x48"),
        "{err}"
    );
}

#[test]
fn no_point_passing_is_an_empty_cloud_and_a_warning() {
    let (views, depths, pairs) = scene(64, 48, 0.004);
    let zero: Vec<DepthMap> = depths
        .iter()
        .map(|d| DepthMap::new(d.width, d.height))
        .collect();
    let (out, warnings) = run(&sets(&views, &pairs), &zero).unwrap();
    assert!(out.cloud.is_empty());
    assert!(
        warnings.iter().any(
            |w| w.contains("stitch: no point passed the consistency check")
                && w.contains("kept fractions: 00000000 0.0000")
        ),
        "{warnings:?}"
    );
}
