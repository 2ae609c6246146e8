//! Tests on tiny DTU and BlendedMVS folders written in each layout.

use std::fs;
use std::path::Path;

use mvsflow_core::ParamValue;
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

use super::dtu::split;
use super::*;
use crate::formats::pfm::write_pfm;
use crate::io::view_select::testing::{cam_text, params, write_image};

/// K of the depth maps' resolution (8x6).
fn k() -> Matrix3<f64> {
    Matrix3::new(10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0)
}

fn pose(id: usize) -> Matrix4<f64> {
    let r = Rotation3::from_axis_angle(&Vector3::y_axis(), 0.05 * id as f64);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m[(0, 3)] = -0.1 * id as f64;
    m[(2, 3)] = 2.0;
    m
}

/// Views 0-2, each with the two others as neighbours; view 2 lists one only.
const PAIR: &str = "3\n0\n2 1 9.0 2 5.0\n1\n2 0 9.0 2 4.0\n2\n1 0 3.0\n";

fn write_depth(path: &Path, w: u32, h: u32, z: f32) {
    fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut d = DepthMap::new(w, h);
    d.data.iter_mut().for_each(|v| *v = z);
    let mut f = fs::File::create(path).unwrap();
    write_pfm(&mut f, &d).unwrap();
}

/// A DTU training folder of two scans (`scan1_train`, and `scan2` named
/// as the full-resolution sets name them), lights 0-6, 32x24 images with
/// 8x6 depth maps (MVSNet's factor 4); pixel red = 10 * light + view.
fn dtu_fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    fs::create_dir_all(d.join("Cameras/train")).unwrap();
    fs::write(
        d.join("Cameras/pair.txt"),
        PAIR.replace(
            "1\n2 0 9.0 2 4.0\n2\n1 0 3.0",
            "1\n2 0 9.0 2 4.0\n2\n2 0 3.0 1 2.0",
        ),
    )
    .unwrap();
    for id in 0..3 {
        fs::write(
            d.join(format!("Cameras/train/{id:08}_cam.txt")),
            cam_text(&pose(id), &k(), "425.0 2.5"),
        )
        .unwrap();
    }
    for scan in ["scan1_train", "scan2"] {
        for id in 0..3u32 {
            for light in 0..7u32 {
                write_image(
                    &d.join(format!(
                        "Rectified/{scan}/rect_{:03}_{light}_r5000.png",
                        id + 1
                    )),
                    32,
                    24,
                    (10 * light + id) as u8,
                );
            }
            write_depth(
                &d.join(format!("Depths/{scan}/depth_map_{id:04}.pfm")),
                8,
                6,
                500.0 + id as f32,
            );
        }
    }
    dir
}

/// Two BlendedMVS scenes: `sceneA` at the top (the low-resolution set) and
/// `sceneB` nested in a subset folder (the full-resolution set); images
/// 8x6 like their depth maps; view v has depth 100 (v + 1).
fn blended_fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for scene in ["sceneA", "subset_0-29/sceneB/sceneB/sceneB"] {
        let s = dir.path().join(scene);
        fs::create_dir_all(s.join("cams")).unwrap();
        fs::write(s.join("cams/pair.txt"), PAIR).unwrap();
        for id in 0..3usize {
            fs::write(
                s.join(format!("cams/{id:08}_cam.txt")),
                cam_text(&pose(id), &k(), "1.0 0.01 192 3.0"),
            )
            .unwrap();
            write_image(
                &s.join(format!("blended_images/{id:08}.jpg")),
                8,
                6,
                id as u8,
            );
            write_image(
                &s.join(format!("blended_images/{id:08}_masked.jpg")),
                8,
                6,
                200,
            );
            write_depth(
                &s.join(format!("rendered_depth_maps/{id:08}.pfm")),
                8,
                6,
                100.0 * (id as f32 + 1.0),
            );
        }
    }
    dir
}

fn open(set: &[(&str, ParamValue)]) -> Result<TrainingSet, NodeError> {
    let mut all = vec![("augment", ParamValue::Bool(false))];
    all.extend(set.iter().cloned());
    TrainingSet::open(&params(&Factory.descriptor(), &all))
}

