//! The Slurm scripts under a real Slurm: a single-node cluster on localhost
//! (munged, slurmctld and slurmd with a minimal configuration written here,
//! in a temporary folder, on free ports), `scripts/slurm/submit.sh` submits
//! the shard array and the gather job, and the outputs must equal a
//! single-process run. Without Slurm (or not as root, which slurmd needs)
//! the tests say they skipped; `.ci/run` installs Slurm and sets
//! `MVSFLOW_REQUIRE_SLURM=1`, so CI never skips them.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::{mvsflow_bin, mvsflow_in, project_root, stderr, stdout, write_graph};

/// A running single-node cluster; shut down when dropped.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

fn find(name: &str) -> Option<PathBuf> {
    let path = std::env::var("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/usr/bin", "/sbin", "/usr/local/sbin"].map(PathBuf::from))
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// Two distinct free ports (both held until both are chosen).
fn free_ports() -> (u16, u16) {
    let a = TcpListener::bind("127.0.0.1:0").unwrap();
    let b = TcpListener::bind("127.0.0.1:0").unwrap();
    (
        a.local_addr().unwrap().port(),
        b.local_addr().unwrap().port(),
    )
}

/// Why a cluster cannot start here, if it cannot.
fn unavailable() -> Option<String> {
    let missing: Vec<&str> = [
        "munged",
        "slurmctld",
        "slurmd",
        "sbatch",
        "squeue",
        "scontrol",
        "sinfo",
        "scancel",
    ]
    .into_iter()
    .filter(|b| find(b).is_none())
    .collect();
    if !missing.is_empty() {
        return Some(format!(
            "{} not installed (Debian: apt-get install slurm-wlm munge)",
            missing.join(", ")
        ));
    }
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    if !root {
        return Some("slurmd runs jobs as their user and needs root".into());
    }
    None
}

