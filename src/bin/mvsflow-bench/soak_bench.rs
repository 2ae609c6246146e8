//! `--soak`: resident memory over a long run. The demo graph (network,
//! stitch, writers) on a generated scene of many views, as one shard
//! (`--shard 0/1`: every view streams through the network and the
//! writers, the gather's inputs go to the shard store), in a child
//! `mvsflow`, its resident memory sampled every 50 ms. A leak shows as
//! memory that keeps rising with the views done. The measure is the
//! Theil-Sen slope of the anonymous resident memory (`RssAnon`: the
//! heap and stacks, not the binary's pages, which page in as new code
//! runs) over the last three quarters of the run, per view: the highest
//! RSS per quarter moves in steps of the allocator's heap growth (the
//! anonymous RSS grew 1-15 KiB per view over sixteen runs here while the
//! live heap grew by about 1 KiB, as heaptrack shows: fragmentation of the
//! heap that `process::keep_freed_memory` tells glibc never to trim); a
//! leak rises with every view, which moves most of the pairwise slopes.
//! (The per-image feature store grows until it is full: `--soak-store`
//! small enough that it is full within the first quarter.)
//!
//! ```text
//! cargo run --release --bin mvsflow-bench -- --soak [--soak-views 256]
//!     [--soak-size 96x128] [--threads 2]
//! ```

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::{cpu_model, parse_size, simd};

/// A benchmark's `mvsflow run` of a generated scene (`--soak`, `--scene`).
pub struct ChildRun<'a> {
    pub views: usize,
    pub size: &'a str,
    pub neighbours: usize,
    pub iterations: usize,
    pub threads: usize,
    /// `--memory-budget` of the run, if any.
    pub budget: Option<&'a str>,
    /// `--feature-store` of the run, if any.
    pub store: Option<&'a str>,
}

/// The resident set of process `pid` and its anonymous part, in bytes
/// (Linux `/proc`; the anonymous part is the whole set on kernels without
/// `RssAnon`).
fn rss(pid: u32) -> Option<(u64, u64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let all = mvsflow_core::process::status_bytes(&s, "VmRSS")?;
    Some((
        all,
        mvsflow_core::process::status_bytes(&s, "RssAnon").unwrap_or(all),
    ))
}

/// Theil-Sen slope of `y` over `x`: the median of the pairwise slopes (0
/// for fewer than two distinct x). Robust to a few jumps: memory that
/// rises with every view moves most pairs, a heap that grew in two or
/// three steps moves few.
fn slope(points: &[(f64, f64)]) -> f64 {
    let mut slopes: Vec<f64> = Vec::new();
    for (i, &(x0, y0)) in points.iter().enumerate() {
        for &(x1, y1) in &points[i + 1..] {
            if x1 != x0 {
                slopes.push((y1 - y0) / (x1 - x0));
            }
        }
    }
    if slopes.is_empty() {
        return 0.0;
    }
    slopes.sort_by(f64::total_cmp);
    let n = slopes.len();
    if n % 2 == 1 {
        slopes[n / 2]
    } else {
        0.5 * (slopes[n / 2 - 1] + slopes[n / 2])
    }
}

