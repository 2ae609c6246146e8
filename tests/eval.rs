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
#[test]
fn dtu_benchmark_runner_scores_every_scan() {
    use crate::common::{mvsflow, small_scene, write_mvsnet_scaled};
    use mvsflow_nodes::formats::matlab::write::{compressed, doubles, file, matrix};
    let tmp = tempfile::tempdir().unwrap();
    let (data, gt) = (tmp.path().join("dtu"), tmp.path().join("MVS Data"));
    let scene = small_scene(3);
    let views: Vec<_> = (0..3).map(|i| scene.render(i).unwrap()).collect();
    let items: Vec<_> = views
        .iter()
        .map(|v| (v.gt_depth.as_deref().unwrap(), v))
        .collect();
    let mut cloud = mvsflow_nodes::fusion::backproject::backproject(&items, 2).unwrap();
    // In DTU's millimetres: the nearest surface at about 425.
    let near = views[0].gt_depth.as_ref().unwrap().valid_range().unwrap().0;
    let s = 425.0 / near as f64;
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
    let graph = crate::common::project_root().join("graphs/cer-mvs-dtu.toml");
    // The bundled model (trained on scenes like this one): a cloud to score.
    let weights = crate::common::project_root().join("models/demo-synthetic.safetensors");
    let bench = |out: &str, extra: &[&str]| {
        let out = tmp.path().join(out);
        let mut args = vec![
            "bench".to_string(),
            "dtu".into(),
            "--data".into(),
            data.display().to_string(),
            "--gt".into(),
            gt.display().to_string(),
            "--graph".into(),
            graph.display().to_string(),
            "--weights".into(),
            weights.display().to_string(),
            "--scans".into(),
            "1,4".into(),
            "--out".into(),
            out.display().to_string(),
            "--set".into(),
            "neighbours=2".into(),
            "--set".into(),
            "iterations=1".into(),
            "--no-progress".into(),
        ];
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
    let acc = json["mean"]["accuracy"].as_f64();
    assert!(
        acc.is_some_and(|a| a.is_finite() && a >= 0.0),
        "{md}\n{text}"
    );
    // Resumed: scored scans are not run again.
    let (o, _) = bench("all", &[]);
    assert!(
        stdout(&o).contains("scan1: scored already"),
        "{}",
        stdout(&o)
    );
    // Two shards, one table.
    let (o, out) = bench("sharded", &["--shard", "0/2"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let md = std::fs::read_to_string(out.join("dtu.md")).unwrap();
    assert!(md.contains("Not scored yet (1): scan4"), "{md}");
    let (o, out) = bench("sharded", &["--shard", "1/2"]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let md = std::fs::read_to_string(out.join("dtu.md")).unwrap();
    assert!(
        md.contains("**mean of 2**") && !md.contains("Not scored"),
        "{md}"
    );
    // A missing GT file is named before any scan runs.
    std::fs::remove_file(gt.join("ObsMask/Plane4.mat")).unwrap();
    let (o, out) = bench("missing", &[]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("Plane4.mat"), "{err}");
    assert!(!out.join("scan1").exists(), "nothing ran");
}
