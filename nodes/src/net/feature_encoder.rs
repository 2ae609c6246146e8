//! `net.feature_encoder`: RAFT BasicEncoder features of every view of an
//! item at 1/4 resolution (cer-mvs-reference.md "Feature and context
//! encoders", `fnet`: instance norm, 64 channels).

use std::sync::Arc;

use burn::tensor::Device;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::net::device::burn_device;
use crate::net::encoder::{BasicEncoder, FEATURE_DIM, Norm};
use crate::net::inputs;
use crate::net::values::{FEATURES, Features};
use crate::net::weights::shared_weights;
use crate::scene::{VIEW_SET, ViewSet};

pub const NORMS: [&str; 2] = ["instance", "none"];

pub fn parse_norm(s: &str) -> Result<Norm, NodeError> {
    match s {
        "instance" => Ok(Norm::Instance),
        "none" => Ok(Norm::None),
        other => Err(NodeError::msg(format!("unknown norm `{other}`"))),
    }
}

/// An encoder from the node's `weights`, or randomly initialised (logged).
pub fn encoder(
    ctx: &BuildCtx,
    device: &Device,
    output_dim: usize,
) -> Result<Arc<BasicEncoder>, NodeError> {
    match ctx.weights.filter(|w| !w.path.as_os_str().is_empty()) {
        Some(w) => shared_weights(&w.path, &w.prefix, device, |d| {
            BasicEncoder::new(d, output_dim)
        }),
        None => {
            tracing::warn!(
                node = ctx.node_id,
                "no checkpoint: the encoder is randomly initialised"
            );
            Ok(Arc::new(BasicEncoder::new(device, output_dim)))
        }
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        let d = NodeDescriptor::new(
            "net.feature_encoder",
            NodeKind::Map,
            "Feature maps of every view at 1/4 resolution (RAFT BasicEncoder `fnet`)",
        )
        .input(PortSpec::new(
            "views",
            VIEW_SET,
            "Reference view and neighbours",
        ))
        .output(PortSpec::new(
            "features",
            FEATURES,
            "(1, V, 64, H/4, W/4) features and the cameras of the feature maps",
        ))
        .param(
            ParamSpec::float(
                "rescale",
                1.0,
                "Resize the images by this factor first (multi-resolution inference: 1 and 2)",
            )
            .range(0.125, 8.0),
        )
        .param(ParamSpec::choice(
            "norm",
            &NORMS,
            "instance",
            "Normalisation after each convolution (published fnet: instance)",
        ))
        .with_weights();
        if cfg!(feature = "gpu") {
            d.with_gpu()
        } else {
            d
        }
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let device = burn_device(ctx.placement);
        Ok(NodeImpl::Map(Box::new(FeatureEncoder {
            encoder: encoder(ctx, &device, FEATURE_DIM)?,
            norm: parse_norm(params.str("norm")?)?,
            rescale: params.float("rescale")?,
            device,
        })))
    }
}

struct FeatureEncoder {
    encoder: Arc<BasicEncoder>,
    norm: Norm,
    rescale: f64,
    device: Device,
}

impl MapNode for FeatureEncoder {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let views = inputs.get::<ViewSet>("views")?;
        let input = inputs::prepare(views, self.rescale, &self.device)?;
        let maps = self.encoder.forward(input.images.clone(), self.norm);
        let [v, c, h, w] = maps.dims();
        let features = Features::new(maps.reshape([1, v, c, h, w]), &input, &self.device);
        Ok(Outputs::new().with("features", features))
    }
}
