//! The command line: validate, nodes, run options and messages.

use crate::common::{
    expect_clean_failure, mvsflow, mvsflow_in, project_root, stderr, stdout, write_graph,
};

#[test]
fn validate_prints_five_mistakes_with_locations() {
    let dir = tempfile::tempdir().unwrap();
    let g = write_graph(
        dir.path(),
        "five.toml",
        r#"[graph]
name = "five"

[nodes.scene]
type = "io.synthetic_scene"
veiws = 3

[nodes.depth]
type = "io.pfm_writter"
inputs = { depth = "scene.depth" }

[nodes.cloud]
type = "fusion.backproject"
inputs = { depth = "scne.depth", views = "scene.views" }
stride = 0

[nodes.ply]
type = "io.ply_writer"
inputs = { points = "scene.views" }
"#,
    );
    let o = mvsflow_in(dir.path(), &["validate", "five.toml"]);
    let err = expect_clean_failure(&o);
    for needle in [
        "unknown parameter `veiws`",
        "did you mean `views`?",
        "five.toml:6:1",
        "unknown node type `io.pfm_writter`",
        "did you mean `io.pfm_writer`?",
        "five.toml:9:8",
        "unknown source node `scne`",
        "five.toml:14:20",
        "`stride` = 0 is out of range [1, 64]",
        "five.toml:15:10",
        "port type mismatch: `scene.views` gives `ViewSet`, the input takes `PointCloud`",
        "five.toml:19:21",
        "five.toml: 5 errors",
    ] {
        assert!(err.contains(needle), "missing `{needle}` in:\n{err}");
    }
    assert_eq!(o.status.code(), Some(1));
    let _ = g;
}

#[test]
fn nodes_lists_every_type_as_text_and_json() {
    let o = mvsflow(&["nodes"]);
    assert!(o.status.success());
    let text = stdout(&o);
    for name in [
        "io.synthetic_scene",
        "io.mvsnet_scene",
        "io.colmap_scene",
        "io.pfm_writer",
        "io.depth_png",
        "io.ply_writer",
        "fusion.backproject",
        "fusion.multires",
    ] {
        assert!(text.contains(name), "{name} missing from `mvsflow nodes`");
    }
    let o = mvsflow(&["nodes", "--json"]);
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).expect("valid JSON");
    let arr = json.as_array().unwrap();
    // Every registered type, whatever other branches add.
    assert_eq!(arr.len(), mvsflow_nodes::builtin_registry().names().count());
    let scene = arr
        .iter()
        .find(|n| n["name"] == "io.synthetic_scene")
        .unwrap();
    assert_eq!(scene["kind"], "source");
    let width = scene["params"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "width")
        .unwrap();
    assert_eq!(width["default"], 160);
    assert_eq!(width["type"]["kind"], "int");

    let o = mvsflow(&["nodes", "io.ply_writter"]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("did you mean `io.ply_writer`?"), "{err}");
}

