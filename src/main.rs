//! The `mvsflow` command line: run, validate and inspect node graphs.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod ablate;
use mvsflow_core::executor::{self, ExecOptions};
use mvsflow_core::{Registry, graph, output, registry};

#[derive(Parser)]
#[command(
    name = "mvsflow",
    version,
    about = "Learned multi-view stereo as declarative node graphs"
)]
struct Cli {
    /// More log output (-v: info, -vv: debug, -vvv: trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Load node types from a plugin library (repeatable); see "Writing a plugin".
    #[arg(long = "plugin", value_name = "LIB", global = true)]
    plugins: Vec<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Validate a graph, then run it.
    Run {
        /// The graph file.
        graph: PathBuf,
        /// Override a graph parameter: `--set name=value` (repeatable).
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
        /// Output directory (default: out/<graph name>/).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Skip items whose outputs already exist.
        #[arg(long)]
        resume: bool,
        /// Bound on memory held by items in flight, e.g. 512M, 4G.
        #[arg(long, value_name = "SIZE", value_parser = parse_bytes)]
        memory_budget: Option<u64>,
        /// Most views in flight at once.
        #[arg(long, default_value_t = 4, value_name = "N")]
        max_in_flight: usize,
        /// CPU worker threads (default: one per core).
        #[arg(long, value_name = "N", default_value_t = 0)]
        threads: usize,
        /// Never draw progress bars.
        #[arg(long)]
        no_progress: bool,
        /// Run shard I of N (0-based, 0 <= I < N): the views at positions
        /// k % N == I up to the gather nodes; their inputs go to OUT/shards/.
        #[arg(long, value_name = "I/N", value_parser = parse_shard, conflicts_with = "gather")]
        shard: Option<mvsflow_core::Shard>,
        /// Run only the gather nodes (and what follows them) on every
        /// shard's stored inputs in OUT/shards/.
        #[arg(long)]
        gather: bool,
    },
    /// Check a graph and print every problem with its location.
    Validate {
        graph: PathBuf,
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
    },
    /// List node types with their ports and parameters.
    Nodes {
        /// Only this node type.
        name: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long, conflicts_with = "markdown")]
        json: bool,
        /// Print Markdown (the README's node reference).
        #[arg(long)]
        markdown: bool,
    },
    /// Score a point cloud against a ground-truth cloud (PLY files from anywhere):
    /// DTU accuracy/completeness and T&T precision/recall/F-score.
    Eval {
        /// The predicted cloud (PLY).
        #[arg(long, value_name = "PLY")]
        pred: PathBuf,
        /// The ground-truth cloud (PLY).
        #[arg(long, value_name = "PLY")]
        gt: PathBuf,
        /// Precision/recall threshold (T&T: per scene, e.g. Barn 0.01).
        #[arg(long, default_value_t = 1.0)]
        tau: f64,
        /// Distances >= this are outliers, left out of the means (DTU: 20 mm).
        #[arg(long, default_value_t = 20.0, value_name = "DIST")]
        max_dist: f64,
        /// Count outliers as max-dist instead of leaving them out.
        #[arg(long)]
        clamp: bool,
        /// Decimate both clouds to this spacing first (DTU: 0.2 mm); 0 = off.
        #[arg(long, default_value_t = 0.2, value_name = "DIST")]
        spacing: f64,
        /// How to decimate: radius (DTU) or voxel (mean per voxel, T&T).
        #[arg(long, default_value = "radius", value_parser = ["radius", "voxel"])]
        decimation: String,
        /// Observation mask for predicted points: xmin,ymin,zmin,xmax,ymax,zmax.
        #[arg(
            long,
            value_name = "BOX",
            value_delimiter = ',',
            allow_hyphen_values = true
        )]
        mask_box: Option<Vec<f64>>,
        /// Observation mask file: DTU's ObsMask .mat (ObsMask, BB, Res).
        #[arg(long, value_name = "MAT")]
        mask_mat: Option<PathBuf>,
        /// DTU table plane (`Plane{scan}.mat`): GT points below it leave completeness and recall.
        #[arg(long, value_name = "MAT")]
        plane_mat: Option<PathBuf>,
        /// T&T alignment of the prediction: a 4x4 matrix in text (`<scene>_trans.txt`).
        #[arg(long, value_name = "FILE")]
        align: Option<PathBuf>,
        /// T&T crop of both clouds: an Open3D SelectionPolygonVolume JSON (`<scene>.json`).
        #[arg(long, value_name = "JSON")]
        crop: Option<PathBuf>,
        /// T&T: refine the alignment (from --align, or the identity) by the
        /// evaluation script's three ICP passes at --tau.
        #[arg(long)]
        refine: bool,
        /// Also write the metrics as JSON to this file.
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
    },
    /// Train the network nodes of a graph with a [train] table: checkpoints,
    /// model.safetensors, loss.csv and loss.png go to the run directory.
    Train {
        /// The training graph.
        graph: PathBuf,
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
        /// Run directory (default: out/<graph name>/).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Continue from the checkpoint in the run directory.
        #[arg(long)]
        resume: bool,
        /// Stop after this many steps of this run (the schedule still spans [train] steps).
        #[arg(long, value_name = "N")]
        max_steps: Option<usize>,
        /// CPU worker threads (default: one per core).
        #[arg(long, value_name = "N", default_value_t = 0)]
        threads: usize,
        /// Never draw the progress bar.
        #[arg(long)]
        no_progress: bool,
    },
    /// Train every graph of an ablation set, score each on held-out scenes, and
    /// write results.md, results.png and results.json.
    Ablate {
        /// The training graphs (e.g. graphs/ablations/loss-*.toml).
        #[arg(required = true)]
        graphs: Vec<PathBuf>,
        /// The evaluation graph (needs a `weights` parameter and an eval.depth_summary node).
        #[arg(
            long,
            default_value = "graphs/eval-synthetic.toml",
            value_name = "GRAPH"
        )]
        eval: PathBuf,
        /// Results directory; each graph trains into <out>/<graph name>/.
        #[arg(long, default_value = "out/ablation", value_name = "DIR")]
        out: PathBuf,
        /// Override a parameter of every training graph (e.g. steps=300).
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
        /// Override a parameter of the evaluation graph (e.g. samples=4).
        #[arg(long = "eval-set", value_name = "NAME=VALUE", value_parser = parse_set)]
        eval_sets: Vec<(String, String)>,
        /// CPU worker threads (default: one per core).
        #[arg(long, value_name = "N", default_value_t = 0)]
        threads: usize,
        /// Never draw progress bars.
        #[arg(long)]
        no_progress: bool,
    },
}

