use super::*;
use crate::scene::DepthMap;
use crate::world::material::Footprint;

const KINDS: [SceneKind; 4] = [
    SceneKind::Table,
    SceneKind::Facade,
    SceneKind::Room,
    SceneKind::Terrain,
];

fn ideal(world: &World, view: usize) -> Sensor {
    Sensor::draw(
        world.seed,
        view,
        world.exposure(&world.cameras[view]),
        false,
    )
}

/// Bilinear depth at (col, row); `None` if any tap is invalid or outside.
fn sample_depth(d: &DepthMap, col: f64, row: f64) -> Option<f64> {
    let (x0, y0) = (col.floor(), row.floor());
    if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= d.width as f64 || y0 + 1.0 >= d.height as f64 {
        return None;
    }
    let (fx, fy) = (col - x0, row - y0);
    let at = |x: f64, y: f64| d.data[y as usize * d.width as usize + x as usize] as f64;
    let taps = [
        at(x0, y0),
        at(x0 + 1.0, y0),
        at(x0, y0 + 1.0),
        at(x0 + 1.0, y0 + 1.0),
    ];
    if taps.iter().any(|&t| t <= 0.0) {
        return None;
    }
    // Depth edges: taps far apart are not one surface.
    let (lo, hi) = taps
        .iter()
        .fold((f64::MAX, 0f64), |a, &t| (a.0.min(t), a.1.max(t)));
    if hi > lo * 1.02 {
        return None;
    }
    Some(
        (taps[0] * (1.0 - fx) + taps[1] * fx) * (1.0 - fy)
            + (taps[2] * (1.0 - fx) + taps[3] * fx) * fy,
    )
}

/// Pixel (col, row) of `from` at depth `d`, seen by `to`: its pixel there
/// and its depth in `to`.
fn reproject(
    from: &Camera,
    to: &Camera,
    col: usize,
    row: usize,
    d: f64,
) -> Option<(f64, f64, f64)> {
    let k = from.pixel_from_cam;
    let pc = nalgebra::Vector4::new(
        (col as f64 - k[(0, 2)]) / k[(0, 0)] * d,
        (row as f64 - k[(1, 2)]) / k[(1, 1)] * d,
        d,
        1.0,
    );
    let pw = from.world_from_cam()? * pc;
    to.project(&Vector3::new(pw.x, pw.y, pw.z))
}

#[test]
fn deterministic_from_seed() {
    for kind in KINDS {
        let a = World::generate(kind, 3, 4, 48, 32);
        let b = World::generate(kind, 3, 4, 48, 32);
        let sa = Sensor::draw(a.seed, 1, 1.0, true);
        let (va, _) = a.render(1, a.cameras[1].clone(), &sa, 2).unwrap();
        let (vb, _) = b.render(1, b.cameras[1].clone(), &sa, 2).unwrap();
        assert_eq!(va.image, vb.image, "{kind:?}");
        assert_eq!(va.gt_depth, vb.gt_depth, "{kind:?}");
        let c = World::generate(kind, 4, 4, 48, 32);
        let (vc, _) = c.render(1, c.cameras[1].clone(), &sa, 2).unwrap();
        assert_ne!(va.image, vc.image, "{kind:?}: another seed, another scene");
    }
}

#[test]
fn every_kind_renders_a_textured_scene_in_front_of_its_cameras() {
    for kind in KINDS {
        let (mut usable, mut contrasted) = (0, 0);
        for seed in 0..4 {
            let world = World::generate(kind, seed, 6, 80, 60);
            assert!(world.triangles() > 50, "{kind:?} has geometry");
            let (view, stats) = world
                .render(2, world.cameras[2].clone(), &ideal(&world, 2), 1)
                .unwrap();
            let px = view.image.as_raw();
            let mean = px.iter().map(|&v| v as f64).sum::<f64>() / px.len() as f64;
            let std = (px.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>()
                / px.len() as f64)
                .sqrt();
            assert!(
                (15.0..240.0).contains(&mean),
                "{kind:?} seed {seed}: exposure puts the image mid-range: mean {mean}"
            );
            // A few scenes are near-featureless by design (a sparse table
            // on a faint floor before painted walls).
            if std > 8.0 {
                contrasted += 1;
            }
            if stats.valid > 0.4 && stats.back_facing < 0.02 {
                usable += 1;
            }
        }
        assert!(
            contrasted >= 3,
            "{kind:?}: most images have contrast (std > 8), {contrasted} of 4"
        );
        assert!(
            usable >= 2,
            "{kind:?}: most scenes are usable, {usable} of 4"
        );
    }
}

#[test]
fn depth_is_consistent_across_views() {
    for kind in KINDS {
        let world = World::generate(kind, 11, 6, 96, 72);
        let (r, n) = (2, 3);
        let (vr, _) = world
            .render(r, world.cameras[r].clone(), &ideal(&world, r), 1)
            .unwrap();
        let (vn, _) = world
            .render(n, world.cameras[n].clone(), &ideal(&world, n), 1)
            .unwrap();
        let (dr, dn) = (vr.gt_depth.unwrap(), vn.gt_depth.unwrap());
        let (cam_r, cam_n) = (&world.cameras[r], &world.cameras[n]);
        let mut errors = Vec::new();
        for row in (0..72).step_by(3) {
            for col in (0..96).step_by(3) {
                let d = dr.data[row * 96 + col] as f64;
                if d <= 0.0 {
                    continue;
                }
                let Some((c, rr, z)) = reproject(cam_r, cam_n, col, row, d) else {
                    continue;
                };
                if let Some(dz) = sample_depth(&dn, c, rr) {
                    // Occluded in the neighbour: its surface is nearer.
                    if dz > z * 0.98 {
                        errors.push((dz - z).abs() / z);
                    }
                }
            }
        }
        assert!(
            errors.len() > 50,
            "{kind:?}: views overlap ({} points)",
            errors.len()
        );
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        assert!(
            median < 2e-3,
            "{kind:?}: median relative depth error {median}"
        );
    }
}