impl Cluster {
    /// A cluster, or None (with a message) where none can run and none is required.
    fn start() -> Option<Cluster> {
        if let Some(why) = unavailable() {
            assert!(
                std::env::var_os("MVSFLOW_REQUIRE_SLURM").is_none(),
                "MVSFLOW_REQUIRE_SLURM is set but no Slurm cluster can start: {why}"
            );
            eprintln!("skipped: no local Slurm cluster: {why}");
            return None;
        }
        // Short paths: the munge socket's path must fit a sockaddr_un.
        let dir = tempfile::Builder::new()
            .prefix("mvsflow-slurm")
            .tempdir_in("/tmp")
            .unwrap();
        let d = dir.path();
        for sub in ["state", "spool"] {
            std::fs::create_dir_all(d.join(sub)).unwrap();
        }
        use std::os::unix::fs::PermissionsExt;
        let conf = d.join("slurm.conf");
        // From here on, Drop stops whatever was started.
        let cluster = Cluster { dir, conf };
        let d = cluster.dir.path();
        let key = d.join("munge.key");
        let bytes: Vec<u8> = (0..1024u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8 ^ std::process::id() as u8)
            .collect();
        std::fs::write(&key, bytes).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o400)).unwrap();
        let socket = d.join("munge.sock");
        run_ok(
            Command::new(find("munged").unwrap())
                .arg("--force")
                .arg(format!("--key-file={}", key.display()))
                .arg(format!("--socket={}", socket.display()))
                .arg(format!("--pid-file={}", d.join("munged.pid").display()))
                .arg(format!("--log-file={}", d.join("munged.log").display()))
                .arg(format!("--seed-file={}", d.join("munged.seed").display())),
        );
        let host = String::from_utf8(Command::new("hostname").arg("-s").output().unwrap().stdout)
            .unwrap()
            .trim()
            .to_string();
        let p = |name: &str| d.join(name).display().to_string();
        // What this machine has (slurmd refuses a node configured larger);
        // the jobs ask for little memory, nothing enforces it.
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let (ctld_port, d_port) = free_ports();
        std::fs::write(
            &cluster.conf,
            format!(
                "ClusterName=mvsflowtest\n\
                 SlurmctldHost={host}(127.0.0.1)\n\
                 SlurmUser=root\nSlurmdUser=root\n\
                 SlurmctldPort={}\nSlurmdPort={}\n\
                 AuthType=auth/munge\nAuthInfo=socket={}\nCredType=cred/munge\n\
                 StateSaveLocation={}\nSlurmdSpoolDir={}\n\
                 SlurmctldPidFile={}\nSlurmdPidFile={}\n\
                 SlurmctldLogFile={}\nSlurmdLogFile={}\n\
                 ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\n\
                 MpiDefault=none\nSchedulerType=sched/backfill\n\
                 SelectType=select/cons_tres\nSelectTypeParameters=CR_CPU\n\
                 ReturnToService=2\nJobAcctGatherType=jobacct_gather/none\n\
                 AccountingStorageType=accounting_storage/none\nJobCompType=jobcomp/none\n\
                 MinJobAge=600\n\
                 NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=1000 State=UNKNOWN\n\
                 PartitionName=ci Nodes=ALL Default=YES MaxTime=INFINITE State=UP\n",
                ctld_port,
                d_port,
                socket.display(),
                p("state"),
                p("spool"),
                p("slurmctld.pid"),
                p("slurmd.pid"),
                p("slurmctld.log"),
                p("slurmd.log"),
            ),
        )
        .unwrap();
        run_ok(
            Command::new(find("slurmctld").unwrap())
                .args(["-f".as_ref(), cluster.conf.as_os_str()]),
        );
        run_ok(
            Command::new(find("slurmd").unwrap()).args(["-f".as_ref(), cluster.conf.as_os_str()]),
        );
        // The node up and idle before anything is submitted.
        let start = Instant::now();
        loop {
            let o = cluster
                .cmd("sinfo")
                .args(["-h", "-o", "%T"])
                .output()
                .unwrap();
            let state = String::from_utf8_lossy(&o.stdout).trim().to_string();
            if state == "idle" {
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "the node is `{state}` after 60 s; {}",
                cluster.logs()
            );
            std::thread::sleep(Duration::from_millis(300));
        }
        Some(cluster)
    }

    /// A Slurm client command talking to this cluster.
    fn cmd(&self, name: &str) -> Command {
        let mut c = Command::new(find(name).unwrap_or_else(|| PathBuf::from(name)));
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn logs(&self) -> String {
        ["slurmctld.log", "slurmd.log"]
            .iter()
            .map(|f| {
                let text = std::fs::read_to_string(self.dir.path().join(f)).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(15).collect();
                format!(
                    "--- {f}:\n{}",
                    tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                )
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// `submit.sh ARGS` in `dir`; the job ids it printed.
    fn submit(&self, dir: &Path, args: &[&str]) -> Vec<String> {
        let o = self
            .cmd("bash")
            .arg(project_root().join("scripts/slurm/submit.sh"))
            .args(args)
            .current_dir(dir)
            .env("MVSFLOW", mvsflow_bin())
            // The script's resources suit a real node; these fit this one.
            .env("SBATCH_OPTS", "--cpus-per-task=1 --mem=100M")
            .env_remove("RUST_LOG")
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "submit.sh: {}\n{}",
            stderr(&o),
            self.logs()
        );
        // "shards: job array 1 (0-1); gather: job 2 (after ...)"
        let text = stdout(&o);
        let ids: Vec<String> = text
            .split(|c: char| !c.is_ascii_digit() && c != '-')
            .filter(|t| !t.is_empty() && !t.contains('-'))
            .map(String::from)
            .collect();
        assert!(ids.len() >= 2, "no job ids in `{text}`");
        vec![ids[0].clone(), ids[ids.len() - 1].clone()]
    }

    /// Wait for every job of `ids` (an array counts with its tasks) to end;
    /// each must have completed.
    fn wait(&self, ids: &[String], dir: &Path) {
        let start = Instant::now();
        loop {
            let o = self
                .cmd("squeue")
                .args(["-h", "-o", "%i %T %r", "-j", &ids.join(",")])
                .output()
                .unwrap();
            let queued = String::from_utf8_lossy(&o.stdout).trim().to_string();
            // A failed shard leaves the gather pending for ever.
            if o.status.success()
                && (queued.is_empty() || queued.contains("DependencyNeverSatisfied"))
            {
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(900),
                "jobs still queued after 15 min: {queued}\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(500));
        }
        for id in ids {
            let o = self
                .cmd("scontrol")
                .args(["show", "job", id])
                .output()
                .unwrap();
            let text = String::from_utf8_lossy(&o.stdout).into_owned();
            let states: Vec<&str> = text
                .split_whitespace()
                .filter_map(|t| t.strip_prefix("JobState="))
                .collect();
            if states.is_empty() || states.iter().any(|s| *s != "COMPLETED") {
                let outputs: String = std::fs::read_dir(dir)
                    .unwrap()
                    .flatten()
                    .filter(|e| e.file_name().to_string_lossy().ends_with(".out"))
                    .map(|e| {
                        format!(
                            "--- {}:\n{}",
                            e.file_name().to_string_lossy(),
                            std::fs::read_to_string(e.path()).unwrap_or_default()
                        )
                    })
                    .collect();
                panic!("job {id}: {states:?}\n{outputs}\n{}", self.logs());
            }
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // Jobs first (a failed test may leave a shard running), then the
        // daemons; `kill` of the shell (procps may be missing).
        if self.conf.is_file() {
            let _ = self.cmd("scancel").args(["-p", "ci"]).output();
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(30) {
                let o = self.cmd("squeue").args(["-h", "-o", "%i"]).output();
                if o.is_ok_and(|o| !o.status.success() || o.stdout.is_empty()) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(300));
            }
            let _ = self.cmd("scontrol").arg("shutdown").output();
            std::thread::sleep(Duration::from_millis(500));
        }
        let d = self.dir.path();
        let mut pids = Vec::new();
        for pid in ["slurmd.pid", "slurmctld.pid", "munged.pid"] {
            if let Ok(p) = std::fs::read_to_string(d.join(pid))
                && let Ok(p) = p.trim().parse::<u32>()
            {
                let _ = Command::new("sh")
                    .arg("-c")
                    .arg(format!("kill {p}"))
                    .output();
                pids.push(p);
            }
        }
        // Ended (or a zombie an init that does not reap leaves) before the
        // folder goes: munged writes its seed file there on exit.
        let running = |p: &u32| {
            std::fs::read_to_string(format!("/proc/{p}/stat")).is_ok_and(|s| {
                s.rsplit(')')
                    .next()
                    .is_some_and(|r| !r.trim_start().starts_with('Z'))
            })
        };
        let start = Instant::now();
        while pids.iter().any(running) && start.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

fn run_ok(c: &mut Command) {
    let o = c.output().unwrap();
    assert!(
        o.status.success(),
        "{:?}: {}{}",
        c.get_program(),
        stdout(&o),
        stderr(&o)
    );
}

/// The same files with the same bytes under `a` and `b` (those `files` lists).
fn same_files(a: &Path, b: &Path) {
    let (fa, fb) = (crate::shard::files(a), crate::shard::files(b));
    assert_eq!(fa, fb, "the same files");
    for f in &fa {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{f} differs between the single-process and the Slurm run"
        );
    }
}

#[test]
fn a_graph_and_a_benchmark_sharded_on_a_real_slurm_equal_one_process() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();

    // A graph: two shards and the gather.
    write_graph(dir, "g.toml", crate::shard::GRAPH);
    let ids = cluster.submit(dir, &["2", "g.toml", "out", "--set", "views=4"]);
    // Meanwhile, the same graph in one process.
    let o = mvsflow_in(
        dir,
        &[
            "run",
            "g.toml",
            "--out",
            "single",
            "--set",
            "views=4",
            "--no-progress",
            // As each array task runs (--cpus-per-task=1).
            "--threads",
            "1",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    cluster.wait(&ids, dir);
    assert!(dir.join("out/fused.ply").is_file(), "the gather ran");
    same_files(&dir.join("single"), &dir.join("out"));

    // A two-scan DTU benchmark: the scans over two array tasks, the table
    // by the gather job.
    let (data, gt) = crate::eval::dtu_fixture(dir);
    let mut args: Vec<String> = [
        "--data",
        &data.display().to_string(),
        "--gt",
        &gt.display().to_string(),
        "--scans",
        "1,4",
        "--set",
        "neighbours=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(crate::eval::bench_args("cer-mvs-dtu.toml"));
    let with = |out: &str| -> Vec<String> {
        let mut a = args.clone();
        a.extend(["--out".to_string(), dir.join(out).display().to_string()]);
        a
    };
    let mut submit = vec!["2".to_string(), "bench".into(), "dtu".into()];
    submit.extend(with("bench-slurm"));
    let submit: Vec<&str> = submit.iter().map(String::as_str).collect();
    let ids = cluster.submit(dir, &submit);
    cluster.wait(&ids, dir);
    let mut single = vec!["bench".to_string(), "dtu".into()];
    single.extend(with("bench-single"));
    single.extend(["--threads".to_string(), "1".into()]);
    let single: Vec<&str> = single.iter().map(String::as_str).collect();
    let o = crate::common::mvsflow(&single);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = |out: &str| {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(out).join("dtu.json")).unwrap())
                .unwrap();
        let scores: Vec<(f64, f64, u64)> = v["scans"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                (
                    s["accuracy"].as_f64().unwrap_or(f64::NAN),
                    s["completeness"].as_f64().unwrap_or(f64::NAN),
                    s["points"].as_u64().unwrap(),
                )
            })
            .collect();
        (scores, v["table"]["rows"].as_array().unwrap().len())
    };
    let (slurm, single) = (table("bench-slurm"), table("bench-single"));
    assert_eq!(slurm.0.len(), 2, "both scans scored");
    assert_eq!(
        format!("{slurm:?}"),
        format!("{single:?}"),
        "the same scores"
    );
    for scan in ["scan1", "scan4"] {
        same_files(
            &dir.join("bench-single").join(scan).join("depth"),
            &dir.join("bench-slurm").join(scan).join("depth"),
        );
    }
}
