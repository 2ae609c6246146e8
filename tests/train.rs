//! `mvsflow train` and `mvsflow ablate` on a tiny training graph (32x24
//! crops, one GRU iteration per stage): learning, exact resume, checkpoint
//! safety, bad settings, wgpu, and the ablation runner.

use std::path::{Path, PathBuf};

use crate::common::{expect_clean_failure, mvsflow, project_root, stderr, stdout};

/// A tiny training graph in `dir`, using the repository's network subgraph.
pub(crate) fn tiny_graph(dir: &Path, name: &str) -> PathBuf {
    let net = project_root().join("graphs/cer-mvs-net.toml");
    let text = format!(
        r#"[graph]
name = "{name}"

[params]
lr = 1e-3
steps = 4
samples = 1000
aggregation = ["mean"]
device = "auto"
loss = "dynamic"
weights = ""
validate_every = 0

[weights.cer]
path = "${{weights}}"

[train]
steps = "${{steps}}"
batch = 1
lr = "${{lr}}"
schedule = "constant"
seed = 3
checkpoint_every = 2
validate_every = "${{validate_every}}"
validate_samples = 2

[nodes.samples]
type = "io.synthetic_stream"
samples = "${{samples}}"
width = 40
height = 32
views = 3
neighbours = 1
crop_width = 32
crop_height = 24

[nodes.net]
type = "graph"
file = "{net}"
inputs = {{ views = "samples.views" }}
iterations = 1
aggregation = "${{aggregation}}"
net_device = "${{device}}"

[nodes.loss]
type = "train.loss"
inputs = {{ state = "net.state", gt = "samples.depth" }}
variant = "${{loss}}"
"#,
        net = net.display()
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn train(graph: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        graph.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ];
    args.extend_from_slice(extra);
    mvsflow(&args)
}

pub(crate) fn losses(dir: &Path) -> Vec<f64> {
    std::fs::read_to_string(dir.join("loss.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect()
}

fn ok(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}",
        stdout(o),
        stderr(o)
    );
}

#[test]
fn training_learns_and_resumes_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let g = tiny_graph(tmp.path(), "tiny-train");
    // Straight through.
    let a = tmp.path().join("a");
    // A validation pass on 2 held-out samples every 2 steps.
    let val = ["--set", "validate_every=2"];
    ok(&train(&g, &a, &[&val[..], &["--set", "steps=6"]].concat()));
    for f in [
        "model.safetensors",
        "checkpoint.safetensors",
        "loss.csv",
        "validation.csv",
        "loss.png",
        "run.json",
        "report.html",
    ] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    assert_eq!(losses(&a).len(), 6);
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("run.json")).unwrap()).unwrap();
    assert_eq!(
        (record["kind"].as_str(), record["status"].as_str()),
        (Some("train"), Some("finished"))
    );
    assert_eq!(record["items"], 6, "steps done");
    let html = std::fs::read_to_string(a.join("report.html")).unwrap();
    assert!(html.contains("<section id=\"training\">") && html.contains("6 steps logged"));
    assert!(
        html.contains("Validation on held-out samples: 3 passes"),
        "validation in the report"
    );
    let validation = |d: &Path| -> Vec<(usize, f64, usize)> {
        std::fs::read_to_string(d.join("validation.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                (
                    f[0].parse().unwrap(),
                    f[1].parse().unwrap(),
                    f[2].parse().unwrap(),
                )
            })
            .collect()
    };
    let v = validation(&a);
    assert_eq!(
        v.iter().map(|r| (r.0, r.2)).collect::<Vec<_>>(),
        [(2, 2), (4, 2), (6, 2)]
    );
    assert!(v.iter().all(|r| r.1.is_finite() && r.1 > 0.0), "{v:?}");
    // Stopped after 3 steps (checkpoint at 3, the end of that run), resumed.
    let b = tmp.path().join("b");
    ok(&train(
        &g,
        &b,
        &[&val[..], &["--set", "steps=6", "--max-steps", "3"]].concat(),
    ));
    assert_eq!(losses(&b).len(), 3);
    let o = train(
        &g,
        &b,
        &[&val[..], &["--set", "steps=6", "--resume"]].concat(),
    );
    ok(&o);
    assert!(
        stdout(&o).contains("trained steps 3..6 of 6"),
        "{}",
        stdout(&o)
    );
    assert_eq!(
        losses(&a),
        losses(&b),
        "the resumed run saw the same losses"
    );
    assert_eq!(
        validation(&a),
        validation(&b),
        "and the same validation losses"
    );
    let tensors = |d: &Path| {
        let bytes = std::fs::read(d.join("model.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut all: Vec<(String, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(n, t)| (n, t.data().to_vec()))
            .collect();
        all.sort();
        all
    };
    assert!(
        tensors(&a) == tensors(&b),
        "a resumed run ends with exactly the same parameters"
    );
    // The model loads as inference weights (keys as in published checkpoints).
    let model =
        safetensors::SafeTensors::deserialize(&std::fs::read(a.join("model.safetensors")).unwrap())
            .unwrap()
            .names()
            .into_iter()
            .map(String::from)
            .collect::<Vec<_>>();
    assert!(
        model.contains(&"module.fnet.conv1.weight".to_string()),
        "{model:?}"
    );
    assert!(model.contains(&"module.update_block.gru.convz.weight".to_string()));
    assert_eq!(model.len(), 62, "{model:?}");

    // One sample over and over: the loss must fall.
    let c = tmp.path().join("c");
    ok(&train(
        &g,
        &c,
        &[
            "--set",
            "steps=12",
            "--set",
            "samples=1",
            "--set",
            "lr=2e-3",
        ],
    ));
    let l = losses(&c);
    let tail = l[9..].iter().sum::<f64>() / 3.0;
    assert!(tail < 0.8 * l[0], "loss did not fall: {l:?}");

    // Resume refuses another graph's checkpoint, and a run without --resume
    // refuses to overwrite one.
    let err = expect_clean_failure(&train(
        &g,
        &a,
        &[
            "--set",
            "aggregation=[\"mean\", \"max\"]",
            "--resume",
            "--set",
            "steps=8",
        ],
    ));
    assert!(err.contains("does not fit this graph"), "{err}");
    assert!(
        err.contains("module.update_block.corr_encoder.0.weight"),
        "{err}"
    );
    let other = tiny_graph(tmp.path(), "other-graph");
    let err = expect_clean_failure(&train(&other, &a, &["--resume", "--set", "steps=8"]));
    assert!(err.contains("written by graph `tiny-train`"), "{err}");
    let err = expect_clean_failure(&train(&g, &a, &[]));
    assert!(err.contains("pass --resume"), "{err}");
    let err = expect_clean_failure(&train(&g, &tmp.path().join("none"), &["--resume"]));
    assert!(err.contains("no checkpoint"), "{err}");

    // A checkpoint that cannot be written (file-size limit: "disk full")
    // fails the run and leaves the last good checkpoint as it was.
    #[cfg(target_os = "linux")]
    {
        let before = std::fs::read(b.join("checkpoint.safetensors")).unwrap();
        let script = format!(
            "trap '' XFSZ; ulimit -f 6000; exec {} train {} --out {} --no-progress --resume --set steps=8",
            crate::common::mvsflow_bin().display(),
            g.display(),
            b.display()
        );
        let o = std::process::Command::new("bash")
            .args(["-c", &script])
            .output()
            .unwrap();
        let err = expect_clean_failure(&o);
        assert!(err.contains("checkpoint"), "{err}");
        assert!(err.contains("is intact; continue with --resume"), "{err}");
        assert_eq!(
            std::fs::read(b.join("checkpoint.safetensors")).unwrap(),
            before
        );
        let leftovers: Vec<_> = std::fs::read_dir(&b)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp-"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }
}

#[test]
fn bad_train_settings_are_located() {
    let tmp = tempfile::tempdir().unwrap();
    let g = tiny_graph(tmp.path(), "tiny-bad");
    let o = mvsflow(&["validate", g.to_str().unwrap(), "--set", "lr=0"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("[train]: parameter `lr` = 0 is out of range [1e-12, 10]"),
        "{err}"
    );
    assert!(err.contains("tiny-bad.toml:"), "{err}");
    let text = std::fs::read_to_string(&g)
        .unwrap()
        .replace("checkpoint_every = 2", "checkpoint_evry = 2");
    std::fs::write(&g, text).unwrap();
    let err = expect_clean_failure(&mvsflow(&["validate", g.to_str().unwrap()]));
    assert!(
        err.contains("unknown key `checkpoint_evry` in [train]"),
        "{err}"
    );
    assert!(err.contains("did you mean `checkpoint_every`?"), "{err}");
    // A graph without [train] or without a loss cannot train.
    let demo = project_root().join("graphs/demo.toml");
    let err = expect_clean_failure(&train(&demo, &tmp.path().join("d"), &[]));
    assert!(err.contains("has no [train] table"), "{err}");
}

/// A few steps on wgpu (Mesa's software driver on CI); without an adapter
/// the nodes fall back to the CPU, which the note says.
#[test]
fn training_runs_on_wgpu() {
    let tmp = tempfile::tempdir().unwrap();
    let g = tiny_graph(tmp.path(), "tiny-gpu");
    let out = tmp.path().join("gpu");
    let o = train(&g, &out, &["--set", "device=gpu", "--set", "steps=2"]);
    ok(&o);
    if stderr(&o).contains("running on the CPU") {
        eprintln!("note: no GPU adapter; the wgpu training test ran on the CPU");
    }
    let l = losses(&out);
    assert_eq!(l.len(), 2);
    assert!(l.iter().all(|x| x.is_finite() && *x > 0.0), "{l:?}");
}

/// Tiny settings for the ablation runner: one step on 32x24 crops, one
/// iteration, one small held-out scene.
const TINY_ABLATION: [&str; 16] = [
    "--set",
    "steps=1",
    "--set",
    "iterations=1",
    "--set",
    "crop_width=32",
    "--set",
    "crop_height=24",
    "--eval-set",
    "samples=1",
    "--eval-set",
    "width=64",
    "--eval-set",
    "height=48",
    "--eval-set",
    "iterations=1",
];

fn ablation_graphs() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(project_root().join("graphs/ablations"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with("loss-") || n.starts_with("aggregation-")
        })
        .collect();
    v.sort();
    v
}

/// Every ablation graph trains and is scored (the aggregation ones with
/// their own aggregation: a mismatch would fail to load the model), and the
/// runner writes the table, plot and JSON; a second run reuses the models.
#[test]
fn ablation_runner_runs_every_ablation_graph() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ablation");
    let graphs = ablation_graphs();
    assert_eq!(graphs.len(), 8);
    let mut args: Vec<String> = vec!["ablate".into()];
    args.extend(graphs.iter().map(|g| g.display().to_string()));
    args.extend([
        "--out".to_string(),
        out.display().to_string(),
        "--no-progress".into(),
    ]);
    args.extend(TINY_ABLATION.iter().map(|s| s.to_string()));
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = mvsflow(&argv);
    ok(&o);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    for g in &graphs {
        let name = g.file_stem().unwrap().to_string_lossy();
        assert!(
            md.contains(&format!("| {name} | 1 |")),
            "{name} missing:\n{md}"
        );
    }
    assert!(md.contains("< 1% |"), "{md}");
    assert!(out.join("results.png").is_file());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(json.as_array().unwrap().len(), 8);
    // The ablation's report, linking each graph's training and evaluation reports.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(
        html.contains("<section id=\"ablation\">"),
        "no ablation section"
    );
    for g in &graphs {
        let name = g.file_stem().unwrap().to_string_lossy();
        assert!(
            html.contains(&format!("href=\"{name}/eval/report.html\"")),
            "{name}"
        );
        assert!(out.join(&*name).join("report.html").is_file());
        assert!(out.join(&*name).join("eval/report.html").is_file());
    }
    let out_arg = out.display().to_string();
    let mut again = vec!["ablate", argv[1], "--out", &out_arg, "--no-progress"];
    again.extend(TINY_ABLATION);
    let o2 = mvsflow(&again);
    ok(&o2);
    assert!(stdout(&o2).contains("already trained"), "{}", stdout(&o2));
}

