//! Scale-out from the command line: `--shard i/n` runs on one machine give,
//! after `--gather`, the same files as a single run; bad shard input is a
//! clear message.

use std::path::Path;

use crate::common::{expect_clean_failure, mvsflow_in, stderr, stdout, write_graph};

/// Exact depth from the synthetic scene into every gather node type that
/// takes per-view values: the stitch, the back-projection, the depth
/// summary and the COLMAP workspace.
pub(crate) const GRAPH: &str = r#"[graph]
name = "tiny-shards"
description = "synthetic scene -> exact depth -> stitch, back-projection, depth summary, COLMAP workspace"

[params]
views = 5
seed = 3

[nodes.scene]
type = "io.synthetic_scene"
views = "${views}"
width = 64
height = 48
seed = "${seed}"
neighbours = 4

[nodes.depth]
type = "io.pfm_writer"
inputs = { depth = "scene.depth" }
dir = "depth"

[nodes.eval]
type = "eval.depth"
inputs = { depth = "scene.depth", gt = "scene.depth" }

[nodes.summary]
type = "eval.depth_summary"
inputs = { metrics = "eval.metrics" }
file = "eval/depth.json"

[nodes.stitch]
type = "fusion.dcc_stitch"
inputs = { depth = "scene.depth", views = "scene.views" }

[nodes.fused]
type = "io.ply_writer"
inputs = { points = "stitch.points" }
file = "fused.ply"

[nodes.cloud]
type = "fusion.backproject"
inputs = { depth = "scene.depth", views = "scene.views" }
stride = 2

[nodes.points]
type = "io.ply_writer"
inputs = { points = "cloud.points" }
file = "points.ply"

[nodes.workspace]
type = "io.colmap_workspace"
inputs = { depth = "scene.depth", views = "scene.views" }
dir = "colmap"
"#;

fn run(dir: &Path, args: &[&str]) -> std::process::Output {
    let mut all = vec!["run", "g.toml", "--no-progress", "--threads", "2"];
    all.extend_from_slice(args);
    mvsflow_in(dir, &all)
}

fn ok(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "stdout: {}\nstderr: {}",
        stdout(o),
        stderr(o)
    );
}

/// Every output file under `root` (not the shard store, the run record or
/// the report), relative, sorted.
pub fn files(root: &Path) -> Vec<String> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
            // The run's record and report say when and how it ran, which
            // differs between runs that wrote the same outputs.
            if rel == "shards" || rel == "run.json" || rel == "report.html" {
                continue;
            }
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push(rel);
            }
        }
    }
    let mut v = Vec::new();
    walk(root, root, &mut v);
    v.sort();
    v
}

#[test]
fn two_shards_and_a_gather_write_what_one_run_writes() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(dir.path(), "g.toml", GRAPH);
    ok(&run(dir.path(), &["--out", "single"]));
    let o = run(dir.path(), &["--out", "multi", "--shard", "0/2"]);
    ok(&o);
    assert!(
        stdout(&o).contains("tiny-shards shard 0/2: 3 views"),
        "{}",
        stdout(&o)
    );
    let multi = dir.path().join("multi");
    assert!(multi.join("depth/00000000.pfm").exists());
    assert!(
        !multi.join("depth/00000001.pfm").exists(),
        "not this shard's"
    );
    assert!(!multi.join("fused.ply").exists(), "a shard runs no gather");
    // One shard is not enough.
    let o = run(dir.path(), &["--out", "multi", "--gather"]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("missing shard 1/2 of 2"), "{err}");
    assert!(!multi.join("fused.ply").exists());

    ok(&run(dir.path(), &["--out", "multi", "--shard", "1/2"]));
    let o = run(dir.path(), &["--out", "multi", "--gather"]);
    ok(&o);
    assert!(
        stdout(&o).contains("tiny-shards gather: 5 views"),
        "{}",
        stdout(&o)
    );
    let single = dir.path().join("single");
    let (a, b) = (files(&single), files(&multi));
    assert_eq!(a, b, "the same files");
    for f in &a {
        let (x, y) = (
            std::fs::read(single.join(f)).unwrap(),
            std::fs::read(multi.join(f)).unwrap(),
        );
        assert!(x == y, "{f} differs between the single and the sharded run");
    }
    let cloud = mvsflow_nodes::formats::ply::read_ply(multi.join("fused.ply")).unwrap();
    assert!(cloud.len() > 100, "a real cloud: {} points", cloud.len());
}

#[test]
fn bad_shard_arguments_are_refused_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(dir.path(), "g.toml", GRAPH);
    for (args, needle) in [
        (
            &["--shard", "2/2"][..],
            "shard index 2 is out of range for 2 shards",
        ),
        (
            &["--shard", "0/0"][..],
            "the shard count n must be at least 1",
        ),
        (&["--shard", "1"][..], "expected `i/n` with 0 <= i < n"),
        (&["--shard", "0/2", "--gather"][..], "cannot be used with"),
    ] {
        let o = run(dir.path(), args);
        let err = expect_clean_failure(&o);
        assert!(
            err.contains(needle),
            "{args:?}: missing `{needle}` in:\n{err}"
        );
        assert_eq!(o.status.code(), Some(2), "{args:?}: a usage error");
    }
    assert!(!dir.path().join("out").exists(), "nothing ran");

    // A gather with no shard store at all.
    let o = run(dir.path(), &["--out", "o", "--gather"]);
    let err = expect_clean_failure(&o);
    assert!(err.contains("--gather: no shard store in"), "{err}");
    assert!(err.contains("--shard i/n"), "says what to run: {err}");
}

