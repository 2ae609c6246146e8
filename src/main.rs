//! The `mvsflow` command line: run, validate and inspect node graphs.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;

mod ablate;
mod bench;
mod cli;

use cli::{Cli, Command};
use mvsflow_core::executor::{self, ExecOptions};
use mvsflow_core::{Registry, graph, output, registry};

/// The built-in nodes and those of the `--plugin` libraries; the command
/// uses this one registry throughout. A plugin that cannot be loaded is an
/// error before anything runs.
fn registry(plugins: &[PathBuf]) -> Result<Registry, mvsflow_core::plugin::PluginError> {
    let mut reg = mvsflow_nodes::builtin_registry();
    for path in plugins {
        mvsflow_core::plugin::load_plugin(&mut reg, path)?;
    }
    Ok(reg)
}

fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

/// Validate; on errors print them all and return `None`.
fn load(path: &Path, sets: &[(String, String)], reg: &Registry) -> Option<graph::Graph> {
    let loaded = graph::load(path, sets, reg);
    let color = std::io::stderr().is_terminal();
    if !loaded.diagnostics.items.is_empty() {
        eprint!("{}", loaded.diagnostics.render(&loaded.sources, color));
    }
    if loaded.graph.is_none() {
        let n = loaded.diagnostics.error_count();
        eprintln!(
            "{}: {n} error{}",
            path.display(),
            if n == 1 { "" } else { "s" }
        );
    }
    loaded.graph
}