fn err(set: &[(&str, ParamValue)]) -> String {
    match open(set) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn path(p: &Path) -> ParamValue {
    ParamValue::Path(p.to_path_buf())
}

fn strs(v: &[&str]) -> ParamValue {
    ParamValue::StrList(v.iter().map(|s| s.to_string()).collect())
}

fn load(set: &TrainingSet, k: usize) -> (ViewSet, DepthMap) {
    set.sample(k, 7).unwrap()
}

#[test]
fn dtu_samples_are_scan_light_view_with_cameras_at_the_image_resolution() {
    let dir = dtu_fixture();
    let set = open(&[
        ("dtu", path(dir.path())),
        ("dtu_scans", strs(&["scan1", "2"])),
    ])
    .unwrap();
    // 2 scans x 7 lights x 3 references, in order (the trainer shuffles).
    assert_eq!(set.keys.len(), 42);
    assert_eq!(set.keys[0].name, "dtu-scan1-l0-00000000");
    assert_eq!(set.keys[41].name, "dtu-scan2-l6-00000002");
    let (views, depth) = load(&set, 4); // scan1, light 1, view 1
    assert_eq!(views.reference.name, "00000001");
    assert_eq!(views.neighbours.len(), 2);
    assert_eq!(views.scale, 1.0);
    // One light for all the views of the sample.
    for v in views.all() {
        assert_eq!(v.image.get_pixel(0, 0)[0] as usize, 10 + v.index);
        assert_eq!((v.camera.width, v.camera.height), (32, 24));
        // K for the 8x6 depth maps, times 4, no half-pixel shift.
        assert_eq!(v.camera.pixel_from_cam[(0, 0)], 40.0);
        assert_eq!(v.camera.pixel_from_cam[(1, 2)], 12.0);
    }
    // GT depth nearest-upsampled to the image.
    assert_eq!((depth.width, depth.height), (32, 24));
    assert!(depth.data.iter().all(|&z| z == 501.0));
}

#[test]
fn dtu_splits_lists_and_lights() {
    let dir = dtu_fixture();
    fs::write(dir.path().join("mine.txt"), "scan2\n\n# a comment\n").unwrap();
    let set = open(&[
        ("dtu", path(dir.path())),
        ("dtu_scans", strs(&["mine.txt"])),
        ("dtu_lights", ParamValue::FloatList(vec![3.0])),
    ])
    .unwrap();
    assert_eq!(set.keys.len(), 3);
    assert_eq!(set.keys[0].name, "dtu-scan2-l3-00000000");
    assert_eq!(split("train").unwrap().len(), 79);
    assert_eq!(split("cer-mvs").unwrap().len(), 84);
    assert_eq!(split("val").unwrap().len(), 18);
    assert_eq!(split("test").unwrap().len(), 22);
    // The splits never share a scan.
    let train = split("cer-mvs").unwrap();
    assert!(split("test").unwrap().iter().all(|s| !train.contains(s)));
    assert!(split("val").unwrap().iter().all(|s| !train.contains(s)));
}

#[test]
fn dtu_faults_name_the_file_or_the_entry() {
    let dir = dtu_fixture();
    let d = dir.path();
    let dtu = ("dtu", path(d));
    let scans = |s: &[&str]| ("dtu_scans", strs(s));
    // The default scan list (MVSNet's train split): scan2 is there, scan6 not.
    assert!(err(&[dtu.clone()]).contains("DTU scan `scan6` has no image folder"));
    let e = err(&[dtu.clone(), scans(&["scan7"])]);
    assert!(e.contains("scan7_train") && e.contains("Rectified"), "{e}");
    let e = err(&[dtu.clone(), scans(&["missing.txt"])]);
    assert!(e.contains("missing.txt") && e.contains("dtu_scans"), "{e}");
    let e = err(&[
        dtu.clone(),
        scans(&["scan1"]),
        ("dtu_lights", ParamValue::FloatList(vec![7.0])),
    ]);
    assert!(e.contains("0 to 6"), "{e}");
    let e = err(&[
        dtu.clone(),
        scans(&["scan1"]),
        ("neighbours", ParamValue::Int(3)),
    ]);
    assert!(
        e.contains("pair.txt") && e.contains("fewer than neighbours = 3"),
        "{e}"
    );
    fs::remove_file(d.join("Rectified/scan2/rect_002_5_r5000.png")).unwrap();
    let e = err(&[dtu.clone(), scans(&["scan2"])]);
    assert!(
        e.contains("rect_002_5_r5000.png") && e.contains("light 5"),
        "{e}"
    );
    fs::remove_file(d.join("Cameras/train/00000001_cam.txt")).unwrap();
    let e = err(&[dtu.clone(), scans(&["scan1"])]);
    assert!(e.contains("00000001_cam.txt"), "{e}");
    // Depth maps that are not a whole fraction of the images.
    let dir = dtu_fixture();
    write_depth(
        &dir.path().join("Depths/scan1_train/depth_map_0000.pfm"),
        7,
        6,
        1.0,
    );
    let e = err(&[("dtu", path(dir.path())), scans(&["scan1"])]);
    assert!(
        e.contains("depth map is 7x6 but image") && e.contains("32x24"),
        "{e}"
    );
    let e = err(&[]);
    assert!(e.contains("no training data"), "{e}");
}

#[test]
fn blendedmvs_finds_both_layouts_scales_to_the_median_and_skips_short_lists() {
    let dir = blended_fixture();
    let set = open(&[
        ("blendedmvs", path(dir.path())),
        ("neighbours", ParamValue::Int(2)),
    ])
    .unwrap();
    // View 2 lists one neighbour: left out in each scene.
    let names: Vec<&str> = set.keys.iter().map(|k| k.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "blendedmvs-sceneA-00000000",
            "blendedmvs-sceneA-00000001",
            "blendedmvs-sceneB-00000000",
            "blendedmvs-sceneB-00000001"
        ]
    );
    let (views, depth) = load(&set, 2);
    // Views 0, 1, 2 at depths 100, 200, 300: the median of all their pixels is 200.
    assert_eq!(views.scale, 3.0);
    assert_eq!(views.reference.image.get_pixel(0, 0)[0], 0);
    assert!(depth.data.iter().all(|&z| z == 100.0));
    let masked = open(&[
        ("blendedmvs", path(dir.path())),
        ("blendedmvs_scenes", strs(&["sceneB"])),
        ("blendedmvs_masked", ParamValue::Bool(true)),
    ])
    .unwrap();
    assert_eq!(masked.keys.len(), 2);
    let (views, _) = load(&masked, 0);
    assert!(
        views.reference.image.get_pixel(0, 0)[0] > 150,
        "the masked image"
    );
    let e = err(&[
        ("blendedmvs", path(dir.path())),
        ("blendedmvs_scenes", strs(&["sceneC"])),
    ]);
    assert!(e.contains("BlendedMVS scene `sceneC` not found"), "{e}");
    fs::remove_file(dir.path().join("sceneA/rendered_depth_maps/00000001.pfm")).unwrap();
    let e = err(&[("blendedmvs", path(dir.path()))]);
    assert!(e.contains("00000001.pfm") && e.contains("pair.txt:"), "{e}");
}

