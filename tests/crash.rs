//! Crashes and faults lose nothing: a run or a training killed (SIGKILL)
//! at any moment and then resumed writes exactly what an uninterrupted one
//! writes; a full disk or a read-only output directory is a clear error
//! that leaves the last good files (and checkpoint) as they were.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use crate::common::{expect_clean_failure, mvsflow_bin, project_root, stderr};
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
    train_steps(graph, out, resume, 8)
}

fn train_steps(graph: &Path, out: &Path, resume: bool, steps: usize) -> std::process::Child {
    let mut cmd = Command::new(mvsflow_bin());
    cmd.args(["train"])
        .arg(graph)
        .arg("--out")
        .arg(out)
        .args([
            "--no-progress",
            "--no-report",
            "--set",
            &format!("steps={steps}"),
        ])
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
        assert!(
            o.status.success(),
            "rerun after {ms} ms (resume {resume}): {}",
            stderr(&o)
        );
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
    assert!(
        mid_run >= 2,
        "the kills should land mid-run ({mid_run} of 3 did)"
    );
}

/// `mvsflow ARGS` (in the project root) with every file it writes limited
/// to `kib` KiB (`ulimit -f`, RLIMIT_FSIZE): a write past the limit fails
/// as on a full disk (EFBIG rather than ENOSPC, with SIGXFSZ ignored so
/// the write returns the error instead of killing the process).
fn with_file_limit(kib: u64, args: &[&str]) -> Output {
    Command::new("bash")
        .arg("-c")
        .arg(format!(
            "trap '' XFSZ; ulimit -f {kib} && exec \"$0\" \"$@\""
        ))
        .arg(mvsflow_bin())
        .args(args)
        .current_dir(project_root())
        .env_remove("RUST_LOG")
        .output()
        .expect("bash runs mvsflow")
}

/// Every file under `root`, hidden ones included, with its bytes.
fn snapshot(root: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(root, root, &mut m);
    m
}

/// Files a write left half-done (`write_atomic`'s `.NAME.tmp-PID`).
fn temporaries(files: &BTreeMap<String, Vec<u8>>) -> Vec<&String> {
    files.keys().filter(|f| f.contains(".tmp-")).collect()
}

/// A full disk in the middle of a run: the run stops with an error naming
/// the file it could not write and why; every file of the previous run
/// that the new one could not replace whole is byte for byte the old one,
/// and no partial file is left under any name.
#[test]
fn a_full_disk_fails_clearly_and_keeps_the_last_good_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = run(&out, false).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let good = snapshot(&out);
    const LIMIT_KIB: u64 = 16;
    let large = good
        .values()
        .filter(|b| b.len() as u64 > LIMIT_KIB * 1024)
        .count();
    assert!(
        large >= 5,
        "the demo writes files larger than the limit: {:?}",
        good.keys()
    );
    // Another seed: every output would change.
    let mut args = vec![
        "run",
        "graphs/demo.toml",
        "--no-progress",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend(SETS);
    args.extend(["--set", "seed=8"]);
    let err = expect_clean_failure(&with_file_limit(LIMIT_KIB, &args));
    assert!(
        err.contains("File too large") && err.contains(out.to_str().unwrap()),
        "the error names the file and the cause:\n{err}"
    );
    let now = snapshot(&out);
    assert!(
        temporaries(&now).is_empty(),
        "partial files left: {:?}",
        temporaries(&now)
    );
    for (f, old) in &good {
        let Some(new) = now.get(f) else {
            panic!("{f} of the last good run is gone")
        };
        // A file the limit let through was replaced whole (atomically).
        if old.len() as u64 > LIMIT_KIB * 1024 {
            assert!(new == old, "{f}: the last good file was changed");
        }
    }
}

/// A read-only output directory: root ignores permission bits, so as
/// root a read-only bind mount of it; otherwise mode 0555. Undone on drop.
struct ReadOnly {
    dir: PathBuf,
    mounted: bool,
}

