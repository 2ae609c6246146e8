//! The tensor side of `mvsflow train` ([`mvsflow_core::Trainer`]): back
//! propagation of each sample's loss, gradient accumulation over the batch,
//! global gradient-norm clipping and AdamW (torch's decoupled form, host
//! side: 1.1 M parameters cost well under a millisecond per step next to
//! the network's seconds), and checkpoints as `.safetensors`.
//!
//! A run directory holds `checkpoint.safetensors` (parameters, AdamW
//! moments, step; what `--resume` reads), `model.safetensors` (parameters
//! only, keys as in the published checkpoints, for `[weights]` of an
//! inference graph), `loss.csv` and `loss.png`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::{Device, Tensor};
use mvsflow_core::train::{
    CheckpointMeta, LossRow, StepStats, TrainLoop, TrainerSpec, ValidationRow,
};
use mvsflow_core::{NodeError, Params, PortType, Problem, Resources, Trainer, TypedValue, Value};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::train::params::{NamedTensor, TrainSession, Trainable};

mvsflow_core::param_enum! {
    /// The learning-rate schedule.
    pub enum Schedule {
        /// Linear warm-up from lr/25 to lr over `warmup · steps`, then
        /// linear decay to lr/25/1e4 (torch `OneCycleLR`, linear annealing).
        OneCycle = "one-cycle",
        /// `lr` at every step.
        Constant = "constant",
    }
}

mvsflow_core::node_params! {
    /// The optimiser's keys of `[train]` (AdamW, schedule, clipping); the
    /// defaults are the published CER-MVS configuration.
    pub struct OptimiserParams {
        /// Peak learning rate
        pub lr: f64 = 2.5e-4, in [1e-12, 10.0];
        /// AdamW decoupled weight decay
        pub weight_decay: f64 = 5e-5, in [0.0, 1.0];
        /// AdamW epsilon
        pub eps: f64 = 1e-8, in [1e-30, 1.0];
        /// AdamW betas, two numbers in [0, 1)
        pub betas: Vec<f64> = [0.9, 0.999];
        /// Warm-up fraction of the one-cycle schedule
        pub warmup: f64 = 0.001, in [0.0, 0.999];
        /// Learning-rate schedule
        pub schedule: Schedule = Schedule::OneCycle;
        /// Global gradient-norm clip (0 = off)
        pub clip: f64 = 1.0, in [0.0, 1e12];
    }
}

/// What the trainer adds to `[train]` (the registry hands it to validation).
pub fn trainer_spec() -> TrainerSpec {
    TrainerSpec {
        params: OptimiserParams::specs(),
        validate: |params| match OptimiserParams::from_params(params) {
            Ok(p) if !betas_ok(&p.betas) => vec![
                Problem::param(
                    "betas",
                    format!("AdamW betas are two numbers in [0, 1), found {:?}", p.betas),
                )
                .help("betas = [0.9, 0.999]"),
            ],
            _ => vec![],
        },
    }
}

fn betas_ok(b: &[f64]) -> bool {
    b.len() == 2 && b.iter().all(|x| (0.0..1.0).contains(x))
}

impl OptimiserParams {
    /// The learning rate of step `step` (0-based) of `total`.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        match self.schedule {
            Schedule::Constant => self.lr,
            Schedule::OneCycle => one_cycle(step, total, self.lr, self.warmup),
        }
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

pub const CHECKPOINT: &str = "checkpoint.safetensors";
pub const MODEL: &str = "model.safetensors";
pub const CURVE: &str = "loss.png";
const FORMAT: &str = "mvsflow-train-1";

/// The value of a `Loss` port: one sample's differentiable loss.
#[derive(Clone, Debug)]
pub struct LossValue {
    /// One element, on the autodiff device of the network.
    pub tensor: Tensor<1>,
}

impl TypedValue for LossValue {
    const PORT_TYPE: PortType = mvsflow_core::train::LOSS;
    fn bytes(&self) -> usize {
        4
    }
}

/// AdamW moments of one parameter.
#[derive(Clone)]
struct Moments {
    m: Vec<f32>,
    v: Vec<f32>,
}

