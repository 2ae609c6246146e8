//! `mvsflow eval` on PLY files, and the evaluators inside graphs.

use mvsflow_nodes::formats::ply::write_ply;
use mvsflow_nodes::scene::PointCloud;

use crate::common::{expect_clean_failure, mvsflow_in, stdout};

/// A 5 x 5 x 5 grid of unit spacing, shifted by `d`.
fn grid(d: [f32; 3]) -> PointCloud {
    let mut c = PointCloud::default();
    for x in 0..5 {
        for y in 0..5 {
            for z in 0..5 {
                c.positions
                    .push([x as f32 + d[0], y as f32 + d[1], z as f32 + d[2]]);
                c.colors.push([200, 100, 50]);
            }
        }
    }
    c
}

fn write(dir: &std::path::Path, name: &str, c: &PointCloud) {
    let mut f = std::fs::File::create(dir.join(name)).unwrap();
    write_ply(&mut f, c).unwrap();
}

#[test]
fn eval_cli_scores_a_shifted_cloud_exactly() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "gt.ply", &grid([0.0; 3]));
    // |offset| = 0.3: every point's nearest neighbour is its twin.
    write(dir.path(), "pred.ply", &grid([0.0, 0.3, 0.0]));
    let o = mvsflow_in(
        dir.path(),
        &[
            "eval",
            "--pred",
            "pred.ply",
            "--gt",
            "gt.ply",
            "--spacing",
            "0",
            "--tau",
            "0.5",
            "--json",
            "m.json",
        ],
    );
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let text = stdout(&o);
    for needle in [
        "accuracy",
        "completeness",
        "f_score",
        "100.00%",
        "wrote m.json",
    ] {
        assert!(text.contains(needle), "missing {needle}:\n{text}");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("m.json")).unwrap()).unwrap();
    let close = |k: &str, v: f64| {
        let got = json[k].as_f64().unwrap();
        assert!((got - v).abs() < 1e-6, "{k}: {got} != {v}");
    };
    close("accuracy", 0.3);
    close("completeness", 0.3);
    close("precision", 1.0);
    close("recall", 1.0);
    close("fscore", 1.0);
    assert_eq!(json["gt_points_scored"], 125);

    // tau below the offset: nothing is within it.
    let o = mvsflow_in(
        dir.path(),
        &[
            "eval",
            "--pred",
            "pred.ply",
            "--gt",
            "gt.ply",
            "--spacing",
            "0",
            "--tau",
            "0.25",
        ],
    );
    assert!(o.status.success());
    assert!(stdout(&o).contains("f_score       0.00%"), "{}", stdout(&o));

    // A mask box that keeps the x <= 1 slabs of the prediction (50 points).
    let o = mvsflow_in(
        dir.path(),
        &[
            "eval",
            "--pred",
            "pred.ply",
            "--gt",
            "gt.ply",
            "--spacing",
            "0",
            "--mask-box",
            "-1,-1,-1,1.5,10,10",
        ],
    );
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    assert!(
        stdout(&o).contains("(50 of 125 predicted"),
        "{}",
        stdout(&o)
    );
}

#[test]
fn eval_cli_names_missing_and_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "gt.ply", &grid([0.0; 3]));
    std::fs::write(
        dir.path().join("bad.ply"),
        "ply\nformat ascii 1.0\nelement vertex 2\n",
    )
    .unwrap();
    let o = mvsflow_in(
        dir.path(),
        &["eval", "--pred", "nope.ply", "--gt", "gt.ply"],
    );
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("predicted cloud") && err.contains("nope.ply"),
        "{err}"
    );
    let o = mvsflow_in(dir.path(), &["eval", "--pred", "gt.ply", "--gt", "bad.ply"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("ground-truth cloud") && err.contains("bad.ply") && err.contains("end_header"),
        "{err}"
    );
    let o = mvsflow_in(
        dir.path(),
        &["eval", "--pred", "gt.ply", "--gt", "gt.ply", "--tau", "0"],
    );
    let err = expect_clean_failure(&o);
    assert!(err.contains("--tau"), "{err}");
    assert_eq!(o.status.code(), Some(2));
    // A DTU plane file that is not a MAT file.
    std::fs::write(dir.path().join("Plane1.mat"), "not a mat file").unwrap();
    let o = mvsflow_in(
        dir.path(),
        &[
            "eval",
            "--pred",
            "gt.ply",
            "--gt",
            "gt.ply",
            "--plane-mat",
            "Plane1.mat",
        ],
    );
    let err = expect_clean_failure(&o);
    assert!(err.contains("Plane1.mat"), "{err}");
}

