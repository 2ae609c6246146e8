//! The executor's training mode: samples streamed through the same nodes
//! built for training, losses handed to the trainer, checkpoints and the
//! loss log written as it goes.

use super::*;
use crate::param::Params;
use crate::train::{TrainLoop, ValidationRow};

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
    pub validation: Vec<ValidationRow>,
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
/// The validation log file of a run directory (`[train] validate_every`).
pub const VALIDATION_CSV: &str = "validation.csv";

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

fn train_inner(
    graph: &Graph,
    opts: &TrainOptions,
    trainer: &mut dyn Trainer,
    report: &mut TrainReport,
) -> Result<(), ExecError> {
    let train_params = graph.train.clone().ok_or_else(|| {
        ExecError::Plan(format!(
            "graph `{}` has no [train] table; `mvsflow train` needs one (steps, batch, lr, ...)",
            graph.name
        ))
    })?;
    let settings = TrainLoop::from_params(&train_params).map_err(|source| ExecError::Build {
        node: "[train]".into(),
        source,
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
    let _lock = super::lock_out_dir(&opts.out_dir, super::LOCK_FILE)?;
    let mut manifest = RunManifest::start("train", graph, opts.threads);
    super::write_manifest(&manifest, &opts.out_dir);
    let result = train_locked(graph, opts, trainer, report, train_params, settings);
    manifest.items = report.steps_done;
    manifest.finish(
        &opts.out_dir,
        result.as_ref().err().map(|e| e.to_string()),
        &[],
        &[],
    );
    super::write_manifest(&manifest, &opts.out_dir);
    result
}

fn train_locked(
    graph: &Graph,
    opts: &TrainOptions,
    trainer: &mut dyn Trainer,
    report: &mut TrainReport,
    train_params: Params,
    settings: TrainLoop,
) -> Result<(), ExecError> {
    let resources = Arc::new(Resources::new());
    trainer
        .begin(&train_params, resources.clone())
        .map_err(|source| ExecError::Build {
            node: "[train]".into(),
            source,
        })?;
    let placements = place(graph);
    let built = build_nodes(graph, &placements, true, &resources)?;
    let items = plan_items(graph, &built)?;
    if items.is_empty() {
        return Err(ExecError::Plan(
            "the graph's sources emit no samples to train on".into(),
        ));
    }
    // Validation holds the sources' last items out of training.
    let held_out = if settings.validate_every > 0 {
        settings.validate_samples
    } else {
        0
    };
    if held_out > 0 && items.len() < 2 * held_out {
        return Err(ExecError::Plan(format!(
            "[train] validate_samples = {held_out} would hold out {held_out} of the sources' {} \
             samples; at least as many must be left to train on",
            items.len()
        )));
    }
    let (items, held_out) = items.split_at(items.len() - held_out);

    let mut start = 0;
    let csv = opts.out_dir.join(LOSS_CSV);
    let val_csv = opts.out_dir.join(VALIDATION_CSV);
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
        // A pass after step `start` ran before the checkpoint was written.
        if let Ok(text) = std::fs::read_to_string(&val_csv) {
            report.validation = text
                .lines()
                .filter_map(ValidationRow::parse)
                .filter(|r| r.step <= start)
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
    // Any integer is a seed; negative ones wrap.
    let order = SampleOrder::new(items.len(), settings.seed as u64);
    let inner_opts = ExecOptions {
        out_dir: opts.out_dir.clone(),
        threads: opts.threads,
        max_in_flight: 1,
        memory_budget: None,
        feature_store: None,
        resume: false,
        progress: false,
    };
    let log = Arc::new(OutputLog::default());
    let began = Instant::now();
    let offset = report.log.last().map_or(0.0, |r| r.seconds);
    let write_csv = |path: &Path, header: &str, rows: Vec<String>| {
        let text: String = std::iter::once(header.to_string())
            .chain(rows)
            .map(|l| l + "\n")
            .collect();
        crate::output::write_atomic(path, |w| w.write_all(text.as_bytes())).map_err(|e| {
            ExecError::OutputDir {
                path: path.to_path_buf(),
                source: e,
            }
        })
    };
    let save = |trainer: &mut dyn Trainer, step: usize, report: &TrainReport| {
        trainer
            .save(
                &opts.out_dir,
                &CheckpointMeta {
                    step,
                    graph: graph.name.clone(),
                },
                &report.log,
                &report.validation,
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
        let mut run = SampleRun {
            graph,
            opts: &inner_opts,
            built: &built,
            placements: &placements,
            log: &log,
            resources: &resources,
            progress: TrainProgress {
                step,
                total: settings.steps,
            },
        };
        let losses = run.losses(batch, trainer, true)?;
        if losses.is_empty() {
            return Err(ExecError::Plan(format!(
                "step {step}: no loss was computed (is the loss node connected to the samples?)"
            )));
        }
        let stats = trainer
            .step(step, settings.steps, losses.len())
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
            lr: stats.lr,
            grad_norm: stats.grad_norm,
            seconds: offset + began.elapsed().as_secs_f64(),
        });
        report.steps_done = step + 1;
        // The log is rewritten every step (it is small), so it can be
        // watched during a run; rows past the last checkpoint are dropped
        // again by --resume.
        write_csv(
            &csv,
            LossRow::HEADER,
            report.log.iter().map(LossRow::csv).collect(),
        )?;
        if settings.validate_every > 0 && (step + 1) % settings.validate_every == 0 {
            run.progress.step = step + 1;
            let v = run.losses(held_out.to_vec(), trainer, false)?;
            let loss = v.iter().sum::<f64>() / v.len().max(1) as f64;
            report.validation.push(ValidationRow {
                step: step + 1,
                loss,
                samples: v.len(),
                seconds: offset + began.elapsed().as_secs_f64(),
            });
            write_csv(
                &val_csv,
                ValidationRow::HEADER,
                report.validation.iter().map(ValidationRow::csv).collect(),
            )?;
            if opts.progress && bar.is_hidden() {
                eprintln!(
                    "validation after step {}: loss {loss:.5} ({} held-out samples)",
                    step + 1,
                    v.len()
                );
            }
        }
        let done_here = (step + 1 - start) as f64;
        bar.set_message(format!(
            "loss {loss:.4} lr {:.2e} {:.2} steps/s",
            stats.lr,
            done_here / began.elapsed().as_secs_f64().max(1e-9)
        ));
        bar.set_position((step + 1) as u64);
        // Without a terminal the bar is hidden: a line per 2% instead.
        let every = (settings.steps / 50).max(1);
        if opts.progress && bar.is_hidden() && ((step + 1) % every == 0 || step + 1 == end) {
            let rate = done_here / began.elapsed().as_secs_f64().max(1e-9);
            eprintln!(
                "train step {}/{}: loss {loss:.5} lr {:.2e} grad-norm {:.3} {rate:.2} steps/s eta {:.0} s",
                step + 1,
                settings.steps,
                stats.lr,
                stats.grad_norm,
                (end - step - 1) as f64 / rate.max(1e-9)
            );
        }
        if (step + 1) % settings.checkpoint_every == 0 || step + 1 == end {
            save(trainer, step + 1, report)?;
        }
    }
    bar.finish_and_clear();
    Ok(())
}

/// What running samples through the nodes needs: one scheduler per batch
/// (or validation pass) over the nodes built once for the run.
struct SampleRun<'a> {
    graph: &'a Graph,
    opts: &'a ExecOptions,
    built: &'a Vec<Arc<NodeImpl>>,
    placements: &'a Vec<Placement>,
    log: &'a Arc<OutputLog>,
    resources: &'a Arc<Resources>,
    progress: TrainProgress,
}

impl SampleRun<'_> {
    /// Run `items` and return every sample's loss: back-propagated into
    /// the trainer's gradients when `train`, only evaluated otherwise.
    fn losses(
        &self,
        items: Vec<ItemKey>,
        trainer: &mut dyn Trainer,
        train: bool,
    ) -> Result<Vec<f64>, ExecError> {
        let graph = self.graph;
        let mut losses: Vec<f64> = Vec::with_capacity(items.len());
        {
            let mut sched = Scheduler::new(
                graph,
                self.opts,
                self.built.clone(),
                self.placements.clone(),
                items,
                self.log.clone(),
                self.resources.clone(),
            );
            sched.train = Some(self.progress);
            let losses_ref = &mut losses;
            sched.loss_tap = Some(Box::new(move |node, item, value| {
                // The backward pass runs tensor kernels; a panic in one is
                // reported like a node's, not allowed to end the process.
                let outcome = catch_unwind(AssertUnwindSafe(|| {
                    if train {
                        trainer.accumulate(value)
                    } else {
                        trainer.evaluate(value)
                    }
                }));
                let l = match outcome {
                    Ok(r) => r.map_err(|source| ExecError::Node {
                        node: graph.nodes[node].id.clone(),
                        item: Some(item.name.clone()),
                        source,
                    })?,
                    Err(panic) => {
                        return Err(ExecError::Panic {
                            node: format!(
                                "{} ({})",
                                graph.nodes[node].id,
                                if train { "backward" } else { "validation" }
                            ),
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
        Ok(losses)
    }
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
            let mut rng = crate::rng::SplitMix64::new(
                self.seed ^ (epoch as u64).wrapping_mul(crate::rng::GOLDEN_GAMMA),
            );
            // Fisher-Yates.
            for i in (1..self.n).rev() {
                p.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
            }
            *cache = (epoch, p);
        }
        cache.1[k % self.n]
    }
}
