use super::*;
use crate::formats::colmap::fixture::{image, model, write_binary, write_text};
use crate::io::view_select::testing::{params, write_image};
use mvsflow_core::ParamValue;
use nalgebra::{Matrix4, Rotation3};

const D_YAW: f64 = 0.3;

/// Four views, names sorted a..d but ids not (7, 2, 11, 30): a at x=-1
/// and b at 0 see 21 points at z = 10..12 (triangulation angle about
/// 5 degrees, the prior's peak); c at x=6 sees the 11 farthest (about
/// 30 degrees); d (rotated, SIMPLE_PINHOLE) sees none.
fn scene_model(distorted: bool) -> ColmapModel {
    let c1 = ColmapCamera {
        id: 1,
        model: CameraModel::PINHOLE,
        width: 8,
        height: 6,
        params: vec![10.0, 10.0, 4.5, 3.5],
    };
    let c5 = if distorted {
        ColmapCamera {
            id: 5,
            model: CameraModel::from_name("OPENCV").unwrap(),
            width: 8,
            height: 6,
            params: vec![12.0, 12.0, 4.5, 3.5, 0.1, 0.0, 0.0, 0.0],
        }
    } else {
        ColmapCamera {
            id: 5,
            model: CameraModel::SIMPLE_PINHOLE,
            width: 8,
            height: 6,
            params: vec![12.0, 4.5, 3.5],
        }
    };
    let yaw = [(D_YAW / 2.0).cos(), 0.0, (D_YAW / 2.0).sin(), 0.0];
    let images = vec![
        image(7, 1, "a.png", [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0]),
        image(2, 1, "b.png", [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        image(11, 5, "c.png", [1.0, 0.0, 0.0, 0.0], [-6.0, 0.0, 0.0]),
        image(30, 1, "d.png", yaw, [0.0, 0.0, 1.0]),
    ];
    let points: Vec<(u64, [f64; 3], &[u32])> = (0..=20u64)
        .map(|k| {
            let xyz = [
                0.1 * (k % 3) as f64 - 0.1,
                0.05 * (k % 2) as f64,
                10.0 + 0.1 * k as f64,
            ];
            let seen: &[u32] = if k >= 10 { &[7, 2, 11] } else { &[7, 2] };
            (1000 + 3 * k, xyz, seen)
        })
        .collect();
    model(vec![c1, c5], images, &points)
}

enum Layout {
    Text(&'static str),
    Binary(&'static str),
}

fn workspace(layout: Layout, distorted: bool) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let m = scene_model(distorted);
    match layout {
        Layout::Text(sub) => write_text(&dir.path().join(sub), &m),
        Layout::Binary(sub) => write_binary(&dir.path().join(sub), &m),
    }
    for (i, name) in ["a", "b", "c", "d"].iter().enumerate() {
        write_image(
            &dir.path().join(format!("images/{name}.png")),
            8,
            6,
            i as u8,
        );
    }
    dir
}

fn open(dir: &Path, set: &[(&str, ParamValue)]) -> Result<ColmapScene, NodeError> {
    let mut all = vec![("dir", ParamValue::Path(dir.to_path_buf()))];
    all.extend(set.iter().cloned());
    ColmapScene::open(&params(&Factory.descriptor(), &all))
}

fn neighbour_names(scene: &ColmapScene, item: usize) -> Vec<String> {
    let set = scene.load_item(&scene.items()[item]).unwrap();
    set.neighbours.iter().map(|v| v.name.clone()).collect()
}

fn close(a: (f64, f64), b: (f64, f64)) -> bool {
    (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9
}

#[test]
fn loads_cameras_depths_and_neighbours_in_every_layout() {
    for layout in [
        Layout::Text("sparse"),
        Layout::Binary("sparse"),
        Layout::Binary("sparse/0"),
        Layout::Text(""),
    ] {
        let dir = workspace(layout, false);
        let scene = open(dir.path(), &[]).unwrap();
        let names: Vec<&str> = scene.items().iter().map(|k| k.name.as_str()).collect();
        assert_eq!(names, ["a", "b", "c", "d"]);

        let a = scene.load_item(&scene.items()[0]).unwrap();
        let k = a.reference.camera.pixel_from_cam;
        assert_eq!(
            k,
            Matrix3::new(10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0),
            "cx, cy shifted by -0.5"
        );
        let mut pose = Matrix4::identity();
        pose[(0, 3)] = 1.0;
        assert_eq!(a.reference.camera.cam_from_world, pose);
        assert_eq!(
            (a.reference.camera.width, a.reference.camera.height),
            (8, 6)
        );
        assert_eq!(a.reference.index, 0);
        assert_eq!(a.scale, 1.0);
        // 21 depths 10.0, 10.1, ..., 12.0: numpy percentiles 1 and 99.
        assert!(
            close(a.reference.depth_range.unwrap(), (10.02, 11.98)),
            "{:?}",
            a.reference.depth_range
        );

        let c = scene.load_item(&scene.items()[2]).unwrap();
        assert_eq!(
            c.reference.camera.pixel_from_cam,
            Matrix3::new(12.0, 0.0, 4.0, 0.0, 12.0, 3.0, 0.0, 0.0, 1.0)
        );
        assert!(close(c.reference.depth_range.unwrap(), (11.01, 11.99)));

        let d = scene.load_item(&scene.items()[3]).unwrap();
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), D_YAW);
        let pose = d.reference.camera.cam_from_world;
        assert!((pose.fixed_view::<3, 3>(0, 0) - r.matrix()).abs().max() < 1e-12);
        assert_eq!(pose.fixed_view::<3, 1>(0, 3), Vector3::new(0.0, 0.0, 1.0));
        assert!(
            close(d.reference.depth_range.unwrap(), (10.02, 11.99)),
            "scene-wide range"
        );
        assert!(d.neighbours.is_empty());

        assert_eq!(neighbour_names(&scene, 0), ["b", "c"]);
        assert_eq!(neighbour_names(&scene, 1), ["a", "c"]);
        assert_eq!(
            neighbour_names(&scene, 2),
            ["b", "a"],
            "the smaller angle scores higher above 5 degrees"
        );
        assert!(scene.skipped_images().is_empty() && scene.unlisted_files().is_empty());
    }
}

#[test]
fn neighbour_count_min_shared_and_tnt_scale() {
    let dir = workspace(Layout::Binary("sparse"), false);
    let scene = open(dir.path(), &[("neighbours", ParamValue::Int(1))]).unwrap();
    assert_eq!(neighbour_names(&scene, 0), ["b"]);
    // a and b share 21 points, each of them shares only 11 with c.
    let scene = open(dir.path(), &[("min_shared", ParamValue::Int(12))]).unwrap();
    assert_eq!(neighbour_names(&scene, 0), ["b"]);
    assert!(neighbour_names(&scene, 2).is_empty());
    let scene = open(dir.path(), &[("scale", ParamValue::Str("tnt".into()))]).unwrap();
    let a = scene.load_item(&scene.items()[0]).unwrap();
    assert!((a.scale - 400.0 / 10.02).abs() < 1e-9);
}

#[test]
fn distorted_camera_is_rejected() {
    let dir = workspace(Layout::Text("sparse"), true);
    let e = open(dir.path(), &[]).err().unwrap().to_string();
    assert!(
        e.ends_with(
            "camera 5 uses OPENCV (distorted); undistort first with `colmap image_undistorter`"
        ),
        "{e}"
    );
}

#[test]
fn missing_and_unlisted_images_are_skipped() {
    let dir = workspace(Layout::Binary("sparse"), false);
    fs::remove_file(dir.path().join("images/c.png")).unwrap();
    write_image(&dir.path().join("images/extra/e.png"), 8, 6, 9);
    let scene = open(dir.path(), &[]).unwrap();
    let names: Vec<&str> = scene.items().iter().map(|k| k.name.as_str()).collect();
    assert_eq!(names, ["a", "b", "d"]);
    assert_eq!(scene.skipped_images(), ["c.png"]);
    assert_eq!(scene.unlisted_files(), ["extra/e.png"]);
    assert_eq!(neighbour_names(&scene, 0), ["b"]);
    assert_eq!(
        scene.load_item(&scene.items()[2]).unwrap().reference.index,
        2
    );

    for n in ["a", "b", "d"] {
        fs::remove_file(dir.path().join(format!("images/{n}.png"))).unwrap();
    }
    let e = open(dir.path(), &[]).err().unwrap().to_string();
    assert!(e.contains("none of the 4 images of the model"), "{e}");
}

#[test]
fn image_size_must_match_its_camera() {
    let dir = workspace(Layout::Text("sparse"), false);
    write_image(&dir.path().join("images/b.png"), 16, 12, 0);
    let scene = open(dir.path(), &[]).unwrap();
    let e = scene.load_item(&scene.items()[1]).unwrap_err().to_string();
    assert!(
        e.contains("b.png: image is 16x12, but its camera says 8x6"),
        "{e}"
    );
}

#[test]
fn truncated_model_and_missing_folders() {
    let dir = workspace(Layout::Binary("sparse"), false);
    let cams = dir.path().join("sparse/cameras.bin");
    let b = fs::read(&cams).unwrap();
    fs::write(&cams, &b[..57]).unwrap();
    let e = open(dir.path(), &[]).err().unwrap().to_string();
    assert!(
        e.ends_with("cameras.bin: truncated at byte 57 (camera 1 of 2)"),
        "{e}"
    );

    fs::remove_dir_all(dir.path().join("images")).unwrap();
    let e = open(dir.path(), &[]).err().unwrap().to_string();
    assert!(e.contains("images: image folder not found"), "{e}");
}

#[test]
fn output_names_from_image_paths() {
    assert_eq!(item_name("IMG_0001.JPG"), "IMG_0001");
    assert_eq!(item_name("cam0/0001.png"), "cam0_0001");
    assert_eq!(item_name("a.b.jpg"), "a.b");
}
