//! The executor, the only scheduler: it builds the nodes of a validated
//! graph, streams items (reference views) through the per-item nodes on
//! node threads (kernels parallelise on the rayon compute pool) or the GPU
//! queue, bounds the items in flight (count and memory budget), feeds
//! gather nodes once every item has passed, and stops at the first failure
//! keeping everything already written.

use std::collections::{BTreeMap, HashMap};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::device::{DeviceChoice, Placement};
use crate::graph::{Graph, Rate};
use crate::image_store::{ImageStore, StoreStats};
use crate::node::{
    BuildCtx, GatherInputs, Inputs, ItemKey, NodeError, NodeImpl, NodeKind, Outputs, RunCtx,
};
use crate::output::OutputLog;
use crate::registry::Registry;
use crate::resources::Resources;
use crate::shard::{self, Shard, ShardWriter};
use crate::train::{CheckpointMeta, LOSS, LossRow, TrainProgress, Trainer};
use crate::value::Value;

pub mod manifest;
mod progress;
mod scale_out;
mod scheduler;
mod train;

use manifest::{MANIFEST, RunManifest};
use progress::progress_bars;
use scale_out::{ScaleOut, build_nodes_in_run};
pub use scale_out::{run_gather, run_shard};
use scheduler::{Scheduler, panic_message};
pub use train::{LOSS_CSV, TrainFailure, TrainOptions, TrainReport, train};

#[derive(Clone, Debug)]
pub struct ExecOptions {
    pub out_dir: PathBuf,
    /// CPU worker threads; 0 = one per core.
    pub threads: usize,
    /// Most items (reference views) in flight at once.
    pub max_in_flight: usize,
    /// Bound on the bytes the run holds: half for the items in flight (one
    /// item is always admitted), half for the per-image store.
    pub memory_budget: Option<u64>,
    /// Capacity of the per-image store; `None`: half the budget (the
    /// default capacity without one). Part of the budget either way.
    pub feature_store: Option<u64>,
    /// Skip the work of items whose outputs already exist.
    pub resume: bool,
    /// Show progress bars (they are hidden anyway when stderr is not a terminal).
    pub progress: bool,
}

impl ExecOptions {
    pub fn new(out_dir: impl Into<PathBuf>) -> Self {
        ExecOptions {
            out_dir: out_dir.into(),
            threads: 0,
            max_in_flight: 4,
            memory_budget: None,
            feature_store: None,
            resume: false,
            progress: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExecError {
    #[error("cannot write to the output directory `{}`: {source}", path.display())]
    OutputDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("node `{node}`: {source}")]
    Build {
        node: String,
        #[source]
        source: NodeError,
    },
    #[error("node `{node}` failed{}: {source}", item.as_ref().map(|i| format!(" on item {i}")).unwrap_or_default())]
    Node {
        node: String,
        item: Option<String>,
        #[source]
        source: NodeError,
    },
    #[error("node `{node}` panicked{}: {message}", item.as_ref().map(|i| format!(" on item {i}")).unwrap_or_default())]
    Panic {
        node: String,
        item: Option<String>,
        message: String,
    },
    #[error(
        "another mvsflow ({holder}) is writing to `{}`: wait for it to finish, or pass another --out",
        path.display()
    )]
    Busy { path: PathBuf, holder: String },
    #[error("{0}")]
    Plan(String),
}

/// What a run did.
#[derive(Debug, Default, Clone)]
pub struct RunReport {
    pub out_dir: PathBuf,
    /// Every file written, sorted.
    pub files: Vec<PathBuf>,
    pub items: usize,
    /// Items skipped entirely by `--resume`.
    pub items_skipped: usize,
    /// Most items that were in flight at one time.
    pub max_items_in_flight: usize,
    /// Per node id: runs and total time.
    pub node_stats: Vec<(String, usize, Duration)>,
    /// What the per-image store did, and its capacity in bytes.
    pub image_store: (StoreStats, u64),
}

/// A run that stopped on an error; `report` lists what was written before.
#[derive(Debug)]
pub struct RunFailure {
    pub error: ExecError,
    pub report: RunReport,
}

struct Done {
    node: usize,
    item: Option<usize>,
    result: Result<Outputs, ExecError>,
    elapsed: Duration,
}

struct ItemState {
    values: HashMap<(usize, String), Value>,
    bytes: u64,
    needed: Vec<bool>,
    started: Vec<bool>,
    remaining: usize,
    /// Source nodes of this item still loading (its size is not known yet).
    loading: usize,
}

type Job = Box<dyn FnOnce() + Send>;

/// Run a validated graph.
pub fn run(graph: &Graph, opts: &ExecOptions) -> Result<RunReport, Box<RunFailure>> {
    run_with(graph, opts, ScaleOut::Whole)
}