#[test]
fn set_overrides_and_unknown_set_is_an_error() {
    let o = mvsflow(&["validate", "graphs/demo.toml", "--set", "veiws=3"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("--set veiws=3: the graph has no parameter `veiws`"),
        "{err}"
    );
    assert!(err.contains("did you mean `views`?"), "{err}");
    let o = mvsflow(&["validate", "graphs/demo.toml", "--set", "views=1"]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("`views` = 1 is out of range"), "{err}");
}

#[test]
fn default_output_dir_is_out_graph_name() {
    let dir = tempfile::tempdir().unwrap();
    let demo = crate::common::project_root().join("graphs/demo.toml");
    let o = mvsflow_in(
        dir.path(),
        &[
            "run",
            demo.to_str().unwrap(),
            "--set",
            "views=2",
            "--set",
            "width=32",
            "--set",
            "height=24",
            "--no-progress",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(dir.path().join("out/demo/points.ply").is_file());
    assert!(stdout(&o).contains("out/demo/"), "{}", stdout(&o));
}

#[test]
fn memory_budget_and_resume_flags() {
    let out = tempfile::tempdir().unwrap();
    let args = |extra: &[&str]| {
        let mut a = vec![
            "run",
            "graphs/demo.toml",
            "--out",
            out.path().to_str().unwrap(),
        ];
        a.extend([
            "--set",
            "views=3",
            "--set",
            "width=32",
            "--set",
            "height=24",
        ]);
        a.extend(extra.iter().copied());
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let run = |extra: &[&str]| {
        let a = args(extra);
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        mvsflow(&refs)
    };
    // A budget below what the network needs for one view is refused
    // before the network runs, with the budget it would need.
    let err = expect_clean_failure(&run(&["--memory-budget", "1K"]));
    assert!(
        err.contains("needs about") && err.contains("pass --memory-budget 4M or more"),
        "{err}"
    );
    // One that holds a view (32x24: about 2 MB) runs, a view at a time.
    let o = run(&[
        "--memory-budget",
        "8M",
        "--max-in-flight",
        "2",
        "--threads",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["--memory-budget", "lots"]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("expected a size like 512M or 4G"), "{err}");
}

/// Paths given with `--set` resolve against the current directory, as
/// every CLI's arguments do; paths written in a graph file stay relative
/// to that file (README "Reconstruct your own photos" relies on both).
#[test]
fn set_paths_resolve_against_the_current_directory() {
    let dir = tempfile::tempdir().unwrap();
    let scene = crate::common::small_scene(3);
    crate::common::write_mvsnet(&dir.path().join("work/scene"), &scene);
    std::fs::copy(
        project_root().join("models/demo-synthetic.safetensors"),
        dir.path().join("model.safetensors"),
    )
    .unwrap();
    let graph = project_root().join("graphs/cer-mvs-dtu.toml");
    let graph = graph.to_str().unwrap();
    let o = mvsflow_in(
        dir.path(),
        &[
            "validate",
            graph,
            "--set",
            "scene=work/scene",
            "--set",
            "weights=model.safetensors",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    // The same relative path from another directory is not found, and the
    // message says where it was looked for.
    let o = mvsflow(&["validate", graph, "--set", "scene=work/scene"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("resolve relative to the current directory"),
        "{err}"
    );
    // A graph's own relative paths (demo.toml's weights) still resolve
    // against the graph file from anywhere.
    let demo = project_root().join("graphs/demo.toml");
    let o = mvsflow_in(dir.path(), &["validate", demo.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// `validate --files` lists what a graph reads (resolved) and writes (inside
/// the output directory), so a graph from someone else can be checked
/// before it runs.
#[test]
fn validate_lists_the_files_a_graph_reads_and_writes() {
    let o = mvsflow(&["validate", "graphs/demo.toml", "--files"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    let reads = text.find("reads:").expect("a reads section");
    let writes = text
        .find("writes (inside the output directory):")
        .expect("a writes section");
    assert!(text.starts_with("ok\n") && reads < writes, "{text}");
    assert!(
        text[reads..writes].contains("[weights.cer]")
            && text[reads..writes].contains("demo-synthetic.safetensors"),
        "{text}"
    );
    assert!(
        text[writes..].contains("fused_ply.file") && text[writes..].contains("fused.ply"),
        "{text}"
    );
}

/// A long sharded run keeps its memory flat: `mvsflow-bench --soak` runs
/// the demo graph on 256 views (48x64, network and writers, `--shard 0/1`)
/// with a 2 MB per-image feature store, full after a few dozen views, and
/// fits the slope of the anonymous RSS after the first quarter (Theil-Sen,
/// per view). A leak of 32 KB per view (one 48x64 RGB image in f32s would
/// be 36 KB) adds 32 KiB per view to it; glibc's heap fragmentation and the
/// store's per-image bookkeeping measured 1-15 KiB per view here (the
/// highest RSS per quarter, the measure before, moves in allocator steps
/// of up to 1.8 MiB).
#[test]
fn a_long_sharded_run_keeps_its_memory_flat() {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_mvsflow-bench"))
        .args([
            "--soak",
            "--soak-views",
            "256",
            "--soak-size",
            "48x64",
            "--threads",
            "1",
        ])
        .args(["--soak-store", "2M"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let line = stdout(&o);
    let r: serde_json::Value = serde_json::from_str(line.trim()).unwrap();
    let growth = r["anon_growth_kib_per_view"].as_f64().unwrap();
    assert!(
        r["peak_rss_mib"].as_f64().unwrap() > 10.0,
        "the RSS was sampled: {r}"
    );
    assert!(
        growth < 28.0,
        "the anonymous RSS grew {growth:.1} KiB per view after the first quarter: {r}"
    );
}

/// `mvsflow-bench --scene` runs graphs/bench-scene.toml (both rescales,
/// fusion, stitch) in a child and reports what the kernel measured of it,
/// with the per-image store's summary: each image encoded once per
/// resolution, the other uses reused.
#[test]
fn the_scene_benchmark_reports_cpu_seconds_and_memory_per_view() {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_mvsflow-bench"))
        .args(["--scene", "--scene-views", "3", "--scene-size", "48x64"])
        .args([
            "--scene-neighbours",
            "2",
            "--scene-iterations",
            "1",
            "--threads",
            "1",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    for key in [
        "wall_seconds_per_view",
        "cpu_seconds_per_view",
        "user_seconds",
    ] {
        assert!(r[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {r}");
    }
    assert!(r["peak_rss_bytes"].as_u64().unwrap() > 10 << 20, "{r}");
    // 3 images at two resolutions: 6 encoder passes, 3 x 2 x 2 reuses.
    let store = r["store"].as_str().unwrap_or_default();
    assert!(store.contains("6 computed, 12 reused"), "{r}");
}

/// The memory-budget case of a large scene: 1920x1080 views with 10
/// neighbours under `--memory-budget 2G` stop at the first view, before
/// the network runs, saying what budget they need (the network needs
/// about 6.8 GB for such a view; the run's peak RSS before it stops is
/// about 0.55 GB, measured with /usr/bin/time).
#[test]
fn a_scene_too_large_for_the_memory_budget_stops_before_the_network_runs() {
    let out = tempfile::tempdir().unwrap();
    let o = mvsflow(&[
        "run",
        "graphs/demo.toml",
        "--no-progress",
        "--out",
        out.path().to_str().unwrap(),
        "--set",
        "views=11",
        "--set",
        "width=1920",
        "--set",
        "height=1080",
        "--set",
        "neighbours=10",
        "--memory-budget",
        "2G",
    ]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("net/fnet")
            && err.contains("needs about 6.8 GB of working memory")
            && err.contains("pass --memory-budget 14G or more"),
        "{err}"
    );
    assert!(
        !out.path().join("depth").exists(),
        "the network wrote depth"
    );
}
