//! `train.loss`: the CER-MVS sequence loss of one sample (docs/reproduction.md
//! "Training loss"): every GRU prediction of the state against the
//! ground-truth depth, with the paper's four supervision variants.

use burn::tensor::{Tensor, TensorData};
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::net::values::GruState;
use crate::scene::DepthMap;
use crate::train::loss::{LossConfig, LossVariant, sequence_loss};
use crate::train::trainer::LossValue;

const STATE: Port<GruState> = Port::new("state", "The last GRU stage's state (all predictions)");
const GT: Port<DepthMap> = Port::new(
    "gt",
    "Ground-truth depth of the reference view at its image resolution (0 = unknown)",
);
const LOSS: Port<LossValue> = Port::new(
    "loss",
    "The sample's loss (back-propagated by `mvsflow train`)",
);

mvsflow_core::node_params! {
    /// Parameters of `train.loss`.
    pub struct LossParams {
        /// Blend of disparity and truncated-depth error: dynamic (depth weight step/steps, the paper's), disparity (0), depth (1), average (0.5)
        pub variant: LossVariant = LossVariant::Dynamic;
        /// Iteration i of n has weight gamma^(n-1-i)
        pub gamma: f64 = LossConfig::default().gamma, in [0.0, 1.0];
        /// Depth errors are truncated at this (scaled scene units)
        pub truncation: f64 = LossConfig::default().depth_threshold, in [1e-9, 1e12];
        /// Weight of the error over all pixels, added to the error over valid ones
        pub unmasked_weight: f64 = LossConfig::default().unmasked_weight, in [0.0, 1e3];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "train.loss",
            NodeKind::Map,
            "CER-MVS sequence loss of every GRU prediction against the GT depth",
        )
        .input(STATE.spec())
        .input(GT.spec())
        .output(LOSS.spec())
        .params(LossParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = LossParams::from_params(params)?;
        let variant = p.variant;
        let config = LossConfig {
            gamma: p.gamma,
            depth_threshold: p.truncation,
            unmasked_weight: p.unmasked_weight,
            ..LossConfig::default()
        };
        Ok(NodeImpl::Map(Box::new(LossNode { variant, config })))
    }
}

struct LossNode {
    variant: LossVariant,
    config: LossConfig,
}

/// GT disparity in the network's units, `1 / (depth · s)`, 0 where the
/// depth is 0; NaN, infinite or negative depths are errors.
pub fn gt_disparity(gt: &DepthMap, scale: f64) -> Result<Vec<f32>, NodeError> {
    let bad = gt
        .data
        .iter()
        .filter(|d| !d.is_finite() || **d < 0.0)
        .count();
    if bad > 0 {
        return Err(NodeError::msg(format!(
            "the ground-truth depth ({}x{}) has {bad} NaN, infinite or negative pixel(s); \
             mark unknown depth with 0",
            gt.width, gt.height
        )));
    }
    if !gt.data.iter().any(|d| *d > 0.0) {
        return Err(NodeError::msg(format!(
            "the ground-truth depth ({}x{}) has no valid pixel (all 0): nothing to supervise",
            gt.width, gt.height
        )));
    }
    Ok(gt
        .data
        .iter()
        .map(|&d| {
            if d > 0.0 {
                (1.0 / (d as f64 * scale)) as f32
            } else {
                0.0
            }
        })
        .collect())
}

impl MapNode for LossNode {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let state = inputs.get(STATE)?;
        let gt = inputs.get(GT)?;
        if state.predictions.is_empty() {
            return Err(NodeError::msg("the GRU state holds no prediction"));
        }
        if !(state.scale.is_finite() && state.scale > 0.0) {
            return Err(NodeError::msg(format!(
                "the GRU state has scene scale {}; expected > 0",
                state.scale
            )));
        }
        let [_, _, h, w] = state.predictions[0].dims();
        let (gw, gh) = (gt.width as usize, gt.height as usize);
        // The predictions are at 1/4 of the network input; the GT must show
        // the same field of view at an integer multiple of that.
        if gw < w || gh < h || gw * h != gh * w {
            return Err(NodeError::msg(format!(
                "ground-truth depth is {gw}x{gh} but the predictions are {w}x{h}: \
                 give the GT of the network's input images"
            )));
        }
        let disp = gt_disparity(gt, state.scale)?;
        let device = state.predictions[0].device();
        let disp_gt = Tensor::<4>::from_data(TensorData::new(disp, [1, 1, gh, gw]), &device);
        let w_depth = match ctx.train {
            Some(p) => self.variant.depth_weight(p.step, p.total),
            // Outside training the dynamic variant is at its end (w = 1).
            None => self.variant.depth_weight(1, 1),
        };
        let loss = sequence_loss(&state.predictions, disp_gt, w_depth, &self.config);
        Ok(Outputs::new().with(LOSS, LossValue { tensor: loss }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gt_disparity_rejects_bad_depth() {
        let mut gt = DepthMap::new(4, 4);
        let err = gt_disparity(&gt, 1.0).unwrap_err().to_string();
        assert!(err.contains("no valid pixel"), "{err}");
        gt.data[3] = f32::NAN;
        gt.data[4] = 2.0;
        let err = gt_disparity(&gt, 1.0).unwrap_err().to_string();
        assert!(err.contains("1 NaN, infinite or negative"), "{err}");
        gt.data[3] = 0.0;
        let d = gt_disparity(&gt, 100.0).expect("valid");
        assert_eq!(d[4], 0.005);
        assert_eq!(d[0], 0.0);
    }
}
