//! Crashes lose nothing: a run or a training killed (SIGKILL) at any
//! moment and then resumed writes exactly what an uninterrupted one writes.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::common::{mvsflow_bin, project_root, stderr};
use crate::shard::files;

/// The demo graph, small: a few seconds in a test build.
const SETS: [&str; 6] = [
    "--set",
    "views=4",
    "--set",
    "width=160",
    "--set",
    "height=120",
];

fn run(out: &Path, resume: bool) -> std::process::Child {
    let mut cmd = Command::new(mvsflow_bin());
    cmd.current_dir(project_root())
        .args(["run", "graphs/demo.toml", "--no-progress", "--out"])
        .arg(out)
        .args(SETS)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .env_remove("RUST_LOG");
    if resume {
        cmd.arg("--resume");
    }
    cmd.spawn().expect("mvsflow starts")
}

#[test]
fn a_run_killed_at_any_moment_resumes_to_the_same_files() {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    let o = run(&whole, false).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let expected = files(&whole);
    assert!(expected.iter().any(|f| f == "fused.ply"), "{expected:?}");
    let mut interrupted = 0;
    for (i, ms) in [300u64, 1500, 4000].into_iter().enumerate() {
        let out = dir.path().join(format!("killed{i}"));
        let mut child = run(&out, false);
        std::thread::sleep(Duration::from_millis(ms));
        // SIGKILL: no destructor, no flush, whatever it was writing.
        let _ = child.kill();
        let _ = child.wait();
        interrupted += (out.exists() && files(&out) != expected) as usize;
        let o = run(&out, true).wait_with_output().unwrap();
        assert!(o.status.success(), "resume after {ms} ms: {}", stderr(&o));
        assert_eq!(
            files(&out),
            expected,
            "resume after {ms} ms: the same files"
        );
        for f in &expected {
            let (a, b) = (
                std::fs::read(whole.join(f)).unwrap(),
                std::fs::read(out.join(f)).unwrap(),
            );
            assert!(
                a == b,
                "resume after {ms} ms: {f} differs from the uninterrupted run"
            );
        }
    }
    assert!(
        interrupted >= 2,
        "the kills should land mid-run ({interrupted} of 3 did)"
    );
}

/// A safetensors file as its header (JSON: tensor names, shapes, offsets
/// and the metadata map, whose key order the writer does not fix) and its
/// tensor bytes.
fn safetensors_parts(path: &Path) -> (serde_json::Value, Vec<u8>) {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header, bytes[8 + n..].to_vec())
}

fn train(graph: &Path, out: &Path, resume: bool) -> std::process::Child {
    let mut cmd = Command::new(mvsflow_bin());
    cmd.args(["train"])
        .arg(graph)
        .arg("--out")
        .arg(out)
        .args(["--no-progress", "--no-report", "--set", "steps=8"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .env_remove("RUST_LOG");
    if resume {
        cmd.arg("--resume");
    }
    cmd.spawn().expect("mvsflow starts")
}

/// A training run killed at any moment and resumed from its last
/// checkpoint (or started again when it had none) ends with the model and
/// the loss log of an uninterrupted run.
#[test]
fn a_training_killed_at_any_moment_resumes_to_the_same_model() {
    let dir = tempfile::tempdir().unwrap();
    // Checkpoints every 2 of 8 steps (the tiny graph's checkpoint_every).
    let graph = crate::train::tiny_graph(dir.path(), "tiny-kill");
    let whole = dir.path().join("whole");
    let began = std::time::Instant::now();
    let o = train(&graph, &whole, false).wait_with_output().unwrap();
    let took = began.elapsed();
    assert!(o.status.success(), "{}", stderr(&o));
    let model = safetensors_parts(&whole.join("model.safetensors"));
    let losses = crate::train::losses(&whole);
    assert_eq!(losses.len(), 8);
    let mut mid_run = 0;
    // Kills spread over the run: before the first checkpoint, between
    // checkpoints, near the end.
    for (i, share) in [0.2, 0.5, 0.8].into_iter().enumerate() {
        let out = dir.path().join(format!("killed{i}"));
        let at = took.mul_f64(share);
        let ms = at.as_millis();
        let mut child = train(&graph, &out, false);
        std::thread::sleep(at);
        mid_run += child.try_wait().unwrap().is_none() as usize;
        let _ = child.kill();
        let _ = child.wait();
        let resume = out.join("checkpoint.safetensors").is_file();
        let o = train(&graph, &out, resume).wait_with_output().unwrap();
        assert!(o.status.success(), "rerun after {ms} ms (resume {resume}): {}", stderr(&o));
        assert_eq!(
            crate::train::losses(&out),
            losses,
            "after a kill at {ms} ms: the loss log of an uninterrupted run"
        );
        assert!(
            safetensors_parts(&out.join("model.safetensors")) == model,
            "after a kill at {ms} ms: model.safetensors differs from the uninterrupted run's"
        );
    }
    assert!(mid_run >= 2, "the kills should land mid-run ({mid_run} of 3 did)");
}