fn main() -> ExitCode {
    mvsflow_core::process::keep_freed_memory();
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let reg = match registry(&cli.plugins) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    match cli.command {
        Command::Validate { graph, sets, files } => match load(&graph, &sets, &reg) {
            Some(g) => {
                println!("ok");
                if files {
                    print_files(&g);
                }
                ExitCode::SUCCESS
            }
            None => ExitCode::FAILURE,
        },
        Command::Nodes {
            name,
            json,
            markdown,
        } => nodes(&reg, name.as_deref(), json, markdown),
        Command::Eval {
            pred,
            gt,
            tau,
            max_dist,
            clamp,
            spacing,
            decimation,
            mask_box,
            mask_mat,
            plane_mat,
            align,
            crop,
            refine,
            json,
        } => {
            use mvsflow_nodes::eval::cloud::Decimation;
            use mvsflow_nodes::eval::pointcloud::{CloudEvalParams, ObservationMask, Outliers};
            let mut mask = ObservationMask::default();
            if let Some(b) = mask_box {
                if b.len() != 6 {
                    eprintln!(
                        "error: --mask-box needs 6 numbers xmin,ymin,zmin,xmax,ymax,zmax, got {}",
                        b.len()
                    );
                    return ExitCode::from(2);
                }
                mask.bounds = Some(([b[0], b[1], b[2]], [b[3], b[4], b[5]]));
            }
            let files = (|| -> Result<_, mvsflow_core::NodeError> {
                use mvsflow_nodes::eval::pointcloud::{GroundPlane, ObsGrid};
                use mvsflow_nodes::formats::tnt;
                Ok((
                    mask_mat.as_deref().map(ObsGrid::from_mat).transpose()?,
                    plane_mat
                        .as_deref()
                        .map(GroundPlane::from_mat)
                        .transpose()?,
                    align.as_deref().map(tnt::read_alignment).transpose()?,
                    crop.as_deref().map(tnt::CropVolume::read).transpose()?,
                ))
            })();
            let (grid, plane, alignment, crop) = match files {
                Ok(f) => f,
                Err(e) => {
                    eprintln!("error: {}", error_chain(&e));
                    return ExitCode::FAILURE;
                }
            };
            mask.grid = grid;
            let params = CloudEvalParams {
                spacing,
                decimation: if decimation == "voxel" {
                    Decimation::Voxel
                } else {
                    Decimation::Radius
                },
                max_dist,
                outliers: if clamp {
                    Outliers::Clamp
                } else {
                    Outliers::Exclude
                },
                tau,
                mask,
                plane,
                alignment,
                crop,
                refine,
            };
            eval(&pred, &gt, &params, json.as_deref())
        }
        Command::Ablate {
            graphs,
            eval,
            out,
            sets,
            eval_sets,
            threads,
            no_progress,
            no_report,
        } => ablate::run(
            &ablate::AblateArgs {
                graphs,
                eval,
                out,
                sets,
                eval_sets,
                threads,
                progress: !no_progress,
                report: !no_report,
            },
            &reg,
        ),
        Command::Train {
            graph,
            sets,
            out,
            resume,
            max_steps,
            threads,
            no_progress,
            no_report,
        } => {
            let Some(g) = load(&graph, &sets, &reg) else {
                return ExitCode::FAILURE;
            };
            let out_dir = out.unwrap_or_else(|| Path::new("out").join(&g.name));
            let opts = executor::TrainOptions {
                out_dir: out_dir.clone(),
                threads,
                resume,
                progress: !no_progress,
                max_steps,
            };
            let code = train(&g, &opts);
            if !no_report && g.report && own_run(&out_dir) {
                write_report(&out_dir);
            }
            code
        }
        Command::Bench { which } => {
            let runner = |o: cli::BenchOptions, name: &str| bench::Runner {
                graph: o
                    .graph
                    .unwrap_or_else(|| PathBuf::from(format!("graphs/cer-mvs-{name}.toml"))),
                weights: o.weights,
                sets: o.sets,
                out: o
                    .out
                    .unwrap_or_else(|| PathBuf::from(format!("out/bench-{name}"))),
                shard: o.shard,
                gather: o.gather,
                threads: o.threads,
                progress: !o.no_progress && std::io::stderr().is_terminal(),
            };
            match which {
                cli::BenchCommand::Dtu {
                    data,
                    gt,
                    scans,
                    options,
                } => bench::dtu::dtu(
                    &bench::dtu::DtuBench {
                        runner: runner(options, "dtu"),
                        data,
                        gt,
                        scans: if scans.is_empty() {
                            mvsflow_nodes::io::training_set::DTU_TEST_SCANS.to_vec()
                        } else {
                            let mut seen = std::collections::HashSet::new();
                            scans.into_iter().filter(|n| seen.insert(*n)).collect()
                        },
                    },
                    &reg,
                ),
                cli::BenchCommand::Tnt {
                    data,
                    gt,
                    scenes,
                    tau,
                    options,
                } => bench::tnt::tnt(
                    &bench::tnt::TntBench {
                        runner: runner(options, "tnt"),
                        data,
                        gt,
                        scenes: bench::tnt::expand_scenes(&scenes),
                        taus: tau,
                    },
                    &reg,
                ),
            }
        }
        Command::Report { dir } => match mvsflow_nodes::report::write_report(
            &dir,
            &mvsflow_nodes::report::ReportOptions::default(),
        ) {
            Ok(s) => {
                println!("{}", report_line(&s));
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        },
        Command::Run {
            graph,
            sets,
            out,
            resume,
            memory_budget,
            feature_store,
            max_in_flight,
            threads,
            no_progress,
            shard,
            gather,
            no_report,
        } => {
            let Some(g) = load(&graph, &sets, &reg) else {
                return ExitCode::FAILURE;
            };
            let out_dir = out.unwrap_or_else(|| Path::new("out").join(&g.name));
            let opts = ExecOptions {
                out_dir: out_dir.clone(),
                threads,
                max_in_flight,
                memory_budget,
                feature_store,
                resume,
                progress: !no_progress,
            };
            let result = match (shard, gather) {
                (Some(s), _) => executor::run_shard(&g, &opts, s, &reg),
                (None, true) => executor::run_gather(&g, &opts, &reg),
                (None, false) => executor::run(&g, &opts),
            };
            // Shards leave the report to the gather.
            let report = !no_report && g.report && shard.is_none() && own_run(&out_dir);
            let code = run_result(&g, result, shard, gather, &out_dir);
            if report {
                write_report(&out_dir);
            }
            code
        }
    }
}

/// Whether `dir/run.json` was written by this process (a run that could
/// not even take the directory, e.g. because another one holds it, has
/// no report to write there).
fn own_run(dir: &Path) -> bool {
    mvsflow_core::executor::manifest::RunManifest::read(dir)
        .is_ok_and(|m| m.pid == std::process::id())
}

/// Write `dir/report.html`, saying where; a failure is a warning (the
/// run's own outputs are written).
pub(crate) fn write_report(dir: &Path) {
    match mvsflow_nodes::report::write_report(dir, &mvsflow_nodes::report::ReportOptions::default())
    {
        Ok(s) => println!("{}", report_line(&s)),
        Err(e) => eprintln!("warning: no report: {e}"),
    }
}

fn report_line(s: &mvsflow_nodes::report::ReportSummary) -> String {
    format!(
        "report: {} ({:.1} MB; {} view{}, {} cloud{} with {} points shown)",
        s.path.display(),
        s.bytes as f64 / 1e6,
        s.views,
        if s.views == 1 { "" } else { "s" },
        s.clouds,
        if s.clouds == 1 { "" } else { "s" },
        s.points_shown
    )
}

/// Print what a run did (or why it failed); the exit code.
fn run_result(
    g: &graph::Graph,
    result: Result<executor::RunReport, Box<executor::RunFailure>>,
    shard: Option<mvsflow_core::Shard>,
    gather: bool,
    out_dir: &Path,
) -> ExitCode {
    match result {
        Ok(report) => {
            let skipped = if report.items_skipped > 0 {
                format!(", {} skipped by --resume", report.items_skipped)
            } else {
                String::new()
            };
            let what = match (shard, gather) {
                (Some(s), _) => format!("{} shard {s}", g.name),
                (None, true) => format!("{} gather", g.name),
                (None, false) => g.name.clone(),
            };
            println!(
                "{what}: {} view{}{skipped}; wrote {} file{} to {}/",
                report.items,
                if report.items == 1 { "" } else { "s" },
                report.files.len(),
                if report.files.len() == 1 { "" } else { "s" },
                out_dir.display()
            );
            print!("{}", output::summarize(&out_dir, &report.files));
            let (store, capacity) = report.image_store;
            if store.computed > 0 {
                println!("{}", store.summary(capacity));
            }
            ExitCode::SUCCESS
        }
        Err(failure) => {
            eprintln!("error: {}", error_chain(&failure.error));
            let n = failure.report.files.len();
            if n > 0 {
                eprintln!(
                    "kept {n} file{} already written in {}/:",
                    if n == 1 { "" } else { "s" },
                    out_dir.display()
                );
                eprint!("{}", output::summarize(&out_dir, &failure.report.files));
            }
            ExitCode::FAILURE
        }
    }
}

/// `mvsflow train`: run the executor's training mode with burn's trainer.
fn train(g: &graph::Graph, opts: &executor::TrainOptions) -> ExitCode {
    use mvsflow_nodes::train::trainer::{BurnTrainer, CHECKPOINT, MODEL};
    let mut trainer = BurnTrainer::new();
    let dir = opts.out_dir.display();
    match executor::train(g, opts, &mut trainer) {
        Ok(r) => {
            let last = r.log.last();
            println!(
                "{}: trained steps {}..{} of {}{}; wrote {dir}/{MODEL}, {dir}/{CHECKPOINT}, {dir}/{}, {dir}/loss.png",
                g.name,
                r.start_step,
                r.steps_done,
                g.train
                    .as_ref()
                    .and_then(|t| mvsflow_core::TrainLoop::from_params(t).ok())
                    .map_or(0, |t| t.steps),
                last.map(|l| format!(" (last loss {:.5})", l.loss))
                    .unwrap_or_default(),
                executor::LOSS_CSV,
            );
            ExitCode::SUCCESS
        }
        Err(f) => {
            eprintln!("error: {}", error_chain(&f.error));
            if opts.out_dir.join(CHECKPOINT).is_file() {
                eprintln!(
                    "the last checkpoint ({dir}/{CHECKPOINT}) is intact; continue with --resume"
                );
            }
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes on one line: `a: b: c`, without repeating a
/// cause that the message already contains.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let s = c.to_string();
        if !text.contains(&s) {
            text.push_str(": ");
            text.push_str(&s);
        }
        cur = c.source();
    }
    text
}

/// `mvsflow eval`: read both clouds, score, print, optionally write JSON.
fn eval(
    pred: &Path,
    gt: &Path,
    params: &mvsflow_nodes::eval::pointcloud::CloudEvalParams,
    json: Option<&Path>,
) -> ExitCode {
    use mvsflow_nodes::eval::pointcloud::{evaluate_clouds, render_report, write_json};
    use mvsflow_nodes::formats::ply::read_ply;
    let bad = [
        ("--tau", params.tau, params.tau > 0.0),
        ("--max-dist", params.max_dist, params.max_dist > 0.0),
        ("--spacing", params.spacing, params.spacing >= 0.0),
    ];
    for (flag, value, ok) in bad {
        if !(ok && value.is_finite()) {
            eprintln!("error: {flag} {value} must be a finite number > 0 (--spacing may be 0)");
            return ExitCode::from(2);
        }
    }
    if let Some((lo, hi)) = &params.mask.bounds
        && (0..3).any(|i| lo[i].is_nan() || hi[i].is_nan() || lo[i] > hi[i])
    {
        eprintln!("error: --mask-box: min {lo:?} exceeds max {hi:?}");
        return ExitCode::from(2);
    }
    let read = |what: &str, path: &Path| {
        read_ply(path).map_err(|e| {
            eprintln!("error: cannot read the {what} cloud: {}", error_chain(&e));
        })
    };
    let (Ok(pred_cloud), Ok(gt_cloud)) = (read("predicted", pred), read("ground-truth", gt)) else {
        return ExitCode::FAILURE;
    };
    if pred_cloud.is_empty() {
        eprintln!("warning: {}: the predicted cloud is empty", pred.display());
    }
    let m = match evaluate_clouds(&pred_cloud, &gt_cloud, params) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("error: {}: {}", gt.display(), error_chain(&e));
            return ExitCode::FAILURE;
        }
    };
    print!(
        "{}",
        render_report(&m, &format!("{} vs {}", pred.display(), gt.display()))
    );
    if let Some(path) = json {
        if let Err(e) = output::write_atomic(path, |w| write_json(w, &m)) {
            eprintln!("error: cannot write {}: {e}", path.display());
            return ExitCode::FAILURE;
        }
        println!("wrote {}", path.display());
    }
    ExitCode::SUCCESS
}