#[derive(Default)]
pub struct BurnTrainer {
    /// The run's resources, where the nodes built for training registered
    /// their modules.
    resources: Option<Arc<Resources>>,
    /// The optimiser's settings, and the seed of the loop's.
    optimiser: Option<OptimiserParams>,
    params: Vec<Arc<dyn Trainable>>,
    /// Sum of the batch's gradients per parameter key.
    accumulated: HashMap<String, Vec<f32>>,
    moments: HashMap<String, Moments>,
    /// AdamW's step count (bias correction).
    adam_steps: u64,
}

impl BurnTrainer {
    pub fn new() -> Self {
        Self::default()
    }

    fn params(&mut self) -> Result<&[Arc<dyn Trainable>], NodeError> {
        if self.params.is_empty() {
            let resources = self
                .resources
                .as_ref()
                .ok_or_else(|| NodeError::msg("the trainer was not started (internal error)"))?;
            self.params = resources
                .get::<TrainSession>()
                .map(|s| s.params())
                .unwrap_or_default();
            if self.params.is_empty() {
                return Err(NodeError::msg(
                    "the graph has no trainable parameters (no network node was built for training)",
                ));
            }
        }
        Ok(&self.params)
    }

    fn all_values(&mut self) -> Result<Vec<NamedTensor>, NodeError> {
        let mut out = Vec::new();
        for p in self.params()? {
            out.extend(p.values()?);
        }
        Ok(out)
    }
}

/// A `Loss` value and its finite value on the host.
fn loss_value(loss: &Value) -> Result<(&LossValue, f64), NodeError> {
    let loss = loss.downcast_ref::<LossValue>().ok_or_else(|| {
        NodeError::msg(format!(
            "a `Loss` port carried a {} value (a loss node of another tensor layer?)",
            loss.port_type()
        ))
    })?;
    let value = crate::tensor::device::host_values(loss.tensor.clone())?
        .first()
        .copied()
        .ok_or_else(|| NodeError::msg("the loss tensor is empty"))? as f64;
    if !value.is_finite() {
        return Err(NodeError::msg(format!(
            "the loss is {value}: check the ground truth and lower [train] lr"
        )));
    }
    Ok((loss, value))
}

impl Trainer for BurnTrainer {
    fn begin(&mut self, params: &Params, resources: Arc<Resources>) -> Result<(), NodeError> {
        let seed = TrainLoop::from_params(params)?.seed as u64;
        self.optimiser = Some(OptimiserParams::from_params(params)?);
        self.resources = Some(resources);
        self.params.clear();
        // The initialisation of modules without a checkpoint follows the seed.
        Device::flex().seed(seed);
        Device::flex().autodiff().seed(seed);
        Ok(())
    }

    fn accumulate(&mut self, loss: &Value) -> Result<f64, NodeError> {
        let (loss, value) = loss_value(loss)?;
        let grads = loss.tensor.backward();
        let params = self.params()?.to_vec();
        for p in &params {
            for (name, g) in p.gradients(&grads)? {
                if let Some(g) = g {
                    match self.accumulated.get_mut(&name) {
                        Some(acc) => acc.iter_mut().zip(&g).for_each(|(a, b)| *a += b),
                        None => {
                            self.accumulated.insert(name, g);
                        }
                    }
                }
            }
        }
        Ok(value)
    }

    fn evaluate(&mut self, loss: &Value) -> Result<f64, NodeError> {
        // The autodiff graph of the forward pass is dropped unused.
        Ok(loss_value(loss)?.1)
    }