/// Every ablation graph is the training graph with exactly the one
/// parameter its name says changed.
#[test]
fn ablation_graphs_change_one_parameter() {
    let dir = project_root().join("graphs/ablations");
    let mut seen = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        let name = path.file_stem().unwrap().to_string_lossy().into_owned();
        let Some((kind, _)) = name.split_once('-') else {
            continue;
        };
        if kind != "loss" && kind != "aggregation" {
            continue;
        }
        let doc: toml_edit::DocumentMut = std::fs::read_to_string(&path).unwrap().parse().unwrap();
        assert_eq!(
            doc["graph"]["extends"].as_str(),
            Some("../train-synthetic.toml"),
            "{name}"
        );
        let params = doc["params"].as_table().unwrap();
        assert_eq!(params.len(), 1, "{name}");
        assert!(params.contains_key(kind), "{name}");
        assert!(
            doc.get("nodes").is_none() && doc.get("train").is_none(),
            "{name}"
        );
        seen += 1;
    }
    assert_eq!(seen, 8);
}

/// `io.mvsnet_scene` with GT depth PFMs (DTU / BlendedMVS training folders)
/// feeds the same training graph through `train.augment`; a missing PFM and an unconfigured `depth`
/// port are clear errors.
#[test]
fn training_reads_mvsnet_folders_with_gt_depth() {
    use crate::common::{small_scene, write_mvsnet};
    let tmp = tempfile::tempdir().unwrap();
    let scene_dir = tmp.path().join("scan1");
    let scene = small_scene(3);
    write_mvsnet(&scene_dir, &scene);
    std::fs::create_dir_all(scene_dir.join("depths")).unwrap();
    for i in 0..3 {
        let depth = scene.render(i).unwrap().gt_depth.unwrap();
        let mut f = std::fs::File::create(scene_dir.join(format!("depths/{i:08}.pfm"))).unwrap();
        mvsflow_nodes::formats::pfm::write_pfm(&mut f, &depth).unwrap();
    }
    let net = project_root().join("graphs/cer-mvs-net.toml");
    let graph = |depth: &str| {
        format!(
            r#"[graph]
name = "mvsnet-train"

[weights.cer]
path = ""

[train]
steps = 3
batch = 1
checkpoint_every = 3

[nodes.scene]
type = "io.mvsnet_scene"
dir = "{dir}"
neighbours = 1
{depth}

# The reference augmentation: random scale, then a crop.
[nodes.aug]
type = "train.augment"
inputs = {{ views = "scene.views", depth = "scene.depth" }}
crop_width = 32
crop_height = 24

[nodes.net]
type = "graph"
file = "{net}"
inputs = {{ views = "aug.views" }}
iterations = 1

[nodes.loss]
type = "train.loss"
inputs = {{ state = "net.state", gt = "aug.depth" }}
"#,
            dir = scene_dir.display(),
            net = net.display()
        )
    };
    let g = crate::common::write_graph(
        tmp.path(),
        "ok.toml",
        &graph("depth = \"depths/{id:08}.pfm\""),
    );
    ok(&train(&g, &tmp.path().join("run"), &[]));
    // One epoch: every view of the scan once.
    let l = losses(&tmp.path().join("run"));
    assert_eq!(l.len(), 3);
    assert!(l.iter().all(|x| x.is_finite()), "{l:?}");

    std::fs::remove_file(scene_dir.join("depths/00000001.pfm")).unwrap();
    let err = expect_clean_failure(&train(&g, &tmp.path().join("run2"), &[]));
    assert!(err.contains("depths/00000001.pfm"), "{err}");

    let g = crate::common::write_graph(tmp.path(), "nodepth.toml", &graph(""));
    let err = expect_clean_failure(&train(&g, &tmp.path().join("run3"), &[]));
    assert!(
        err.contains("produced no `depth` output, which node `aug` needs"),
        "{err}"
    );
}