#[test]
fn a_gather_refuses_foreign_or_lacking_shards() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(dir.path(), "g.toml", GRAPH);
    for i in ["0/2", "1/2"] {
        ok(&run(dir.path(), &["--out", "o", "--shard", i]));
    }
    // Other `--set` values: another graph.
    let o = run(dir.path(), &["--out", "o", "--gather", "--set", "seed=4"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("shard 0/2") && err.contains("was written by graph `tiny-shards` with other"),
        "{err}"
    );
    // A shard of another split beside them.
    ok(&run(dir.path(), &["--out", "o", "--shard", "2/3"]));
    let err = expect_clean_failure(&run(dir.path(), &["--out", "o", "--gather"]));
    assert!(
        err.contains("shards of 2 different splits (of 2, of 3)"),
        "{err}"
    );
    std::fs::remove_dir_all(dir.path().join("o/shards/shard-2-of-3")).unwrap();
    // An item file lost.
    let item = dir.path().join("o/shards/shard-1-of-2/items/00000003.bin");
    let saved = std::fs::read(&item).unwrap();
    std::fs::remove_file(&item).unwrap();
    let err = expect_clean_failure(&run(dir.path(), &["--out", "o", "--gather"]));
    assert!(err.contains("items/00000003.bin: cannot read"), "{err}");
    // A truncated item file.
    std::fs::write(&item, &saved[..saved.len() / 2]).unwrap();
    let err = expect_clean_failure(&run(dir.path(), &["--out", "o", "--gather"]));
    assert!(
        err.contains("items/00000003.bin") && err.contains("truncated"),
        "{err}"
    );
    std::fs::write(&item, &saved).unwrap();
    // A manifest that lost an item: the run's items are not all there.
    let mpath = dir.path().join("o/shards/shard-1-of-2/manifest.json");
    let m = std::fs::read_to_string(&mpath).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&m).unwrap();
    json["items"].as_array_mut().unwrap().pop();
    std::fs::write(&mpath, serde_json::to_string(&json).unwrap()).unwrap();
    let err = expect_clean_failure(&run(dir.path(), &["--out", "o", "--gather"]));
    assert!(err.contains("missing item 00000003 (shard 1/2)"), "{err}");
    assert!(!dir.path().join("o/fused.ply").exists());
    std::fs::write(&mpath, m).unwrap();
    ok(&run(dir.path(), &["--out", "o", "--gather"]));
    assert!(dir.path().join("o/fused.ply").exists());
}

#[test]
fn the_slurm_scripts_run_shards_then_the_gather() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(dir.path(), "g.toml", GRAPH);
    let root = crate::common::project_root();
    let sbatch = root.join("scripts/slurm/mvsflow.sbatch");
    // The job array's tasks, as Slurm would start them, then the gather.
    let job = |args: &[&str], task: Option<&str>| {
        let mut c = std::process::Command::new("bash");
        c.arg(&sbatch)
            .args(args)
            .current_dir(dir.path())
            .env("MVSFLOW", crate::common::mvsflow_bin())
            .env("SLURM_CPUS_PER_TASK", "2")
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env_remove("RUST_LOG");
        if let Some(t) = task {
            c.env("SLURM_ARRAY_TASK_ID", t).env("MVSFLOW_SHARDS", "2");
        }
        c.output().unwrap()
    };
    let o = job(&["shard", "g.toml", "out"], None);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("not a job array task"),
        "{}",
        stderr(&o)
    );
    for t in ["0", "1"] {
        ok(&job(
            &["shard", "g.toml", "out", "--set", "views=4"],
            Some(t),
        ));
    }
    ok(&job(&["gather", "g.toml", "out", "--set", "views=4"], None));
    assert!(dir.path().join("out/fused.ply").exists());

    // submit.sh: the array, then the gather after it (a stand-in sbatch
    // records its arguments and answers job ids).
    let bin = dir.path().join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let fake = bin.join("sbatch");
    std::fs::write(
        &fake,
        "#!/bin/bash\necho \"$*\" >> \"$SBATCH_LOG\"\necho \"$((40 + $(wc -l < \"$SBATCH_LOG\")));cluster\"\n",
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let log = dir.path().join("sbatch.log");
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let o = std::process::Command::new("bash")
        .arg(root.join("scripts/slurm/submit.sh"))
        .args(["3", "g.toml", "out", "--set", "views=4"])
        .current_dir(dir.path())
        .env("PATH", path)
        .env("SBATCH_LOG", &log)
        .output()
        .unwrap();
    ok(&o);
    let calls = std::fs::read_to_string(&log).unwrap();
    let calls: Vec<&str> = calls.lines().collect();
    assert_eq!(calls.len(), 2, "{calls:?}");
    assert!(calls[0].contains("--array=0-2"), "{}", calls[0]);
    assert!(calls[0].contains("MVSFLOW_SHARDS=3"), "{}", calls[0]);
    assert!(
        calls[0].ends_with("mvsflow.sbatch shard g.toml out --set views=4"),
        "{}",
        calls[0]
    );
    assert!(
        calls[1].contains("--dependency=afterok:41 "),
        "{}",
        calls[1]
    );
    assert!(
        calls[1].ends_with("mvsflow.sbatch gather g.toml out --set views=4"),
        "{}",
        calls[1]
    );
    assert!(
        stdout(&o).contains("job array 41 (0-2); gather: job 42"),
        "{}",
        stdout(&o)
    );
}
