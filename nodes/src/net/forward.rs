//! The whole CER-MVS forward pass for one reference view (test mode),
//! composed from the encoders, the correlation pyramid of each cascade stage
//! and the update operator (docs/reproduction.md to "Update operator"). The graph nodes run the same pieces one
//! node per box; this function is what the parity tests and tools call.

use burn::tensor::{Device, Tensor};

use crate::net::correlation::{
    Aggregation, CorrelationError, CorrelationPyramid, Hypotheses, MAX_DISPARITY, Neighbours,
    aggregate, cascade_hypothesis_count, pair_projections,
};
use crate::net::encoder::{Norm, split_context};
use crate::net::model::CerMvs;
use crate::net::profile::{self, OpClass};
use crate::net::update::UpdateBlock;

/// One cascade stage: hypothesis count D, increment between hypotheses and
/// GRU iterations.
#[derive(Clone, Debug, PartialEq)]
pub struct StageConfig {
    pub hypothesis_count: usize,
    pub increment: f64,
    pub iterations: usize,
}

/// The network's configuration; `Default` is the published one (cascade
/// `[(64, 64, 8), (-1, 320, 8)]`, 3 pyramid levels, radius 5, mean).
#[derive(Clone, Debug, PartialEq)]
pub struct NetConfig {
    pub stages: Vec<StageConfig>,
    pub pyramid_levels: usize,
    pub lookup_radius: usize,
    pub aggregations: Vec<Aggregation>,
}

impl Default for NetConfig {
    fn default() -> Self {
        let (levels, radius) = (3, 5);
        NetConfig {
            stages: vec![
                StageConfig {
                    hypothesis_count: 64,
                    increment: MAX_DISPARITY / 64.0,
                    iterations: 8,
                },
                StageConfig {
                    hypothesis_count: cascade_hypothesis_count(radius, levels),
                    increment: MAX_DISPARITY / 320.0,
                    iterations: 8,
                },
            ],
            pyramid_levels: levels,
            lookup_radius: radius,
            aggregations: vec![Aggregation::Mean],
        }
    }
}

/// What one forward produces (disparities in the network's scaled units).
pub struct ForwardOutput {
    /// (B, V, 64, h, w)
    pub features: Tensor<5>,
    /// Raw context output (B, 128, h, w).
    pub context: Tensor<4>,
    /// Every iteration's disparity (B, 1, h, w), stage by stage.
    pub predictions: Vec<Tensor<4>>,
    /// Every iteration's increment.
    pub deltas: Vec<Tensor<4>>,
    /// GRU state after the first iteration (for parity).
    pub first_state: Option<Tensor<4>>,
    /// Level-0 volume of each stage (B, N, D, h, w); N = 1 (the mean over
    /// neighbours) for mean aggregation.
    pub volumes: Vec<Tensor<5>>,
    /// Hypothesis origin of each stage.
    pub origins: Vec<Tensor<4>>,
}

/// The GRU iterations of one stage on its pyramid. The disparity is
/// detached before every iteration (no gradient across iterations).
#[allow(clippy::too_many_arguments)]
pub fn iterate_stage(
    update: &UpdateBlock,
    pyramid: &CorrelationPyramid,
    aggregations: &[Aggregation],
    mut net: Tensor<4>,
    inp: &Tensor<4>,
    mut disparity: Tensor<4>,
    stage: usize,
    iterations: usize,
    mut on_iteration: impl FnMut(&Tensor<4>, &Tensor<4>, &Tensor<4>),
) -> Result<(Tensor<4>, Tensor<4>), CorrelationError> {
    let context = profile::timed(OpClass::Update, || update.context(inp.clone()));
    for _ in 0..iterations {
        let d = disparity.detach();
        let corr = profile::timed(OpClass::Correlation, || {
            aggregate(pyramid.lookup(d.clone()), aggregations)
        })?;
        let (next, delta) = profile::timed(OpClass::Update, || {
            update.forward(net, &context, corr, d.clone(), stage)
        });
        net = next;
        disparity = d + delta.clone();
        on_iteration(&net, &delta, &disparity);
    }
    Ok((net, disparity))
}

