//! The executor, the only scheduler: it builds the nodes of a validated
//! graph, streams items (reference views) through the per-item nodes on a
//! rayon pool or the GPU queue, bounds the items in flight (count and
//! memory budget), feeds gather nodes once every item has passed, and
//! stops at the first failure keeping everything already written.

use std::collections::{BTreeMap, HashMap};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::device::{self, DeviceChoice, Placement};
use crate::graph::{Graph, Rate};
use crate::node::{
    BuildCtx, GatherInputs, Inputs, ItemKey, NodeError, NodeImpl, NodeKind, Outputs, RunCtx,
};
use crate::output::OutputLog;
use crate::registry::Registry;
use crate::shard::{self, Shard, ShardWriter};
use crate::train::{CheckpointMeta, LOSS, LossRow, TrainProgress, Trainer};
use crate::value::Value;

#[derive(Clone, Debug)]
pub struct ExecOptions {
    pub out_dir: PathBuf,
    /// CPU worker threads; 0 = one per core.
    pub threads: usize,
    /// Most items (reference views) in flight at once.
    pub max_in_flight: usize,
    /// Bound on the bytes held by items in flight; one item is always admitted.
    pub memory_budget: Option<u64>,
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
    let mut report = RunReport {
        out_dir: opts.out_dir.clone(),
        ..Default::default()
    };
    let fail = |error: ExecError, report: RunReport, log: &OutputLog| {
        Box::new(RunFailure {
            error,
            report: RunReport {
                files: log.files(),
                ..report
            },
        })
    };
    if let Err(e) = check_out_dir(&opts.out_dir) {
        return Err(fail(e, report, &log));
    }
    let placements = place(graph);
    let in_run = scale.nodes_in_run(graph);
    let built = match build_nodes_in_run(graph, &placements, &in_run) {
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
    let mut sched = Scheduler::new(graph, opts, built, placements, items, log.clone());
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
    match result {
        Ok(()) => Ok(report),
        Err(error) => Err(Box::new(RunFailure { error, report })),
    }
}

/// Build every node on its placement (for training: `Some(session)`).
fn build_nodes(
    graph: &Graph,
    placements: &[Placement],
    training: Option<u64>,
) -> Result<Vec<Arc<NodeImpl>>, ExecError> {
    (0..graph.nodes.len())
        .map(|i| build_node(graph, placements, i, training))
        .collect()
}

/// Build node `i` on its placement.
fn build_node(
    graph: &Graph,
    placements: &[Placement],
    i: usize,
    training: Option<u64>,
) -> Result<Arc<NodeImpl>, ExecError> {
    let n = &graph.nodes[i];
    let ctx = BuildCtx {
        node_id: &n.id,
        weights: n.weights.as_ref(),
        graph_dir: &n.graph_dir,
        placement: &placements[i],
        training,
    };
    n.factory
        .build(&n.params, &ctx)
        .map(Arc::new)
        .map_err(|source| ExecError::Build {
            node: n.id.clone(),
            source,
        })
}

/// Options of a training run.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// The run directory: checkpoints, `loss.csv`, the curve.
    pub out_dir: PathBuf,
    /// CPU worker threads; 0 = one per core.
    pub threads: usize,
    /// Continue from the checkpoint in `out_dir`.
    pub resume: bool,
    /// Show the progress bar.
    pub progress: bool,
    /// Stop after this many steps of this run (the schedule still spans
    /// `[train] steps`); `None` = to the end.
    pub max_steps: Option<usize>,
}

/// What a training run did.
#[derive(Debug, Default, Clone)]
pub struct TrainReport {
    pub out_dir: PathBuf,
    /// Step this run started from (0, or the resumed checkpoint's).
    pub start_step: usize,
    /// Steps completed in total.
    pub steps_done: usize,
    pub log: Vec<LossRow>,
}

/// A training run that stopped on an error; `report` holds what was done
/// (the last checkpoint written is intact).
#[derive(Debug)]
pub struct TrainFailure {
    pub error: ExecError,
    pub report: TrainReport,
}

/// The loss log file of a run directory.
pub const LOSS_CSV: &str = "loss.csv";

/// Train the graph: the executor's training mode. Samples (the items of
/// the graph's sources, in a seeded order per epoch) stream through the
/// per-item nodes, which are built for training; every loss value goes to
/// `trainer` as it is computed, and after every `batch` samples the trainer
/// takes an optimiser step. Checkpoints go to `opts.out_dir`.
pub fn train(
    graph: &Graph,
    opts: &TrainOptions,
    trainer: &mut dyn Trainer,
) -> Result<TrainReport, Box<TrainFailure>> {
    let mut report = TrainReport {
        out_dir: opts.out_dir.clone(),
        ..Default::default()
    };
    match train_inner(graph, opts, trainer, &mut report) {
        Ok(()) => Ok(report),
        Err(error) => Err(Box::new(TrainFailure { error, report })),
    }
}

