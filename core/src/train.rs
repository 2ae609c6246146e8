//! Training settings (the graph's `[train]` table), the learning-rate
//! schedule, and the contract between the executor's training mode and the
//! tensor layer that owns parameters and gradients ([`Trainer`]). The
//! executor streams samples through the same nodes as inference; what a
//! gradient is, and how parameters change, is the trainer's business.

use std::path::Path;
use std::sync::Arc;

use crate::diag::suggest;
use crate::diag::{Diagnostic, Diagnostics};
use crate::graph::tv::{Entry, TvKind};
use crate::node::NodeError;
use crate::resources::Resources;
use crate::value::{PortType, Value};

/// The port type of a training loss (a node with such an output is a loss node).
pub const LOSS: PortType = PortType("Loss");

/// The learning-rate schedule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Schedule {
    /// Linear warm-up from lr/25 to lr over `warmup · steps`, then linear
    /// decay to lr/25/1e4 (torch `OneCycleLR`, linear annealing).
    OneCycle,
    /// `lr` at every step.
    Constant,
}

/// The `[train]` table; `Default` is the published CER-MVS configuration
/// except for the number of steps.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSettings {
    pub steps: usize,
    /// Samples (reference views) per optimiser step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    pub weight_decay: f64,
    pub eps: f64,
    pub betas: (f64, f64),
    /// Warm-up fraction of the one-cycle schedule.
    pub warmup: f64,
    pub schedule: Schedule,
    /// Global gradient-norm clip; 0 = none.
    pub clip: f64,
    /// Seed of the initialisation and of the sample order.
    pub seed: u64,
    /// Write a checkpoint every this many steps (and after the last).
    pub checkpoint_every: usize,
}

impl Default for TrainSettings {
    fn default() -> Self {
        TrainSettings {
            steps: 1000,
            batch: 2,
            lr: 2.5e-4,
            weight_decay: 5e-5,
            eps: 1e-8,
            betas: (0.9, 0.999),
            warmup: 0.001,
            schedule: Schedule::OneCycle,
            clip: 1.0,
            seed: 0,
            checkpoint_every: 500,
        }
    }
}

/// The keys of `[train]`, with what each means (also the `--help` of the table).
pub const TRAIN_KEYS: [(&str, &str); 11] = [
    ("steps", "optimiser steps (integer >= 1)"),
    ("batch", "samples per step (integer >= 1)"),
    ("lr", "peak learning rate (> 0)"),
    ("weight_decay", "AdamW decoupled weight decay (>= 0)"),
    ("eps", "AdamW epsilon (> 0)"),
    ("betas", "AdamW betas, two numbers in [0, 1)"),
    (
        "warmup",
        "warm-up fraction of the one-cycle schedule, in [0, 1)",
    ),
    ("schedule", "\"one-cycle\" or \"constant\""),
    ("clip", "global gradient-norm clip (0 = off)"),
    (
        "seed",
        "seed of the initialisation and of the sample order (integer)",
    ),
    (
        "checkpoint_every",
        "steps between checkpoints (integer >= 1)",
    ),
];