#[test]
fn evaluators_in_a_graph_have_exact_ground_truth() {
    // The exact depth scored against itself, and a stride-2 back-projection
    // of it against the full one (a subset of the GT points).
    let dir = tempfile::tempdir().unwrap();
    crate::common::write_graph(
        dir.path(),
        "exact.toml",
        r#"[graph]
name = "exact"

[nodes.scene]
type = "io.synthetic_scene"
views = 3
width = 64
height = 48
seed = 1

[nodes.eval]
type = "eval.depth"
inputs = { depth = "scene.depth", gt = "scene.depth" }

[nodes.summary]
type = "eval.depth_summary"
inputs = { metrics = "eval.metrics" }

[nodes.full]
type = "fusion.backproject"
inputs = { depth = "scene.depth", views = "scene.views" }

[nodes.sparse]
type = "fusion.backproject"
inputs = { depth = "scene.depth", views = "scene.views" }
stride = 2

[nodes.score]
type = "eval.pointcloud"
inputs = { points = "sparse.points", gt = "full.points" }
spacing = 0.0
tau = 0.05

[nodes.figure]
type = "io.metrics_png"
inputs = { metrics = "score.metrics" }
file = "eval/pointcloud.png"
"#,
    );
    let o = mvsflow_in(
        dir.path(),
        &["run", "exact.toml", "--out", "out", "--no-progress"],
    );
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("point-cloud evaluation"), "{text}");
    let read = |f: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.path().join("out").join(f)).unwrap()).unwrap()
    };
    let depth = read("eval/depth.json");
    assert_eq!(depth["summary"]["abs_rel"], 0.0);
    assert_eq!(depth["summary"]["rmse"], 0.0);
    assert_eq!(depth["summary"]["completeness"], 1.0);
    assert_eq!(
        depth["summary"]["within"],
        serde_json::json!([1.0, 1.0, 1.0])
    );
    assert_eq!(depth["summary"]["gt_pixels"], 3 * 64 * 48);
    let cloud = read("eval/pointcloud.json");
    assert_eq!(cloud["accuracy"], 0.0);
    assert_eq!(cloud["precision"], 1.0);
    assert_eq!(cloud["pred_points_scored"], 3 * 32 * 24);
    assert!(cloud["completeness"].as_f64().unwrap() > 0.0);
    assert!(dir.path().join("out/eval/pointcloud.png").is_file());
}

#[test]
fn eval_cli_aligns_and_crops_like_tanks_and_temples() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "gt.ply", &grid([0.0; 3]));
    // The prediction in its own frame: shifted by (10, 0, 0).
    write(dir.path(), "pred.ply", &grid([10.0, 0.0, 0.0]));
    std::fs::write(
        dir.path().join("scene_trans.txt"),
        "1 0 0 -10\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    // Keep x <= 1.5 and z in [0, 2]: 2 x 5 x 3 = 30 points of each cloud.
    std::fs::write(
        dir.path().join("scene.json"),
        r#"{"class_name": "SelectionPolygonVolume", "orthogonal_axis": "Z",
            "axis_min": 0.0, "axis_max": 2.0,
            "bounding_polygon": [[-1, -1, 0], [1.5, -1, 0], [1.5, 9, 0], [-1, 9, 0]]}"#,
    )
    .unwrap();
    let args = |extra: &[&'static str]| {
        let mut v = vec![
            "eval",
            "--pred",
            "pred.ply",
            "--gt",
            "gt.ply",
            "--spacing",
            "0",
            "--tau",
            "0.5",
            "--json",
            "m.json",
        ];
        v.extend_from_slice(extra);
        v
    };
    // Runs with these arguments: the JSON report and stdout.
    let score = |extra: &[&'static str]| {
        let o = mvsflow_in(dir.path(), &args(extra));
        assert!(o.status.success(), "{}", crate::common::stderr(&o));
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("m.json")).unwrap())
                .unwrap();
        (m, crate::common::stdout(&o))
    };
    let (m, _) = score(&["--align", "scene_trans.txt", "--crop", "scene.json"]);
    assert_eq!(m["accuracy"], 0.0, "{m}");
    assert_eq!(m["fscore"], 1.0, "{m}");
    assert_eq!(m["gt_points_scored"], 30, "{m}");
    // An alignment 0.3 off: --refine (the script's ICP passes) recovers it.
    std::fs::write(
        dir.path().join("off_trans.txt"),
        "1 0 0 -9.7\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    let off_args = ["--align", "off_trans.txt", "--crop", "scene.json"];
    let (off, _) = score(&off_args);
    assert!(
        (off["accuracy"].as_f64().unwrap() - 0.3).abs() < 1e-6,
        "{off}"
    );
    let (refined, text) = score(&[&off_args[..], &["--refine"]].concat());
    assert!(refined["accuracy"].as_f64().unwrap() < 1e-6, "{refined}");
    let tx = refined["alignment"][0][3].as_f64().unwrap();
    assert!((tx + 10.0).abs() < 1e-6, "{refined}");
    assert!(
        text.contains("alignment applied to the prediction"),
        "{text}"
    );
    // A bad alignment file names itself.
    std::fs::write(dir.path().join("bad.txt"), "1 0 0\n").unwrap();
    let o = mvsflow_in(dir.path(), &args(&["--align", "bad.txt"]));
    let err = expect_clean_failure(&o);
    assert!(err.contains("bad.txt") && err.contains("found 3"), "{err}");
}

