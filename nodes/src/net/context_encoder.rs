//! `net.context_encoder`: the context of the reference view (RAFT
//! BasicEncoder `cnet`, no normalisation, 128 channels split into the
//! initial GRU state `tanh` and the context input `relu`).

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, Outputs, Params,
    Port, RunCtx,
};

use crate::net::encoder::{CONTEXT_DIM, Norm, split_context};
use crate::net::feature_encoder::EncoderNode;
use crate::net::values::Context;
use crate::scene::ViewSet;

const VIEWS: Port<ViewSet> = Port::new("views", "Reference view (neighbours are ignored)");
const CONTEXT_OUT: Port<Context> = Port::new(
    "context",
    "net = tanh(first 64 ch.), inp = relu(last 64 ch.), at 1/4 resolution",
);

mvsflow_core::node_params! {
    /// Parameters of `net.context_encoder`.
    pub struct ContextEncoderParams {
        /// Resize the images by this factor first (multi-resolution inference: 1 and 2)
        pub rescale: f64 = 1.0, in [0.125, 8.0];
        /// Normalisation after each convolution (published cnet: none)
        pub norm: Norm = Norm::None;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        EncoderNode::descriptor(
            "net.context_encoder",
            "Context of the reference view: initial GRU state and context input (RAFT `cnet`)",
            VIEWS,
            CONTEXT_OUT.spec(),
            ContextEncoderParams::specs(),
        )
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = ContextEncoderParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(ContextEncoder(EncoderNode::build(
            ctx,
            CONTEXT_DIM,
            p.norm,
            p.rescale,
        )?))))
    }
}

struct ContextEncoder(EncoderNode);

impl MapNode for ContextEncoder {
    fn run(&self, _ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let views = inputs.get(VIEWS)?;
        let reference_only = ViewSet {
            reference: views.reference.clone(),
            neighbours: vec![],
            scale: views.scale,
        };
        let (context, _) = self.0.encode(&reference_only)?;
        let (net, inp) = split_context(context);
        Ok(Outputs::new().with(CONTEXT_OUT, Context { net, inp }))
    }
}
