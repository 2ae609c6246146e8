//! Crashes lose nothing: a run killed (SIGKILL) at any moment and then
//! resumed writes exactly what an uninterrupted run writes.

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