    fn step(&mut self, step: usize, total: usize, samples: usize) -> Result<StepStats, NodeError> {
        let opt = self
            .optimiser
            .clone()
            .ok_or_else(|| NodeError::msg("the trainer was not started (internal error)"))?;
        let lr = opt.lr_at(step, total);
        let inv = 1.0 / samples.max(1) as f32;
        let mut sum_sq = 0f64;
        for g in self.accumulated.values_mut() {
            for x in g.iter_mut() {
                *x *= inv;
                sum_sq += (*x as f64) * (*x as f64);
            }
        }
        let norm = sum_sq.sqrt();
        if !norm.is_finite() {
            return Err(NodeError::msg(format!(
                "the gradient norm is {norm}; the step was not applied"
            )));
        }
        // torch clip_grad_norm_: scale by max / (norm + 1e-6) when below 1.
        let clip = opt.clip;
        let coef = if clip > 0.0 {
            (clip / (norm + 1e-6)).min(1.0) as f32
        } else {
            1.0
        };
        self.adam_steps += 1;
        let [b1, b2] = opt.betas[..] else {
            return Err(NodeError::msg(format!(
                "[train] betas must be two numbers, got {:?}",
                opt.betas
            )));
        };
        let t = self.adam_steps as i32;
        let bc1 = 1.0 - b1.powi(t);
        let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
        let step_size = (lr / bc1) as f32;
        let decay = (1.0 - lr * opt.weight_decay) as f32;
        let eps = opt.eps as f32;
        let (b1, b2) = (b1 as f32, b2 as f32);
        let bc2_sqrt = bc2_sqrt as f32;
        let params = self.params()?.to_vec();
        for p in &params {
            let mut updated = HashMap::new();
            for mut t in p.values()? {
                // A parameter without a gradient this step (not used by the
                // graph) is left as it is, as torch's AdamW does.
                let Some(g) = self.accumulated.get(&t.name) else {
                    continue;
                };
                let mo = self
                    .moments
                    .entry(t.name.clone())
                    .or_insert_with(|| Moments {
                        m: vec![0.0; g.len()],
                        v: vec![0.0; g.len()],
                    });
                #[allow(clippy::needless_range_loop)] // four arrays in step, as the formula reads
                for i in 0..t.values.len() {
                    let gi = g[i] * coef;
                    let w = t.values[i] * decay;
                    mo.m[i] = b1 * mo.m[i] + (1.0 - b1) * gi;
                    mo.v[i] = b2 * mo.v[i] + (1.0 - b2) * gi * gi;
                    let denom = mo.v[i].sqrt() / bc2_sqrt + eps;
                    t.values[i] = w - step_size * mo.m[i] / denom;
                }
                updated.insert(t.name, t.values);
            }
            p.set(&updated)?;
        }
        self.accumulated.clear();
        Ok(StepStats {
            lr,
            grad_norm: norm,
        })
    }

    fn save(
        &mut self,
        dir: &Path,
        meta: &CheckpointMeta,
        log: &[LossRow],
        validation: &[ValidationRow],
    ) -> Result<(), NodeError> {
        let values = self.all_values()?;
        let mut metadata = HashMap::new();
        metadata.insert("format".to_string(), FORMAT.to_string());
        metadata.insert("step".to_string(), meta.step.to_string());
        metadata.insert("graph".to_string(), meta.graph.clone());
        metadata.insert("adam_steps".to_string(), self.adam_steps.to_string());
        // Parameters only: what inference graphs load.
        let model: Vec<(String, Vec<usize>, &[f32])> = values
            .iter()
            .map(|t| (t.name.clone(), t.shape.clone(), t.values.as_slice()))
            .collect();
        let model_bytes = serialize(&model, &metadata)?;
        let mut full = model.clone();
        for t in &values {
            if let Some(mo) = self.moments.get(&t.name) {
                full.push((
                    format!("optimizer.exp_avg.{}", t.name),
                    t.shape.clone(),
                    &mo.m,
                ));
                full.push((
                    format!("optimizer.exp_avg_sq.{}", t.name),
                    t.shape.clone(),
                    &mo.v,
                ));
            }
        }
        let full_bytes = serialize(&full, &metadata)?;
        // The model first: a run killed between the two writes then holds
        // a model newer than its checkpoint, which --resume recomputes and
        // rewrites. The other order left a checkpoint at the last step with
        // the previous step's model, and a resume had no step left to run
        // (found by tests/crash.rs, killed at 80 % of a run).
        write(&dir.join(MODEL), &model_bytes)?;
        write(&dir.join(CHECKPOINT), &full_bytes)?;
        let png = dir.join(CURVE);
        let curve = crate::train::curve::render(log, validation, &meta.graph);
        let mut bytes = Vec::new();
        curve
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .map_err(|e| NodeError::file(&png, format!("cannot encode the loss curve: {e}")))?;
        write(&png, &bytes)
    }