impl TrainSettings {
    /// Read `[train]` entries, reporting every problem at its key or value.
    pub fn from_entries(entries: &[Entry], diags: &mut Diagnostics) -> TrainSettings {
        let mut s = TrainSettings::default();
        let names: Vec<&str> = TRAIN_KEYS.iter().map(|(k, _)| *k).collect();
        for e in entries {
            let what = TRAIN_KEYS
                .iter()
                .find(|(k, _)| *k == e.key)
                .map(|(_, w)| *w);
            let Some(what) = what else {
                let mut d = Diagnostic::error(format!("unknown key `{}` in [train]", e.key))
                    .at_opt(e.key_loc.pair())
                    .note(format!("[train] has the keys {}", names.join(", ")));
                if let Some(s) = suggest(&e.key, names.iter().copied()) {
                    d = d.help(format!("did you mean `{s}`?"));
                }
                diags.push(d);
                continue;
            };
            let bad = |diags: &mut Diagnostics, found: String| {
                diags.push(
                    Diagnostic::error(format!(
                        "[train] `{}`: expected {what}, found {found}",
                        e.key
                    ))
                    .at_opt(e.value.loc.pair())
                    .label("here"),
                );
            };
            let number = match &e.value.kind {
                TvKind::Int(i) => Some(*i as f64),
                TvKind::Float(f) => Some(*f),
                _ => None,
            };
            let found = || match &e.value.kind {
                TvKind::Str(v) => format!("\"{v}\""),
                TvKind::Int(i) => i.to_string(),
                TvKind::Float(f) => f.to_string(),
                other => other_kind(other),
            };
            match e.key.as_str() {
                "steps" | "batch" | "checkpoint_every" => match &e.value.kind {
                    TvKind::Int(i) if *i >= 1 => {
                        let v = *i as usize;
                        match e.key.as_str() {
                            "steps" => s.steps = v,
                            "batch" => s.batch = v,
                            _ => s.checkpoint_every = v,
                        }
                    }
                    _ => bad(diags, found()),
                },
                "seed" => match &e.value.kind {
                    TvKind::Int(i) => s.seed = *i as u64,
                    _ => bad(diags, found()),
                },
                "lr" | "eps" => match number {
                    Some(v) if v > 0.0 && v.is_finite() => {
                        if e.key == "lr" {
                            s.lr = v
                        } else {
                            s.eps = v
                        }
                    }
                    _ => bad(diags, found()),
                },
                "weight_decay" | "clip" => match number {
                    Some(v) if v >= 0.0 && v.is_finite() => {
                        if e.key == "clip" {
                            s.clip = v
                        } else {
                            s.weight_decay = v
                        }
                    }
                    _ => bad(diags, found()),
                },
                "warmup" => match number {
                    Some(v) if (0.0..1.0).contains(&v) => s.warmup = v,
                    _ => bad(diags, found()),
                },
                "betas" => {
                    let pair = match &e.value.kind {
                        TvKind::Array(a) if a.len() == 2 => {
                            let n: Vec<Option<f64>> = a
                                .iter()
                                .map(|t| match t.kind {
                                    TvKind::Int(i) => Some(i as f64),
                                    TvKind::Float(f) => Some(f),
                                    _ => None,
                                })
                                .collect();
                            match (n[0], n[1]) {
                                (Some(a), Some(b))
                                    if (0.0..1.0).contains(&a) && (0.0..1.0).contains(&b) =>
                                {
                                    Some((a, b))
                                }
                                _ => None,
                            }
                        }
                        _ => None,
                    };
                    match pair {
                        Some(p) => s.betas = p,
                        None => bad(diags, found()),
                    }
                }
                "schedule" => match e.value.as_str() {
                    Some("one-cycle") => s.schedule = Schedule::OneCycle,
                    Some("constant") => s.schedule = Schedule::Constant,
                    _ => bad(diags, found()),
                },
                _ => unreachable!("every key of TRAIN_KEYS is handled"),
            }
        }
        s
    }

    /// The learning rate of step `step` (0-based).
    pub fn lr_at(&self, step: usize) -> f64 {
        match self.schedule {
            Schedule::Constant => self.lr,
            Schedule::OneCycle => one_cycle(step, self.steps, self.lr, self.warmup),
        }
    }
}

fn other_kind(k: &TvKind) -> String {
    match k {
        TvKind::Bool(b) => b.to_string(),
        TvKind::Array(_) => "an array".into(),
        TvKind::Table(_) => "a table".into(),
        TvKind::Datetime(d) => d.clone(),
        _ => "a value".into(),
    }
}

/// torch `OneCycleLR(max_lr, total, pct_start = warmup, anneal_strategy =
/// "linear", div_factor = 25, final_div_factor = 1e4)` at `step`.
pub fn one_cycle(step: usize, total: usize, max_lr: f64, warmup: f64) -> f64 {
    let initial = max_lr / 25.0;
    let min = initial / 1e4;
    let up_end = warmup * total as f64 - 1.0;
    let down_end = total.saturating_sub(1) as f64;
    let t = step as f64;
    if up_end > 0.0 && t <= up_end {
        initial + (max_lr - initial) * t / up_end
    } else {
        let start = up_end.max(0.0);
        let span = (down_end - start).max(1.0);
        let pct = ((t - start) / span).clamp(0.0, 1.0);
        max_lr + (min - max_lr) * pct
    }
}

