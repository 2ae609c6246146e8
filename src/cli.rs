//! The command line of `mvsflow`: commands, their options and the parsers
//! of option values.

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "mvsflow",
    version,
    about = "Learned multi-view stereo as declarative node graphs"
)]
pub(crate) struct Cli {
    /// More log output (-v: info, -vv: debug, -vvv: trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub(crate) verbose: u8,
    /// Load node types from a plugin library (repeatable); see "Writing a plugin".
    #[arg(long = "plugin", value_name = "LIB", global = true)]
    pub(crate) plugins: Vec<PathBuf>,
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Subcommand)]
pub(crate) enum Command {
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
        /// Bound on the run's memory, e.g. 512M, 4G: half for the items in
        /// flight, half for the per-image store (features computed once per image).
        #[arg(long, value_name = "SIZE", value_parser = parse_bytes)]
        memory_budget: Option<u64>,
        /// Capacity of the per-image feature store, e.g. 256M (default: half
        /// the memory budget, 1 GB without one); counts in the budget.
        #[arg(long, value_name = "SIZE", value_parser = parse_bytes)]
        feature_store: Option<u64>,
        /// Most views in flight at once.
        #[arg(long, default_value_t = 4, value_name = "N")]
        max_in_flight: usize,
        /// CPU worker threads (default: one per core).
        #[arg(
            long,
            overrides_with = "threads",
            value_name = "N",
            default_value_t = 0
        )]
        threads: usize,
        /// Never draw progress bars.
        #[arg(long, overrides_with = "no_progress")]
        no_progress: bool,
        /// Run shard I of N (0-based, 0 <= I < N): the views at positions
        /// k % N == I up to the gather nodes; their inputs go to OUT/shards/.
        #[arg(long, value_name = "I/N", value_parser = parse_shard, conflicts_with = "gather")]
        shard: Option<mvsflow_core::Shard>,
        /// Run only the gather nodes (and what follows them) on every
        /// shard's stored inputs in OUT/shards/.
        #[arg(long)]
        gather: bool,
        /// Do not write report.html (also `[graph] report = false`).
        #[arg(long)]
        no_report: bool,
    },
    /// Check a graph and print every problem with its location.
    Validate {
        graph: PathBuf,
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
        /// Also list every file and folder the graph reads and writes (check
        /// a graph someone sent you before running it).
        #[arg(long)]
        files: bool,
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
        /// Do not write report.html (also `[graph] report = false`).
        #[arg(long)]
        no_report: bool,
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
        /// Do not write report.html (also `[graph] report = false`).
        #[arg(long)]
        no_report: bool,
    },
    /// Run a public benchmark end to end and print its table beside the paper's.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// Build (or rebuild) report.html of a run directory from what a
    /// finished or interrupted run left there.
    Report {
        /// The run's output directory.
        dir: PathBuf,
    },
}

/// What every benchmark runner takes.
#[derive(clap::Args)]
pub(crate) struct BenchOptions {
    /// The checkpoint (.pth / .safetensors); default: the graph's.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// The reconstruction graph (takes `scene` and `weights`, writes points.ply); default: the benchmark's.
    #[arg(long, value_name = "GRAPH")]
    pub graph: Option<PathBuf>,
    /// Override a graph parameter (repeatable).
    #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
    pub sets: Vec<(String, String)>,
    /// Results directory (default out/bench-<benchmark>): OUT/<scene>/ per scene, the table in OUT.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Run the scenes at positions k % N == I of the list (another machine runs the rest).
    #[arg(long, value_name = "I/N", value_parser = parse_shard, conflicts_with = "gather")]
    pub shard: Option<mvsflow_core::Shard>,
    /// Run nothing: write the table from the scores in OUT, failing while a scene is unscored (the job after the shards).
    #[arg(long)]
    pub gather: bool,
    /// CPU worker threads (default: one per core).
    #[arg(
        long,
        overrides_with = "threads",
        value_name = "N",
        default_value_t = 0
    )]
    pub threads: usize,
    /// Never draw progress bars.
    #[arg(long, overrides_with = "no_progress")]
    pub no_progress: bool,
}

#[derive(Subcommand)]
pub(crate) enum BenchCommand {
    /// DTU: every evaluation scan through the DTU graph, scored with the DTU
    /// protocol (ObsMask, plane, 0.2 mm, 20 mm); OUT/dtu.md and OUT/dtu.json
    /// with the mean beside the paper's Table 2. Resumable scan by scan.
    Dtu {
        /// The evaluation scans in the MVSNet layout (scanN/images, cams, pair.txt).
        #[arg(long, value_name = "DIR")]
        data: PathBuf,
        /// DTU's `MVS Data` folder (Points/stl/stlNNN_total.ply, ObsMask/ObsMaskN_10.mat, ObsMask/PlaneN.mat).
        #[arg(long, value_name = "DIR")]
        gt: PathBuf,
        /// Scans to run (default: the 22 evaluation scans), e.g. --scans 1,4,9.
        #[arg(long, value_delimiter = ',', value_name = "N,...")]
        scans: Vec<u32>,
        #[command(flatten)]
        options: BenchOptions,
    },
    /// Tanks and Temples: every scene through the T&T graph, the
    /// leaderboard's submission layout (OUT/submission/<set>/<Scene>.ply and
    /// .log), and the scenes with GT on disk scored as the official script
    /// does (alignment + ICP, crop, τ/2 voxels, F at the scene's τ);
    /// OUT/tnt.md and OUT/tnt.json beside the paper's Table 3.
    Tnt {
        /// The scenes in the MVSNet layout: DIR/intermediate/Family/{images,cams,pair.txt} (the MVSNet release) or DIR/Family/...
        #[arg(long, value_name = "DIR")]
        data: PathBuf,
        /// The evaluation data: GT/<Scene>/{<Scene>.ply, <Scene>.json, <Scene>_trans.txt}; scenes without them go to the leaderboard only.
        #[arg(long, value_name = "DIR")]
        gt: Option<PathBuf>,
        /// Scenes or sets (intermediate, advanced, training), e.g. --scenes training or --scenes Barn,Truck.
        #[arg(
            long,
            value_delimiter = ',',
            value_name = "SCENE,...",
            default_value = "intermediate,advanced"
        )]
        scenes: Vec<String>,
        /// τ of a scene, over the official one (repeatable), e.g. --tau Barn=0.01.
        #[arg(long, value_name = "SCENE=TAU", value_parser = parse_tau)]
        tau: Vec<(String, f64)>,
        #[command(flatten)]
        options: BenchOptions,
    },
}

pub(crate) fn parse_tau(s: &str) -> Result<(String, f64), String> {
    let (k, v) = parse_set(s)?;
    match v.trim().parse::<f64>() {
        Ok(t) if t.is_finite() && t > 0.0 => Ok((k, t)),
        _ => Err(format!(
            "expected SCENE=TAU with a positive number, found `{s}`"
        )),
    }
}

pub(crate) fn parse_shard(s: &str) -> Result<mvsflow_core::Shard, String> {
    s.parse()
}

pub(crate) fn parse_set(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_string(), v.to_string())),
        _ => Err(format!("expected NAME=VALUE, found `{s}`")),
    }
}

/// `512M`, `4G`, `1.5GB`, `2GiB`, or plain bytes.
pub(crate) fn parse_bytes(s: &str) -> Result<u64, String> {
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