/// graphs/train-dtu.toml and graphs/train-blendedmvs.toml train, at tiny
/// settings, on folders in the datasets' own layouts (written here from a
/// synthetic scene): DTU with its full-resolution naming (Cameras/,
/// Rectified_raw/scanN/ with 7 lights, Depths_raw/scanN/), BlendedMVS with
/// five scene folders.
#[test]
fn dataset_training_graphs_run_on_their_layouts() {
    use crate::common::{cam_txt, small_scene};
    use std::fmt::Write as _;
    let tmp = tempfile::tempdir().unwrap();
    let scene = small_scene(4);
    let views: Vec<_> = (0..4).map(|i| scene.render(i).unwrap()).collect();
    let mut pair = String::from("4\n");
    for i in 0..4 {
        let nb = &scene.neighbours[i];
        let list: Vec<String> = nb.iter().map(|j| format!("{j} 1.0")).collect();
        let _ = writeln!(pair, "{i}\n{} {}", nb.len(), list.join(" "));
    }
    let write_depth = |path: &Path, i: usize| {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let mut f = std::fs::File::create(path).unwrap();
        mvsflow_nodes::formats::pfm::write_pfm(&mut f, views[i].gt_depth.as_ref().unwrap())
            .unwrap();
    };
    let cam = |i: usize| {
        let (lo, hi) = views[i].depth_range.unwrap();
        cam_txt(&views[i].camera, lo, hi)
    };

    let dtu = tmp.path().join("dtu");
    std::fs::create_dir_all(dtu.join("Cameras")).unwrap();
    std::fs::create_dir_all(dtu.join("Rectified_raw/scan1")).unwrap();
    std::fs::write(dtu.join("Cameras/pair.txt"), &pair).unwrap();
    for (i, v) in views.iter().enumerate() {
        std::fs::write(dtu.join(format!("Cameras/{i:08}_cam.txt")), cam(i)).unwrap();
        for light in 0..7 {
            let name = format!("Rectified_raw/scan1/rect_{:03}_{light}_r5000.png", i + 1);
            v.image.save(dtu.join(name)).unwrap();
        }
        write_depth(
            &dtu.join(format!("Depths_raw/scan1/depth_map_{i:04}.pfm")),
            i,
        );
    }

    let blended = tmp.path().join("blended");
    for s in 0..5 {
        let dir = blended.join(format!("scene{s}"));
        std::fs::create_dir_all(dir.join("cams")).unwrap();
        std::fs::create_dir_all(dir.join("blended_images")).unwrap();
        std::fs::write(dir.join("cams/pair.txt"), &pair).unwrap();
        for (i, v) in views.iter().enumerate() {
            std::fs::write(dir.join(format!("cams/{i:08}_cam.txt")), cam(i)).unwrap();
            v.image
                .save(dir.join(format!("blended_images/{i:08}.jpg")))
                .unwrap();
            write_depth(&dir.join(format!("rendered_depth_maps/{i:08}.pfm")), i);
        }
    }

    let small = [
        "--set",
        "steps=2",
        "--set",
        "neighbours=2",
        "--set",
        "iterations=1",
        "--set",
        "crop_width=32",
        "--set",
        "crop_height=24",
    ];
    for (graph, data, extra) in [
        ("train-dtu", &dtu, vec!["--set", "scans=[\"scan1\"]"]),
        ("train-blendedmvs", &blended, vec![]),
    ] {
        let data = format!("data={}", data.display());
        let mut args = vec!["--set", data.as_str()];
        args.extend_from_slice(&small);
        args.extend(extra);
        let out = tmp.path().join(graph);
        let g = project_root().join(format!("graphs/{graph}.toml"));
        ok(&train(&g, &out, &args));
        let l = losses(&out);
        assert_eq!(l.len(), 2, "{graph}");
        assert!(
            l.iter().all(|x| x.is_finite() && *x > 0.0),
            "{graph}: {l:?}"
        );
    }
    // Without the data folder: the error says what to set.
    let err = expect_clean_failure(&train(
        &project_root().join("graphs/train-dtu.toml"),
        &tmp.path().join("none"),
        &small,
    ));
    assert!(err.contains("no training data"), "{err}");
}

