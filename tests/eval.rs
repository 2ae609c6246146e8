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