#[test]
fn neighbours_are_scored_like_mvsnet_pairs() {
    for kind in KINDS {
        let world = World::generate(kind, 5, 8, 64, 48);
        let scores = world.neighbour_scores(&world.cameras, 3);
        assert!(
            !scores.iter().any(|&(j, _)| j == 3),
            "{kind:?}: never the reference itself"
        );
        assert!(
            scores.windows(2).all(|w| w[0].1 >= w[1].1),
            "{kind:?}: best first"
        );
        assert!(scores.iter().all(|&(_, s)| s > 0.0));
    }
    // A rig with one camera repeated has no baseline: no usable neighbour.
    let mut world = World::generate(SceneKind::Table, 5, 3, 64, 48);
    let c = world.cameras[0].clone();
    world.cameras = vec![c.clone(), c.clone(), c];
    assert!(
        world.neighbour_scores(&world.cameras, 0).is_empty(),
        "zero baseline scores nothing"
    );
}

#[test]
fn supersampling_smooths_edges_but_keeps_the_picture() {
    let world = World::generate(SceneKind::Table, 2, 4, 64, 48);
    let s = ideal(&world, 0);
    let (a, _) = world.render(0, world.cameras[0].clone(), &s, 1).unwrap();
    let (b, _) = world.render(0, world.cameras[0].clone(), &s, 3).unwrap();
    assert_eq!(
        a.gt_depth, b.gt_depth,
        "depth is the pixel centre's either way"
    );
    let diff: f64 = a
        .image
        .as_raw()
        .iter()
        .zip(b.image.as_raw())
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.image.as_raw().len() as f64;
    assert!(diff > 0.0 && diff < 20.0, "mean abs difference {diff}");
}

/// A surface point looks the same from two views (ideal camera, specular
/// lobes off): textures are solid, shading and soft shadows depend on the
/// point alone. Stereo has nothing to match otherwise. The neighbour's
/// colour is shaded at the exact reprojection rather than interpolated
/// from its image: detail a few pixels across (which photos have) would
/// make the interpolation, not the renderer, disagree.
#[test]
fn a_surface_point_has_one_colour_in_every_view() {
    for kind in KINDS {
        let mut world = World::generate(kind, 21, 6, 128, 96);
        world.materials.iter_mut().for_each(|m| m.specular = 0.0);
        let (r, n) = (2, 3);
        let (cam_r, cam_n) = (&world.cameras[r], &world.cameras[n]);
        let (wr, wn) = (
            cam_r.world_from_cam().unwrap(),
            cam_n.world_from_cam().unwrap(),
        );
        let (mut seen_r, mut seen_n) = (Vec::new(), Vec::new());
        for row in (2..94).step_by(2) {
            for col in (2..126).step_by(2) {
                let (ray_r, Some(hit), a) = world.trace(cam_r, &wr, col as f64, row as f64, 1.0)
                else {
                    continue;
                };
                let Some((c, rr, z)) = reproject(cam_r, cam_n, col, row, hit.t as f64) else {
                    continue;
                };
                if !(0.0..128.0).contains(&c) || !(0.0..96.0).contains(&rr) {
                    continue;
                }
                // Visible in the neighbour: its ray there hits the same point.
                let (ray_n, Some(there), _) = world.trace(cam_n, &wn, c, rr, 1.0) else {
                    continue;
                };
                if (there.t as f64 - z).abs() > 1e-3 * z {
                    continue;
                }
                // Averaged over the same footprint (a nearer or more
                // head-on view resolves finer detail, as a camera does):
                // the point's colour is what must agree.
                let footprint = Footprint {
                    centre: (ray_n.origin + ray_n.dir * there.t).cast::<f64>(),
                    ..world.footprint(&ray_r, &hit, hit.t as f64 / cam_r.pixel_from_cam[(0, 0)])
                };
                let b = world.shade_over(&ray_n, &there, &footprint);
                seen_r.extend_from_slice(a.as_slice());
                seen_n.extend_from_slice(b.as_slice());
            }
        }
        let samples = seen_r.len() / 3;
        assert!(samples > 100, "{kind:?}: overlap ({samples})");
        // Both developed by the reference's ideal camera (one exposure).
        let sensor = Sensor::draw(world.seed, r, world.exposure(cam_r), false);
        let (a, b) = (
            sensor.develop(&mut seen_r, samples, 1, (0.0, 0.0, 1.0)),
            sensor.develop(&mut seen_n, samples, 1, (0.0, 0.0, 1.0)),
        );
        let mut diffs: Vec<f64> = a
            .as_raw()
            .chunks_exact(3)
            .zip(b.as_raw().chunks_exact(3))
            .map(|(a, b)| {
                (0..3)
                    .map(|i| (a[i] as f64 - b[i] as f64).abs())
                    .sum::<f64>()
                    / 3.0
            })
            .collect();
        diffs.sort_by(f64::total_cmp);
        let median = diffs[diffs.len() / 2];
        let p90 = diffs[diffs.len() * 9 / 10];
        assert!(
            median < 0.5 && p90 < 1.0,
            "{kind:?}: colour differences median {median:.1}, 90th percentile {p90:.1} (8-bit levels)"
        );
    }
}
