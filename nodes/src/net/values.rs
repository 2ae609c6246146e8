//! The values the network nodes pass along edges, with their port types.
//! Tensors stay on the device that produced them.

use burn::tensor::{Device, Tensor};
use mvsflow_core::{PortType, TypedValue};

use crate::net::correlation::{Aggregation, CorrelationPyramid, Hypotheses};
use crate::net::inputs::Cameras;

/// Bytes of an f32 tensor (what a value holding it reports as its size).
pub(crate) fn tensor_bytes<const D: usize>(t: &Tensor<D>) -> usize {
    t.dims().iter().product::<usize>() * 4
}

/// Feature maps of every view with the cameras the volume needs.
#[derive(Clone, Debug)]
pub struct Features {
    /// One (1, C, h, w) map per view, view 0 the reference. Inference
    /// shares them with the run's per-image store (no per-view copy of the
    /// neighbours' features).
    pub maps: Vec<Tensor<4>>,
    /// (1, V, 4, 4) world-to-camera, translations times the scene scale.
    pub cam_from_world: Tensor<4>,
    /// (1, V, 3, 3) intrinsics of the 1/4-resolution maps.
    pub pixel_from_cam: Tensor<4>,
    /// Scene scale `s`.
    pub scale: f64,
}

impl Features {
    pub fn new(maps: Vec<Tensor<4>>, cameras: &Cameras, device: &Device) -> Self {
        let (cam_from_world, pixel_from_cam) = cameras.camera_tensors(device);
        Features {
            maps,
            cam_from_world,
            pixel_from_cam,
            scale: cameras.scale,
        }
    }
}

impl TypedValue for Features {
    const PORT_TYPE: PortType = PortType("Features");
    /// The maps' bytes, those shared with the per-image store included
    /// (an over-count where they are, so a memory budget errs safe).
    fn bytes(&self) -> usize {
        self.maps.iter().map(tensor_bytes).sum()
    }
}

/// Context of the reference view: initial GRU state and context input.
#[derive(Clone, Debug)]
pub struct Context {
    /// tanh of the first 64 channels (B, 64, h, w).
    pub net: Tensor<4>,
    /// relu of the last 64 channels (B, 64, h, w).
    pub inp: Tensor<4>,
}

impl TypedValue for Context {
    const PORT_TYPE: PortType = PortType("Context");
    fn bytes(&self) -> usize {
        2 * tensor_bytes(&self.net)
    }
}

/// The hypotheses of one cascade stage.
#[derive(Clone, Debug)]
pub struct StagePlan {
    pub hypotheses: Hypotheses,
}

impl TypedValue for StagePlan {
    const PORT_TYPE: PortType = PortType("Hypotheses");
    fn bytes(&self) -> usize {
        tensor_bytes(&self.hypotheses.origin)
    }
}

/// The correlation pyramid of one stage and how its lookups aggregate.
#[derive(Clone, Debug)]
pub struct CostVolume {
    pub pyramid: CorrelationPyramid,
    pub aggregations: Vec<Aggregation>,
    /// Scene scale `s` of the features it was built from.
    pub scale: f64,
}

impl TypedValue for CostVolume {
    const PORT_TYPE: PortType = PortType("CostVolume");
    fn bytes(&self) -> usize {
        self.pyramid.levels.iter().map(tensor_bytes).sum()
    }
}

/// The GRU's state after a stage: hidden state, disparity (scaled units)
/// and every iteration's prediction so far (training supervises them all).
#[derive(Clone, Debug)]
pub struct GruState {
    pub net: Tensor<4>,
    pub disparity: Tensor<4>,
    pub predictions: Vec<Tensor<4>>,
    pub scale: f64,
}

impl TypedValue for GruState {
    const PORT_TYPE: PortType = PortType("GruState");
    fn bytes(&self) -> usize {
        tensor_bytes(&self.net) + tensor_bytes(&self.disparity) * (1 + self.predictions.len())
    }
}
