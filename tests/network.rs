//! The CER-MVS network as graph nodes computes exactly what the network
//! function computes (which the parity tests check against the published
//! code): the subgraph `graphs/cer-mvs-net.toml` on a synthetic scene, with
//! the parity checkpoint, against `net::forward::forward`.

use std::path::PathBuf;

use burn::tensor::{Device, Tensor, TensorData};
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
        let poses: Vec<f32> = input
            .poses
            .iter()
            .flat_map(|p| p.transpose().iter().copied().collect::<Vec<_>>())
            .collect();
        let ks: Vec<f32> = input
            .intrinsics_quarter
            .iter()
            .flat_map(|k| k.transpose().iter().copied().collect::<Vec<_>>())
            .collect();
        let [_, c, h, w] = input.images.dims();
        let result = forward(
            &model,
            &NetConfig::default(),
            input.images.clone().reshape([1, v, c, h, w]),
            Tensor::from_data(TensorData::new(poses, [1, v, 4, 4]), &device),
            Tensor::from_data(TensorData::new(ks, [1, v, 3, 3]), &device),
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