fn run_with(
    graph: &Graph,
    opts: &ExecOptions,
    scale: ScaleOut,
) -> Result<RunReport, Box<RunFailure>> {
    let log = Arc::new(OutputLog::default());
    let report = RunReport {
        out_dir: opts.out_dir.clone(),
        ..Default::default()
    };
    if let Err(e) = check_out_dir(&opts.out_dir) {
        return Err(fail(e, report, &log));
    }
    // Shards of one run write side by side; anything else has the
    // directory to itself.
    let lock_name = match &scale {
        ScaleOut::Shard(shard, _) => format!(".mvsflow-shard-{}.lock", shard.index),
        _ => LOCK_FILE.to_string(),
    };
    let _lock = match lock_out_dir(&opts.out_dir, &lock_name) {
        Ok(l) => l,
        Err(e) => return Err(fail(e, report, &log)),
    };
    // Shards write side by side and leave the record to the gather.
    let kind = match &scale {
        ScaleOut::Shard(..) => None,
        ScaleOut::Gather(..) => Some("gather"),
        ScaleOut::Whole => Some("run"),
    };
    let mut manifest = kind.map(|k| RunManifest::start(k, graph, opts.threads));
    if let Some(m) = &manifest {
        write_manifest(m, &opts.out_dir);
    }
    let result = run_locked(graph, opts, scale, report, log);
    if let Some(m) = &mut manifest {
        let (r, error) = match &result {
            Ok(r) => (r, None),
            Err(f) => (&f.report, Some(f.error.to_string())),
        };
        m.items = r.items;
        m.items_skipped = r.items_skipped;
        m.finish(&opts.out_dir, error, &r.node_stats, &r.files);
        write_manifest(m, &opts.out_dir);
    }
    result
}

/// The failure of a run that stopped before its scheduler: `report` with
/// the files written so far.
fn fail(error: ExecError, report: RunReport, log: &OutputLog) -> Box<RunFailure> {
    Box::new(RunFailure {
        error,
        report: RunReport {
            files: log.files(),
            ..report
        },
    })
}

/// A run's record is for people and the report; failing to write it does
/// not fail the run (its outputs are written the same way and would fail).
fn write_manifest(m: &RunManifest, out_dir: &Path) {
    if let Err(e) = m.write(out_dir) {
        tracing::warn!("cannot write {}/{MANIFEST}: {e}", out_dir.display());
    }
}

fn run_locked(
    graph: &Graph,
    opts: &ExecOptions,
    scale: ScaleOut,
    mut report: RunReport,
    log: Arc<OutputLog>,
) -> Result<RunReport, Box<RunFailure>> {
    let placements = place(graph);
    let in_run = scale.nodes_in_run(graph);
    // The run's resources: created here, shared by its nodes, dropped with it.
    let resources = Arc::new(Resources::new());
    let store =
        resources.get_or_init(|| ImageStore::for_budget(opts.memory_budget, opts.feature_store));
    let built = match build_nodes_in_run(graph, &placements, &in_run, &resources) {
        Ok(b) => b,
        Err(e) => return Err(fail(e, report, &log)),
    };
    let items = match plan_items(graph, &built) {
        Ok(items) => items,
        Err(e) => return Err(fail(e, report, &log)),
    };
    report.items = items.len();
    let prepared = match scale.prepare(graph, opts, items, &log) {
        Ok(p) => p,
        Err(e) => return Err(fail(e, report, &log)),
    };
    let run_items = report.items;
    let items = prepared.items;
    if matches!(scale, ScaleOut::Shard(..)) {
        report.items = items.len();
    }
    let mut sched = Scheduler::new(
        graph,
        opts,
        built,
        placements,
        items,
        log.clone(),
        resources,
    );
    sched.once_nodes.retain(|&i| in_run[i]);
    sched.gathered = prepared.gathered;
    sched.shard_writer = prepared.writer;
    let mut result = sched.run();
    if let (Ok(()), Some(writer)) = (&result, sched.shard_writer.take()) {
        result = writer.finish(run_items).map(|_| ());
    }
    report.items_skipped = sched.items_skipped;
    report.max_items_in_flight = sched.max_in_flight_seen;
    report.node_stats = graph
        .nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.id.clone(), sched.runs[i], sched.time[i]))
        .collect();
    report.files = log.files();
    report.image_store = (store.stats(), store.capacity());
    match result {
        Ok(()) => Ok(report),
        Err(error) => Err(Box::new(RunFailure { error, report })),
    }
}

/// Build every node on its placement, for training when `training`.
fn build_nodes(
    graph: &Graph,
    placements: &[Placement],
    training: bool,
    resources: &Resources,
) -> Result<Vec<Arc<NodeImpl>>, ExecError> {
    (0..graph.nodes.len())
        .map(|i| build_node(graph, placements, i, training, resources))
        .collect()
}

/// Build node `i` on its placement.
fn build_node(
    graph: &Graph,
    placements: &[Placement],
    i: usize,
    training: bool,
    resources: &Resources,
) -> Result<Arc<NodeImpl>, ExecError> {
    let n = &graph.nodes[i];
    let ctx = BuildCtx {
        node_id: &n.id,
        weights: n.weights.as_ref(),
        graph_dir: &n.graph_dir,
        placement: &placements[i],
        training,
        resources,
    };
    n.factory
        .build(&n.params, &ctx)
        .map(Arc::new)
        .map_err(|source| ExecError::Build {
            node: n.id.clone(),
            source,
        })
}