    fn has_checkpoint(&self, dir: &Path) -> bool {
        dir.join(CHECKPOINT).is_file()
    }

    fn load(&mut self, dir: &Path) -> Result<CheckpointMeta, NodeError> {
        let path = dir.join(CHECKPOINT);
        let bytes = std::fs::read(&path).map_err(|e| NodeError::io(&path, e))?;
        let (_, header) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| NodeError::file(&path, format!("not a safetensors file: {e}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if meta.get("format").map(String::as_str) != Some(FORMAT) {
            return Err(NodeError::file(
                &path,
                format!("not an mvsflow training checkpoint (expected format `{FORMAT}`)"),
            ));
        }
        let number = |key: &str| -> Result<u64, NodeError> {
            meta.get(key)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| NodeError::file(&path, format!("checkpoint metadata lacks `{key}`")))
        };
        let step = number("step")? as usize;
        let adam_steps = number("adam_steps")?;
        let graph = meta.get("graph").cloned().unwrap_or_default();
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| NodeError::file(&path, format!("cannot read checkpoint: {e}")))?;
        let read = |name: &str, shape: &[usize]| -> Result<Vec<f32>, String> {
            let t = st.tensor(name).map_err(|_| format!("missing `{name}`"))?;
            if t.shape() != shape || t.dtype() != Dtype::F32 {
                return Err(format!(
                    "`{name}`: checkpoint {:?} {:?}, graph expects F32 {shape:?}",
                    t.dtype(),
                    t.shape()
                ));
            }
            Ok(t.data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        };
        let current = self.all_values()?;
        let mut problems = Vec::new();
        let mut values = HashMap::new();
        let mut moments = HashMap::new();
        let expected: std::collections::HashSet<&str> =
            current.iter().map(|t| t.name.as_str()).collect();
        for t in &current {
            match read(&t.name, &t.shape) {
                Ok(v) => {
                    values.insert(t.name.clone(), v);
                }
                Err(e) => problems.push(e),
            }
            let m = read(&format!("optimizer.exp_avg.{}", t.name), &t.shape);
            let v = read(&format!("optimizer.exp_avg_sq.{}", t.name), &t.shape);
            if let (Ok(m), Ok(v)) = (m, v) {
                moments.insert(t.name.clone(), Moments { m, v });
            }
        }
        for name in st.names() {
            if !name.starts_with("optimizer.") && !expected.contains(name) {
                problems.push(format!(
                    "unexpected `{name}` (not a parameter of this graph)"
                ));
            }
        }
        if !problems.is_empty() {
            problems.sort();
            return Err(NodeError::file(
                &path,
                format!(
                    "the checkpoint does not fit this graph (was it written by another graph?):\n  {}",
                    problems.join("\n  ")
                ),
            ));
        }
        for p in self.params()?.to_vec() {
            p.set(&values)?;
        }
        self.moments = moments;
        self.adam_steps = adam_steps;
        self.accumulated.clear();
        Ok(CheckpointMeta { step, graph })
    }
}

fn serialize(
    tensors: &[(String, Vec<usize>, &[f32])],
    metadata: &HashMap<String, String>,
) -> Result<Vec<u8>, NodeError> {
    let raw: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, s, v)| {
            (
                n.clone(),
                s.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views = raw
        .iter()
        .map(|(n, s, b)| {
            TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| NodeError::msg(format!("tensor `{n}`: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, Some(metadata.clone()))
        .map_err(|e| NodeError::msg(format!("cannot serialise the checkpoint: {e}")))
}

fn write(path: &PathBuf, bytes: &[u8]) -> Result<(), NodeError> {
    mvsflow_core::output::write_atomic(path, |w| w.write_all(bytes))
        .map_err(|e| NodeError::io(path, e))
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
}