/// A published `.pth` checkpoint initialises training: after one step at
/// a negligible learning rate the model holds the published weights (the
/// parity vectors keep them also as .safetensors, same keys).
#[test]
fn training_starts_from_a_pth_checkpoint() {
    let Some(dir) = mvsflow_nodes::tensor::parity::parity_dir() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let g = tiny_graph(tmp.path(), "from-pth");
    let out = tmp.path().join("run");
    let set = format!("weights={}", dir.join("weights.pth").display());
    ok(&train(
        &g,
        &out,
        &["--set", &set, "--set", "steps=1", "--set", "lr=1e-12"],
    ));
    let read = |p: PathBuf| std::fs::read(p).unwrap();
    let (ours, theirs) = (
        read(out.join("model.safetensors")),
        read(dir.join("weights.safetensors")),
    );
    let ours = safetensors::SafeTensors::deserialize(&ours).unwrap();
    let theirs = safetensors::SafeTensors::deserialize(&theirs).unwrap();
    let f32s = |b: &[u8]| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let mut compared = 0;
    for (name, t) in theirs.tensors() {
        let key = if name.starts_with("module.") {
            name.clone()
        } else {
            format!("module.{name}")
        };
        let Ok(o) = ours.tensor(&key) else { continue };
        let (a, b) = (f32s(o.data()), f32s(t.data()));
        assert_eq!(a.len(), b.len(), "{key}");
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "{key}: {worst}");
        compared += 1;
    }
    assert!(compared >= 40, "only {compared} tensors matched by name");
}