/// `mvsflow bench dtu` end to end on a generated two-scan "DTU" (MVSNet
/// layout scans, STL clouds, ObsMask and Plane MAT files): a row per scan,
/// the mean beside the paper's; a second run resumes (nothing recomputed);
/// two shards fill one table; a missing GT file is named before anything runs.
/// The GT cloud of a small synthetic scene (its exact depth back-projected)
/// with every length times `s`, and the scene.
fn scene_cloud(views: usize) -> (mvsflow_nodes::synthetic::SyntheticScene, PointCloud, f64) {
    use crate::common::small_scene;
    let scene = small_scene(views);
    let rendered: Vec<_> = (0..views).map(|i| scene.render(i).unwrap()).collect();
    let items: Vec<_> = rendered
        .iter()
        .map(|v| (v.gt_depth.as_deref().unwrap(), v))
        .collect();
    let cloud = mvsflow_nodes::fusion::backproject::backproject(&items, 2).unwrap();
    let near = rendered[0]
        .gt_depth
        .as_ref()
        .unwrap()
        .valid_range()
        .unwrap()
        .0;
    (scene, cloud, near as f64)
}

/// A generated two-scan DTU under `root`: the evaluation scans 1 and 4 in
/// the MVSNet layout (`root/dtu`), their STL clouds, observation masks and
/// table planes in DTU's `MVS Data` layout (`root/MVS Data`).
pub(crate) fn dtu_fixture(root: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    use crate::common::write_mvsnet_scaled;
    use mvsflow_nodes::formats::matlab::write::{compressed, doubles, file, matrix};
    let (data, gt) = (root.join("dtu"), root.join("MVS Data"));
    let (scene, mut cloud, near) = scene_cloud(3);
    // In DTU's millimetres: the nearest surface at about 425.
    let s = 425.0 / near;
    for p in &mut cloud.positions {
        p.iter_mut().for_each(|v| *v *= s as f32);
    }
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for p in &cloud.positions {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a] as f64 - 1.0);
            hi[a] = hi[a].max(p[a] as f64 + 1.0);
        }
    }
    // Every voxel observed; every point above the plane z = min z - 5.
    let res = 10.0;
    let dims: Vec<i32> = (0..3)
        .map(|a| ((hi[a] - lo[a]) / res).ceil() as i32 + 1)
        .collect();
    let occupied = vec![1u8; dims.iter().product::<i32>() as usize];
    let bb = [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]];
    std::fs::create_dir_all(gt.join("Points/stl")).unwrap();
    std::fs::create_dir_all(gt.join("ObsMask")).unwrap();
    for n in [1, 4] {
        write_mvsnet_scaled(&data.join(format!("scan{n}")), &scene, s);
        write(
            &gt.join("Points/stl"),
            &format!("stl{n:03}_total.ply"),
            &cloud,
        );
        let mask = file(&[
            compressed(&matrix("BB", &[2, 3], 6, false, 9, &doubles(&bb))),
            compressed(&matrix("Res", &[1, 1], 6, false, 9, &doubles(&[res]))),
            compressed(&matrix("ObsMask", &dims, 9, true, 2, &occupied)),
        ]);
        std::fs::write(gt.join(format!("ObsMask/ObsMask{n}_10.mat")), mask).unwrap();
        let plane = file(&[matrix(
            "P",
            &[4, 1],
            6,
            false,
            9,
            &doubles(&[0.0, 0.0, 1.0, 5.0 - lo[2]]),
        )]);
        std::fs::write(gt.join(format!("ObsMask/Plane{n}.mat")), plane).unwrap();
    }
    (data, gt)
}