/// Test-mode forward. `images` (B, V, 3, H, W) in [-1, 1] (BGR), view 0 the
/// reference; `cam_from_world` (B, V, 4, 4) with scaled translations;
/// `pixel_from_cam` (B, V, 3, 3) already divided by 4.
pub fn forward(
    model: &CerMvs,
    config: &NetConfig,
    images: Tensor<5>,
    cam_from_world: Tensor<4>,
    pixel_from_cam: Tensor<4>,
) -> Result<ForwardOutput, CorrelationError> {
    let [b, v, c, hh, ww] = images.dims();
    let device: Device = images.device();
    let per_view = images.clone().reshape([b * v, c, hh, ww]);
    let (fmaps, context) = profile::timed(OpClass::Encoders, || {
        let fmaps = model.fnet.forward(per_view, Norm::Instance);
        let reference = images.narrow(1, 0, 1).reshape([b, c, hh, ww]);
        (fmaps, model.cnet.forward(reference, Norm::None))
    });
    let [_, fc, h, w] = fmaps.dims();
    let features = fmaps.reshape([b, v, fc, h, w]);
    let (mut net, inp) = split_context(context.clone());
    let projections = pair_projections(cam_from_world, pixel_from_cam)?;
    let maps = crate::net::correlation::per_view(&features);

    let mut out = ForwardOutput {
        features: features.clone(),
        context,
        predictions: vec![],
        deltas: vec![],
        first_state: None,
        volumes: vec![],
        origins: vec![],
    };
    let mut disparity = Tensor::<4>::zeros([b, 1, h, w], &device);
    for (stage, sc) in config.stages.iter().enumerate() {
        // Stage 1 starts from nothing with the origin shifted so that the
        // hypotheses are k·incr; later stages centre on the (detached)
        // current disparity (reference cascade).
        let hypotheses = if stage == 0 {
            Hypotheses::first_stage(&device, b, h, w, sc.hypothesis_count, sc.increment)
        } else {
            Hypotheses::around(disparity.clone(), sc.hypothesis_count, sc.increment)
        };
        out.origins.push(hypotheses.origin.clone());
        let pyramid = profile::timed(OpClass::Correlation, || {
            CorrelationPyramid::build(
                &maps,
                &projections,
                hypotheses,
                config.pyramid_levels,
                config.lookup_radius,
                Neighbours::for_aggregations(&config.aggregations),
            )
        })?;
        out.volumes.push(pyramid.levels[0].clone());
        let head = stage.min(1);
        let (n, d) = iterate_stage(
            &model.update_block,
            &pyramid,
            &config.aggregations,
            net,
            &inp,
            disparity,
            head,
            sc.iterations,
            |state, delta, disp| {
                if out.first_state.is_none() {
                    out.first_state = Some(state.clone());
                }
                out.deltas.push(delta.clone());
                out.predictions.push(disp.clone());
            },
        )?;
        net = n;
        disparity = d;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {

    use super::*;
    use crate::net::weights::load_checkpoint_prefix;
    use crate::tensor::parity::{Recorded, Vectors, check, host_f32, parity_dir};

    fn tensor<const D: usize>(r: &Recorded, device: &Device) -> Tensor<D> {
        r.try_tensor(device).expect("rank of the recorded tensor")
    }

    fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
        host_f32(t.clone()).expect("f32 tensor")
    }

    fn run(file: &str, device: &Device) -> Option<(Vectors, ForwardOutput)> {
        let vec = Vectors::load(file)?;
        let mut model = CerMvs::new(device, 1);
        let weights = parity_dir()?.join("weights.safetensors");
        let applied = load_checkpoint_prefix(&weights, "", &mut model).expect("weights load");
        assert_eq!(applied, 62);
        let images: Tensor<5> = tensor(vec.get("input.images_u8"), device);
        let images = crate::net::encoder::normalize_images(images);
        let poses = tensor(vec.get("internal.poses_scaled"), device);
        let ks = tensor(vec.get("internal.intrinsics_quarter"), device);
        let out = forward(&model, &NetConfig::default(), images, poses, ks).expect("forward");
        Some((vec, out))
    }

    fn check_trajectory(vec: &Vectors, out: &ForwardOutput) {
        assert_eq!(out.predictions.len(), 16);
        let disp: Vec<f32> = out.predictions.iter().flat_map(values).collect();
        check("iter.disp", &disp, vec.get("iter.disp"), 1e-5);
        let delta: Vec<f32> = out.deltas.iter().flat_map(values).collect();
        check("iter.delta", &delta, vec.get("iter.delta"), 1e-5);
        // The model output is disp · scale, multiplied in f64 (parity README).
        let scale = vec.get("input.scale").data_f64.as_ref().expect("f64 scale")[0];
        let last = values(&out.predictions[15]);
        let output: Vec<f32> = last.iter().map(|&d| (d as f64 * scale) as f32).collect();
        check("output.disp", &output, vec.get("output.disp"), 1e-5);
    }

    #[test]
    fn forward_matches_reference_scale1() {
        let device = Device::flex();
        let Some((vec, out)) = run("test_scale1", &device) else {
            return;
        };
        check(
            "iter0.net",
            &values(out.first_state.as_ref().expect("state")),
            vec.get("iter0.net"),
            1e-5,
        );
        check(
            "stage0.corr_pyramid0 (mean over neighbours)",
            &values(&out.volumes[0].clone().permute([0, 1, 3, 4, 2])),
            &vec.get("stage0.corr_pyramid0").mean_over_axis(0),
            1e-4,
        );
        check(
            "stage1.corr_pyramid0 (mean over neighbours)",
            &values(&out.volumes[1].clone().permute([0, 1, 3, 4, 2])),
            &vec.get("stage1.corr_pyramid0").mean_over_axis(0),
            1e-4,
        );
        check_trajectory(&vec, &out);
    }

    #[test]
    fn forward_matches_reference_scale2() {
        let device = Device::flex();
        let Some((vec, out)) = run("test_scale2", &device) else {
            return;
        };
        check(
            "stage0.disps_origin",
            &values(&out.origins[0]),
            vec.get("stage0.disps_origin"),
            1e-6,
        );
        check(
            "stage1.disps_origin",
            &values(&out.origins[1]),
            vec.get("stage1.disps_origin"),
            1e-5,
        );
        check_trajectory(&vec, &out);
    }
}

/// Bytes per reference pixel of one inference (both stages, the published
/// configuration), and per pixel and neighbour: the peak RSS of
/// `mvsflow-bench` at 96x128 and 192x256 with 4 and 10 neighbours, less
/// the process (AMD EPYC, flex backend; 47.5 / 125.5 MB with 4, 54.0 /
/// 150.8 MB with 10 neighbours).
const BYTES_PER_PIXEL: f64 = 1776.0;
const BYTES_PER_PIXEL_NEIGHBOUR: f64 = 85.0;

/// Working memory of one CER-MVS inference on a reference of `pixels`
/// (at the network's input resolution) with `neighbours` neighbours:
/// the measured rate, a quarter added for allocator slack.
pub fn working_memory(pixels: u64, neighbours: usize) -> u64 {
    (pixels as f64 * (BYTES_PER_PIXEL + BYTES_PER_PIXEL_NEIGHBOUR * neighbours as f64) * 1.25)
        as u64
}
