//! The CER-MVS sequence loss (docs/reproduction.md; reference
//! `loss.sequence_loss`): every iteration's disparity is upsampled to the GT
//! resolution (bilinear, align corners), compared in disparity and in
//! truncated depth, blended by a weight `w`, and summed over iterations with
//! weights `gamma^(n-1-i)`. The paper's four variants differ only in `w`.

use burn::tensor::Tensor;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

mvsflow_core::param_enum! {
    /// The loss variants of the paper's ablation (Table 4): how disparity
    /// and depth errors are blended.
    pub enum LossVariant {
        /// `w = step / total_steps`, from disparity to depth (the published one).
        Dynamic = "dynamic",
        /// `w = 0`.
        Disparity = "disparity",
        /// `w = 1` (truncated depth error only).
        Depth = "depth",
        /// `w = 0.5`.
        Average = "average",
    }
}

impl LossVariant {
    /// The depth weight `w` at `step` of `total_steps`.
    pub fn depth_weight(self, step: usize, total_steps: usize) -> f64 {
        match self {
            LossVariant::Dynamic => step as f64 / total_steps.max(1) as f64,
            LossVariant::Disparity => 0.0,
            LossVariant::Depth => 1.0,
            LossVariant::Average => 0.5,
        }
    }
}

/// The loss's constants; `Default` is the published configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct LossConfig {
    /// Weight decay over iterations: iteration i of n has `gamma^(n-1-i)`.
    pub gamma: f64,
    /// Depth errors are truncated at this (scene units, before scaling).
    pub depth_threshold: f64,
    /// Disparities are clamped to at least this before inverting.
    pub depth_cut: f64,
    /// The depth term is divided by this (puts it on the disparity's scale).
    pub depth_scale: f64,
    /// Weight of the unmasked term `mean(e)` added to `mean(valid * e)`.
    pub unmasked_weight: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            gamma: 0.9,
            depth_threshold: 100.0,
            depth_cut: 1e-3,
            depth_scale: 3.6e5,
            unmasked_weight: 0.01,
        }
    }
}

/// The sequence loss of `predictions` (each (B, 1, h, w) disparity) against
/// `disp_gt` (B, 1, H, W; 0 where the GT depth is invalid) with depth weight
/// `w` in [0, 1]. Returns a one-element tensor (differentiable).
pub fn sequence_loss(
    predictions: &[Tensor<4>],
    disp_gt: Tensor<4>,
    w: f64,
    config: &LossConfig,
) -> Tensor<1> {
    let [_, _, height, width] = disp_gt.dims();
    let valid = disp_gt.clone().greater_elem(0.0).float();
    let inv = |d: Tensor<4>| d.clamp_min(config.depth_cut).recip();
    let gt_depth = inv(disp_gt.clone());
    let n = predictions.len();
    let mut total: Option<Tensor<1>> = None;
    for (i, pred) in predictions.iter().enumerate() {
        let up = upsample(pred.clone(), height, width);
        let e_disp = (up.clone() - disp_gt.clone()).abs();
        let e_depth = (inv(up) - gt_depth.clone())
            .abs()
            .clamp_max(config.depth_threshold)
            .div_scalar(config.depth_scale);
        let e = e_depth.mul_scalar(w) + e_disp.mul_scalar(1.0 - w);
        let term = (valid.clone() * e.clone()).mean() + e.mean().mul_scalar(config.unmasked_weight);
        let term = term.mul_scalar(config.gamma.powi((n - 1 - i) as i32));
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
    }
    total.unwrap_or_else(|| Tensor::zeros([1], &disp_gt.device()))
}

/// Bilinear, align-corners upsampling of (B, 1, h, w) to (B, 1, H, W).
/// On the CPU burn's `interpolate`; elsewhere the same map as two matrix
/// products `Ry · x · Rxᵀ` (burn's wgpu backend has no backward for
/// bilinear interpolation, and a matmul is differentiable everywhere).
pub fn upsample(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    if crate::tensor::device::on_cpu(&x.device()) {
        interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(true)
                .with_output_size([height, width]),
        )
    } else {
        upsample_matmul(x, height, width)
    }
}

