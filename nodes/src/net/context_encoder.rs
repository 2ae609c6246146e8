//! `net.context_encoder`: the context of the reference view (RAFT
//! BasicEncoder `cnet`, no normalisation, 128 channels split into the
//! initial GRU state `tanh` and the context input `relu`).

use std::sync::Arc;

use burn::tensor::Device;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PortSpec, RunCtx,
};

use crate::net::device::burn_device;
use crate::net::encoder::{BasicEncoder, CONTEXT_DIM, Norm, split_context};
use crate::net::feature_encoder::{NORMS, encoder, parse_norm};
use crate::net::inputs;
use crate::net::values::{CONTEXT, Context};
use crate::scene::{VIEW_SET, ViewSet};

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        let d = NodeDescriptor::new(
            "net.context_encoder",
            NodeKind::Map,
            "Context of the reference view: initial GRU state and context input (RAFT `cnet`)",
        )
        .input(PortSpec::new(
            "views",
            VIEW_SET,
            "Reference view (neighbours are ignored)",
        ))
        .output(PortSpec::new(
            "context",
            CONTEXT,
            "net = tanh(first 64 ch.), inp = relu(last 64 ch.), at 1/4 resolution",
        ))
        .param(
            ParamSpec::float(
                "rescale",
                1.0,
                "Resize the image by this factor first (multi-resolution inference: 1 and 2)",
            )
            .range(0.125, 8.0),
        )
        .param(ParamSpec::choice(
            "norm",
            &NORMS,
            "none",
            "Normalisation after each convolution (published cnet: none)",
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
        Ok(NodeImpl::Map(Box::new(ContextEncoder {
            encoder: encoder(ctx, &device, CONTEXT_DIM)?,
            norm: parse_norm(params.str("norm")?)?,
            rescale: params.float("rescale")?,
            device,
        })))
    }
}

struct ContextEncoder {
    encoder: Arc<BasicEncoder>,
    norm: Norm,
    rescale: f64,
    device: Device,
}

impl MapNode for ContextEncoder {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let views = inputs.get::<ViewSet>("views")?;
        let reference_only = ViewSet {
            reference: views.reference.clone(),
            neighbours: vec![],
            scale: views.scale,
        };
        let input = inputs::prepare(&reference_only, self.rescale, &self.device)?;
        let (net, inp) = split_context(self.encoder.forward(input.images, self.norm));
        Ok(Outputs::new().with("context", Context { net, inp }))
    }
}
