//! `net.cascade`: plans the disparity hypotheses of a cascade stage
//! (docs/reproduction.md). Without a previous state
//! it is stage 1: the origin is shifted so the hypotheses are exactly
//! k·increment (reference cascade stage 1); with one, the hypotheses centre
//! on the previous stage's disparity, detached.

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::net::correlation::Hypotheses;
use crate::net::values::{Features, GruState, StagePlan};

const FEATURES: Port<Features> = Port::new("features", "Feature maps (their size and device)");
const STATE: Port<GruState> =
    Port::new("state", "Previous stage's GRU state; absent for stage 1").optional();
const HYPOTHESES: Port<StagePlan> = Port::new(
    "hypotheses",
    "Origin, count and increment of the hypotheses",
);

mvsflow_core::node_params! {
    /// Parameters of `net.cascade`.
    pub struct CascadeParams {
        /// Hypotheses D (stage 1: 64; later: (2R+1)·2^(L-1) = 44)
        pub hypothesis_count: usize = 64, in [2.0, 4096.0];
        /// Disparity step between hypotheses (stage 1: 0.0025/64; stage 2: 0.0025/320)
        pub increment: f64 = crate::net::correlation::FIRST_STAGE_INCREMENT, in [1e-12, 1.0];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "net.cascade",
            NodeKind::Map,
            "Disparity hypotheses of one cascade stage",
        )
        .input(FEATURES.spec())
        .input(STATE.spec())
        .output(HYPOTHESES.spec())
        .params(CascadeParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = CascadeParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(Cascade {
            count: p.hypothesis_count,
            increment: p.increment,
        })))
    }
}

struct Cascade {
    count: usize,
    increment: f64,
}

impl MapNode for Cascade {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let features = inputs.get(FEATURES)?;
        let hypotheses = if inputs.has(STATE.name()) {
            let state = inputs.get(STATE)?;
            Hypotheses::around(state.disparity.clone(), self.count, self.increment)
        } else {
            let reference = features
                .maps
                .first()
                .ok_or_else(|| NodeError::msg("the feature maps hold no view"))?;
            let [b, _, h, w] = reference.dims();
            Hypotheses::first_stage(&reference.device(), b, h, w, self.count, self.increment)
        };
        Ok(Outputs::new().with(HYPOTHESES, StagePlan { hypotheses }))
    }
}