impl ChildRun<'_> {
    /// `mvsflow run graph` of the `mvsflow` binary beside this one, from
    /// the repository root, into a fresh temporary output folder named
    /// after `tag` (returned, for removal), with `RAYON_NUM_THREADS`, the
    /// scene's `--set`s and `more` of them, the budget and store flags and
    /// `extra` arguments; stdout discarded, stderr piped.
    pub fn command(
        &self,
        graph: &str,
        tag: &str,
        extra: &[&str],
        more: &[(&str, &str)],
    ) -> Result<(Command, std::path::PathBuf), String> {
        let (height, width) = parse_size(self.size)?;
        let exe =
            std::env::current_exe().map_err(|e| format!("cannot find this executable: {e}"))?;
        let mvsflow = exe.with_file_name("mvsflow");
        if !mvsflow.is_file() {
            return Err(format!(
                "{} not found: build it first (`cargo build --release --bin mvsflow`)",
                mvsflow.display()
            ));
        }
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let out = std::env::temp_dir().join(format!("mvsflow-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let mut cmd = Command::new(&mvsflow);
        cmd.current_dir(root)
            .args(["run", graph, "--no-progress", "--no-report"])
            .args(extra)
            .arg("--out")
            .arg(&out)
            .env("RAYON_NUM_THREADS", self.threads.to_string())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        let sets = [
            ("views", self.views.to_string()),
            ("width", width.to_string()),
            ("height", height.to_string()),
            ("neighbours", self.neighbours.to_string()),
            ("iterations", self.iterations.to_string()),
        ];
        let more = more.iter().map(|&(k, v)| (k, v.to_string()));
        for (k, v) in sets.into_iter().chain(more) {
            cmd.args(["--set", &format!("{k}={v}")]);
        }
        if let Some(b) = self.budget {
            cmd.args(["--memory-budget", b]);
        }
        if let Some(b) = self.store {
            cmd.args(["--feature-store", b]);
        }
        Ok((cmd, out))
    }

    /// The result line of `bench`: the run's settings, then `fields` (an
    /// object).
    pub fn describe(&self, bench: &str, fields: serde_json::Value) -> serde_json::Value {
        let mut json = serde_json::json!({
            "bench": bench,
            "cpu": cpu_model(),
            "simd": simd(),
            "threads": self.threads,
            "views": self.views,
            "size": self.size,
            "neighbours": self.neighbours,
            "iterations": self.iterations,
            "memory_budget": self.budget,
            "feature_store": self.store,
        });
        for (k, v) in fields.as_object().into_iter().flatten() {
            json[k] = v.clone();
        }
        json
    }
}

pub fn run(s: &ChildRun) -> Result<serde_json::Value, String> {
    let (mut cmd, out) = s.command("graphs/demo.toml", "soak", &["--shard", "0/1"], &[])?;
    let began = Instant::now();
    let child = cmd
        .spawn()
        .map_err(|e| format!("cannot start mvsflow: {e}"))?;
    let pid = child.id();
    let sampler = std::thread::spawn(move || {
        let mut samples = Vec::new();
        while let Some(r) = rss(pid) {
            samples.push((began.elapsed().as_secs_f64(), r));
            std::thread::sleep(Duration::from_millis(50));
        }
        samples
    });
    let o = child.wait_with_output().map_err(|e| e.to_string())?;
    let seconds = began.elapsed().as_secs_f64();
    // A reaped child has no /proc entry: the sampler ends.
    let samples = sampler.join().map_err(|_| "the RSS sampler panicked")?;
    let _ = std::fs::remove_dir_all(&out);
    if !o.status.success() {
        return Err(format!(
            "the soak run failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        ));
    }
    if samples.len() < 8 {
        return Err(format!(
            "only {} RSS samples: use more views",
            samples.len()
        ));
    }
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    // Highest RSS per quarter of the run's time.
    let end = samples.last().unwrap().0;
    let quarter_max = |q: usize| {
        samples
            .iter()
            .filter(|(t, _)| ((t / end * 4.0) as usize).min(3) == q)
            .map(|&(_, (r, _))| r)
            .max()
            .unwrap_or(0)
    };
    // Anonymous memory after the first quarter, per view (views assumed
    // to take equal time: one scene, one size).
    let settled: Vec<(f64, f64)> = samples
        .iter()
        .filter(|(t, _)| *t >= end / 4.0)
        .map(|&(t, (_, anon))| (t, anon as f64 / 1024.0))
        .collect();
    let kib_per_view = slope(&settled) * seconds / s.views as f64;
    let quarters: Vec<f64> = (0..4).map(|q| mib(quarter_max(q))).collect();
    // A tenth of the samples, for a plot.
    let step = (samples.len() / 40).max(1);
    let trace: Vec<[f64; 2]> = samples
        .iter()
        .step_by(step)
        .map(|&(t, (r, _))| [(t * 10.0).round() / 10.0, (mib(r) * 10.0).round() / 10.0])
        .collect();
    Ok(s.describe(
        "soak",
        serde_json::json!({
        "seconds": (seconds * 10.0).round() / 10.0,
        "seconds_per_view": seconds / s.views as f64,
        "peak_rss_mib": quarters.iter().cloned().fold(0.0, f64::max),
        "quarter_max_rss_mib": quarters,
        // Growth from the third quarter to the last: a leak of x MiB per
        // view shows as about x * views / 4.
        "growth_mib": quarters[3] - quarters[2],
        // Slope of the anonymous RSS after the first quarter: a leak of x
        // KiB per view shows as x more.
        "anon_growth_kib_per_view": (kib_per_view * 100.0).round() / 100.0,
        "rss_trace_s_mib": trace,
        }),
    ))
}
