//! The short fuzz run of CI: `mvsflow-fuzz` over every reader of outside
//! data for `$MVSFLOW_FUZZ_SECONDS` (default 40 s) with a fixed seed. The
//! long run is the same binary with `--seconds` (README "Fuzzing").

use std::process::Command;

use crate::common::{stderr, stdout};

#[test]
fn every_reader_survives_the_short_fuzz_run() {
    let seconds = std::env::var("MVSFLOW_FUZZ_SECONDS").unwrap_or_else(|_| "40".into());
    let crashes = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_mvsflow-fuzz"))
        .args(["--seconds", &seconds, "--seed", "20261218", "--crash-dir"])
        .arg(crashes.path())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "the fuzzer found failing inputs (saved under {}, which this test removes; rerun \
         `mvsflow-fuzz --seed 20261218 --crash-dir DIR` to keep them):\n{}",
        crashes.path().display(),
        stderr(&o)
    );
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let names: Vec<&str> = lines
        .iter()
        .map(|l| l["target"].as_str().unwrap())
        .collect();
    for t in [
        "pfm",
        "ply",
        "mvsnet-cam",
        "mvsnet-pair",
        "mat",
        "colmap-text",
        "colmap-bin",
        "tnt-alignment",
        "tnt-crop",
        "image",
        "graph-toml",
        "safetensors",
        "pth",
        "shard-store",
    ] {
        assert!(names.contains(&t), "target {t} missing: {names:?}");
    }
    for l in &lines {
        // Every target ran many cases, and its mutations reached both
        // outcomes (a harness that only produces garbage tests one branch).
        assert!(l["cases"].as_u64().unwrap() >= 50, "{l}");
        assert!(
            l["accepted"].as_u64().unwrap() > 0 && l["refused"].as_u64().unwrap() > 0,
            "{l}"
        );
    }
}
