//! The CER-MVS network as graph nodes computes exactly what the network
//! function computes (which the parity tests check against the published
//! code): the subgraph `graphs/cer-mvs-net.toml` on a synthetic scene, with
//! the parity checkpoint, against `net::forward::forward`.

use std::path::PathBuf;

use burn::tensor::Device;
use mvsflow_nodes::formats::pfm;
use mvsflow_nodes::net::forward::{NetConfig, forward};
use mvsflow_nodes::net::inputs::prepare;
use mvsflow_nodes::net::weights::load_cer_mvs;
use mvsflow_nodes::scene::ViewSet;
use mvsflow_nodes::synthetic::{SceneParams, SyntheticScene};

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
    // Each image's features once, through the per-image store: 3 images,
    // each in 3 view sets (the other 6 uses are reused, or computed again
    // by a view running at the same time); the comparison below (with
    // every view set encoded as one batch) shows that this is exact.
    let printed = crate::common::stdout(&o);
    let line = printed
        .lines()
        .find(|l| l.starts_with("per-image store: "))
        .unwrap_or_else(|| panic!("no store summary in {printed}"));
    let count = |what: &str| -> u64 {
        let at = line
            .find(what)
            .unwrap_or_else(|| panic!("{what} in {line}"));
        line[..at]
            .split_whitespace()
            .last()
            .unwrap()
            .parse()
            .unwrap()
    };
    assert_eq!(count(" computed,"), 3, "{line}");
    assert_eq!(count(" reused") + count(" computed twice"), 6, "{line}");
    assert_eq!(count(" evicted"), 0, "{line}");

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
        // The scene's scale rule (`scale = "auto"`, the default).
        let scale = mvsflow_nodes::synthetic::auto_scale(&reference);
        let views = ViewSet {
            reference,
            neighbours,
            scale,
        };
        let input = prepare(&views, 1.0, &device).unwrap();
        let v = input.cameras.poses.len();
        let (poses, ks) = input.cameras.camera_tensors(&device);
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
            .map(|&d| {
                if d > 0.0 {
                    (1.0 / (d as f64 * scale)) as f32
                } else {
                    0.0
                }
            })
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
    // The network and the fusion on the CPU always and on wgpu whenever an
    // adapter exists (Mesa's lavapipe on CI).
    let on = |d: &str, fusion: bool| {
        lines
            .iter()
            .filter(|l| l["device"] == d && (l["file"] == "fusion") == fusion)
            .count()
    };
    assert!(on("cpu", false) >= 6);
    assert!(on("cpu", true) >= 15);
    if !stderr(&o).contains("note: no GPU run") {
        for fusion in [false, true] {
            assert_eq!(
                on("gpu", fusion),
                on("cpu", fusion),
                "the GPU run checks the same tensors"
            );
        }
    }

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
    // One line per device that ran the fusion checks.
    let cpu: Vec<_> = bad.iter().filter(|l| l["device"] == "cpu").collect();
    assert_eq!(cpu.len(), 1, "{bad:?}");
    assert!(
        bad.iter()
            .all(|l| l["name"] == "fusion.bisection.step3.kept_fraction"),
        "{bad:?}"
    );
}

// ---------------------------------------------------------------- bad input

/// `mvsflow validate graphs/demo.toml --set weights=<file>`: must fail
/// cleanly; returns stderr.
fn validate_with_weights(weights: &std::path::Path) -> String {
    crate::common::expect_clean_failure(&mvsflow(&[
        "validate",
        "graphs/demo.toml",
        "--set",
        &format!("weights={}", weights.display()),
    ]))
}

/// Writes `tensors` (name, shape, f32 values) as a safetensors file.
fn write_safetensors(path: &std::path::Path, tensors: &[(String, Vec<usize>, Vec<f32>)]) {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            (
                name.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b)
                    .unwrap(),
            )
        })
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

/// All tensors of a safetensors file as (name, shape, f32 values).
fn read_safetensors(path: &std::path::Path) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let data = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&data).unwrap();
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(name, t)| {
            let v = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (name, t.shape().to_vec(), v)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn checkpoint_of_another_architecture_fails_validation() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("other.safetensors");
    write_safetensors(
        &ckpt,
        &[
            // RAFT's 1/8 encoder: conv1 has 64 outputs, ours too, but a 5x5 kernel.
            (
                "module.fnet.conv1.weight".into(),
                vec![64, 3, 5, 5],
                vec![0.0; 64 * 75],
            ),
            (
                "module.flow_head.conv1.weight".into(),
                vec![2, 2],
                vec![0.0; 4],
            ),
        ],
    );
    let err = validate_with_weights(&ckpt);
    for want in [
        "net/fnet",
        "other.safetensors",
        "fnet.conv1.weight",
        "checkpoint shape [64, 3, 5, 5], model expects [32, 3, 7, 7]",
        "missing key `fnet.conv1.bias`",
        "cer-mvs-net.toml:",
    ] {
        assert!(err.contains(want), "`{want}` missing from:\n{err}");
    }
    // Every weighted node is checked, not just the first.
    assert!(
        err.contains("net/cnet") && err.contains("net/gru0"),
        "{err}"
    );
}

