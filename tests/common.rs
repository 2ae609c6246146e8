//! Shared helpers: running the CLI, and writing synthetic scenes to disk in
//! the MVSNet and COLMAP layouts (fixtures are generated, never downloaded).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use mvsflow_nodes::scene::Camera;
use mvsflow_nodes::synthetic::{SceneParams, SyntheticScene};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

pub fn project_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The binary under test: cargo's, or `MVSFLOW_BIN` when set (checkouts
/// sharing one target directory overwrite each other's `debug/mvsflow`).
pub fn mvsflow_bin() -> PathBuf {
    std::env::var_os("MVSFLOW_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_mvsflow")))
}

/// Run `mvsflow` with `args` from `cwd`.
pub fn mvsflow_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(mvsflow_bin())
        .args(args)
        .current_dir(cwd)
        .env_remove("RUST_LOG")
        .output()
        .expect("the mvsflow binary runs")
}

pub fn mvsflow(args: &[&str]) -> Output {
    mvsflow_in(&project_root(), args)
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failed run: non-zero exit, no panic, and the message on stderr.
pub fn expect_clean_failure(o: &Output) -> String {
    let err = stderr(o);
    assert!(
        !o.status.success(),
        "expected failure, got success.\nstdout: {}\nstderr: {err}",
        stdout(o)
    );
    assert!(!err.contains("panicked"), "must not panic:\n{err}");
    err
}

pub fn small_scene(views: usize) -> SyntheticScene {
    SyntheticScene::new(SceneParams {
        width: 64,
        height: 48,
        views,
        neighbours: views - 1,
        seed: 3,
        ..Default::default()
    })
}

fn matrix_rows(out: &mut String, m: &[f64], cols: usize) {
    for row in m.chunks(cols) {
        let items: Vec<String> = row.iter().map(|x| format!("{x:.17}")).collect();
        let _ = writeln!(out, "{}", items.join(" "));
    }
}

pub fn cam_txt(cam: &Camera, depth_min: f64, depth_max: f64) -> String {
    let mut s = String::from("extrinsic\n");
    let e: Vec<f64> = (0..4)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| cam.cam_from_world[(r, c)])
        .collect();
    matrix_rows(&mut s, &e, 4);
    s.push_str("\nintrinsic\n");
    let k: Vec<f64> = (0..3)
        .flat_map(|r| (0..3).map(move |c| (r, c)))
        .map(|(r, c)| cam.pixel_from_cam[(r, c)])
        .collect();
    matrix_rows(&mut s, &k, 3);
    let _ = writeln!(
        s,
        "\n{depth_min} {} 192 {depth_max}",
        (depth_max - depth_min) / 191.0
    );
    s
}

/// Write `scene` as an MVSNet folder: images/%08d.png, cams/, pair.txt.
pub fn write_mvsnet(dir: &Path, scene: &SyntheticScene) {
    write_mvsnet_scaled(dir, scene, 1.0);
}

/// [`write_mvsnet`] with every length times `s` (camera translations, depth
/// ranges): the same images of the scene made `s` times larger, e.g. in
/// DTU's millimetres.
pub fn write_mvsnet_scaled(dir: &Path, scene: &SyntheticScene, s: f64) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("cams")).unwrap();
    let n = scene.cameras.len();
    let mut pair = format!("{n}\n");
    for i in 0..n {
        let view = scene.render(i).unwrap();
        view.image
            .save(dir.join(format!("images/{i:08}.png")))
            .unwrap();
        let (lo, hi) = view.depth_range.unwrap();
        let mut camera = view.camera.clone();
        for r in 0..3 {
            camera.cam_from_world[(r, 3)] *= s;
        }
        std::fs::write(
            dir.join(format!("cams/{i:08}_cam.txt")),
            cam_txt(&camera, lo * s, hi * s),
        )
        .unwrap();
        let nb = &scene.neighbours[i];
        let _ = writeln!(pair, "{i}");
        let entries: Vec<String> = nb
            .iter()
            .enumerate()
            .map(|(r, j)| format!("{j} {}", 100 - r))
            .collect();
        let _ = writeln!(pair, "{} {}", nb.len(), entries.join(" "));
    }
    std::fs::write(dir.join("pair.txt"), pair).unwrap();
}

