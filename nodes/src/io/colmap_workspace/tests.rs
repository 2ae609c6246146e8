use super::*;
use crate::formats::colmap::{CameraModel, ColmapModel};
use crate::formats::colmap_dense::read_colmap_bin;
use crate::synthetic::{SceneParams, SyntheticScene};

type Writer<'w> = &'w mut dyn FnMut(&mut dyn Write) -> io::Result<()>;

fn file_sink(root: &Path) -> impl Fn(&Path, Writer) -> Result<(), NodeError> + Sync + '_ {
    move |rel, write| {
        let path = root.join(rel);
        mvsflow_core::output::write_atomic(&path, |w| write(w)).map_err(|e| NodeError::io(&path, e))
    }
}

#[test]
fn bin_round_trip_and_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.bin");
    let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
    let mut buf = Vec::new();
    write_colmap_bin(&mut buf, 4, 2, 3, &data).unwrap();
    assert!(buf.starts_with(b"4&2&3&"));
    assert_eq!(buf.len(), 6 + 24 * 4);
    std::fs::write(&p, &buf).unwrap();
    assert_eq!(read_colmap_bin(&p).unwrap(), (4, 2, 3, data));
    std::fs::write(&p, b"4&2&").unwrap();
    assert!(
        read_colmap_bin(&p)
            .unwrap_err()
            .to_string()
            .contains("W&H&C&")
    );
    std::fs::write(&p, b"1&1&1&ab").unwrap();
    assert!(
        read_colmap_bin(&p)
            .unwrap_err()
            .to_string()
            .contains("needs 4 bytes")
    );
}

#[test]
fn normals_of_a_plane_face_the_camera() {
    // The plane z = 2 + 0.5 x seen by K = (100, 0, 16; 0, 100, 12).
    let k = Matrix3::new(100.0, 0.0, 16.0, 0.0, 100.0, 12.0, 0.0, 0.0, 1.0);
    let (w, h) = (32u32, 24u32);
    let mut d = DepthMap::new(w, h);
    for row in 0..h {
        for col in 0..w {
            // z = 2 + 0.5 x, x = (col - cx)/fx z  =>  z = 2 / (1 - 0.5 (col - cx)/fx)
            let a = (col as f64 - 16.0) / 100.0;
            d.set(col, row, (2.0 / (1.0 - 0.5 * a)) as f32);
        }
    }
    d.set(5, 5, 0.0);
    let n = normals_from_depth(&d, &k);
    let plane = (w * h) as usize;
    let expect = Vector3::new(0.5, 0.0, -1.0).normalize();
    for i in [0usize, 37, 100, plane - 1] {
        let got = Vector3::new(n[i] as f64, n[plane + i] as f64, n[2 * plane + i] as f64);
        assert!((got - expect).norm() < 1e-4, "pixel {i}: {got:?}");
    }
    let hole = 5 * w as usize + 5;
    assert_eq!([n[hole], n[plane + hole], n[2 * plane + hole]], [0.0; 3]);
}