#[test]
fn truncated_or_foreign_pth_fails_validation() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.pth");
    std::fs::write(&junk, b"this is not a torch checkpoint").unwrap();
    let err = validate_with_weights(&junk);
    assert!(
        err.contains("junk.pth") && err.contains("cannot read checkpoint"),
        "{err}"
    );
    let Some(weights) = parity_weights() else {
        return;
    };
    let full = std::fs::read(weights.with_extension("pth")).unwrap();
    let cut = dir.path().join("cut.pth");
    std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
    let err = validate_with_weights(&cut);
    assert!(
        err.contains("cut.pth") && err.contains("cannot read checkpoint"),
        "{err}"
    );
}

/// A `.pth` whose pickle names a callable (the classic `os.system`
/// payload) is refused and nothing runs: checkpoints are parsed as data,
/// never unpickled by executing what they name.
#[test]
fn a_pickle_that_names_a_callable_is_refused_and_not_run() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("pwned");
    // Protocol 0: GLOBAL posix.system, a tuple of one string, REDUCE, STOP.
    let payload = format!("cposix\nsystem\n(S'touch {}'\ntR.", marker.display());
    for name in ["evil.pth", "evil.pt"] {
        let path = dir.path().join(name);
        std::fs::write(&path, payload.as_bytes()).unwrap();
        let err = validate_with_weights(&path);
        assert!(
            err.contains(name) && err.contains("cannot read checkpoint"),
            "{err}"
        );
        assert!(!marker.exists(), "the payload ran");
    }
}

#[test]
fn non_finite_weights_fail_validation() {
    let Some(weights) = parity_weights() else {
        return;
    };
    let mut tensors = read_safetensors(&weights);
    let t = tensors
        .iter_mut()
        .find(|(n, _, v)| n.contains("update_block") && n.ends_with("weight") && v.len() > 8)
        .expect("an update-block weight in the parity checkpoint");
    t.2[3] = f32::NAN;
    t.2[5] = f32::INFINITY;
    let name = t.0.clone();
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("diverged.safetensors");
    write_safetensors(&bad, &tensors);
    let err = validate_with_weights(&bad);
    let key = name.trim_start_matches("module.");
    assert!(
        err.contains("NaN or infinite") && err.contains(key) && err.contains("(2 of"),
        "{err}"
    );
}

#[test]
fn zero_neighbours_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    crate::common::write_mvsnet(&scene, &crate::common::small_scene(3));
    // Every reference view lists no neighbour.
    std::fs::write(scene.join("pair.txt"), "3\n0\n0\n1\n0\n2\n0\n").unwrap();
    let graph = crate::common::write_graph(
        dir.path(),
        "g.toml",
        &format!(
            "[weights.cer]\npath = \"\"\n[nodes.scene]\ntype = \"io.mvsnet_scene\"\ndir = \"scene\"\n[nodes.net]\ntype = \"graph\"\nfile = \"{}\"\ninputs = {{ views = \"scene.views\" }}\n[nodes.depth]\ntype = \"io.pfm_writer\"\ninputs = {{ depth = \"net.depth\" }}\n",
            crate::common::project_root()
                .join("graphs/cer-mvs-net.toml")
                .display()
        ),
    );
    let out = dir.path().join("out");
    let err = crate::common::expect_clean_failure(&mvsflow(&[
        "run",
        graph.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ]));
    assert!(err.contains("no neighbour"), "{err}");
}

/// The aggregation ablation is one edit on the network node: the volume and
/// the update block both follow `aggregation` (two blocks of 33 channels).
#[test]
fn aggregation_ablation_is_one_graph_edit() {
    let dir = tempfile::tempdir().unwrap();
    let graph = crate::common::write_graph(
        dir.path(),
        "g.toml",
        &format!(
            "[weights.cer]\npath = \"\"\n[nodes.scene]\ntype = \"io.synthetic_scene\"\nviews = 3\nwidth = 64\nheight = 48\n[nodes.net]\ntype = \"graph\"\nfile = \"{}\"\ninputs = {{ views = \"scene.views\" }}\naggregation = [\"mean\", \"max\"]\niterations = 2\n[nodes.depth]\ntype = \"io.pfm_writer\"\ninputs = {{ depth = \"net.depth\" }}\n",
            crate::common::project_root()
                .join("graphs/cer-mvs-net.toml")
                .display()
        ),
    );
    let out = dir.path().join("out");
    let o = mvsflow(&[
        "run",
        graph.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read_dir(out.join("depth")).unwrap().count(), 3);
}
