//! `net.gru_iterator`: the update iterations of one cascade stage
//! (docs/reproduction.md): lookup at the
//! current disparity, shared correlation encoder and ConvGRU, the stage's
//! disparity head, disparity detached before every iteration.

use burn::tensor::Tensor;
use mvsflow_core::param::ParamField;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, Problem, RunCtx, ValidateCtx,
};

use crate::net::correlation::Aggregation;
use crate::net::epipolar_volume::EpipolarVolumeParams;
use crate::net::forward::iterate_stage;
use crate::net::update::UpdateBlock;
use crate::net::values::{Context, CostVolume, GruState};
use crate::scene::DepthMap;
use crate::tensor::device::{host_values, node_device};
use crate::train::params::{Shared, node_module};

const VOLUME: Port<CostVolume> = Port::new("volume", "The stage's correlation pyramid");
const CONTEXT: Port<Context> = Port::new("context", "Context of the reference view");
const IN_STATE: Port<GruState> = Port::new(
    "state",
    "Previous stage's state; absent for stage 1 (disparity 0, state from the context)",
)
.optional();
const OUT_STATE: Port<GruState> = Port::new(
    "state",
    "Hidden state, disparity and every iteration's prediction",
);
const DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "Depth at 1/4 resolution in scene units (1 / (disparity · s); 0 where disparity <= 0)",
);

mvsflow_core::node_params! {
    /// Parameters of `net.gru_iterator`.
    pub struct GruIteratorParams {
        /// GRU iterations of this stage
        pub iterations: usize = 8, in [1, 256];
        /// Disparity head: 0 = `delta0` (stage 1), 1 = `delta1` (later stages)
        pub head: usize = 0, in [0, 1];
        /// The volume's `aggregation` list (sizes the update block: 33 channels each)
        pub aggregation: Vec<Aggregation> = vec![Aggregation::Mean];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        let d = NodeDescriptor::new(
            "net.gru_iterator",
            NodeKind::Map,
            "GRU update iterations of one cascade stage",
        )
        .input(VOLUME.spec())
        .input(CONTEXT.spec())
        .input(IN_STATE.spec())
        .output(OUT_STATE.spec())
        .output(DEPTH.spec())
        .params(GruIteratorParams::specs())
        .with_weights();
        if cfg!(feature = "gpu") {
            d.with_gpu()
        } else {
            d
        }
    }

    /// The update block is sized by the volume's aggregations, so the list
    /// must be the one of the `net.epipolar_volume` that builds the volume.
    fn validate(&self, params: &Params, ctx: &ValidateCtx) -> Vec<Problem> {
        let Some(up) = ctx.upstream(VOLUME.name()) else {
            return vec![];
        };
        let (Ok(mine), Ok(theirs)) = (
            GruIteratorParams::from_params(params),
            EpipolarVolumeParams::from_params(up.params),
        ) else {
            return vec![];
        };
        if up.type_name != "net.epipolar_volume" || mine.aggregation == theirs.aggregation {
            return vec![];
        }
        vec![
            Problem::param(
                "aggregation",
                format!(
                    "{} differs from the `aggregation` of `{}`, which builds the volume ({})",
                    mine.aggregation.to_param(),
                    up.node_id,
                    theirs.aggregation.to_param()
                ),
            )
            .help("give both nodes the same list"),
        ]
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let device = node_device(ctx);
        let GruIteratorParams {
            iterations,
            head,
            aggregation,
        } = GruIteratorParams::from_params(params)?;
        let aggregations = aggregation.len();
        let update = node_module(ctx, &device, "update block", |d| {
            UpdateBlock::new(d, aggregations)
        })?;
        Ok(NodeImpl::Map(Box::new(GruIterator {
            update,
            iterations,
            head,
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
        let volume = inputs.get(VOLUME)?;
        let context = inputs.get(CONTEXT)?;
        if volume.aggregations != self.aggregation {
            return Err(NodeError::msg(format!(
                "the volume aggregates {:?} but this node's `aggregation` is {:?}: give both nodes the same list",
                volume.aggregations, self.aggregation
            )));
        }
        let (net, disparity, mut predictions, scale) = if inputs.has(IN_STATE.name()) {
            let s = inputs.get(IN_STATE)?;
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
                OUT_STATE,
                GruState {
                    net,
                    disparity,
                    predictions,
                    scale,
                },
            )
            .with(
                DEPTH,
                DepthMap {
                    width: w as u32,
                    height: h as u32,
                    data: depth,
                },
            ))
    }
}