#[test]
fn weights_share_the_samples_and_the_list_is_seeded() {
    let dtu = dtu_fixture();
    let blended = blended_fixture();
    let both = |seed: i64| {
        open(&[
            ("dtu", path(dtu.path())),
            ("dtu_scans", strs(&["scan1"])),
            ("dtu_weight", ParamValue::Float(3.0)),
            ("blendedmvs", path(blended.path())),
            ("samples", ParamValue::Int(40)),
            ("seed", ParamValue::Int(seed)),
        ])
        .unwrap()
    };
    let set = both(0);
    let names: Vec<String> = set.keys.iter().map(|k| k.name.clone()).collect();
    assert_eq!(names.len(), 40);
    let from_dtu = names.iter().filter(|n| n.starts_with("dtu-")).count();
    assert_eq!(from_dtu, 30, "3:1 of 40");
    // 10 BlendedMVS samples from its 4 pairs: each pair 2 or 3 times, named apart.
    let unique: std::collections::HashSet<&String> = names.iter().collect();
    assert_eq!(unique.len(), 40);
    assert!(
        names
            .iter()
            .any(|n| n.starts_with("blendedmvs-") && n.ends_with("-3"))
    );
    // Mixed: the held-out tail is not one dataset.
    assert!(names[32..].iter().any(|n| n.starts_with("dtu-")));
    assert_eq!(both(0).keys, set.keys, "deterministic");
    assert_ne!(both(1).keys, set.keys, "seeded");
    assert_eq!(apportion(&[1.0, 1.0, 1.0], 10), vec![4, 3, 3]);
    assert_eq!(apportion(&[0.5, 0.25], 3), vec![2, 1]);
}

#[test]
fn samples_are_cropped_and_the_world_mixes_in() {
    let dir = dtu_fixture();
    let open_seed = |seed: i64| {
        open(&[
            ("dtu", path(dir.path())),
            ("dtu_scans", strs(&["scan1"])),
            ("dtu_lights", ParamValue::FloatList(vec![0.0])),
            ("world_weight", ParamValue::Float(1.0)),
            ("augment", ParamValue::Bool(true)),
            ("crop_width", ParamValue::Int(24)),
            ("crop_height", ParamValue::Int(16)),
            ("seed", ParamValue::Int(seed)),
        ])
        .unwrap()
    };
    let check = |set: &TrainingSet, k: usize, (views, depth): (ViewSet, DepthMap)| {
        assert_eq!(views.neighbours.len(), 2);
        for v in views.all() {
            assert_eq!(
                (v.image.width(), v.image.height()),
                (24, 16),
                "{}",
                set.keys[k]
            );
        }
        assert_eq!((depth.width, depth.height), (24, 16));
        assert!(depth.data.iter().any(|&z| z > 0.0));
    };
    let set = open_seed(0);
    // samples = 0: the 3 DTU pairs once, and as many world samples.
    assert_eq!(set.keys.len(), 6);
    let dtu = set
        .keys
        .iter()
        .position(|k| k.name.starts_with("dtu-"))
        .unwrap();
    check(&set, dtu, load(&set, dtu));
    // A 24x16 window of a 640x480 world render often keeps no two
    // neighbours' views of it inside, and a sample gives up after 32
    // draws: the first world sample that has a usable draw, over a few
    // seeds (any other error fails).
    let mut loaded = false;
    'seeds: for seed in 0..8 {
        let set = open_seed(seed);
        for k in (0..set.keys.len()).filter(|&k| set.keys[k].name.starts_with("world-")) {
            match set.sample(k, 7) {
                Ok(sample) => {
                    check(&set, k, sample);
                    loaded = true;
                    break 'seeds;
                }
                Err(e) => assert!(e.to_string().contains("no usable scene"), "{e}"),
            }
        }
    }
    assert!(
        loaded,
        "no world sample in 8 seeds x 3 samples had a usable draw"
    );
    let e = err(&[("world_weight", ParamValue::Float(1.0))]);
    assert!(e.contains("set `samples`"), "{e}");
}
