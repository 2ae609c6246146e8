//! The COLMAP dense workspace export (`io.colmap_workspace`), and COLMAP's
//! own `stereo_fusion` on it when the `colmap` binary is on PATH (CI
//! installs it, so there a missing binary is a failure, not a skip).

use std::process::Command;

use mvsflow_nodes::eval::pointcloud::{CloudEvalParams, evaluate_clouds};
use mvsflow_nodes::formats::colmap::ColmapModel;
use mvsflow_nodes::formats::ply::read_ply;

use crate::common::{mvsflow_in, stderr, stdout, write_graph};

const GRAPH: &str = r#"[graph]
name = "export"

[nodes.scene]
type = "io.synthetic_scene"
views = 5
width = 160
height = 120
seed = 3

[nodes.workspace]
type = "io.colmap_workspace"
inputs = { depth = "scene.depth", views = "scene.views" }
dir = "colmap"

[nodes.cloud]
type = "fusion.backproject"
inputs = { depth = "scene.depth", views = "scene.views" }

[nodes.ply]
type = "io.ply_writer"
inputs = { points = "cloud.points" }
file = "exact.ply"
"#;

fn colmap_on_path() -> bool {
    std::env::var_os("PATH")
        .is_some_and(|paths| std::env::split_paths(&paths).any(|d| d.join("colmap").is_file()))
}

#[test]
fn exported_workspace_fuses_with_colmap_onto_the_exact_surface() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(dir.path(), "export.toml", GRAPH);
    let o = mvsflow_in(
        dir.path(),
        &["run", "export.toml", "--out", "out", "--no-progress"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("colmap/stereo/depth_maps/"),
        "{}",
        stdout(&o)
    );
    let ws = dir.path().join("out/colmap");
    let model = ColmapModel::read(&ws.join("sparse")).unwrap();
    assert_eq!((model.cameras.len(), model.images.len()), (5, 5));
    assert!(model.points.values().all(|p| p.track.len() >= 2));
    for name in model.images.values().map(|i| &i.name) {
        for sub in ["depth_maps", "normal_maps"] {
            assert!(
                ws.join(format!("stereo/{sub}/{name}.geometric.bin"))
                    .is_file()
            );
        }
        assert!(ws.join("images").join(name).is_file());
    }

    if !colmap_on_path() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI installs colmap (.ci/run); it is not on PATH"
        );
        eprintln!(
            "skipped: `colmap` is not on PATH (apt-get install colmap) — stereo_fusion not run"
        );
        return;
    }
    let fused = ws.join("fused.ply");
    let o = Command::new("colmap")
        .args(["stereo_fusion", "--workspace_path"])
        .arg(&ws)
        .args([
            "--workspace_format",
            "COLMAP",
            "--input_type",
            "geometric",
            "--output_type",
            "PLY",
            "--output_path",
        ])
        .arg(&fused)
        .output()
        .expect("colmap runs");
    assert!(
        o.status.success(),
        "colmap stereo_fusion failed:\n{}\n{}",
        stdout(&o),
        stderr(&o)
    );
    let fused = read_ply(&fused).unwrap();
    let exact = read_ply(dir.path().join("out/exact.ply")).unwrap();
    assert!(
        fused.len() > 2000,
        "COLMAP fused only {} points",
        fused.len()
    );
    // COLMAP's points against mvsflow's back-projection of the same exact
    // depth. The GT samples are ~0.01 apart, so distances to the nearest
    // sample are ~0.005 when the conventions agree; a half-pixel error in
    // K (cx + 0.5) measures 0.015 here and precision at 0.01 drops to ~6%.
    let params = CloudEvalParams {
        spacing: 0.0,
        max_dist: 1.0,
        tau: 0.01,
        ..Default::default()
    };
    let m = evaluate_clouds(&fused, &exact, &params).unwrap();
    assert!(m.accuracy < 0.008, "accuracy {}", m.accuracy);
    assert!(m.precision > 0.7, "precision {}", m.precision);
}