fn nodes(reg: &Registry, name: Option<&str>, json: bool, markdown: bool) -> ExitCode {
    let descs: Vec<_> = match name {
        Some(n) => match reg.get(n) {
            Some(r) => vec![r.descriptor.clone()],
            None => {
                let names: Vec<&str> = reg.names().collect();
                eprintln!("error: unknown node type `{n}`");
                if let Some(s) = graph::suggest(n, names.iter().copied()) {
                    eprintln!("help: did you mean `{s}`?");
                }
                return ExitCode::FAILURE;
            }
        },
        None => reg.descriptors().cloned().collect(),
    };
    if json {
        match serde_json::to_string_pretty(&descs) {
            Ok(s) => println!("{s}"),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
    } else if markdown {
        print!("{}", reg.render_markdown());
    } else {
        for d in &descs {
            println!("{}", registry::render_node_text(d));
        }
    }
    ExitCode::SUCCESS
}

/// `validate --files`: what the graph reads (resolved) and writes (inside
/// the run's output directory), one line each.
fn print_files(g: &mvsflow_core::graph::Graph) {
    use mvsflow_core::param::PathKind;
    let files = g.files();
    let width = files.iter().map(|f| f.by.len()).max().unwrap_or(0);
    for (title, writes) in [
        ("reads:", false),
        ("writes (inside the output directory):", true),
    ] {
        let these: Vec<_> = files
            .iter()
            .filter(|f| (f.kind == PathKind::Output) == writes)
            .collect();
        println!("{title}{}", if these.is_empty() { " nothing" } else { "" });
        for f in these {
            let what = match f.kind {
                PathKind::InputDir => " (folder)",
                _ => "",
            };
            println!("  {:width$}  {}{what}", f.by, f.path.display());
        }
    }
}
