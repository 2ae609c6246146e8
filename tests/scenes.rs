//! Scene loaders on synthetic scenes written to disk: what the MVSNet and
//! COLMAP loaders read must be the cameras and images that were rendered.

use mvsflow_core::SourceNode;
use mvsflow_core::{NodeFactory, ParamValue, Params};
use mvsflow_nodes::io::colmap_scene::{self, ColmapScene};
use mvsflow_nodes::io::mvsnet_scene::{self, MvsnetScene};

use crate::common::{small_scene, write_colmap, write_mvsnet};

/// The descriptor's defaults with `dir` set, as validation would produce.
fn params(factory: &dyn NodeFactory, dir: &std::path::Path) -> Params {
    let mut p = Params::new();
    for spec in factory.descriptor().params {
        if let Some(d) = spec.default {
            p.insert(&spec.name, d);
        }
    }
    p.insert("dir", ParamValue::Path(dir.to_path_buf()));
    p
}

fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn mvsnet_folder_round_trip() {
    let scene = small_scene(4);
    let dir = tempfile::tempdir().unwrap();
    write_mvsnet(dir.path(), &scene);
    let loaded = MvsnetScene::open(&params(&mvsnet_scene::Factory, dir.path())).unwrap();
    assert_eq!(loaded.items().len(), 4);
    for (i, key) in loaded.items().iter().enumerate() {
        let vs = loaded.load_item(key).unwrap();
        let truth = scene.render(i).unwrap();
        let (a, b) = (&vs.reference.camera, &truth.camera);
        for (x, y) in a.cam_from_world.iter().zip(b.cam_from_world.iter()) {
            assert_close(*x, *y, 1e-9, "pose");
        }
        for (x, y) in a.pixel_from_cam.iter().zip(b.pixel_from_cam.iter()) {
            assert_close(*x, *y, 1e-9, "K");
        }
        assert_eq!(
            vs.reference.image.as_raw(),
            truth.image.as_raw(),
            "PNG images are lossless"
        );
        let nb: Vec<usize> = vs.neighbours.iter().map(|v| v.index).collect();
        assert_eq!(nb, scene.neighbours[i], "neighbours in pair.txt order");
        assert_eq!(vs.scale, 1.0);
    }
}

#[test]
fn colmap_model_round_trip_with_half_pixel_shift() {
    let scene = small_scene(4);
    let dir = tempfile::tempdir().unwrap();
    write_colmap(dir.path(), &scene);
    let loaded = ColmapScene::open(&params(&colmap_scene::Factory, dir.path())).unwrap();
    let names: Vec<&str> = loaded.items().iter().map(|k| k.name.as_str()).collect();
    assert_eq!(names, ["view_0", "view_1", "view_2", "view_3"]);
    for (i, key) in loaded.items().iter().enumerate() {
        let vs = loaded.load_item(key).unwrap();
        let truth = scene.render(i).unwrap();
        let (a, b) = (&vs.reference.camera, &truth.camera);
        // COLMAP's cx, cy are 0.5 larger; the loader must take it back off.
        for (x, y) in a.pixel_from_cam.iter().zip(b.pixel_from_cam.iter()) {
            assert_close(*x, *y, 1e-6, "K after the -0.5 shift");
        }
        for (x, y) in a.cam_from_world.iter().zip(b.cam_from_world.iter()) {
            assert_close(*x, *y, 1e-6, "pose from quaternion");
        }
        // The depth range comes from the sparse points' 1st/99th percentiles,
        // so it lies inside the exact depth range of the view.
        let (lo, hi) = vs.reference.depth_range.unwrap();
        let (tlo, thi) = truth.depth_range.unwrap();
        assert!(
            lo >= tlo * 0.99 && hi <= thi * 1.01 && lo < hi,
            "range {lo}..{hi} vs {tlo}..{thi}"
        );
        assert!(
            !vs.neighbours.is_empty(),
            "views sharing points are neighbours"
        );
    }
}