static SESSIONS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

fn train_inner(
    graph: &Graph,
    opts: &TrainOptions,
    trainer: &mut dyn Trainer,
    report: &mut TrainReport,
) -> Result<(), ExecError> {
    let settings = graph.train.clone().ok_or_else(|| {
        ExecError::Plan(format!(
            "graph `{}` has no [train] table; `mvsflow train` needs one (steps, batch, lr, ...)",
            graph.name
        ))
    })?;
    if let Some(n) = graph
        .nodes
        .iter()
        .find(|n| n.descriptor.kind == NodeKind::Gather)
    {
        return Err(ExecError::Plan(format!(
            "node `{}` ({}) gathers the whole scene; a training graph runs per-sample nodes only",
            n.id, n.type_name
        )));
    }
    let loss_nodes: Vec<&str> = graph
        .nodes
        .iter()
        .filter(|n| n.descriptor.outputs.iter().any(|p| p.ty == LOSS))
        .map(|n| n.id.as_str())
        .collect();
    if loss_nodes.is_empty() {
        return Err(ExecError::Plan(format!(
            "graph `{}` has no loss node: training needs a node with a `Loss` output (e.g. `train.loss`)",
            graph.name
        )));
    }
    check_out_dir(&opts.out_dir)?;
    let session = SESSIONS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    trainer
        .begin(&settings, session)
        .map_err(|source| ExecError::Build {
            node: "[train]".into(),
            source,
        })?;
    let placements = place(graph);
    let built = build_nodes(graph, &placements, Some(session))?;
    let items = plan_items(graph, &built)?;
    if items.is_empty() {
        return Err(ExecError::Plan(
            "the graph's sources emit no samples to train on".into(),
        ));
    }

    let mut start = 0;
    let csv = opts.out_dir.join(LOSS_CSV);
    if opts.resume {
        if !trainer.has_checkpoint(&opts.out_dir) {
            return Err(ExecError::Plan(format!(
                "--resume: no checkpoint in `{}` (train without --resume to start)",
                opts.out_dir.display()
            )));
        }
        let meta = trainer
            .load(&opts.out_dir)
            .map_err(|source| ExecError::Build {
                node: "[train] --resume".into(),
                source,
            })?;
        if meta.graph != graph.name {
            return Err(ExecError::Plan(format!(
                "--resume: the checkpoint in `{}` was written by graph `{}`, not `{}`",
                opts.out_dir.display(),
                meta.graph,
                graph.name
            )));
        }
        start = meta.step;
        // Keep the log of the steps the checkpoint has seen.
        if let Ok(text) = std::fs::read_to_string(&csv) {
            report.log = text
                .lines()
                .filter_map(LossRow::parse)
                .filter(|r| r.step < start)
                .collect();
        }
        tracing::info!("resuming at step {start} of {}", settings.steps);
    } else if trainer.has_checkpoint(&opts.out_dir) {
        return Err(ExecError::Plan(format!(
            "`{}` already holds a training checkpoint: pass --resume to continue it, or choose another --out",
            opts.out_dir.display()
        )));
    }
    report.start_step = start;
    report.steps_done = start;
    let end = match opts.max_steps {
        Some(m) => (start + m).min(settings.steps),
        None => settings.steps,
    };

    let bar = if opts.progress {
        ProgressBar::with_draw_target(Some(settings.steps as u64), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "train [{bar:30}] {pos}/{len} {msg} {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_position(start as u64);
    let order = SampleOrder::new(items.len(), settings.seed);
    let inner_opts = ExecOptions {
        out_dir: opts.out_dir.clone(),
        threads: opts.threads,
        max_in_flight: 1,
        memory_budget: None,
        resume: false,
        progress: false,
    };
    let log = Arc::new(OutputLog::default());
    let began = Instant::now();
    let offset = report.log.last().map_or(0.0, |r| r.seconds);
    let write_log = |rows: &[LossRow]| {
        let text: String = std::iter::once(LossRow::HEADER.to_string())
            .chain(rows.iter().map(LossRow::csv))
            .map(|l| l + "\n")
            .collect();
        crate::output::write_atomic(&csv, |w| w.write_all(text.as_bytes())).map_err(|e| {
            ExecError::OutputDir {
                path: csv.clone(),
                source: e,
            }
        })
    };
    let save = |trainer: &mut dyn Trainer, step: usize, rows: &[LossRow]| {
        trainer
            .save(
                &opts.out_dir,
                &CheckpointMeta {
                    step,
                    graph: graph.name.clone(),
                },
                rows,
            )
            .map_err(|source| ExecError::Node {
                node: "[train] checkpoint".into(),
                item: Some(format!("step {step}")),
                source,
            })
    };
    for step in start..end {
        let batch: Vec<ItemKey> = (0..settings.batch)
            .map(|b| items[order.at(step * settings.batch + b)].clone())
            .collect();
        let mut losses: Vec<f64> = Vec::with_capacity(batch.len());
        {
            let mut sched = Scheduler::new(
                graph,
                &inner_opts,
                built.clone(),
                placements.clone(),
                batch,
                log.clone(),
            );
            sched.train = Some(TrainProgress {
                step,
                total: settings.steps,
            });
            let trainer_ref = &mut *trainer;
            let losses_ref = &mut losses;
            sched.loss_tap = Some(Box::new(move |node, item, value| {
                // The backward pass runs tensor kernels; a panic in one is
                // reported like a node's, not allowed to end the process.
                let outcome = catch_unwind(AssertUnwindSafe(|| trainer_ref.accumulate(value)));
                let l = match outcome {
                    Ok(r) => r.map_err(|source| ExecError::Node {
                        node: graph.nodes[node].id.clone(),
                        item: Some(item.name.clone()),
                        source,
                    })?,
                    Err(panic) => {
                        return Err(ExecError::Panic {
                            node: format!("{} (backward)", graph.nodes[node].id),
                            item: Some(item.name.clone()),
                            message: panic_message(&panic),
                        });
                    }
                };
                losses_ref.push(l);
                Ok(())
            }));
            sched.run()?;
        }
        if losses.is_empty() {
            return Err(ExecError::Plan(format!(
                "step {step}: no loss was computed (is the loss node connected to the samples?)"
            )));
        }
        let lr = settings.lr_at(step);
        let stats = trainer
            .step(lr, losses.len())
            .map_err(|source| ExecError::Node {
                node: "[train] optimiser".into(),
                item: Some(format!("step {step}")),
                source,
            })?;
        let loss = losses.iter().sum::<f64>() / losses.len() as f64;
        if !loss.is_finite() {
            return Err(ExecError::Plan(format!(
                "step {step}: the loss is {loss} (diverged); the last checkpoint in `{}` is intact — \
                 lower [train] lr or raise clip",
                opts.out_dir.display()
            )));
        }
        report.log.push(LossRow {
            step,
            loss,
            lr,
            grad_norm: stats.grad_norm,
            seconds: offset + began.elapsed().as_secs_f64(),
        });
        report.steps_done = step + 1;
        // The log is rewritten every step (it is small), so it can be
        // watched during a run; rows past the last checkpoint are dropped
        // again by --resume.
        write_log(&report.log)?;
        let done_here = (step + 1 - start) as f64;
        bar.set_message(format!(
            "loss {loss:.4} lr {lr:.2e} {:.2} steps/s",
            done_here / began.elapsed().as_secs_f64().max(1e-9)
        ));
        bar.set_position((step + 1) as u64);
        // Without a terminal the bar is hidden: a line per 2% instead.
        let every = (settings.steps / 50).max(1);
        if opts.progress && bar.is_hidden() && ((step + 1) % every == 0 || step + 1 == end) {
            let rate = done_here / began.elapsed().as_secs_f64().max(1e-9);
            eprintln!(
                "train step {}/{}: loss {loss:.5} lr {lr:.2e} grad-norm {:.3} {rate:.2} steps/s eta {:.0} s",
                step + 1,
                settings.steps,
                stats.grad_norm,
                (end - step - 1) as f64 / rate.max(1e-9)
            );
        }
        if (step + 1) % settings.checkpoint_every == 0 || step + 1 == end {
            save(trainer, step + 1, &report.log)?;
        }
    }
    bar.finish_and_clear();
    Ok(())
}

/// The sample order: a seeded permutation of the items, a new one per epoch.
struct SampleOrder {
    n: usize,
    seed: u64,
    cache: std::cell::RefCell<(usize, Vec<usize>)>,
}

impl SampleOrder {
    fn new(n: usize, seed: u64) -> Self {
        SampleOrder {
            n,
            seed,
            cache: std::cell::RefCell::new((usize::MAX, vec![])),
        }
    }

    /// The item of the `k`-th sample.
    fn at(&self, k: usize) -> usize {
        let epoch = k / self.n;
        let mut cache = self.cache.borrow_mut();
        if cache.0 != epoch {
            let mut p: Vec<usize> = (0..self.n).collect();
            let mut state = self.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            // Fisher-Yates with splitmix64.
            for i in (1..self.n).rev() {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                p.swap(i, (z % (i as u64 + 1)) as usize);
            }
            *cache = (epoch, p);
        }
        cache.1[k % self.n]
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
    graph
        .nodes
        .iter()
        .map(|n| match n.device {
            DeviceChoice::Cpu => Placement::Cpu,
            DeviceChoice::Gpu if n.descriptor.gpu => match device::gpu() {
                Ok(g) => Placement::Gpu(g),
                Err(why) => {
                    tracing::warn!(node = %n.id, "no GPU ({why}); running on the CPU");
                    Placement::Cpu
                }
            },
            DeviceChoice::Auto if n.descriptor.gpu => match device::gpu() {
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

struct Scheduler<'g> {
    graph: &'g Graph,
    opts: &'g ExecOptions,
    built: Vec<Arc<NodeImpl>>,
    placements: Vec<Placement>,
    items: Vec<ItemKey>,
    log: Arc<OutputLog>,
    /// Per node: (input port, source node, source port).
    inputs: Vec<Vec<(String, usize, String)>>,
    stream_nodes: Vec<usize>,
    once_nodes: Vec<usize>,
    feeds_scene: Vec<bool>,
    active: BTreeMap<usize, ItemState>,
    next_item: usize,
    once_values: HashMap<(usize, String), Value>,
    once_started: Vec<bool>,
    once_done: Vec<bool>,
    gathered: HashMap<usize, Vec<(ItemKey, Inputs)>>,
    in_flight: usize,
    runs: Vec<usize>,
    time: Vec<Duration>,
    items_skipped: usize,
    retired: usize,
    max_in_flight_seen: usize,
    /// Largest memory held by one item so far (for the budget).
    max_item_bytes: u64,
    bars: Vec<Option<ProgressBar>>,
    tx: Sender<Done>,
    rx: Receiver<Done>,
    gpu_tx: Option<Sender<Job>>,
    /// Training mode: the step the items belong to, and what receives the
    /// loss values (node index, item, value) as they are computed.
    train: Option<TrainProgress>,
    loss_tap: Option<LossTap<'g>>,
    /// `--shard`: where retired items' gather inputs go instead of `gathered`.
    shard_writer: Option<ShardWriter>,
}

type LossTap<'g> = Box<dyn FnMut(usize, &ItemKey, &Value) -> Result<(), ExecError> + 'g>;

impl<'g> Scheduler<'g> {
    fn new(
        graph: &'g Graph,
        opts: &'g ExecOptions,
        built: Vec<Arc<NodeImpl>>,
        placements: Vec<Placement>,
        items: Vec<ItemKey>,
        log: Arc<OutputLog>,
    ) -> Self {
        let n = graph.nodes.len();
        let mut inputs = vec![Vec::new(); n];
        let mut feeds_scene = vec![false; n];
        for e in &graph.edges {
            inputs[e.to].push((e.to_port.clone(), e.from, e.from_port.clone()));
            if graph.nodes[e.to].rate == Rate::Once {
                feeds_scene[e.from] = true;
            }
        }
        let stream_nodes: Vec<usize> = graph
            .order
            .iter()
            .copied()
            .filter(|&i| graph.nodes[i].rate == Rate::Stream)
            .collect();
        let once_nodes: Vec<usize> = graph
            .order
            .iter()
            .copied()
            .filter(|&i| graph.nodes[i].rate == Rate::Once)
            .collect();
        let (tx, rx) = crossbeam_channel::unbounded();
        let bars = progress_bars(graph, opts, items.len());
        Scheduler {
            graph,
            opts,
            built,
            placements,
            items,
            log,
            inputs,
            stream_nodes,
            once_nodes,
            feeds_scene,
            active: BTreeMap::new(),
            next_item: 0,
            once_values: HashMap::new(),
            once_started: vec![false; n],
            once_done: vec![false; n],
            gathered: HashMap::new(),
            in_flight: 0,
            runs: vec![0; n],
            time: vec![Duration::ZERO; n],
            items_skipped: 0,
            retired: 0,
            max_in_flight_seen: 0,
            max_item_bytes: 0,
            bars,
            tx,
            rx,
            gpu_tx: None,
            train: None,
            loss_tap: None,
            shard_writer: None,
        }
    }

    fn run(&mut self) -> Result<(), ExecError> {
        let threads = if self.opts.threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
        } else {
            self.opts.threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("mvsflow-cpu-{i}"))
            .build()
            .map_err(|e| ExecError::Plan(format!("cannot start {threads} worker threads: {e}")))?;
        let gpu_thread = if self.placements.iter().any(Placement::is_gpu) {
            // The GPU queue: one thread submits GPU nodes in order, so the
            // device sees one command stream while the CPU pool works on.
            let (gtx, grx) = crossbeam_channel::unbounded::<Job>();
            self.gpu_tx = Some(gtx);
            Some(
                std::thread::Builder::new()
                    .name("mvsflow-gpu".into())
                    .spawn(move || {
                        for job in grx {
                            job();
                        }
                    })
                    .map_err(|e| {
                        ExecError::Plan(format!("cannot start the GPU queue thread: {e}"))
                    })?,
            )
        } else {
            None
        };
        let result = self.main_loop(&pool);
        self.gpu_tx = None;
        if let Some(t) = gpu_thread {
            let _ = t.join();
        }
        for bar in self.bars.iter().flatten() {
            bar.finish_and_clear();
        }
        result
    }

    fn main_loop(&mut self, pool: &rayon::ThreadPool) -> Result<(), ExecError> {
        let mut failure: Option<ExecError> = None;
        loop {
            if failure.is_none() {
                self.admit();
                self.schedule(pool);
            }
            if self.in_flight == 0 {
                if failure.is_some() || self.finished() {
                    break;
                }
                return Err(ExecError::Plan(
                    "the executor has no runnable task left but the graph is not finished (internal error)".into(),
                ));
            }
            let Ok(done) = self.rx.recv() else {
                return Err(ExecError::Plan(
                    "worker channel closed unexpectedly (internal error)".into(),
                ));
            };
            self.in_flight -= 1;
            self.runs[done.node] += 1;
            self.time[done.node] += done.elapsed;
            match done.result {
                Err(e) => {
                    if failure.is_none() {
                        tracing::error!(
                            "{e}; waiting for {} running task(s) to finish",
                            self.in_flight
                        );
                        failure = Some(e);
                    }
                }
                Ok(outputs) => {
                    if let Err(e) = self.complete(done.node, done.item, outputs)
                        && failure.is_none()
                    {
                        failure = Some(e);
                    }
                    if let Err(e) = self.flush_to_shard_store() {
                        tracing::error!(
                            "{e}; waiting for {} running task(s) to finish",
                            self.in_flight
                        );
                        failure.get_or_insert(e);
                    }
                }
            }
        }
        match failure {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    fn finished(&self) -> bool {
        self.next_item >= self.items.len()
            && self.active.is_empty()
            && self.once_nodes.iter().all(|&i| self.once_done[i])
    }

    fn held_bytes(&self) -> u64 {
        self.active.values().map(|s| s.bytes).sum()
    }

    /// Start new items while the in-flight bound and memory budget allow.
    fn admit(&mut self) {
        while self.next_item < self.items.len()
            && self.active.len() < self.opts.max_in_flight.max(1)
        {
            // The memory budget: admit an item only when the largest item
            // seen so far still fits beside those in flight. While an item
            // is loading its size is unknown, so wait for it.
            if let Some(budget) = self.opts.memory_budget
                && !self.active.is_empty()
                && (self.active.values().any(|s| s.loading > 0)
                    || self.held_bytes() + self.max_item_bytes > budget)
            {
                break;
            }
            let idx = self.next_item;
            self.next_item += 1;
            let needed = self.needed_for(idx);
            let remaining = needed.iter().filter(|&&b| b).count();
            if remaining == 0 {
                self.items_skipped += 1;
                tracing::info!(item = %self.items[idx], "outputs exist; skipped (--resume)");
                for bar in self.bars.iter().flatten() {
                    if bar.length() == Some(self.items.len() as u64) {
                        bar.inc(1);
                    }
                }
                continue;
            }
            let n = self.graph.nodes.len();
            let loading = self
                .stream_nodes
                .iter()
                .filter(|&&i| needed[i] && self.graph.nodes[i].descriptor.kind == NodeKind::Source)
                .count();
            self.active.insert(
                idx,
                ItemState {
                    values: HashMap::new(),
                    bytes: 0,
                    needed,
                    started: vec![false; n],
                    remaining,
                    loading,
                },
            );
            self.max_in_flight_seen = self.max_in_flight_seen.max(self.active.len());
        }
    }

    /// Which per-item nodes must run for item `idx`: with `--resume`, a
    /// writer whose files exist is skipped, and so is everything only it needed.
    fn needed_for(&self, idx: usize) -> Vec<bool> {
        let n = self.graph.nodes.len();
        let mut needed = vec![false; n];
        let item = &self.items[idx];
        for &i in self.stream_nodes.iter().rev() {
            let consumers_needed = self.graph.edges.iter().any(|e| e.from == i && needed[e.to]);
            let is_sink = !self.graph.edges.iter().any(|e| e.from == i);
            let base = if self.feeds_scene[i] || !self.opts.resume {
                true
            } else if is_sink {
                match self.built[i].as_ref() {
                    NodeImpl::Map(m) => {
                        let ctx = RunCtx {
                            node_id: &self.graph.nodes[i].id,
                            item: Some(item),
                            placement: &self.placements[i],
                            out_dir: &self.opts.out_dir,
                            outputs: &self.log,
                            train: None,
                        };
                        !m.outputs_exist(&ctx)
                    }
                    _ => true,
                }
            } else {
                false
            };
            needed[i] = base || consumers_needed;
        }
        needed
    }

    fn schedule(&mut self, pool: &rayon::ThreadPool) {
        // Per-item nodes, oldest item first so items drain in order.
        let mut ready: Vec<(usize, usize, Inputs)> = Vec::new();
        for (&idx, state) in &self.active {
            for &i in &self.stream_nodes {
                if !state.needed[i] || state.started[i] {
                    continue;
                }
                if let Some(inputs) = self.collect_inputs(i, Some(state)) {
                    ready.push((i, idx, inputs));
                }
            }
        }
        for (i, idx, inputs) in ready {
            if let Some(state) = self.active.get_mut(&idx) {
                state.started[i] = true;
            }
            self.spawn(pool, i, Some(idx), TaskInput::Item(inputs));
        }
        // Scene-level nodes.
        let all_items_done = self.next_item >= self.items.len() && self.active.is_empty();
        for k in 0..self.once_nodes.len() {
            let i = self.once_nodes[k];
            if self.once_started[i] {
                continue;
            }
            let is_gather = self.graph.nodes[i].descriptor.kind == NodeKind::Gather;
            if is_gather && !all_items_done {
                continue;
            }
            let Some(inputs) = self.collect_inputs(i, None) else {
                continue;
            };
            self.once_started[i] = true;
            let task = if is_gather {
                let mut items = self.gathered.remove(&i).unwrap_or_default();
                items.sort_by(|a, b| a.0.cmp(&b.0));
                // Scene-level inputs of a gather are given to every item.
                for (_, item_inputs) in &mut items {
                    for (port, v) in inputs.iter() {
                        item_inputs.insert(port.clone(), v.clone());
                    }
                }
                TaskInput::Gather(GatherInputs { items })
            } else {
                TaskInput::Item(inputs)
            };
            self.spawn(pool, i, None, task);
        }
    }

    /// The inputs of node `i`, or `None` while one is not available yet.
    /// For a gather, only its scene-level inputs (per-item ones are gathered).
    fn collect_inputs(&self, i: usize, state: Option<&ItemState>) -> Option<Inputs> {
        let mut inputs = Inputs::new();
        for (port, from, from_port) in &self.inputs[i] {
            let key = (*from, from_port.clone());
            let v = match self.graph.nodes[*from].rate {
                Rate::Stream => match state {
                    Some(s) => s.values.get(&key)?.clone(),
                    None => continue,
                },
                Rate::Once => self.once_values.get(&key)?.clone(),
            };
            inputs.insert(port.clone(), v);
        }
        Some(inputs)
    }

    fn spawn(&mut self, pool: &rayon::ThreadPool, i: usize, item: Option<usize>, input: TaskInput) {
        self.in_flight += 1;
        let node = self.built[i].clone();
        let id = self.graph.nodes[i].id.clone();
        let placement = self.placements[i].clone();
        let key = item.map(|idx| self.items[idx].clone());
        let out_dir = self.opts.out_dir.clone();
        let log = self.log.clone();
        let tx = self.tx.clone();
        let train = self.train;
        let job = move || {
            let start = Instant::now();
            let ctx = RunCtx {
                node_id: &id,
                item: key.as_ref(),
                placement: &placement,
                out_dir: &out_dir,
                outputs: &log,
                train,
            };
            let outcome = catch_unwind(AssertUnwindSafe(|| match (node.as_ref(), &input) {
                (NodeImpl::Source(s), _) => match key.as_ref() {
                    Some(k) => s.load(&ctx, k),
                    None => Err(NodeError::msg(
                        "a source node was scheduled without an item (internal error)",
                    )),
                },
                (NodeImpl::Map(m), TaskInput::Item(inputs)) => m.run(&ctx, inputs),
                (NodeImpl::Gather(g), TaskInput::Gather(inputs)) => g.run(&ctx, inputs),
                _ => Err(NodeError::msg(
                    "node scheduled with the wrong kind of input (internal error)",
                )),
            }));
            let item_name = key.as_ref().map(|k| k.name.clone());
            let result = match outcome {
                Ok(Ok(out)) => Ok(out),
                Ok(Err(source)) => Err(ExecError::Node {
                    node: id.clone(),
                    item: item_name,
                    source,
                }),
                Err(panic) => Err(ExecError::Panic {
                    node: id.clone(),
                    item: item_name,
                    message: panic_message(&panic),
                }),
            };
            // The receiver lives until every task has reported.
            let _ = tx.send(Done {
                node: i,
                item,
                result,
                elapsed: start.elapsed(),
            });
        };
        match (&self.placements[i], &self.gpu_tx) {
            (Placement::Gpu(_), Some(gtx)) => {
                if let Err(e) = gtx.send(Box::new(job)) {
                    // The GPU thread is gone; run the job here rather than lose it.
                    (e.into_inner())();
                }
            }
            _ => pool.spawn(job),
        }
    }

    fn complete(
        &mut self,
        i: usize,
        item: Option<usize>,
        outputs: Outputs,
    ) -> Result<(), ExecError> {
        let declared = &self.graph.nodes[i].descriptor.outputs;
        if let Some(bar) = &self.bars[i] {
            bar.inc(1);
        }
        match item {
            Some(idx) => {
                let item_name = self.items[idx].name.clone();
                let Some(state) = self.active.get_mut(&idx) else {
                    return Ok(());
                };
                for (port, v) in outputs.values {
                    let spec = declared.iter().find(|p| p.name == port);
                    if let (Some(tap), Some(spec)) = (self.loss_tap.as_mut(), spec)
                        && spec.ty == LOSS
                    {
                        // Back-propagated now, so the sample's autodiff graph
                        // is freed before the next sample runs.
                        tap(i, &self.items[idx], &v)?;
                        continue;
                    }
                    if spec.is_some() {
                        state.bytes += v.bytes() as u64;
                        state.values.insert((i, port), v);
                    }
                }
                // A declared output that a node downstream needs but this
                // run did not produce would leave the item waiting forever.
                if let Some(e) = self.graph.edges.iter().find(|e| {
                    e.from == i
                        && state.needed[e.to]
                        && !state.values.contains_key(&(i, e.from_port.clone()))
                }) {
                    return Err(ExecError::Node {
                        node: self.graph.nodes[i].id.clone(),
                        item: Some(item_name),
                        source: NodeError::msg(format!(
                            "produced no `{}` output, which node `{}` needs (is the node configured to produce it?)",
                            e.from_port, self.graph.nodes[e.to].id
                        )),
                    });
                }
                state.remaining -= 1;
                if self.graph.nodes[i].descriptor.kind == NodeKind::Source {
                    state.loading = state.loading.saturating_sub(1);
                }
                self.max_item_bytes = self.max_item_bytes.max(state.bytes);
                tracing::debug!(node = %self.graph.nodes[i].id, item = %item_name, "done");
                if state.remaining == 0 {
                    self.retire(idx);
                }
            }
            None => {
                self.once_done[i] = true;
                for (port, v) in outputs.values {
                    self.once_values.insert((i, port), v);
                }
                tracing::debug!(node = %self.graph.nodes[i].id, "done");
            }
        }
        Ok(())
    }

    /// Every per-item node is done for item `idx`: hand its values to the
    /// gather nodes and free the rest.
    fn retire(&mut self, idx: usize) {
        let Some(state) = self.active.remove(&idx) else {
            return;
        };
        self.retired += 1;
        tracing::info!(
            "view {} done ({}/{}, {} in flight)",
            self.items[idx],
            self.retired + self.items_skipped,
            self.items.len(),
            self.active.len()
        );
        // Every gather, also those a `--shard` run leaves out of `once_nodes`.
        for g in 0..self.graph.nodes.len() {
            if self.graph.nodes[g].descriptor.kind != NodeKind::Gather {
                continue;
            }
            let mut inputs = Inputs::new();
            for (port, from, from_port) in &self.inputs[g] {
                if let Some(v) = state.values.get(&(*from, from_port.clone())) {
                    inputs.insert(port.clone(), v.clone());
                }
            }
            self.gathered
                .entry(g)
                .or_default()
                .push((self.items[idx].clone(), inputs));
        }
    }
}

enum TaskInput {
    Item(Inputs),
    Gather(GatherInputs),
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".into()
    }
}

fn progress_bars(graph: &Graph, opts: &ExecOptions, items: usize) -> Vec<Option<ProgressBar>> {
    let target = if opts.progress {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let multi = MultiProgress::with_draw_target(target);
    let style = ProgressStyle::with_template(
        "{prefix:>24.bold} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ");
    graph
        .nodes
        .iter()
        .map(|n| {
            // One bar per long stage: per-item nodes and gathers. Writers and
            // cheap scene-level nodes stay silent.
            let len = match (n.rate, n.descriptor.kind) {
                (Rate::Stream, _) if items > 1 => items as u64,
                (Rate::Once, NodeKind::Gather) => 1,
                _ => return None,
            };
            let bar = multi.add(ProgressBar::new(len));
            bar.set_style(style.clone());
            bar.set_prefix(n.id.clone());
            Some(bar)
        })
        .collect()
}

// ---------------------------------------------------------------------------
// Scale-out: `--shard i/n` runs every n-th item up to the gather nodes and
// stores what they would receive; `--gather` loads every shard's store and
// runs the scene-level nodes only. The store format lives in `shard.rs`.

/// Run shard `shard` of a graph: the per-item nodes (and the scene-level
/// nodes before any gather) for the items at positions `k % n == i`, their
/// per-view outputs, and the gather nodes' inputs into
/// `OUT/shards/shard-I-of-N/` (manifest written last). `registry` holds
/// the codecs of the stored port types.
pub fn run_shard(
    graph: &Graph,
    opts: &ExecOptions,
    shard: Shard,
    registry: &Registry,
) -> Result<RunReport, Box<RunFailure>> {
    run_with(graph, opts, ScaleOut::Shard(shard, registry))
}

/// Run the gather nodes (and everything after them) of a graph on the
/// inputs every shard stored; a missing shard or item, or a shard of
/// another graph, is an error before anything runs.
pub fn run_gather(
    graph: &Graph,
    opts: &ExecOptions,
    registry: &Registry,
) -> Result<RunReport, Box<RunFailure>> {
    run_with(graph, opts, ScaleOut::Gather(registry))
}

enum ScaleOut<'r> {
    Whole,
    Shard(Shard, &'r Registry),
    Gather(&'r Registry),
}

/// What a scale-out mode gives the scheduler.
struct Prepared {
    /// The items to stream (a shard's; none for a gather run).
    items: Vec<ItemKey>,
    /// Gather inputs loaded from the store.
    gathered: HashMap<usize, Vec<(ItemKey, Inputs)>>,
    writer: Option<ShardWriter>,
}

impl ScaleOut<'_> {
    fn nodes_in_run(&self, graph: &Graph) -> Vec<bool> {
        match self {
            ScaleOut::Whole => vec![true; graph.nodes.len()],
            ScaleOut::Shard(..) => shard::nodes_in_shard_run(graph),
            ScaleOut::Gather(_) => shard::nodes_in_gather_run(graph),
        }
    }

    fn prepare(
        &self,
        graph: &Graph,
        opts: &ExecOptions,
        items: Vec<ItemKey>,
        log: &Arc<OutputLog>,
    ) -> Result<Prepared, ExecError> {
        match self {
            ScaleOut::Whole => Ok(Prepared {
                items,
                gathered: HashMap::new(),
                writer: None,
            }),
            ScaleOut::Shard(s, registry) => {
                let writer = ShardWriter::new(graph, &opts.out_dir, *s, registry, log.clone())?;
                let total = items.len();
                let mine: Vec<ItemKey> = items
                    .into_iter()
                    .enumerate()
                    .filter(|(k, _)| s.owns(*k))
                    .map(|(_, it)| it)
                    .collect();
                if mine.is_empty() {
                    tracing::warn!(
                        "shard {s}: the run has {total} items, none of them in this shard"
                    );
                } else {
                    tracing::info!("shard {s}: {} of {total} items", mine.len());
                }
                Ok(Prepared {
                    items: mine,
                    gathered: HashMap::new(),
                    writer: Some(writer),
                })
            }
            ScaleOut::Gather(registry) => {
                let loaded = shard::load_store(graph, &opts.out_dir, &items, registry)?;
                tracing::info!(
                    "gather: {} items from {} shards",
                    items.len(),
                    loaded.shards
                );
                Ok(Prepared {
                    items: Vec::new(),
                    gathered: loaded.gathered,
                    writer: None,
                })
            }
        }
    }
}

/// [`build_nodes`] for the nodes a scale-out run runs; the others get a
/// placeholder that is never scheduled (no checkpoint is read for them).
fn build_nodes_in_run(
    graph: &Graph,
    placements: &[Placement],
    in_run: &[bool],
) -> Result<Vec<Arc<NodeImpl>>, ExecError> {
    (0..graph.nodes.len())
        .map(|i| {
            if in_run[i] {
                build_node(graph, placements, i, None)
            } else {
                Ok(Arc::new(not_in_this_run()))
            }
        })
        .collect()
}

/// A node a scale-out run leaves out (never scheduled).
fn not_in_this_run() -> NodeImpl {
    struct NotInRun;
    impl crate::node::MapNode for NotInRun {
        fn run(&self, ctx: &RunCtx, _inputs: &Inputs) -> Result<Outputs, NodeError> {
            Err(NodeError::msg(format!(
                "node `{}` is not part of this --shard/--gather run (internal error)",
                ctx.node_id
            )))
        }
    }
    NodeImpl::Map(Box::new(NotInRun))
}

impl Scheduler<'_> {
    /// `--shard`: move the gather inputs of retired items to the store,
    /// one file per item, so memory holds only the items in flight.
    fn flush_to_shard_store(&mut self) -> Result<(), ExecError> {
        let Some(writer) = self.shard_writer.as_mut() else {
            return Ok(());
        };
        if self.gathered.is_empty() {
            return Ok(());
        }
        let mut by_item: BTreeMap<ItemKey, Vec<(String, String, Value)>> = BTreeMap::new();
        for (g, list) in self.gathered.drain() {
            for (key, inputs) in list {
                let entries = by_item.entry(key).or_default();
                for (port, v) in inputs.iter() {
                    entries.push((self.graph.nodes[g].id.clone(), port.clone(), v.clone()));
                }
            }
        }
        for (key, mut entries) in by_item {
            entries.sort_by(|a, b| (&a.0, &a.1).cmp(&(&b.0, &b.1)));
            writer.write_item(&key, &entries)?;
        }
        Ok(())
    }
}