#[test]
fn workspace_round_trips_through_the_colmap_reader() {
    let scene = SyntheticScene::new(SceneParams {
        width: 64,
        height: 48,
        views: 3,
        neighbours: 2,
        seed: 2,
        ..Default::default()
    });
    let views: Vec<View> = (0..3).map(|i| scene.render(i).unwrap()).collect();
    // View 2 exported at half resolution, as a network depth would be.
    let half = {
        let g = views[2].gt_depth.as_ref().unwrap();
        let mut d = DepthMap::new(32, 24);
        for r in 0..24 {
            for c in 0..32 {
                d.set(c, r, g.get(2 * c, 2 * r));
            }
        }
        d
    };
    let depths = [
        views[0].gt_depth.as_deref().unwrap(),
        views[1].gt_depth.as_deref().unwrap(),
        &half,
    ];
    let exported: Vec<ExportView> = depths
        .iter()
        .zip(&views)
        .map(|(d, v)| export_view(d, v).unwrap())
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let sink = file_sink(dir.path());
    write_workspace(&exported, 4, &sink).unwrap();

    let model = ColmapModel::read(&dir.path().join("sparse")).unwrap();
    assert_eq!(model.cameras.len(), 3);
    for (i, v) in views.iter().enumerate() {
        let image = model
            .images
            .values()
            .find(|im| im.name == format!("{}.png", v.name))
            .unwrap();
        let cam = &model.cameras[&image.camera_id];
        assert_eq!(cam.model, CameraModel::PINHOLE);
        let k = v.camera.pixel_from_cam;
        let s = if i == 2 { 0.5 } else { 1.0 };
        assert_eq!(
            (cam.width, cam.height),
            ((64.0 * s) as u64, (48.0 * s) as u64)
        );
        // K unchanged (dense convention), scaled with the depth map.
        let want = [k[(0, 0)] * s, k[(1, 1)] * s, k[(0, 2)] * s, k[(1, 2)] * s];
        for (a, b) in cam.params.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{:?} vs {want:?}", cam.params);
        }
        let pose = image.cam_from_world().unwrap();
        assert!(
            (pose - v.camera.cam_from_world).abs().max() < 1e-12,
            "{pose} {}",
            v.camera.cam_from_world
        );
        assert!(!image.points2d.is_empty());

        let name = format!("{}.png", v.name);
        let (w, h, c, data) = read_colmap_bin(
            &dir.path()
                .join(format!("stereo/depth_maps/{name}.geometric.bin")),
        )
        .unwrap();
        assert_eq!((w, h, c), (depths[i].width, depths[i].height, 1));
        assert_eq!(data, depths[i].data);
        let (_, _, c, normals) = read_colmap_bin(
            &dir.path()
                .join(format!("stereo/normal_maps/{name}.geometric.bin")),
        )
        .unwrap();
        assert_eq!(c, 3);
        let plane = (w * h) as usize;
        let p = 100;
        let len = (0..3)
            .map(|k| normals[k * plane + p].powi(2))
            .sum::<f32>()
            .sqrt();
        assert!((len - 1.0).abs() < 1e-5);
        let img = image::open(dir.path().join("images").join(&name))
            .unwrap()
            .to_rgb8();
        assert_eq!(img.dimensions(), (w, h));
    }
    // Sparse points: every track has >= 2 views and its observations
    // reproject (with COLMAP's +0.5) onto the point.
    assert!(model.points.len() > 50, "{}", model.points.len());
    for p in model.points.values() {
        assert!(p.track.len() >= 2);
        for (image_id, idx) in &p.track {
            let image = &model.images[image_id];
            let obs = &image.points2d[*idx as usize];
            assert_eq!(obs.point3d_id, Some(p.id));
            let v = exported.iter().find(|e| e.file_name == image.name).unwrap();
            let (c, r, _) = v.camera.project(&Vector3::from(p.xyz)).unwrap();
            assert!((obs.xy[0] - (c + 0.5)).abs() < 1e-9 && (obs.xy[1] - (r + 0.5)).abs() < 1e-9);
        }
    }
    let cfg = std::fs::read_to_string(dir.path().join("stereo/fusion.cfg")).unwrap();
    assert_eq!(cfg, "00000000.png\n00000001.png\n00000002.png\n");
}

#[test]
fn invalid_depths_are_written_as_no_depth() {
    let scene = SyntheticScene::new(SceneParams {
        width: 32,
        height: 24,
        views: 2,
        neighbours: 1,
        ..Default::default()
    });
    let views: Vec<View> = (0..2).map(|i| scene.render(i).unwrap()).collect();
    let mut bad = (**views[0].gt_depth.as_ref().unwrap()).clone();
    for (i, v) in [f32::NAN, f32::INFINITY, -1.0, 0.0].into_iter().enumerate() {
        bad.data[i] = v;
    }
    let exported = vec![
        export_view(&bad, &views[0]).unwrap(),
        export_view(views[1].gt_depth.as_deref().unwrap(), &views[1]).unwrap(),
    ];
    let dir = tempfile::tempdir().unwrap();
    write_workspace(&exported, 4, &file_sink(dir.path())).unwrap();
    let bin = |sub: &str| {
        read_colmap_bin(
            &dir.path()
                .join(format!("stereo/{sub}/00000000.png.geometric.bin")),
        )
        .unwrap()
        .3
    };
    let depth = bin("depth_maps");
    assert_eq!(&depth[..4], &[0.0; 4]);
    assert_eq!(depth[4], bad.data[4]);
    let normals = bin("normal_maps");
    let plane = 32 * 24;
    for i in 0..4 {
        assert_eq!(
            [normals[i], normals[plane + i], normals[2 * plane + i]],
            [0.0; 3]
        );
    }
}

#[test]
fn mismatched_sizes_are_named() {
    let scene = SyntheticScene::new(SceneParams::default());
    let v = scene.render(0).unwrap();
    let err = export_view(&DepthMap::new(80, 20), &v)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("00000000") && err.contains("80x20") && err.contains("160x120"),
        "{err}"
    );
}
