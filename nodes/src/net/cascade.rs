//! `net.cascade`: plans the disparity hypotheses of a cascade stage
//! (cer-mvs-reference.md "Epipolar cost volume"). Without a previous state
//! it is stage 1: the origin is shifted so the hypotheses are exactly
//! k·increment (reference cascade stage 1); with one, the hypotheses centre
//! on the previous stage's disparity, detached.

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::net::correlation::Hypotheses;
use crate::net::values::{FEATURES, Features, GRU_STATE, GruState, HYPOTHESES, StagePlan};

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "net.cascade",
            NodeKind::Map,
            "Disparity hypotheses of one cascade stage",
        )
        .input(PortSpec::new(
            "features",
            FEATURES,
            "Feature maps (their size and device)",
        ))
        .input(
            PortSpec::new(
                "state",
                GRU_STATE,
                "Previous stage's GRU state; absent for stage 1",
            )
            .optional(),
        )
        .output(PortSpec::new(
            "hypotheses",
            HYPOTHESES,
            "Origin, count and increment of the hypotheses",
        ))
        .param(
            ParamSpec::int(
                "hypothesis_count",
                64,
                "Hypotheses D (stage 1: 64; later: (2R+1)·2^(L-1) = 44)",
            )
            .range(2.0, 4096.0),
        )
        .param(
            ParamSpec::float(
                "increment",
                0.0025 / 64.0,
                "Disparity step between hypotheses (stage 1: 0.0025/64; stage 2: 0.0025/320)",
            )
            .range(1e-12, 1.0),
        )
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Map(Box::new(Cascade {
            count: params.usize("hypothesis_count")?,
            increment: params.float("increment")?,
        })))
    }
}

struct Cascade {
    count: usize,
    increment: f64,
}

impl MapNode for Cascade {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let features = inputs.get::<Features>("features")?;
        let hypotheses = if inputs.has("state") {
            let state = inputs.get::<GruState>("state")?;
            Hypotheses::around(state.disparity.clone(), self.count, self.increment)
        } else {
            let [b, _, _, h, w] = features.maps.dims();
            Hypotheses::first_stage(&features.maps.device(), b, h, w, self.count, self.increment)
        };
        Ok(Outputs::new().with("hypotheses", StagePlan { hypotheses }))
    }
}