/// The bench options of the tests: the bundled model, the smallest settings.
pub(crate) fn bench_args(graph: &str) -> Vec<String> {
    let root = crate::common::project_root();
    [
        "--graph",
        &root.join("graphs").join(graph).display().to_string(),
        // The bundled model (trained on scenes like these): a cloud to score.
        "--weights",
        &root
            .join("models/demo-synthetic.safetensors")
            .display()
            .to_string(),
        "--set",
        "iterations=1",
        "--no-progress",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[test]
fn dtu_benchmark_runner_scores_every_scan() {
    use crate::common::mvsflow;
    let tmp = tempfile::tempdir().unwrap();
    let (data, gt) = dtu_fixture(tmp.path());
    let bench = |out: &str, extra: &[&str]| {
        let out = tmp.path().join(out);
        let mut args = vec![
            "bench".to_string(),
            "dtu".into(),
            "--data".into(),
            data.display().to_string(),
            "--gt".into(),
            gt.display().to_string(),
            "--scans".into(),
            "1,4".into(),
            "--out".into(),
            out.display().to_string(),
            "--set".into(),
            "neighbours=2".into(),
        ];
        args.extend(bench_args("cer-mvs-dtu.toml"));
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        (mvsflow(&args), out)
    };
    let (o, out) = bench("all", &[]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("scan1: accuracy") && text.contains("scan4: accuracy"),
        "{text}"
    );
    let md = std::fs::read_to_string(out.join("dtu.md")).unwrap();
    for needle in [
        "| scan1 |",
        "| scan4 |",
        "**mean of 2**",
        "| CER-MVS paper (Table 2) | 0.359 | 0.305 | 0.332 |",
    ] {
        assert!(md.contains(needle), "missing {needle}:\n{md}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("dtu.json")).unwrap()).unwrap();
    // The scores are the DTU protocol's on the written cloud: the scan's
    // mask and plane, 0.2 mm, 20 mm.
    {
        use mvsflow_nodes::eval::cloud::Decimation;
        use mvsflow_nodes::eval::pointcloud::{
            CloudEvalParams, GroundPlane, ObsGrid, ObservationMask, Outliers, evaluate_clouds,
        };
        use mvsflow_nodes::formats::ply::read_ply;
        let m = evaluate_clouds(
            &read_ply(&out.join("scan4/points.ply")).unwrap(),
            &read_ply(&gt.join("Points/stl/stl004_total.ply")).unwrap(),
            &CloudEvalParams {
                spacing: 0.2,
                decimation: Decimation::Radius,
                max_dist: 20.0,
                outliers: Outliers::Exclude,
                tau: 1.0,
                mask: ObservationMask {
                    grid: Some(ObsGrid::from_mat(&gt.join("ObsMask/ObsMask4_10.mat")).unwrap()),
                    ..ObservationMask::default()
                },
                plane: Some(GroundPlane::from_mat(&gt.join("ObsMask/Plane4.mat")).unwrap()),
                alignment: None,
                crop: None,
                refine: false,
            },
        )
        .unwrap();
        let scan4 = &json["scans"][1];
        assert_eq!(scan4["scan"], 4);
        // Means of parallel sums: equal up to the order of additions.
        let close = |k: &str, v: f64| {
            let x = scan4[k].as_f64().unwrap();
            assert!((x - v).abs() <= 1e-9 * v.abs(), "{k}: {x} vs {v}");
        };
        close("accuracy", m.accuracy);
        close("completeness", m.completeness);
        assert!(
            m.accuracy.is_finite() && m.completeness.is_finite(),
            "{md}\n{text}"
        );
    }
    // The report: the table, each scan linked to its own report (with its metrics).
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(
        html.contains("Benchmark: <code>dtu.json</code>"),
        "no table in the report"
    );
    assert!(html.contains("<a href=\"scan1/report.html\">scan1</a>"));
    let scan = std::fs::read_to_string(out.join("scan1/report.html")).unwrap();
    assert!(scan.contains("Point cloud: <code>eval/cloud.json</code>"));
    // Resumed: scored scans are not run again.
    let (o, _) = bench("all", &[]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    assert!(
        stdout(&o).contains("scan1: scored already")
            && stdout(&o).contains("scan4: scored already")
            && !stdout(&o).contains("reconstructing"),
        "{}",
        stdout(&o)
    );
    // Two shards, one table.
    let (o, out) = bench("sharded", &["--shard", "0/2"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let md = std::fs::read_to_string(out.join("dtu.md")).unwrap();
    assert!(md.contains("Not scored yet (1): scan4"), "{md}");
    // The gather job refuses while a shard has not finished.
    let (o, _) = bench("sharded", &["--gather"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("1 of the benchmark's scenes not scored") && err.contains("scan4"),
        "{err}"
    );
    let (o, out) = bench("sharded", &["--shard", "1/2"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let md = std::fs::read_to_string(out.join("dtu.md")).unwrap();
    assert!(
        md.contains("**mean of 2**") && !md.contains("Not scored"),
        "{md}"
    );
    std::fs::remove_file(out.join("dtu.md")).unwrap();
    let (o, _) = bench("sharded", &["--gather"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    assert!(!stdout(&o).contains("reconstructing"), "{}", stdout(&o));
    assert_eq!(std::fs::read_to_string(out.join("dtu.md")).unwrap(), md);
    // A missing GT file is named before any scan runs.
    std::fs::remove_file(gt.join("ObsMask/Plane4.mat")).unwrap();
    let (o, out) = bench("missing", &[]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("Plane4.mat"), "{err}");
    assert!(!out.join("scan1").exists(), "nothing ran");
}

/// A 4x4 similarity as rows: rotation about z by `angle`, scale `s`, translation `t`.
fn similarity(angle: f64, s: f64, t: [f64; 3]) -> [[f64; 4]; 4] {
    let (sin, cos) = angle.sin_cos();
    [
        [s * cos, -s * sin, 0.0, t[0]],
        [s * sin, s * cos, 0.0, t[1]],
        [0.0, 0.0, s, t[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

#[test]
fn tnt_benchmark_runner_scores_scenes_with_gt_and_writes_the_submission() {
    use crate::common::{mvsflow, write_mvsnet};
    use mvsflow_nodes::eval::cloud::Decimation;
    use mvsflow_nodes::eval::pointcloud::{
        CloudEvalParams, ObservationMask, Outliers, evaluate_clouds,
    };
    use mvsflow_nodes::formats::ply::read_ply;
    use mvsflow_nodes::formats::tnt::{CropVolume, read_log};
    let tmp = tempfile::tempdir().unwrap();
    let (data, gt) = (tmp.path().join("tnt"), tmp.path().join("eval"));
    let (scene, cloud, _) = scene_cloud(3);
    // Barn (training: GT here) as the MVSNet release nests it, Family
    // (intermediate: GT withheld) flat.
    write_mvsnet(&data.join("training/Barn"), &scene);
    write_mvsnet(&data.join("Family"), &scene);
    // The GT in its own frame: the reconstruction's frame rotated, scaled
    // by 2 and moved; `_trans.txt` takes the reconstruction there.
    let t = similarity(0.3, 2.0, [5.0, -1.0, 0.5]);
    let mut gt_cloud = cloud.clone();
    for p in &mut gt_cloud.positions {
        let q = [p[0] as f64, p[1] as f64, p[2] as f64];
        for (r, out) in p.iter_mut().enumerate() {
            *out = (t[r][0] * q[0] + t[r][1] * q[1] + t[r][2] * q[2] + t[r][3]) as f32;
        }
    }
    let barn = gt.join("Barn");
    std::fs::create_dir_all(&barn).unwrap();
    write(&barn, "Barn.ply", &gt_cloud);
    let rows: Vec<String> = t
        .iter()
        .map(|r| {
            r.iter()
                .map(|x| format!("{x:.12}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    std::fs::write(barn.join("Barn_trans.txt"), rows.join("\n")).unwrap();
    // A crop around the GT in x-y, all of z.
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in &gt_cloud.positions {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a] as f64 - 0.1);
            hi[a] = hi[a].max(p[a] as f64 + 0.1);
        }
    }
    let crop = serde_json::json!({
        "class_name": "SelectionPolygonVolume",
        "orthogonal_axis": "Z",
        "axis_min": -1e3,
        "axis_max": 1e3,
        "bounding_polygon": [[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0], [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]],
        "version_major": 1,
        "version_minor": 0,
    });
    std::fs::write(barn.join("Barn.json"), crop.to_string()).unwrap();
    // Truck: the same GT, but our cameras are not in the frame its
    // `_trans.txt` starts from; its `_COLMAP_SfM.log` has the cameras in
    // that frame (ours moved by `a`), and the runner registers ours to them
    // first, as the official script does.
    let m4 = |t: [[f64; 4]; 4]| nalgebra::Matrix4::from_fn(|r, c| t[r][c]);
    let rows4 = |m: nalgebra::Matrix4<f64>| -> [[f64; 4]; 4] {
        std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
    };
    let a = m4(similarity(-0.7, 0.5, [1.0, 2.0, 3.0]));
    let truck_trans = rows4(m4(t) * a.try_inverse().unwrap());
    let truck = gt.join("Truck");
    write_mvsnet(&data.join("Truck"), &scene);
    std::fs::create_dir_all(&truck).unwrap();
    write(&truck, "Truck.ply", &gt_cloud);
    std::fs::write(truck.join("Truck.json"), crop.to_string()).unwrap();
    let text: Vec<String> = truck_trans
        .iter()
        .map(|r| {
            r.iter()
                .map(|x| format!("{x:.15}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    std::fs::write(truck.join("Truck_trans.txt"), text.join("\n")).unwrap();
    let colmap: Vec<mvsflow_nodes::formats::tnt::LogPose> = scene
        .cameras
        .iter()
        .enumerate()
        .map(|(i, c)| mvsflow_nodes::formats::tnt::LogPose {
            metadata: [i as i64, i as i64, 0],
            world_from_cam: rows4(a * c.cam_from_world.try_inverse().unwrap()),
        })
        .collect();
    let mut log = Vec::new();
    mvsflow_nodes::formats::tnt::write_log(&mut log, &colmap).unwrap();
    std::fs::write(truck.join("Truck_COLMAP_SfM.log"), log).unwrap();
    let out = tmp.path().join("out");
    let bench = |scenes: &str, out: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "bench".to_string(),
            "tnt".into(),
            "--data".into(),
            data.display().to_string(),
            "--gt".into(),
            gt.display().to_string(),
            "--scenes".into(),
            scenes.into(),
            "--out".into(),
            out.display().to_string(),
            "--set".into(),
            "neighbours=2".into(),
            "--set".into(),
            "neighbours_hr=2".into(),
            "--set".into(),
            "sources=2".into(),
        ];
        args.extend(bench_args("cer-mvs-tnt.toml"));
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        mvsflow(&args)
    };
    // τ in the GT's units (twice the scene's): a scene-sized tolerance.
    let o = bench(
        "Barn,Family,Truck",
        &out,
        &["--tau", "Barn=0.1", "--tau", "Truck=0.1"],
    );
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("Barn: precision"), "{text}");
    assert!(
        text.contains("Family: ") && text.contains("for the leaderboard"),
        "{text}"
    );
    // The submission layout: a cloud and a trajectory per scene.
    for (set, s) in [("training", "Barn"), ("intermediate", "Family")] {
        let sub = out.join("submission").join(set);
        let ply = read_ply(&sub.join(format!("{s}.ply"))).unwrap();
        assert_eq!(ply, read_ply(&out.join(s).join("points.ply")).unwrap());
        let log = read_log(&sub.join(format!("{s}.log"))).unwrap();
        assert_eq!(log.len(), 3);
        for (i, pose) in log.iter().enumerate() {
            assert_eq!(pose.metadata, [i as i64, i as i64, 0]);
            // Camera to world: the camera centre maps the origin.
            let c = scene.cameras[i].cam_from_world.try_inverse().unwrap();
            for r in 0..4 {
                for k in 0..4 {
                    assert!((pose.world_from_cam[r][k] - c[(r, k)]).abs() < 1e-9);
                }
            }
        }
    }
    // The score is the official protocol's on the submitted cloud.
    let score: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("Barn/score.json")).unwrap())
            .unwrap();
    let pred = read_ply(&out.join("Barn/points.ply")).unwrap();
    let m = evaluate_clouds(
        &pred,
        &gt_cloud,
        &CloudEvalParams {
            spacing: 0.05,
            decimation: Decimation::Voxel,
            max_dist: f64::INFINITY,
            outliers: Outliers::Exclude,
            tau: 0.1,
            mask: ObservationMask::default(),
            plane: None,
            alignment: Some(t),
            crop: Some(CropVolume::read(&barn.join("Barn.json")).unwrap()),
            refine: true,
        },
    )
    .unwrap();
    assert_eq!(score["f_score"].as_f64(), Some(m.fscore), "{score}");
    assert_eq!(score["precision"].as_f64(), Some(m.precision));
    assert_eq!(score["registered"], false);
    // Registered through the cameras, Truck scores as Barn does.
    let truck: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("Truck/score.json")).unwrap())
            .unwrap();
    assert_eq!(truck["registered"], true, "{truck}");
    let truck_pred = read_ply(&out.join("Truck/points.ply")).unwrap();
    assert_eq!(truck_pred, pred, "the same scene, the same cloud");
    for k in ["precision", "recall", "f_score"] {
        let (x, y) = (truck[k].as_f64().unwrap(), score[k].as_f64().unwrap());
        assert!((x - y).abs() < 1e-3, "{k}: Truck {x} vs Barn {y}");
    }
    // A real cloud in the GT's frame (one GRU iteration at 64x48: a rough one).
    assert!(m.precision > 0.25, "precision {}", m.precision);
    let md = std::fs::read_to_string(out.join("tnt.md")).unwrap();
    for needle in [
        "| Barn | training | 0.1 |",
        "| Family | intermediate | - | leaderboard | leaderboard | leaderboard | 81.16 |",
        "**mean of 2 (training)**",
        "**intermediate: 1 scene for the leaderboard**",
        "**64.82**",
    ] {
        assert!(md.contains(needle), "missing {needle}:\n{md}");
    }
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("Benchmark: <code>tnt.json</code>"));
    assert!(html.contains("<a href=\"Barn/report.html\">Barn</a>"));
    // Resumed: nothing runs again.
    let o = bench("Barn,Family", &out, &["--tau", "Barn=0.1"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    assert!(
        stdout(&o).contains("Barn: scored already")
            && stdout(&o).contains("Family: scored already")
            && !stdout(&o).contains("reconstructing"),
        "{}",
        stdout(&o)
    );
    // Another τ scores the scene again (its reconstruction is kept).
    let o = bench("Barn", &out, &["--tau", "Barn=0.2"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    assert!(
        stdout(&o).contains("Barn: scoring again (τ 0.1 -> 0.2)"),
        "{}",
        stdout(&o)
    );
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("Barn/score.json")).unwrap())
            .unwrap();
    assert_eq!(again["tau"].as_f64(), Some(0.2));
    // A τ for a scene not run, and a GT folder that is not there, are refused.
    let o = bench("Barn", &out, &["--tau", "barn=0.2"]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("barn is not one of the scenes run"), "{err}");
    // A scene without cameras, with part of its GT, or without a τ: named before anything runs.
    let o2 = tmp.path().join("o2");
    let o = bench("Mine", &o2, &[]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("Mine") && err.contains("cams"), "{err}");
    std::fs::create_dir_all(gt.join("Horse")).unwrap();
    write(&gt.join("Horse"), "Horse.ply", &gt_cloud);
    write_mvsnet(&data.join("Horse"), &scene);
    let o = bench("Horse", &o2, &[]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("Horse.json") && err.contains("Horse_trans.txt"),
        "{err}"
    );
    std::fs::write(gt.join("Horse/Horse.json"), crop.to_string()).unwrap();
    std::fs::write(gt.join("Horse/Horse_trans.txt"), rows.join("\n")).unwrap();
    let o = bench("Horse", &o2, &[]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("--tau Horse="), "{err}");
    assert!(!o2.join("Horse").exists(), "nothing ran");
}