/// The lock file of a run's output directory.
pub const LOCK_FILE: &str = ".mvsflow.lock";

/// Held while a run or training writes to its output directory: an
/// exclusive advisory lock on a file in it (released by the OS when the
/// process ends, however it ends), so a second run into the same `--out`
/// refuses instead of interleaving files with the first. Taking it removes
/// the temporary files a killed run left mid-write.
pub struct OutDirLock {
    held: Option<(std::fs::File, PathBuf)>,
}

impl Drop for OutDirLock {
    /// A run that ends normally leaves no lock file behind (one killed
    /// leaves it unlocked: the next run takes it over).
    fn drop(&mut self) {
        if let Some((file, path)) = self.held.take() {
            let _ = std::fs::remove_file(&path);
            drop(file);
        }
    }
}

pub fn lock_out_dir(dir: &Path, name: &str) -> Result<OutDirLock, ExecError> {
    use std::io::{Read, Seek, Write};
    let path = dir.join(name);
    let err = |source| ExecError::OutputDir {
        path: path.clone(),
        source,
    };
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(err)?;
    match file.try_lock() {
        Ok(()) => {
            file.set_len(0).map_err(err)?;
            file.rewind().map_err(err)?;
            writeln!(file, "pid {}", std::process::id()).map_err(err)?;
            // What a killed run was writing when it died goes: the directory
            // is this run's now.
            let removed =
                crate::output::remove_stale_temps(dir).map_err(|source| ExecError::OutputDir {
                    path: dir.to_path_buf(),
                    source,
                })?;
            if removed > 0 {
                tracing::info!(
                    "removed {removed} temporary files a killed run left in `{}`",
                    dir.display()
                );
            }
            Ok(OutDirLock {
                held: Some((file, path)),
            })
        }
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut holder = String::new();
            let _ = file.read_to_string(&mut holder);
            let holder = holder.trim();
            Err(ExecError::Busy {
                path: dir.to_path_buf(),
                holder: if holder.is_empty() {
                    "another process".into()
                } else {
                    holder.into()
                },
            })
        }
        // A file system without locks (some network mounts): run unguarded
        // rather than not at all.
        Err(std::fs::TryLockError::Error(e)) => {
            tracing::warn!(
                "cannot lock `{}` ({e}); two runs into this directory would not be stopped",
                path.display()
            );
            Ok(OutDirLock { held: None })
        }
    }
}

fn check_out_dir(dir: &Path) -> Result<(), ExecError> {
    let err = |source| ExecError::OutputDir {
        path: dir.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(err)?;
    let probe = dir.join(".mvsflow-write-probe");
    crate::output::write_atomic(&probe, |w| w.write_all(b"ok")).map_err(err)?;
    std::fs::remove_file(&probe).map_err(err)
}

/// Decide each node's device. `auto` takes the GPU when the node has a GPU
/// implementation and an adapter exists, and says so when it falls back.
fn place(graph: &Graph) -> Vec<Placement> {
    let gpu = || graph.gpu.gpu();
    graph
        .nodes
        .iter()
        .map(|n| match n.device {
            DeviceChoice::Cpu => Placement::Cpu,
            DeviceChoice::Gpu if n.descriptor.gpu => match gpu() {
                Ok(g) => Placement::Gpu(g),
                Err(why) => {
                    tracing::warn!(node = %n.id, "no GPU ({why}); running on the CPU");
                    Placement::Cpu
                }
            },
            DeviceChoice::Auto if n.descriptor.gpu => match gpu() {
                Ok(g) if !g.software => Placement::Gpu(g),
                Ok(g) => {
                    tracing::info!(node = %n.id, "only a software GPU ({}); running on the CPU (device = \"gpu\" forces it)", g.name);
                    Placement::Cpu
                }
                Err(why) => {
                    tracing::info!(node = %n.id, "no GPU ({why}); running on the CPU");
                    Placement::Cpu
                }
            },
            _ => Placement::Cpu,
        })
        .collect()
}

/// The items of the run: every source must list the same ones.
fn plan_items(graph: &Graph, built: &[Arc<NodeImpl>]) -> Result<Vec<ItemKey>, ExecError> {
    let mut items: Option<(usize, Vec<ItemKey>)> = None;
    for (i, b) in built.iter().enumerate() {
        if let NodeImpl::Source(s) = b.as_ref() {
            let these = s.items().to_vec();
            match &items {
                None => items = Some((i, these)),
                Some((j, first)) if *first != these => {
                    return Err(ExecError::Plan(format!(
                        "sources `{}` ({} items) and `{}` ({} items) emit different items; \
                         every source of a graph must describe the same views",
                        graph.nodes[*j].id,
                        first.len(),
                        graph.nodes[i].id,
                        these.len()
                    )));
                }
                Some(_) => {}
            }
        }
    }
    Ok(items.map(|(_, v)| v).unwrap_or_default())
}

// ---------------------------------------------------------------------------
// Scale-out: `--shard i/n` runs every n-th item up to the gather nodes and
// stores what they would receive; `--gather` loads every shard's store and
// runs the scene-level nodes only. The store format lives in `shard.rs`.