/// The bundled demo model against random weights on held-out synthetic
/// scenes (`graphs/eval-synthetic.toml`, made small): the model must win by
/// a wide margin, as the README's table says.
#[test]
fn bundled_model_beats_random_weights_on_held_out_scenes() {
    let score = |weights: Option<&str>| -> (Option<f64>, Option<f64>) {
        let out = tempfile::tempdir().unwrap();
        let mut args = vec![
            "run",
            "graphs/eval-synthetic.toml",
            "--out",
            out.path().to_str().unwrap(),
            "--no-progress",
            "--set",
            "samples=2",
            "--set",
            "width=160",
            "--set",
            "height=120",
            "--set",
            "iterations=4",
        ];
        if let Some(w) = weights {
            args.extend(["--set", w]);
        }
        let o = mvsflow(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.path().join("eval/depth.json")).unwrap())
                .unwrap();
        let s = &report["summary"];
        // Thresholds [0.01, 0.02, 0.05]. Null where no pixel was evaluated
        // (random weights may predict no valid depth at all).
        (s["within"][0].as_f64(), s["abs_rel"].as_f64())
    };
    let (model_within, model_abs_rel) = match score(None) {
        (Some(w), Some(a)) => (w, a),
        other => panic!("the bundled model evaluated no pixel: {other:?}"),
    };
    let (random_within, random_abs_rel) = score(Some("weights="));
    let (random_within, random_abs_rel) = (
        random_within.unwrap_or(0.0),
        random_abs_rel.unwrap_or(f64::INFINITY),
    );
    assert!(
        model_within > 0.2 && model_within > 20.0 * random_within,
        "within 1 %: model {model_within}, random {random_within}"
    );
    assert!(
        model_abs_rel < 0.1 && random_abs_rel > 10.0 * model_abs_rel,
        "abs-rel: model {model_abs_rel}, random {random_abs_rel}"
    );
}