impl ReadOnly {
    fn make(dir: &Path) -> Option<ReadOnly> {
        let root = Command::new("id").arg("-u").output().ok()?.stdout == b"0\n";
        if !root {
            set_mode(dir, 0o555);
            return Some(ReadOnly {
                dir: dir.to_path_buf(),
                mounted: false,
            });
        }
        let ok = |args: &[&str]| {
            Command::new("mount")
                .args(args)
                .arg(dir)
                .arg(dir)
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        };
        if !ok(&["--bind"]) {
            return None;
        }
        let ro = ReadOnly {
            dir: dir.to_path_buf(),
            mounted: true,
        };
        ok(&["-o", "remount,bind,ro"]).then_some(ro)
    }
}

impl Drop for ReadOnly {
    fn drop(&mut self) {
        if self.mounted {
            let _ = Command::new("umount").arg(&self.dir).status();
        } else {
            set_mode(&self.dir, 0o755);
        }
    }
}

fn set_mode(dir: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            set_mode(&p, mode);
        }
    }
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(mode)).unwrap();
}

#[test]
fn a_read_only_output_directory_fails_before_any_work_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = run(&out, false).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let good = snapshot(&out);
    let Some(_ro) = ReadOnly::make(&out) else {
        eprintln!(
            "SKIP: cannot make {} read-only here (root without mount rights)",
            out.display()
        );
        return;
    };
    let o = run(&out, false).wait_with_output().unwrap();
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("cannot write to the output directory")
            && (err.contains("Read-only file system") || err.contains("Permission denied")),
        "{err}"
    );
    assert!(
        snapshot(&out) == good,
        "a refused run changed the output directory"
    );
}

/// A full disk when a checkpoint is due: the training stops with an error
/// naming the file (the model, written first); the last checkpoint and
/// model are as they were,
/// and a resume from them (with space again) finishes the run.
#[test]
fn a_full_disk_during_training_keeps_the_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let graph = crate::train::tiny_graph(dir.path(), "tiny-full");
    let out = dir.path().join("out");
    let o = train(&graph, &out, false).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let good = snapshot(&out);
    let ckpt = "checkpoint.safetensors".to_string();
    const LIMIT_KIB: u64 = 64;
    assert!(good[&ckpt].len() as u64 > LIMIT_KIB * 1024);
    let o = with_file_limit(
        LIMIT_KIB,
        &[
            "train",
            graph.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-progress",
            "--no-report",
            "--set",
            "steps=12",
            "--resume",
        ],
    );
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("File too large") && err.contains(".safetensors"),
        "{err}"
    );
    let now = snapshot(&out);
    assert!(
        temporaries(&now).is_empty(),
        "partial files left: {:?}",
        temporaries(&now)
    );
    for f in [&ckpt, &"model.safetensors".to_string()] {
        assert!(now[f] == good[f], "{f} was changed by the failed training");
    }
    let o = train_steps(&graph, &out, true, 12)
        .wait_with_output()
        .unwrap();
    assert!(
        o.status.success(),
        "resume after the full disk: {}",
        stderr(&o)
    );
    assert_eq!(crate::train::losses(&out).len(), 12);
}

/// A full disk while a shard stores its items: a clear error, no partial
/// file, and the shard counts as incomplete, so a gather refuses it
/// rather than reading a half-written store.
#[test]
fn a_full_disk_leaves_a_shard_incomplete_not_corrupt() {
    let dir = tempfile::tempdir().unwrap();
    let graph = crate::common::write_graph(dir.path(), "g.toml", crate::shard::GRAPH);
    let out = dir.path().join("out");
    let (g, o) = (graph.to_str().unwrap(), out.to_str().unwrap());
    let ok = crate::common::mvsflow(&["run", g, "--no-progress", "--out", o, "--shard", "0/1"]);
    assert!(ok.status.success(), "{}", stderr(&ok));
    let err = expect_clean_failure(&with_file_limit(
        4,
        &[
            "run",
            g,
            "--no-progress",
            "--out",
            o,
            "--shard",
            "0/1",
            "--set",
            "seed=4",
        ],
    ));
    assert!(err.contains("File too large"), "{err}");
    assert!(temporaries(&snapshot(&out)).is_empty());
    let err = expect_clean_failure(&crate::common::mvsflow(&[
        "run",
        g,
        "--no-progress",
        "--out",
        o,
        "--gather",
    ]));
    assert!(
        err.contains("no complete shard") && err.contains("incomplete"),
        "{err}"
    );
}
