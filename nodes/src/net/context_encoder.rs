//! `net.context_encoder`: the context of the reference view (RAFT
//! BasicEncoder `cnet`, no normalisation, 128 channels split into the
//! initial GRU state `tanh` and the context input `relu`).

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, Outputs, Params,
    PortSpec, RunCtx,
};

use crate::net::encoder::{CONTEXT_DIM, split_context};
use crate::net::feature_encoder::EncoderNode;
use crate::net::values::{CONTEXT, Context};
use crate::scene::ViewSet;

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        EncoderNode::descriptor(
            "net.context_encoder",
            "Context of the reference view: initial GRU state and context input (RAFT `cnet`)",
            "Reference view (neighbours are ignored)",
            PortSpec::new(
                "context",
                CONTEXT,
                "net = tanh(first 64 ch.), inp = relu(last 64 ch.), at 1/4 resolution",
            ),
            "none",
            "Normalisation after each convolution (published cnet: none)",
        )
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Map(Box::new(ContextEncoder(EncoderNode::build(
            params,
            ctx,
            CONTEXT_DIM,
        )?))))
    }
}

struct ContextEncoder(EncoderNode);

impl MapNode for ContextEncoder {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let views = inputs.get::<ViewSet>("views")?;
        let reference_only = ViewSet {
            reference: views.reference.clone(),
            neighbours: vec![],
            scale: views.scale,
        };
        let (context, _) = self.0.encode(&reference_only)?;
        let (net, inp) = split_context(context);
        Ok(Outputs::new().with("context", Context { net, inp }))
    }
}
