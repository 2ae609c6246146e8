//! The CER-MVS network as graph nodes computes exactly what the network
//! function computes (which the parity tests check against the published
//! code): the subgraph `graphs/cer-mvs-net.toml` on a synthetic scene, with
//! the parity checkpoint, against `net::forward::forward`.

use std::path::PathBuf;

use burn::tensor::Device;
use mvsflow_nodes::io::pfm;
use mvsflow_nodes::io::synthetic_scene::{SceneParams, SyntheticScene};
use mvsflow_nodes::net::forward::{NetConfig, forward};
use mvsflow_nodes::net::inputs::prepare;
use mvsflow_nodes::net::weights::load_cer_mvs;
use mvsflow_nodes::scene::ViewSet;

use crate::common::{mvsflow, stderr};

fn parity_weights() -> Option<PathBuf> {
    let dir = std::env::var_os("MVSFLOW_PARITY_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| crate::common::project_root().join("../shared/parity/public"));
    if dir.is_dir() {
        return Some(dir.join("weights.safetensors"));
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "parity vectors missing at {} (CI never skips)",
        dir.display()
    );
    eprintln!("SKIPPED: parity vectors not found at {}", dir.display());
    None
}

#[test]
fn network_graph_equals_network_function() {
    let Some(weights) = parity_weights() else {
        return;
    };
    let out = tempfile::tempdir().unwrap();
    let o = mvsflow(&[
        "run",
        "graphs/demo.toml",
        "--out",
        out.path().to_str().unwrap(),
        "--no-progress",
        "--set",
        "views=3",
        "--set",
        "width=64",
        "--set",
        "height=48",
        "--set",
        "seed=2",
        "--set",
        &format!("weights={}", weights.display()),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));

    let scene = SyntheticScene::new(SceneParams {
        width: 64,
        height: 48,
        views: 3,
        neighbours: 4,
        seed: 2,
        ..Default::default()
    });
    let device = Device::flex();
    let model = load_cer_mvs(&weights, &device, 1).unwrap();
    for i in 0..3 {
        let reference = std::sync::Arc::new(scene.render(i).unwrap());
        let neighbours = scene.neighbours[i]
            .iter()
            .map(|&j| std::sync::Arc::new(scene.render(j).unwrap()))
            .collect();
        let views = ViewSet {
            reference,
            neighbours,
            scale: 1.0,
        };
        let input = prepare(&views, 1.0, &device);
        let v = input.poses.len();
        let (poses, ks) = input.camera_tensors(&device);
        let [_, c, h, w] = input.images.dims();
        let result = forward(
            &model,
            &NetConfig::default(),
            input.images.clone().reshape([1, v, c, h, w]),
            poses,
            ks,
        )
        .unwrap();
        let disp: Vec<f32> = result.predictions[15]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let expected: Vec<f32> = disp
            .iter()
            .map(|&d| if d > 0.0 { 1.0 / d } else { 0.0 })
            .collect();
        let written = pfm::read_pfm(out.path().join(format!("depth/{i:08}.pfm"))).unwrap();
        assert_eq!((written.width, written.height), (16, 12), "1/4 resolution");
        for (a, b) in written.data.iter().zip(&expected) {
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                "view {i}: graph {a} vs function {b}"
            );
        }
    }
}

#[test]
fn parity_tool_reports_every_tensor_within_tolerance() {
    let Some(weights) = parity_weights() else {
        return;
    };
    let dir = weights.parent().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_mvsflow-parity"))
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        stderr(&o)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    let names: Vec<&str> = lines.iter().map(|l| l["name"].as_str().unwrap()).collect();
    for n in [
        "fnet.out",
        "cnet.out",
        "stage0.corr_pyramid0",
        "iter0.net",
        "iter.disp",
        "output.disp",
        "multires.out",
        "multires.mask",
        "fusion.bisection.step0.kept_fraction",
        "fusion.bisection.step9.kept_fraction",
        "fusion.final_exponent",
        "fusion.mask_final",
        "fusion.depth_avg_final",
        "fusion.points_all",
        "fusion.colors_all",
    ] {
        assert!(names.contains(&n), "{n} missing: {names:?}");
    }
    assert!(lines.iter().all(
        |l| l["ok"] == true && l["max_rel_err"].as_f64().unwrap() <= l["tol"].as_f64().unwrap()
    ));

    // A directory without vectors is an error, not an empty success.
    let empty = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_mvsflow-parity"))
        .arg(empty.path())
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no test_*.safetensors or fusion.safetensors vector files"),
        "{}",
        stderr(&o)
    );

    // Fusion vectors alone need no weights; a wrong bisection path fails.
    let only = tempfile::tempdir().unwrap();
    std::fs::copy(
        dir.join("fusion.safetensors"),
        only.path().join("fusion.safetensors"),
    )
    .unwrap();
    let mut meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
    let write_meta = |m: &serde_json::Value| {
        std::fs::write(only.path().join("meta.json"), m.to_string()).unwrap()
    };
    write_meta(&meta);
    let tool = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_mvsflow-parity"))
            .arg(only.path())
            .output()
            .unwrap()
    };
    let o = tool();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!String::from_utf8_lossy(&o.stdout).contains("fnet.out"));
    meta["fusion"]["info"]["bisection"][3]["mean_ge_glb"] = serde_json::Value::Bool(false);
    write_meta(&meta);
    let o = tool();
    assert!(!o.status.success());
    let bad: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|l: &serde_json::Value| l["ok"] == false)
        .collect();
    assert_eq!(bad.len(), 1, "{bad:?}");
    assert_eq!(bad[0]["name"], "fusion.bisection.step3.kept_fraction");
}
