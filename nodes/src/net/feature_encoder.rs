//! `net.feature_encoder`: RAFT BasicEncoder features of every view of an
//! item at 1/4 resolution (docs/reproduction.md, `fnet`: instance norm, 64 channels).

use burn::tensor::{Device, Tensor};
use mvsflow_core::image_store::{ImageId, ImageStore};
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, Port, PortSpec, RunCtx,
};

use crate::net::encoder::{BasicEncoder, FEATURE_DIM, Norm};
use crate::net::inputs;
use crate::net::values::{Features, tensor_bytes};
use crate::scene::{View, ViewSet};
use crate::tensor::device::node_device;
use crate::train::params::{Shared, node_module};

const VIEWS: Port<ViewSet> = Port::new("views", "Reference view and neighbours");
const FEATURES_OUT: Port<Features> = Port::new(
    "features",
    "(1, V, 64, H/4, W/4) features and the cameras of the feature maps",
);

mvsflow_core::node_params! {
    /// Parameters of `net.feature_encoder`.
    pub struct FeatureEncoderParams {
        /// Resize the images by this factor first (multi-resolution inference: 1 and 2)
        pub rescale: f64 = 1.0, in [0.125, 8.0];
        /// Normalisation after each convolution (published fnet: instance)
        pub norm: Norm = Norm::Instance;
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
    /// `rescale` and `norm` parameters (`params`), weights, GPU when built
    /// with it.
    pub fn descriptor(
        name: &str,
        summary: &str,
        views: Port<ViewSet>,
        output: PortSpec,
        params: Vec<ParamSpec>,
    ) -> NodeDescriptor {
        let d = NodeDescriptor::new(name, NodeKind::Map, summary)
            .input(views.spec())
            .output(output)
            .params(params)
            .with_weights();
        if cfg!(feature = "gpu") {
            d.with_gpu()
        } else {
            d
        }
    }

    pub fn build(
        ctx: &BuildCtx,
        output_dim: usize,
        norm: Norm,
        rescale: f64,
    ) -> Result<Self, NodeError> {
        let device = node_device(ctx);
        Ok(EncoderNode {
            encoder: encoder(ctx, &device, output_dim)?,
            norm,
            rescale,
            device,
        })
    }

    /// The encoder's output for `views` (all of them, view 0 first).
    pub fn encode(&self, views: &ViewSet) -> Result<(Tensor<4>, inputs::Cameras), NodeError> {
        let input = inputs::prepare(views, self.rescale, &self.device)?;
        Ok((
            self.encoder.get().forward(input.images, self.norm),
            input.cameras,
        ))
    }

    /// As [`encode`](Self::encode), each image's output computed once per
    /// run: looked up in the run's [`ImageStore`] as `slot`, the missing
    /// ones encoded together and stored. Exact, because the encoder sees
    /// one image at a time (convolutions and instance norm are per image).
    /// Training encodes every time (the outputs carry the step's graph).
    ///
    /// One (1, C, h, w) map per view: the stored ones are shared with the
    /// store, not copied into a batch (at rescale 2 and 10 neighbours a
    /// view's batch was 0.9 GB beside the store's copy).
    pub fn encode_stored(
        &self,
        ctx: &RunCtx,
        views: &ViewSet,
    ) -> Result<(Vec<Tensor<4>>, inputs::Cameras), NodeError> {
        let store = match ctx.resources.get::<ImageStore>() {
            Some(store) if !self.device.is_autodiff() => store,
            _ => {
                let (maps, cameras) = self.encode(views)?;
                let v = maps.dims()[0];
                return Ok((
                    (0..v).map(|j| maps.clone().narrow(0, j, 1)).collect(),
                    cameras,
                ));
            }
        };
        let cameras = inputs::cameras(views, self.rescale)?;
        let slot = format!("{}@{}", ctx.node_id, self.rescale);
        let all: Vec<&View> = views.all().collect();
        let ids: Vec<ImageId> = all.iter().map(|v| v.image_id()).collect();
        let maps = store.get_or_compute_many(&ids, &slot, |missing: &[usize]| {
            let subset: Vec<&View> = missing.iter().map(|&i| all[i]).collect();
            let images = inputs::images(&subset, self.rescale, &self.device);
            let encoded = self.encoder.get().forward(images, self.norm);
            Ok::<_, NodeError>(
                (0..missing.len())
                    .map(|j| {
                        let one = encoded.clone().narrow(0, j, 1);
                        let bytes = tensor_bytes(&one) as u64;
                        (one, bytes)
                    })
                    .collect(),
            )
        })?;
        Ok((maps.iter().map(|t| (**t).clone()).collect(), cameras))
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        EncoderNode::descriptor(
            "net.feature_encoder",
            "Feature maps of every view at 1/4 resolution (RAFT BasicEncoder `fnet`)",
            VIEWS,
            FEATURES_OUT.spec(),
            FeatureEncoderParams::specs(),
        )
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = FeatureEncoderParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(FeatureEncoder(EncoderNode::build(
            ctx,
            FEATURE_DIM,
            p.norm,
            p.rescale,
        )?))))
    }
}

struct FeatureEncoder(EncoderNode);

impl MapNode for FeatureEncoder {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let views = inputs.get(VIEWS)?;
        let (maps, cameras) = self.0.encode_stored(ctx, views)?;
        let features = Features::new(maps, &cameras, &self.0.device);
        Ok(Outputs::new().with(FEATURES_OUT, features))
    }

    /// The whole network's working memory (its first node sees the views;
    /// inference only: training holds the autodiff graph, not estimated).
    fn working_memory(&self, inputs: &Inputs) -> Option<u64> {
        if self.0.device.is_autodiff() {
            return None;
        }
        let views = inputs.get(VIEWS).ok()?;
        let r = self.0.rescale;
        let (w, h) = (
            views.reference.image.width() as f64,
            views.reference.image.height() as f64,
        );
        Some(crate::net::forward::working_memory(
            (w * r * h * r) as u64,
            views.neighbours.len(),
        ))
    }
}
