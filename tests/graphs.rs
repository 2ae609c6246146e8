//! Every graph in graphs/ validates and runs end to end on a tiny scene.

use mvsflow_nodes::formats::{pfm, ply};

use crate::common::{
    mvsflow, mvsflow_in, project_root, small_scene, stderr, stdout, write_colmap, write_graph,
    write_mvsnet,
};

fn graph_files() -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = walk(&project_root().join("graphs"));
    v.sort();
    v
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else if p.extension().is_some_and(|x| x == "toml") {
            out.push(p);
        }
    }
    out
}

/// A graph declaring `[graph.inputs]` is a subgraph: it is validated as
/// part of the graphs that include it.
fn is_subgraph(path: &std::path::Path) -> bool {
    std::fs::read_to_string(path)
        .unwrap()
        .contains("[graph.inputs]")
}

#[test]
fn every_graph_validates() {
    let files = graph_files();
    assert!(!files.is_empty());
    for f in files.into_iter().filter(|f| !is_subgraph(f)) {
        let mut args = vec!["validate".to_string(), f.to_str().unwrap().to_string()];
        // Graphs that load a plugin take its path as the `plugin` parameter
        // (defaulting to a release build); use the one the tests built.
        if std::fs::read_to_string(&f).unwrap().contains("[plugins]") {
            let lib = crate::plugins::example_plugin();
            args.extend(["--set".into(), format!("plugin={}", lib.display())]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = mvsflow(&args);
        assert!(o.status.success(), "{}:\n{}", f.display(), stderr(&o));
        assert_eq!(stdout(&o).trim(), "ok");
    }
}

#[test]
fn demo_runs_end_to_end() {
    let out = tempfile::tempdir().unwrap();
    let o = mvsflow(&[
        "run",
        "graphs/demo.toml",
        "--out",
        out.path().to_str().unwrap(),
        "--set",
        "views=3",
        "--set",
        "width=64",
        "--set",
        "height=48",
        "--set",
        "seed=5",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("3 views; wrote 20 files"), "{text}");
    assert!(
        text.contains("depth evaluation (3 views)") && text.contains("completeness"),
        "the run prints the evaluation summary: {text}"
    );
    assert!(
        text.contains("2 files (.ply)"),
        "the run ends by saying what it wrote: {text}"
    );

    // The network's depth maps at 1/4 resolution, previews of both depths.
    for i in 0..3 {
        let written = pfm::read_pfm(out.path().join(format!("depth/{i:08}.pfm"))).unwrap();
        assert_eq!((written.width, written.height), (16, 12));
        assert!(written.data.iter().all(|d| d.is_finite() && *d >= 0.0));
        assert!(out.path().join(format!("depth_png/{i:08}.png")).is_file());
        assert!(
            out.path()
                .join(format!("gt_depth_png/{i:08}.png"))
                .is_file()
        );
    }
    for i in 0..3 {
        assert!(out.path().join(format!("error_png/{i:08}.png")).is_file());
        assert!(out.path().join(format!("photo/{i:08}.png")).is_file());
    }
    // The run's record and its report (tests/report.rs opens one in a browser).
    assert!(out.path().join("run.json").is_file());
    assert!(
        text.contains("report: ") && out.path().join("report.html").is_file(),
        "{text}"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("eval/depth.json")).unwrap())
            .unwrap();
    assert_eq!(report["views"], 3);
    // GT pixels are counted at the network's 16x12 resolution.
    assert_eq!(report["summary"]["gt_pixels"], 3 * 16 * 12);
    assert_eq!(report["per_view"].as_array().unwrap().len(), 3);
    let figure = image::open(out.path().join("eval/depth.png")).unwrap();
    assert!(figure.width() > 200 && figure.height() > 100);
    let cloud = ply::read_ply(out.path().join("points.ply")).unwrap();
    // stride 2 over 3 views of 64x48, every pixel has depth.
    assert_eq!(cloud.len(), 3 * 32 * 24);
    assert!(
        cloud.colors.iter().any(|c| c != &cloud.colors[0]),
        "the cloud is coloured"
    );
    // The network's depth through the stitch (random weights: any number of
    // points, at most every pixel of the 32x24 stitching resolution).
    let fused = ply::read_ply(out.path().join("fused.ply")).unwrap();
    assert!(fused.len() <= 3 * 32 * 24, "{}", fused.len());
    assert!(fused.positions.iter().flatten().all(|x| x.is_finite()));
}

/// The paper pipelines (two network resolutions, multires, stitch) run end
/// to end on a tiny MVSNet folder with random weights.
#[test]
fn paper_pipelines_run_on_a_tiny_mvsnet_scene() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    write_mvsnet(&scene, &small_scene(3));
    for graph in ["cer-mvs-dtu", "cer-mvs-tnt"] {
        let out = dir.path().join(graph);
        let file = project_root().join(format!("graphs/{graph}.toml"));
        let o = mvsflow(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--set",
            &format!("scene={}", scene.display()),
            "--no-progress",
        ]);
        assert!(o.status.success(), "{graph}: {}", stderr(&o));
        // Multires output at 1/2 of 64x48 for every view.
        for i in 0..3 {
            let d = pfm::read_pfm(out.join(format!("depth/{i:08}.pfm"))).unwrap();
            assert_eq!((d.width, d.height), (32, 24), "{graph}");
        }
        let cloud = ply::read_ply(out.join("points.ply")).unwrap();
        // DTU stitches at native (64x48), T&T at half native (32x24).
        let pixels = if graph == "cer-mvs-dtu" {
            64 * 48
        } else {
            32 * 24
        };
        assert!(cloud.len() <= 3 * pixels, "{graph}: {}", cloud.len());
    }
}

