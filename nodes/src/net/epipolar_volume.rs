//! `net.epipolar_volume`: the correlation pyramid of one stage from the
//! reference and neighbour features, their cameras and the planned
//! hypotheses (cer-mvs-reference.md "Epipolar cost volume"), with the
//! neighbour aggregations the lookup will use (paper ablation: mean, max,
//! std, stacked as extra 33-channel blocks).

use std::str::FromStr;

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::net::correlation::{Aggregation, CorrelationPyramid, Neighbours, pair_projections};
use crate::net::values::{COST_VOLUME, CostVolume, FEATURES, Features, HYPOTHESES, StagePlan};

pub const AGGREGATIONS: [&str; 3] = ["mean", "max", "std"];

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "net.epipolar_volume",
            NodeKind::Map,
            "Correlation pyramid of one cascade stage over all neighbours",
        )
        .input(PortSpec::new(
            "features",
            FEATURES,
            "Feature maps and cameras of every view",
        ))
        .input(PortSpec::new(
            "hypotheses",
            HYPOTHESES,
            "The stage's hypotheses (net.cascade)",
        ))
        .output(PortSpec::new(
            "volume",
            COST_VOLUME,
            "Pyramid levels (1, N, D_l, H/4, W/4), N = 1 when the mean of the neighbours is all the lookup needs, and the aggregations",
        ))
        .param(
            ParamSpec::int(
                "pyramid_levels",
                3,
                "Pyramid levels L (average-pooled by 2 along the hypotheses)",
            )
            .range(1.0, 8.0),
        )
        .param(
            ParamSpec::int(
                "lookup_radius",
                5,
                "Lookup radius R: 2R+1 samples per level",
            )
            .range(0.0, 32.0),
        )
        .param(ParamSpec::str_list(
            "aggregation",
            Some(&AGGREGATIONS),
            &["mean"],
            "How lookups combine over neighbours; each adds L·(2R+1) channels",
        ))
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let aggregations = params
            .str_list("aggregation")?
            .iter()
            .map(|a| Aggregation::from_str(a).map_err(|e| NodeError::msg(e.to_string())))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(NodeImpl::Map(Box::new(EpipolarVolume {
            levels: params.usize("pyramid_levels")?,
            radius: params.usize("lookup_radius")?,
            aggregations,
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
        let features = inputs.get::<Features>("features")?;
        let plan = inputs.get::<StagePlan>("hypotheses")?;
        if features.maps.dims()[1] < 2 {
            return Err(NodeError::msg(
                "the view set has no neighbour view: a cost volume needs at least one",
            ));
        }
        let err = |e: crate::net::correlation::CorrelationError| NodeError::msg(e.to_string());
        let projections = pair_projections(
            features.cam_from_world.clone(),
            features.pixel_from_cam.clone(),
        )
        .map_err(err)?;
        let pyramid = CorrelationPyramid::build(
            features.maps.clone(),
            &projections,
            plan.hypotheses.clone(),
            self.levels,
            self.radius,
            Neighbours::for_aggregations(&self.aggregations),
        )
        .map_err(err)?;
        Ok(Outputs::new().with(
            "volume",
            CostVolume {
                pyramid,
                aggregations: self.aggregations.clone(),
                scale: features.scale,
            },
        ))
    }
}