fn parse_shard(s: &str) -> Result<mvsflow_core::Shard, String> {
    s.parse()
}

fn parse_set(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_string(), v.to_string())),
        _ => Err(format!("expected NAME=VALUE, found `{s}`")),
    }
}

/// `512M`, `4G`, `1.5GB`, `2GiB`, or plain bytes.
fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let x: f64 = num
        .parse()
        .map_err(|_| format!("expected a size like 512M or 4G, found `{s}`"))?;
    let mult = match unit.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 1.0,
        "K" | "KB" => 1e3,
        "KIB" => 1024.0,
        "M" | "MB" => 1e6,
        "MIB" => 1024.0 * 1024.0,
        "G" | "GB" => 1e9,
        "GIB" => 1024.0 * 1024.0 * 1024.0,
        "T" | "TB" => 1e12,
        other => {
            return Err(format!(
                "unknown size unit `{other}` in `{s}` (use K, M, G or T)"
            ));
        }
    };
    Ok((x * mult) as u64)
}

/// The `--plugin` libraries, loaded into every registry a command uses.
static PLUGINS: std::sync::OnceLock<Vec<PathBuf>> = std::sync::OnceLock::new();

/// The built-in nodes and those of `--plugin` libraries. A plugin that
/// cannot be loaded ends the command (exit status 1) before anything runs.
fn registry() -> Registry {
    let mut reg = mvsflow_nodes::builtin_registry();
    for path in PLUGINS.get().into_iter().flatten() {
        if let Err(e) = mvsflow_core::plugin::load_plugin(&mut reg, path) {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
    reg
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
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let _ = PLUGINS.set(cli.plugins.clone());
    match cli.command {
        Command::Validate { graph, sets } => match load(&graph, &sets, &registry()) {
            Some(_) => {
                println!("ok");
                ExitCode::SUCCESS
            }
            None => ExitCode::FAILURE,
        },
        Command::Nodes {
            name,
            json,
            markdown,
        } => nodes(name.as_deref(), json, markdown),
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
            use mvsflow_nodes::eval::pointcloud::{
                CloudEvalParams, Decimation, ObservationMask, Outliers,
            };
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
                use mvsflow_nodes::eval::tnt;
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
        } => ablate::run(&ablate::AblateArgs {
            graphs,
            eval,
            out,
            sets,
            eval_sets,
            threads,
            progress: !no_progress,
        }),
        Command::Train {
            graph,
            sets,
            out,
            resume,
            max_steps,
            threads,
            no_progress,
        } => {
            let Some(g) = load(&graph, &sets, &registry()) else {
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
            train(&g, &opts)
        }
        Command::Run {
            graph,
            sets,
            out,
            resume,
            memory_budget,
            max_in_flight,
            threads,
            no_progress,
            shard,
            gather,
        } => {
            let reg = registry();
            let Some(g) = load(&graph, &sets, &reg) else {
                return ExitCode::FAILURE;
            };
            let out_dir = out.unwrap_or_else(|| Path::new("out").join(&g.name));
            let opts = ExecOptions {
                out_dir: out_dir.clone(),
                threads,
                max_in_flight,
                memory_budget,
                resume,
                progress: !no_progress,
            };
            let result = match (shard, gather) {
                (Some(s), _) => executor::run_shard(&g, &opts, s, &reg),
                (None, true) => executor::run_gather(&g, &opts, &reg),
                (None, false) => executor::run(&g, &opts),
            };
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
                g.train.as_ref().map_or(0, |t| t.steps),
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
    use mvsflow_nodes::io::ply::read_ply;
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

fn nodes(name: Option<&str>, json: bool, markdown: bool) -> ExitCode {
    let reg = registry();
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
