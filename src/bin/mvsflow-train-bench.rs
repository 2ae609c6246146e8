//! `mvsflow-train-bench`: training speed of a training graph (steps and
//! samples per second, peak memory) through the real trainer, one JSON line.
//!
//! ```text
//! cargo run --release --bin mvsflow-train-bench -- [--graph graphs/train-synthetic.toml]
//!     [--steps 20] [--threads 2] [--set name=value ...]
//! ```
//!
//! The first step (allocation, first-touch) is left out of the median.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use mvsflow_core::executor::{self, TrainOptions};
use mvsflow_core::process::peak_rss_bytes;
use mvsflow_nodes::train::trainer::BurnTrainer;

#[derive(Parser, Debug)]
#[command(about = "Benchmark training: steps/s and samples/s of a training graph (JSON line)")]
struct Args {
    /// The training graph.
    #[arg(long, default_value = "graphs/train-synthetic.toml")]
    graph: PathBuf,
    /// Timed steps (plus one warm-up step).
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// CPU worker threads (0 = one per core).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Override a graph parameter (repeatable).
    #[arg(long = "set", value_name = "NAME=VALUE")]
    sets: Vec<String>,
}

fn main() -> ExitCode {
    mvsflow_core::process::keep_freed_memory();
    let args = Args::parse();
    let mut sets = Vec::new();
    for s in &args.sets {
        match s.split_once('=') {
            Some((k, v)) => sets.push((k.trim().to_string(), v.to_string())),
            None => {
                eprintln!("error: --set {s}: expected NAME=VALUE");
                return ExitCode::from(2);
            }
        }
    }
    let registry = mvsflow_nodes::builtin_registry();
    let loaded = mvsflow_core::graph::load(&args.graph, &sets, &registry);
    if !loaded.diagnostics.items.is_empty() {
        eprint!("{}", loaded.diagnostics.render(&loaded.sources, false));
    }
    let Some(graph) = loaded.graph else {
        return ExitCode::FAILURE;
    };
    let Some(settings) = graph
        .train
        .as_ref()
        .and_then(|t| mvsflow_core::train::TrainLoop::from_params(t).ok())
    else {
        eprintln!("error: {}: no [train] table", args.graph.display());
        return ExitCode::FAILURE;
    };
    let out = std::env::temp_dir().join(format!("mvsflow-train-bench-{}", std::process::id()));
    let opts = TrainOptions {
        out_dir: out.clone(),
        threads: args.threads,
        resume: false,
        progress: false,
        max_steps: Some(args.steps + 1),
    };
    let result = executor::train(&graph, &opts, &mut BurnTrainer::new());
    let _ = std::fs::remove_dir_all(&out);
    let report = match result {
        Ok(r) => r,
        Err(f) => {
            eprintln!("error: {}", f.error);
            return ExitCode::FAILURE;
        }
    };
    let times: Vec<f64> = report
        .log
        .windows(2)
        .map(|w| w[1].seconds - w[0].seconds)
        .collect();
    if times.is_empty() {
        eprintln!("error: too few steps to time (use --steps 2 or more)");
        return ExitCode::FAILURE;
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let line = serde_json::json!({
        "bench": "train",
        "graph": graph.name,
        "device": "cpu",
        "threads": args.threads,
        "batch": settings.batch,
        "timed_steps": times.len(),
        "s_per_step_median": median,
        "steps_per_s": 1.0 / median,
        "samples_per_s": settings.batch as f64 / median,
        "peak_rss_bytes": peak_rss_bytes(),
    });
    println!("{line}");
    ExitCode::SUCCESS
}
