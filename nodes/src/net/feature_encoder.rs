//! `net.feature_encoder`: RAFT BasicEncoder features of every view of an
//! item at 1/4 resolution (cer-mvs-reference.md "Feature and context
//! encoders", `fnet`: instance norm, 64 channels).

use burn::tensor::{Device, Tensor};
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::net::device::node_device;
use crate::net::encoder::{BasicEncoder, FEATURE_DIM, Norm};
use crate::net::inputs;
use crate::net::values::{FEATURES, Features};
use crate::scene::{VIEW_SET, ViewSet};
use crate::train::params::{Shared, node_module};

pub const NORMS: [&str; 2] = ["instance", "none"];

pub fn parse_norm(s: &str) -> Result<Norm, NodeError> {
    match s {
        "instance" => Ok(Norm::Instance),
        "none" => Ok(Norm::None),
        other => Err(NodeError::msg(format!("unknown norm `{other}`"))),
    }
}

/// An encoder from the node's `weights` (trainable when the node is built
/// for training), or randomly initialised (logged).
pub fn encoder(
    ctx: &BuildCtx,
    device: &Device,
    output_dim: usize,
) -> Result<Shared<BasicEncoder>, NodeError> {
    node_module(ctx, device, "encoder", |d| BasicEncoder::new(d, output_dim))
}

/// What both encoder nodes share: a BasicEncoder from the node's weights,
/// its normalisation and the input rescale.
pub struct EncoderNode {
    pub encoder: Shared<BasicEncoder>,
    pub norm: Norm,
    pub rescale: f64,
    pub device: Device,
}

impl EncoderNode {
    /// The descriptor of an encoder node: `views` in, `output` out, the
    /// `rescale` and `norm` parameters, weights, GPU when built with it.
    pub fn descriptor(
        name: &str,
        summary: &str,
        views_doc: &str,
        output: PortSpec,
        default_norm: &str,
        norm_doc: &str,
    ) -> NodeDescriptor {
        let d = NodeDescriptor::new(name, NodeKind::Map, summary)
            .input(PortSpec::new("views", VIEW_SET, views_doc))
            .output(output)
            .param(
                ParamSpec::float(
                    "rescale",
                    1.0,
                    "Resize the images by this factor first (multi-resolution inference: 1 and 2)",
                )
                .range(0.125, 8.0),
            )
            .param(ParamSpec::choice("norm", &NORMS, default_norm, norm_doc))
            .with_weights();
        if cfg!(feature = "gpu") {
            d.with_gpu()
        } else {
            d
        }
    }

    pub fn build(params: &Params, ctx: &BuildCtx, output_dim: usize) -> Result<Self, NodeError> {
        let device = node_device(ctx);
        Ok(EncoderNode {
            encoder: encoder(ctx, &device, output_dim)?,
            norm: parse_norm(params.str("norm")?)?,
            rescale: params.float("rescale")?,
            device,
        })
    }

    /// The encoder's output for `views` (all of them, view 0 first).
    pub fn encode(&self, views: &ViewSet) -> Result<(Tensor<4>, inputs::NetInput), NodeError> {
        let input = inputs::prepare(views, self.rescale, &self.device)?;
        Ok((
            self.encoder.get().forward(input.images.clone(), self.norm),
            input,
        ))
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        EncoderNode::descriptor(
            "net.feature_encoder",
            "Feature maps of every view at 1/4 resolution (RAFT BasicEncoder `fnet`)",
            "Reference view and neighbours",
            PortSpec::new(
                "features",
                FEATURES,
                "(1, V, 64, H/4, W/4) features and the cameras of the feature maps",
            ),
            "instance",
            "Normalisation after each convolution (published fnet: instance)",
        )
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Map(Box::new(FeatureEncoder(EncoderNode::build(
            params,
            ctx,
            FEATURE_DIM,
        )?))))
    }
}

struct FeatureEncoder(EncoderNode);

impl MapNode for FeatureEncoder {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let views = inputs.get::<ViewSet>("views")?;
        let (maps, input) = self.0.encode(views)?;
        let [v, c, h, w] = maps.dims();
        let features = Features::new(maps.reshape([1, v, c, h, w]), &input, &self.0.device);
        Ok(Outputs::new().with("features", features))
    }
}
