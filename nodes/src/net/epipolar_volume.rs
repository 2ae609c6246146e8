//! `net.epipolar_volume`: the correlation pyramid of one stage from the
//! reference and neighbour features, their cameras and the planned
//! hypotheses (docs/reproduction.md), with the
//! neighbour aggregations the lookup will use (paper ablation: mean, max,
//! std, stacked as extra 33-channel blocks).

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::net::correlation::{Aggregation, CorrelationPyramid, Neighbours, pair_projections};
use crate::net::values::{CostVolume, Features, StagePlan};

const FEATURES: Port<Features> = Port::new("features", "Feature maps and cameras of every view");
const HYPOTHESES: Port<StagePlan> = Port::new("hypotheses", "The stage's hypotheses (net.cascade)");
const VOLUME: Port<CostVolume> = Port::new(
    "volume",
    "Pyramid levels (1, N, D_l, H/4, W/4), N = 1 when the mean of the neighbours is all the lookup needs, and the aggregations",
);

mvsflow_core::node_params! {
    /// Parameters of `net.epipolar_volume`.
    pub struct EpipolarVolumeParams {
        /// Pyramid levels L (average-pooled by 2 along the hypotheses)
        pub pyramid_levels: usize = 3, in [1, 8];
        /// Lookup radius R: 2R+1 samples per level
        pub lookup_radius: usize = 5, in [0, 32];
        /// How lookups combine over neighbours; each adds L·(2R+1) channels
        pub aggregation: Vec<Aggregation> = vec![Aggregation::Mean];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "net.epipolar_volume",
            NodeKind::Map,
            "Correlation pyramid of one cascade stage over all neighbours",
        )
        .input(FEATURES.spec())
        .input(HYPOTHESES.spec())
        .output(VOLUME.spec())
        .params(EpipolarVolumeParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = EpipolarVolumeParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(EpipolarVolume {
            levels: p.pyramid_levels,
            radius: p.lookup_radius,
            aggregations: p.aggregation,
        })))
    }
}

struct EpipolarVolume {
    levels: usize,
    radius: usize,
    aggregations: Vec<Aggregation>,
}

impl MapNode for EpipolarVolume {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let features = inputs.get(FEATURES)?;
        let plan = inputs.get(HYPOTHESES)?;
        if features.maps.len() < 2 {
            return Err(NodeError::msg(
                "the view set has no neighbour view: a cost volume needs at least one",
            ));
        }
        let err = |e: crate::net::correlation::CorrelationError| NodeError::from_source(e);
        let projections = pair_projections(
            features.cam_from_world.clone(),
            features.pixel_from_cam.clone(),
        )
        .map_err(err)?;
        let pyramid = CorrelationPyramid::build(
            &features.maps,
            &projections,
            plan.hypotheses.clone(),
            self.levels,
            self.radius,
            Neighbours::for_aggregations(&self.aggregations),
        )
        .map_err(err)?;
        Ok(Outputs::new().with(
            VOLUME,
            CostVolume {
                pyramid,
                aggregations: self.aggregations.clone(),
                scale: features.scale,
            },
        ))
    }
}