/// The stitch on exact depth through a graph: about p = 25 % of the pixels
/// survive the bisection, written as a PLY. Placed on the GPU (lavapipe on
/// CI), its f32 reprojection kernel gives nearly the same cloud.
#[test]
fn stitch_of_exact_depth_keeps_about_a_quarter() {
    let dir = tempfile::tempdir().unwrap();
    let graph = |device: &str| {
        format!(
            r#"
[nodes.scene]
type = "io.synthetic_scene"
width = 64
height = 48
views = 4
neighbours = 3

[nodes.stitch]
type = "fusion.dcc_stitch"
device = "{device}"
inputs = {{ depth = "scene.depth", views = "scene.views" }}

[nodes.ply]
type = "io.ply_writer"
inputs = {{ points = "stitch.points" }}
file = "fused.ply"
"#
        )
    };
    write_graph(dir.path(), "g.toml", &graph("cpu"));
    write_graph(dir.path(), "gpu.toml", &graph("gpu"));
    let o = mvsflow_in(
        dir.path(),
        &["run", "g.toml", "--out", "out", "--no-progress"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("WARN"), "{}", stderr(&o));
    let cloud = ply::read_ply(dir.path().join("out/fused.ply")).unwrap();
    let share = cloud.len() as f64 / (4.0 * 64.0 * 48.0);
    assert!((share - 0.25).abs() < 0.05, "{share}");

    let o = mvsflow_in(
        dir.path(),
        &["run", "gpu.toml", "--out", "gpu", "--no-progress"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    if stderr(&o).contains("no GPU") {
        eprintln!("SKIPPED the stitch on wgpu: {}", stderr(&o));
        return;
    }
    let on_gpu = ply::read_ply(dir.path().join("gpu/fused.ply")).unwrap();
    let differ = (on_gpu.len() as f64 - cloud.len() as f64).abs();
    assert!(
        differ <= 1e-3 * cloud.len() as f64,
        "{} points on the GPU, {} on the CPU",
        on_gpu.len(),
        cloud.len()
    );
}

#[test]
fn colmap_graph_runs_on_a_colmap_workspace() {
    let scene_dir = tempfile::tempdir().unwrap();
    write_colmap(scene_dir.path(), &small_scene(3));
    let out = tempfile::tempdir().unwrap();
    let o = mvsflow(&[
        "run",
        "graphs/cer-mvs-colmap.toml",
        "--set",
        &format!("scene={}", scene_dir.path().display()),
        "--set",
        "iterations=2",
        "--out",
        out.path().to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // 64x48 images: the network's depth is 16x12, back-projected in full
    // (random weights: how many of its depths are valid means nothing).
    let cloud = ply::read_ply(out.path().join("points.ply")).unwrap();
    assert!(cloud.len() <= 3 * 32 * 24, "{}", cloud.len());
    for name in ["view_0", "view_1", "view_2"] {
        let d = pfm::read_pfm(out.path().join(format!("depth/{name}.pfm"))).unwrap();
        assert_eq!(
            (d.width, d.height),
            (32, 24),
            "multires depth: half the image"
        );
        assert!(
            out.path()
                .join(format!("colmap/stereo/depth_maps/{name}.png.geometric.bin"))
                .is_file()
        );
    }
    let model =
        mvsflow_nodes::formats::colmap::ColmapModel::read(&out.path().join("colmap/sparse"))
            .unwrap();
    assert_eq!(model.cameras.values().next().unwrap().width, 32);
}

#[test]
fn colmap_graph_without_a_scene_says_so() {
    let out = tempfile::tempdir().unwrap();
    let o = mvsflow(&[
        "run",
        "graphs/cer-mvs-colmap.toml",
        "--out",
        out.path().to_str().unwrap(),
    ]);
    let err = crate::common::expect_clean_failure(&o);
    assert!(
        err.contains("image folder not found") && err.contains("scene"),
        "{err}"
    );
}

/// The held-out evaluation graph runs on a tiny MVSNet folder with exact
/// depth and a GT cloud (the layout scripts/heldout/render_scene.py writes)
/// and writes both metric reports.
#[test]
fn heldout_evaluation_runs_on_a_tiny_scene() {
    let dir = tempfile::tempdir().unwrap();
    let scene_dir = dir.path().join("scene");
    let scene = small_scene(3);
    write_mvsnet(&scene_dir, &scene);
    std::fs::create_dir_all(scene_dir.join("depths")).unwrap();
    let views: Vec<_> = (0..3).map(|i| scene.render(i).unwrap()).collect();
    for (i, view) in views.iter().enumerate() {
        let depth = view.gt_depth.as_ref().unwrap();
        let mut f = std::fs::File::create(scene_dir.join(format!("depths/{i:08}.pfm"))).unwrap();
        pfm::write_pfm(&mut f, depth).unwrap();
    }
    let items: Vec<_> = views
        .iter()
        .map(|v| (v.gt_depth.as_deref().unwrap(), v))
        .collect();
    let cloud = mvsflow_nodes::fusion::backproject::backproject(&items, 2).unwrap();
    let mut f = std::fs::File::create(scene_dir.join("gt.ply")).unwrap();
    ply::write_ply(&mut f, &cloud).unwrap();
    let out = dir.path().join("out");
    let file = project_root().join("graphs/eval-heldout.toml");
    let o = mvsflow(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--set",
        &format!("scene={}", scene_dir.display()),
        "--set",
        &format!("gt={}", scene_dir.join("gt.ply").display()),
        "--set",
        "neighbours=2",
        "--set",
        "iterations=2",
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let depth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval/depth.json")).unwrap())
            .unwrap();
    assert_eq!(depth["views"], 3);
    let cloud: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval/pointcloud.json")).unwrap())
            .unwrap();
    assert!(
        cloud["fscore"]
            .as_f64()
            .is_some_and(|f| (0.0..=1.0).contains(&f))
    );
}