/// Where training is: the loss nodes read it (dynamic supervision).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainProgress {
    /// 0-based step.
    pub step: usize,
    pub total: usize,
}

/// One row of the loss log (`loss.csv`).
#[derive(Clone, Debug, PartialEq)]
pub struct LossRow {
    pub step: usize,
    /// Mean loss over the step's samples.
    pub loss: f64,
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Seconds since training (this run) started.
    pub seconds: f64,
}

impl LossRow {
    pub const HEADER: &'static str = "step,loss,lr,grad_norm,seconds";

    pub fn csv(&self) -> String {
        format!(
            "{},{:.8e},{:.6e},{:.6e},{:.3}",
            self.step, self.loss, self.lr, self.grad_norm, self.seconds
        )
    }

    pub fn parse(line: &str) -> Option<LossRow> {
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != 5 {
            return None;
        }
        Some(LossRow {
            step: f[0].parse().ok()?,
            loss: f[1].parse().ok()?,
            lr: f[2].parse().ok()?,
            grad_norm: f[3].parse().ok()?,
            seconds: f[4].parse().ok()?,
        })
    }
}

/// What a checkpoint records besides the tensors.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointMeta {
    /// Steps completed.
    pub step: usize,
    /// Name of the graph that trained it.
    pub graph: String,
}

/// The result of one optimiser step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Global gradient norm of the mean gradient, before clipping.
    pub grad_norm: f64,
}

/// The tensor layer's side of training, implemented by the network crate.
/// The executor calls `begin` before it builds the nodes, `accumulate` for
/// every sample's loss, `step` after every batch, and `save` at checkpoints.
pub trait Trainer {
    /// Prepare a session. Nodes built with `BuildCtx::training` register
    /// their parameters in the run's `resources`, where the trainer finds
    /// them; the resources live as long as the run.
    fn begin(
        &mut self,
        settings: &TrainSettings,
        resources: Arc<Resources>,
    ) -> Result<(), NodeError>;
    /// Back-propagate one sample's loss (a `Loss` value) and add the
    /// gradients to the accumulated ones; returns the loss value.
    fn accumulate(&mut self, loss: &Value) -> Result<f64, NodeError>;
    /// Apply the mean of the accumulated gradients of `samples` samples.
    fn step(&mut self, lr: f64, samples: usize) -> Result<StepStats, NodeError>;
    /// Write the resumable state (parameters, optimiser state, `meta`) to
    /// `dir`, atomically: an interrupted save leaves the previous one intact.
    /// `log` is the loss log so far (for a curve).
    fn save(&mut self, dir: &Path, meta: &CheckpointMeta, log: &[LossRow])
    -> Result<(), NodeError>;
    /// Restore the state written by `save` in `dir`.
    fn load(&mut self, dir: &Path) -> Result<CheckpointMeta, NodeError>;
    /// Whether `dir` holds a state `load` can read.
    fn has_checkpoint(&self, dir: &Path) -> bool;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_cycle_warms_up_then_decays() {
        let (total, max) = (1000, 1e-3);
        assert!((one_cycle(0, total, max, 0.1) - max / 25.0).abs() < 1e-12);
        assert!((one_cycle(99, total, max, 0.1) - max).abs() < 1e-12);
        assert!(one_cycle(50, total, max, 0.1) < max);
        assert!(one_cycle(500, total, max, 0.1) < max);
        let last = one_cycle(999, total, max, 0.1);
        assert!((last - max / 25.0 / 1e4).abs() < 1e-15, "{last}");
        // A warm-up shorter than one step starts at the peak.
        assert!((one_cycle(0, 100, max, 0.001) - max).abs() < 1e-12);
    }

    #[test]
    fn loss_rows_round_trip() {
        let r = LossRow {
            step: 3,
            loss: 0.125,
            lr: 2.5e-4,
            grad_norm: 1.5,
            seconds: 2.25,
        };
        assert_eq!(LossRow::parse(&r.csv()), Some(r));
        assert_eq!(LossRow::parse("step,loss"), None);
    }
}
