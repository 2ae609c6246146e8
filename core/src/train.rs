//! Training settings (the graph's `[train]` table), the learning-rate
//! schedule, and the contract between the executor's training mode and the
//! tensor layer that owns parameters and gradients ([`Trainer`]). The
//! executor streams samples through the same nodes as inference; what a
//! gradient is, and how parameters change, is the trainer's business.

use std::path::Path;
use std::sync::Arc;

use crate::node::{NodeError, ParamSpec, Problem};
use crate::param::Params;
use crate::resources::Resources;
use crate::value::{PortType, Value};

/// The port type of a training loss (a node with such an output is a loss node).
pub const LOSS: PortType = PortType("Loss");

crate::node_params! {
    /// The `[train]` keys the executor reads: how many steps of how many
    /// samples, in which order, checkpointed how often. The trainer of the
    /// node crate declares the rest (its optimiser; [`TrainerSpec`]).
    pub struct TrainLoop {
        /// Optimiser steps
        pub steps: usize = 1000, in [1, 1e12];
        /// Samples (reference views) per optimiser step
        pub batch: usize = 2, in [1, 1e6];
        /// Seed of the initialisation and of the sample order
        pub seed: i64 = 0;
        /// Steps between checkpoints (and one after the last)
        pub checkpoint_every: usize = 500, in [1, 1e12];
        /// Steps between validation passes, the loss on held-out samples (0 = none)
        pub validate_every: usize = 0, in [0, 1e12];
        /// Samples of a validation pass: the sources' last items, held out of training
        pub validate_samples: usize = 8, in [1, 1e6];
    }
}

/// What a trainer adds to the `[train]` table: its parameters (validated
/// with the loop's, as node parameters are) and its own rules.
#[derive(Clone)]
pub struct TrainerSpec {
    pub params: Vec<ParamSpec>,
    pub validate: fn(&Params) -> Vec<Problem>,
}

impl Default for TrainerSpec {
    fn default() -> Self {
        TrainerSpec {
            params: Vec::new(),
            validate: |_| Vec::new(),
        }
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

/// One row of the validation log (`validation.csv`): the mean loss on the
/// held-out samples after `step` steps.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidationRow {
    /// Steps completed when the pass ran.
    pub step: usize,
    /// Mean loss over the held-out samples (the training loss, no backward).
    pub loss: f64,
    pub samples: usize,
    /// Seconds since training started, as in [`LossRow`].
    pub seconds: f64,
}

impl ValidationRow {
    pub const HEADER: &'static str = "step,loss,samples,seconds";

    pub fn csv(&self) -> String {
        format!(
            "{},{:.8e},{},{:.3}",
            self.step, self.loss, self.samples, self.seconds
        )
    }

    pub fn parse(line: &str) -> Option<ValidationRow> {
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != 4 {
            return None;
        }
        Some(ValidationRow {
            step: f[0].parse().ok()?,
            loss: f[1].parse().ok()?,
            samples: f[2].parse().ok()?,
            seconds: f[3].parse().ok()?,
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
    /// The learning rate of the step (the trainer's schedule).
    pub lr: f64,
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
    /// `params` is the validated `[train]` table: the loop's keys and the
    /// trainer's own ([`TrainerSpec`]).
    fn begin(&mut self, params: &Params, resources: Arc<Resources>) -> Result<(), NodeError>;
    /// Back-propagate one sample's loss (a `Loss` value) and add the
    /// gradients to the accumulated ones; returns the loss value.
    fn accumulate(&mut self, loss: &Value) -> Result<f64, NodeError>;
    /// The value of one held-out sample's loss, without back-propagating
    /// it (a validation pass: nothing is accumulated).
    fn evaluate(&mut self, loss: &Value) -> Result<f64, NodeError>;
    /// Apply the mean of the accumulated gradients of `samples` samples as
    /// step `step` (0-based) of `total`.
    fn step(&mut self, step: usize, total: usize, samples: usize) -> Result<StepStats, NodeError>;
    /// Write the resumable state (parameters, optimiser state, `meta`) to
    /// `dir`, atomically: an interrupted save leaves the previous one intact.
    /// `log` is the loss log so far and `validation` the validation log
    /// (for a curve).
    fn save(
        &mut self,
        dir: &Path,
        meta: &CheckpointMeta,
        log: &[LossRow],
        validation: &[ValidationRow],
    ) -> Result<(), NodeError>;
    /// Restore the state written by `save` in `dir`.
    fn load(&mut self, dir: &Path) -> Result<CheckpointMeta, NodeError>;
    /// Whether `dir` holds a state `load` can read.
    fn has_checkpoint(&self, dir: &Path) -> bool;
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let v = ValidationRow {
            step: 100,
            loss: 0.0625,
            samples: 8,
            seconds: 12.5,
        };
        assert_eq!(ValidationRow::parse(&v.csv()), Some(v));
        assert_eq!(ValidationRow::parse(ValidationRow::HEADER), None);
    }
}
