//! `net.gru_iterator`: the update iterations of one cascade stage
//! (cer-mvs-reference.md "Lookup" and "Update operator"): lookup at the
//! current disparity, shared correlation encoder and ConvGRU, the stage's
//! disparity head, disparity detached before every iteration.

use std::str::FromStr;

use burn::tensor::Tensor;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::net::correlation::Aggregation;
use crate::net::device::{host_values, node_device};
use crate::net::epipolar_volume::AGGREGATIONS;
use crate::net::forward::iterate_stage;
use crate::net::update::UpdateBlock;
use crate::net::values::{CONTEXT, COST_VOLUME, Context, CostVolume, GRU_STATE, GruState};
use crate::scene::{DEPTH_MAP, DepthMap};
use crate::train::params::{Shared, node_module};

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        let d = NodeDescriptor::new(
            "net.gru_iterator",
            NodeKind::Map,
            "GRU update iterations of one cascade stage",
        )
        .input(PortSpec::new(
            "volume",
            COST_VOLUME,
            "The stage's correlation pyramid",
        ))
        .input(PortSpec::new(
            "context",
            CONTEXT,
            "Context of the reference view",
        ))
        .input(
            PortSpec::new(
                "state",
                GRU_STATE,
                "Previous stage's state; absent for stage 1 (disparity 0, state from the context)",
            )
            .optional(),
        )
        .output(PortSpec::new(
            "state",
            GRU_STATE,
            "Hidden state, disparity and every iteration's prediction",
        ))
        .output(PortSpec::new(
            "depth",
            DEPTH_MAP,
            "Depth at 1/4 resolution in scene units (1 / (disparity · s); 0 where disparity <= 0)",
        ))
        .param(ParamSpec::int("iterations", 8, "GRU iterations of this stage").range(1.0, 256.0))
        .param(
            ParamSpec::int(
                "head",
                0,
                "Disparity head: 0 = `delta0` (stage 1), 1 = `delta1` (later stages)",
            )
            .range(0.0, 1.0),
        )
        .param(ParamSpec::str_list(
            "aggregation",
            Some(&AGGREGATIONS),
            &["mean"],
            "The volume's `aggregation` list (sizes the update block: 33 channels each)",
        ))
        .with_weights();
        if cfg!(feature = "gpu") {
            d.with_gpu()
        } else {
            d
        }
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let device = node_device(ctx);
        let aggregation = params
            .str_list("aggregation")?
            .iter()
            .map(|a| Aggregation::from_str(a).map_err(|e| NodeError::msg(e.to_string())))
            .collect::<Result<Vec<_>, _>>()?;
        let aggregations = aggregation.len();
        let update = node_module(ctx, &device, "update block", |d| {
            UpdateBlock::new(d, aggregations)
        })?;
        Ok(NodeImpl::Map(Box::new(GruIterator {
            update,
            iterations: params.usize("iterations")?,
            head: params.usize("head")?,
            aggregation,
        })))
    }
}

struct GruIterator {
    update: Shared<UpdateBlock>,
    iterations: usize,
    head: usize,
    aggregation: Vec<Aggregation>,
}

impl MapNode for GruIterator {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let volume = inputs.get::<CostVolume>("volume")?;
        let context = inputs.get::<Context>("context")?;
        if volume.aggregations != self.aggregation {
            return Err(NodeError::msg(format!(
                "the volume aggregates {:?} but this node's `aggregation` is {:?}: give both nodes the same list",
                volume.aggregations, self.aggregation
            )));
        }
        let (net, disparity, mut predictions, scale) = if inputs.has("state") {
            let s = inputs.get::<GruState>("state")?;
            (
                s.net.clone(),
                s.disparity.clone(),
                s.predictions.clone(),
                s.scale,
            )
        } else {
            let [b, _, h, w] = context.net.dims();
            let zeros = Tensor::<4>::zeros([b, 1, h, w], &context.net.device());
            (context.net.clone(), zeros, vec![], f64::NAN)
        };
        let (net, disparity) = iterate_stage(
            &self.update.get(),
            &volume.pyramid,
            &volume.aggregations,
            net,
            &context.inp,
            disparity,
            self.head,
            self.iterations,
            |_, _, d| predictions.push(d.clone()),
        )
        .map_err(|e| NodeError::msg(e.to_string()))?;
        // Stage 1 has no state yet: the scale comes with the volume.
        let scale = if scale.is_nan() { volume.scale } else { scale };
        let [_, _, h, w] = disparity.dims();
        let depth: Vec<f32> = host_values(disparity.clone())?
            .into_iter()
            .map(|d| {
                let d = d as f64 * scale;
                if d > 0.0 { (1.0 / d) as f32 } else { 0.0 }
            })
            .collect();
        Ok(Outputs::new()
            .with(
                "state",
                GruState {
                    net,
                    disparity,
                    predictions,
                    scale,
                },
            )
            .with(
                "depth",
                DepthMap {
                    width: w as u32,
                    height: h as u32,
                    data: depth,
                },
            ))
    }
}