/// Write `scene` as an undistorted COLMAP workspace (images/, sparse/*.txt)
/// with sparse points sampled from the exact depth: PINHOLE cameras with
/// COLMAP's +0.5 pixel-centre convention.
pub fn write_colmap(dir: &Path, scene: &SyntheticScene) {
    let sparse = dir.join("sparse");
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(&sparse).unwrap();
    let views: Vec<_> = (0..scene.cameras.len())
        .map(|i| scene.render(i).unwrap())
        .collect();
    let mut cameras = String::from("# Camera list\n");
    // Non-contiguous ids, as COLMAP models often have.
    let id = |i: usize| 3 * i + 2;
    let mut obs: Vec<Vec<(f64, f64, i64)>> = vec![vec![]; views.len()];
    let mut points = String::new();
    let mut pid = 10u64;
    for (i, v) in views.iter().enumerate() {
        let k = v.camera.pixel_from_cam;
        let _ = writeln!(
            cameras,
            "{} PINHOLE {} {} {} {} {} {}",
            id(i),
            v.camera.width,
            v.camera.height,
            k[(0, 0)],
            k[(1, 1)],
            k[(0, 2)] + 0.5,
            k[(1, 2)] + 0.5
        );
        v.image
            .save(dir.join(format!("images/view_{i}.png")))
            .unwrap();
        // Sample sparse points from view i's exact depth.
        let depth = v.gt_depth.as_ref().unwrap();
        let wfc = v.camera.world_from_cam().unwrap();
        for row in (2..v.camera.height).step_by(9) {
            for col in (2..v.camera.width).step_by(9) {
                let d = depth.get(col, row) as f64;
                if d <= 0.0 {
                    continue;
                }
                let p = v.camera.backproject(&wfc, col as f64, row as f64, d);
                let mut track = Vec::new();
                for (j, w) in views.iter().enumerate() {
                    let Some((c, r, z)) = w.camera.project(&p) else {
                        continue;
                    };
                    if c < 0.0
                        || r < 0.0
                        || c > (w.camera.width - 1) as f64
                        || r > (w.camera.height - 1) as f64
                    {
                        continue;
                    }
                    let dz =
                        w.gt_depth
                            .as_ref()
                            .unwrap()
                            .get(c.round() as u32, r.round() as u32) as f64;
                    if (dz - z).abs() > 0.01 * z {
                        continue; // occluded in view j
                    }
                    track.push((id(j), obs[j].len()));
                    obs[j].push((c + 0.5, r + 0.5, pid as i64));
                }
                let t: Vec<String> = track.iter().map(|(a, b)| format!("{a} {b}")).collect();
                let _ = writeln!(
                    points,
                    "{pid} {} {} {} 128 128 128 0.5 {}",
                    p.x,
                    p.y,
                    p.z,
                    t.join(" ")
                );
                pid += 1;
            }
        }
    }
    let mut images = String::from("# Image list\n");
    for (i, v) in views.iter().enumerate() {
        let m = v.camera.cam_from_world;
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_fn(|a, b| m[(a, b)]));
        let q = UnitQuaternion::from_rotation_matrix(&r);
        let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let _ = writeln!(
            images,
            "{} {} {} {} {} {} {} {} {} view_{i}.png",
            id(i),
            q.w,
            q.i,
            q.j,
            q.k,
            t.x,
            t.y,
            t.z,
            id(i)
        );
        let o: Vec<String> = obs[i]
            .iter()
            .map(|(x, y, p)| format!("{x} {y} {p}"))
            .collect();
        let _ = writeln!(images, "{}", o.join(" "));
    }
    std::fs::write(sparse.join("cameras.txt"), cameras).unwrap();
    std::fs::write(sparse.join("images.txt"), images).unwrap();
    std::fs::write(sparse.join("points3D.txt"), points).unwrap();
}

/// Write a graph file into `dir` and return its path.
pub fn write_graph(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}