/// The align-corners bilinear weights from `n` to `m` samples, (m, n).
fn bilinear_matrix(m: usize, n: usize) -> Vec<f32> {
    let mut r = vec![0.0f32; m * n];
    for i in 0..m {
        let src = if m > 1 {
            i as f64 * (n as f64 - 1.0) / (m as f64 - 1.0)
        } else {
            0.0
        };
        let j0 = (src.floor() as usize).min(n - 1);
        let j1 = (j0 + 1).min(n - 1);
        let t = (src - j0 as f64) as f32;
        r[i * n + j0] += 1.0 - t;
        r[i * n + j1] += t;
    }
    r
}

/// [`upsample`] as two matrix products (any device, differentiable).
pub fn upsample_matmul(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    use burn::tensor::TensorData;
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let ry = Tensor::<2>::from_data(
        TensorData::new(bilinear_matrix(height, h), [height, h]),
        &device,
    );
    let rxt = Tensor::<2>::from_data(
        TensorData::new(bilinear_matrix(width, w), [width, w]),
        &device,
    )
    .transpose();
    let x3 = x.reshape([b * c, h, w]);
    let y = ry.unsqueeze::<3>().matmul(x3).matmul(rxt.unsqueeze::<3>());
    y.reshape([b, c, height, width])
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;
    use crate::net::forward::{NetConfig, forward};
    use crate::net::model::CerMvs;
    use crate::net::weights::load_checkpoint_prefix;
    use crate::tensor::parity::{Recorded, Vectors, check, host_f32, parity_dir};

    fn tensor<const D: usize>(r: &Recorded, device: &Device) -> Tensor<D> {
        r.try_tensor(device).expect("rank of the recorded tensor")
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        host_f32(t).expect("f32")
    }

    /// Training-mode forward + loss + backward on the public vectors: the
    /// predictions, the loss and the recorded gradients (parity README
    /// tolerances: 1e-5, 1e-6, 1e-3 for cnet/update block, 1e-2 for fnet).
    #[test]
    fn loss_and_gradients_match_reference() {
        let Some(v) = Vectors::load("train") else {
            return;
        };
        let device = Device::flex().autodiff();
        let mut model = CerMvs::new(&device, 1);
        let weights = parity_dir().expect("vectors").join("weights.safetensors");
        load_checkpoint_prefix(&weights, "", &mut model).expect("weights");
        let images =
            crate::net::encoder::normalize_images(tensor::<5>(v.get("input.images_u8"), &device));
        let poses = tensor::<4>(v.get("input.poses"), &device);
        // Feature-resolution intrinsics: the first two rows divided by 4.
        let k = v.get("input.intrinsics");
        let quarter: Vec<f32> = k
            .data
            .iter()
            .enumerate()
            .map(|(i, &x)| if i % 9 < 6 { x / 4.0 } else { x })
            .collect();
        let ks = Tensor::<4>::from_data(TensorData::new(quarter, [1, 5, 3, 3]), &device);
        let out = forward(&model, &NetConfig::default(), images, poses, ks).expect("forward");
        let preds: Vec<f32> = out
            .predictions
            .iter()
            .flat_map(|p| values(p.clone()))
            .collect();
        check(
            "output.predictions",
            &preds,
            v.get("output.predictions"),
            1e-5,
        );

        let disp_gt = tensor::<4>(v.get("input.disp_gt"), &device);
        let loss = sequence_loss(&out.predictions, disp_gt, 0.37, &LossConfig::default());
        check(
            "output.loss",
            &values(loss.clone()),
            v.get("output.loss"),
            1e-6,
        );

        let grads = loss.backward();
        let g = |t: &Tensor<4>| values(t.grad(&grads).expect("gradient"));
        let g1 = |t: &Tensor<1>| values(t.grad(&grads).expect("gradient"));
        let bias = |c: &burn::nn::conv::Conv2d| c.bias.as_ref().expect("bias").val();
        let ub = &model.update_block;
        let picked: Vec<(&str, Vec<f32>, f32)> = vec![
            (
                "grad.fnet.conv1.weight",
                g(&model.fnet.conv1.weight.val()),
                1e-2,
            ),
            ("grad.fnet.conv2.bias", g1(&bias(&model.fnet.conv2)), 1e-2),
            (
                "grad.cnet.conv1.weight",
                g(&model.cnet.conv1.weight.val()),
                1e-3,
            ),
            ("grad.cnet.conv2.bias", g1(&bias(&model.cnet.conv2)), 1e-3),
            (
                "grad.update_block.corr_encoder.0.weight",
                g(&ub.corr_encoder[0].weight.val()),
                1e-3,
            ),
            (
                "grad.update_block.gru.convz.weight",
                g(&ub.gru.convz.weight.val()),
                1e-3,
            ),
            (
                "grad.update_block.gru.convq.bias",
                g1(&bias(&ub.gru.convq)),
                1e-3,
            ),
            (
                "grad.update_block.delta0.2.weight",
                g(&ub.delta0[1].weight.val()),
                1e-3,
            ),
            (
                "grad.update_block.delta1.2.weight",
                g(&ub.delta1[1].weight.val()),
                1e-3,
            ),
            (
                "grad.update_block.delta1.2.bias",
                g1(&bias(&ub.delta1[1])),
                1e-3,
            ),
        ];
        for (name, got, tol) in picked {
            check(name, &got, v.get(name), tol);
        }
    }

    #[test]
    fn matmul_upsampling_equals_interpolate() {
        let device = Device::flex();
        let x = Tensor::<4>::random(
            [2, 1, 6, 8],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &device,
        );
        for (hh, ww) in [(24, 32), (13, 17), (6, 8)] {
            let a = values(upsample(x.clone(), hh, ww));
            let b = values(upsample_matmul(x.clone(), hh, ww));
            let worst = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-6, "{hh}x{ww}: {worst}");
        }
    }

    #[test]
    fn variants_choose_the_depth_weight() {
        assert_eq!(LossVariant::Dynamic.depth_weight(25, 100), 0.25);
        assert_eq!(LossVariant::Disparity.depth_weight(25, 100), 0.0);
        assert_eq!(LossVariant::Depth.depth_weight(25, 100), 1.0);
        assert_eq!(LossVariant::Average.depth_weight(25, 100), 0.5);
        assert!(
            "dynamc"
                .parse::<LossVariant>()
                .unwrap_err()
                .to_string()
                .contains("(one of \"dynamic\", \"disparity\", \"depth\", \"average\")")
        );
    }

    /// A perfect prediction has zero loss; one iteration's error is weighted
    /// by gamma^(n-1-i) and the invalid pixels count only in the 0.01 term.
    #[test]
    fn loss_weights_iterations_and_masks_invalid_pixels() {
        let device = Device::flex();
        let gt = Tensor::<4>::from_data(
            TensorData::new(vec![0.5f32, 0.5, 0.0, 0.5], [1, 1, 2, 2]),
            &device,
        );
        let exact = vec![gt.clone(), gt.clone()];
        let l = values(sequence_loss(
            &exact,
            gt.clone(),
            0.0,
            &LossConfig::default(),
        ))[0];
        assert_eq!(l, 0.0);
        // Off by 0.1 everywhere in the first of two iterations (weight 0.9).
        let off = vec![gt.clone().add_scalar(0.1), gt.clone()];
        let l = values(sequence_loss(&off, gt, 0.0, &LossConfig::default()))[0];
        let want = 0.9 * (0.1 * 3.0 / 4.0 + 0.01 * 0.1);
        assert!((l as f64 - want).abs() < 1e-6, "{l} vs {want}");
    }
}
