//! The update operator (docs/reproduction.md): the
//! correlation encoder and ConvGRU shared by both cascade stages, and one
//! disparity head per stage. Field paths mirror the checkpoint keys
//! (`update_block.gru.convz.weight`, `update_block.delta0.2.bias`, ...;
//! `Vec` indices are renumbered contiguously by the loader, so the
//! `nn.Sequential` slots 0 and 2 are elements 0 and 1 here).

use burn::module::{Module, Param, ParamId};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};

use crate::net::conv;
use crate::net::host_ops;
use crate::net::profile::{OpClass, timed};
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::{Device, Tensor};

/// Channels of the GRU state and of the context input.
pub const HIDDEN: usize = 64;
/// Lookup channels per aggregation: 3 pyramid levels x 11 samples.
pub const LOOKUP_CHANNELS: usize = 33;
/// 7x7 disparity neighbourhood.
pub const DISP_FEATURES: usize = 49;
/// Scale of the disparity increment predicted by a head.
pub const DELTA_SCALE: f64 = 0.01;
/// Scale of the disparity-neighbourhood features.
pub const DISP_FEATURE_SCALE: f64 = 100.0;

/// The update block's convolutions, timed as their own op class.
fn conv2d(c: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    timed(OpClass::UpdateConvs, || conv::conv2d(c, x))
}

fn new_conv(device: &Device, c_in: usize, c_out: usize, k: usize) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .init(device)
}

#[derive(Module, Debug)]
pub struct ConvGru {
    pub convz: Conv2d,
    pub convr: Conv2d,
    pub convq: Conv2d,
}

impl ConvGru {
    pub fn new(device: &Device, input: usize) -> Self {
        let c = HIDDEN + input;
        ConvGru {
            convz: new_conv(device, c, HIDDEN, 3),
            convr: new_conv(device, c, HIDDEN, 3),
            convq: new_conv(device, c, HIDDEN, 3),
        }
    }

    /// The context input's share of the gates, for [`forward_split`]
    /// (Self::forward_split): `inp` (B, 64, h, w), the first 64 channels of
    /// the GRU's input.
    fn context(&self, inp: Tensor<4>) -> SplitContext {
        // Input channels of the gates: [h | inp | the rest].
        let split = |w: Tensor<4>| {
            let c = w.dims()[1];
            let rest = Tensor::cat(
                vec![
                    w.clone().narrow(1, 0, HIDDEN),
                    w.clone().narrow(1, 2 * HIDDEN, c - 2 * HIDDEN),
                ],
                1,
            );
            (rest, w.narrow(1, HIDDEN, HIDDEN))
        };
        // Modules around the derived weights, as they are: under autodiff
        // they are not leaves, their gradients flow to the gates' own
        // parameters (`Param::from_tensor` would make them new leaves).
        let with = |template: &Conv2d, weight: Tensor<4>, bias: Option<Tensor<1>>| Conv2d {
            weight: Param::initialized(ParamId::new(), weight),
            bias: bias.map(|b| Param::initialized(ParamId::new(), b)),
            ..template.clone()
        };
        let bias = |c: &Conv2d| c.bias.as_ref().map(|b| b.val());
        let zr_weight = Tensor::cat(vec![self.convz.weight.val(), self.convr.weight.val()], 0);
        // One gate without a bias (not in any checkpoint) adds zeros.
        let zeros = || Tensor::<1>::zeros([HIDDEN], &inp.device());
        let zr_bias = match (bias(&self.convz), bias(&self.convr)) {
            (None, None) => None,
            (z, r) => Some(Tensor::cat(
                vec![z.unwrap_or_else(zeros), r.unwrap_or_else(zeros)],
                0,
            )),
        };
        let (zr_rest, zr_inp) = split(zr_weight);
        let (q_rest, q_inp) = split(self.convq.weight.val());
        SplitContext {
            zr_pre: conv2d(&with(&self.convz, zr_inp, zr_bias), inp.clone()),
            q_pre: conv2d(&with(&self.convq, q_inp, bias(&self.convq)), inp),
            zr: with(&self.convz, zr_rest, None),
            q: with(&self.convq, q_rest, None),
        }
    }

    /// One ConvGRU step: `h` (B, 64, h, w), `rest` (B, C, h, w) the input
    /// without its 64 context channels, whose share of the gates `context`
    /// holds. Convolutions are
    /// linear, so the context's part of each gate is computed once per
    /// stage rather than in every iteration (64 of the 241 input channels:
    /// a quarter of the gates' multiply-adds, forward and backward). On
    /// the CPU in inference the gates and the blend are fused ops, else
    /// burn compositions (autodiff, wgpu); [`forward_composed`]
    /// (Self::forward_composed), without the split, is their reference.
    fn forward_split(&self, h: Tensor<4>, rest: Tensor<4>, context: &SplitContext) -> Tensor<4> {
        if host_ops::available(&h) {
            self.forward_fused(h, rest, context)
        } else {
            self.forward_split_composed(h, rest, context)
        }
    }

    fn forward_fused(&self, h: Tensor<4>, rest: Tensor<4>, context: &SplitContext) -> Tensor<4> {
        let hx = Tensor::cat(vec![h.clone(), rest], 1);
        let zr = conv2d(&context.zr, hx.clone());
        let gates = host_ops::gru_gates(zr, context.zr_pre.clone(), h.clone(), hx);
        let [_, c, _, _] = gates.dims();
        let z = gates.clone().narrow(1, 0, HIDDEN);
        let q = conv2d(&context.q, gates.narrow(1, HIDDEN, c - HIDDEN));
        host_ops::gru_blend(h, z, q, context.q_pre.clone())
    }

    fn forward_split_composed(
        &self,
        h: Tensor<4>,
        rest: Tensor<4>,
        context: &SplitContext,
    ) -> Tensor<4> {
        let hx = Tensor::cat(vec![h.clone(), rest.clone()], 1);
        let zr = conv2d(&context.zr, hx) + context.zr_pre.clone();
        let z = sigmoid(zr.clone().narrow(1, 0, HIDDEN));
        let r = sigmoid(zr.narrow(1, HIDDEN, HIDDEN));
        let q = conv2d(&context.q, Tensor::cat(vec![r * h.clone(), rest], 1));
        let q = tanh(q + context.q_pre.clone());
        h.clone() + z * (q - h)
    }

    /// The ConvGRU step as the reference composes it, `x` the whole input
    /// (context first), one convolution over all input channels per gate:
    /// the reference of the split.
    #[cfg(test)]
    pub(crate) fn forward_composed(&self, h: Tensor<4>, x: Tensor<4>) -> Tensor<4> {
        let hx = Tensor::cat(vec![h.clone(), x.clone()], 1);
        // z and r read the same input: one convolution with both weights.
        let [z, r]: [Tensor<4>; 2] = conv::conv2d_stacked(&[&self.convz, &self.convr], hx)
            .into_iter()
            .map(sigmoid)
            .collect::<Vec<_>>()
            .try_into()
            .expect("two gates");
        let q = tanh(conv2d(&self.convq, Tensor::cat(vec![r * h.clone(), x], 1)));
        // (1 - z) * h + z * q
        h.clone() + z * (q - h)
    }
}

/// The context input's fixed share of the ConvGRU's gates: the gate
/// weights without their context columns, and the context columns'
/// convolution of the context plus the biases.
#[derive(Clone, Debug)]
struct SplitContext {
    /// z and r stacked (128 outputs) over [h | the rest], no bias.
    zr: Conv2d,
    /// q over [r·h | the rest], no bias.
    q: Conv2d,
    /// (B, 128, h, w): z's and r's pre-activations from the context.
    zr_pre: Tensor<4>,
    /// (B, 64, h, w): q's.
    q_pre: Tensor<4>,
}

/// The context input of one cascade stage's iterations
/// ([`UpdateBlock::context`]).
#[derive(Clone, Debug)]
pub struct GruContext(SplitContext);

#[derive(Module, Debug)]
pub struct UpdateBlock {
    /// 1x1 conv (33 x aggregations -> 64), ReLU, 3x3 conv 64 -> 64, ReLU.
    pub corr_encoder: Vec<Conv2d>,
    pub gru: ConvGru,
    /// Stage-1 head: 3x3 conv 64 -> 256, ReLU, 3x3 conv 256 -> 1.
    pub delta0: Vec<Conv2d>,
    /// Stage-2 head, same shape, own weights.
    pub delta1: Vec<Conv2d>,
}

impl UpdateBlock {
    /// `aggregations`: how many neighbour aggregations the lookup stacks
    /// (1 for the published checkpoints' mean).
    pub fn new(device: &Device, aggregations: usize) -> Self {
        let head = || {
            vec![
                new_conv(device, HIDDEN, 256, 3),
                new_conv(device, 256, 1, 3),
            ]
        };
        UpdateBlock {
            corr_encoder: vec![
                new_conv(device, LOOKUP_CHANNELS * aggregations, 64, 1),
                new_conv(device, 64, 64, 3),
            ],
            gru: ConvGru::new(device, HIDDEN + DISP_FEATURES + 64),
            delta0: head(),
            delta1: head(),
        }
    }

    /// The context `inp` (B,64,h,w) prepared for a stage's iterations: its
    /// share of the GRU's gates.
    pub fn context(&self, inp: Tensor<4>) -> GruContext {
        GruContext(self.gru.context(inp))
    }

    /// One update: GRU state `net` (B,64,h,w), the stage's `context`,
    /// aggregated lookup `corr` (B,33·A,h,w), current disparity `disp`
    /// (B,1,h,w), cascade `stage` (0 or 1). Returns the new state and the
    /// disparity increment.
    pub fn forward(
        &self,
        net: Tensor<4>,
        context: &GruContext,
        corr: Tensor<4>,
        disp: Tensor<4>,
        stage: usize,
    ) -> (Tensor<4>, Tensor<4>) {
        let mut c = corr;
        for conv in &self.corr_encoder {
            c = relu(conv2d(conv, c));
        }
        let d = disparity_features(disp);
        let net = self
            .gru
            .forward_split(net, Tensor::cat(vec![d, c], 1), &context.0);
        let head = if stage == 0 {
            &self.delta0
        } else {
            &self.delta1
        };
        let mut y = net.clone();
        for (i, conv) in head.iter().enumerate() {
            y = conv2d(conv, y);
            if i + 1 < head.len() {
                y = relu(y);
            }
        }
        (net, y * DELTA_SCALE)
    }
}

/// The 7x7 zero-padded neighbourhood of the disparity minus its centre,
/// times 100: (B,1,h,w) -> (B,49,h,w), channel `7·i + j` holding the value
/// at row offset `i - 3` and column offset `j - 3` (`unfold4d`'s order, as
/// the reference's `F.unfold`). Built from 49 shifted slices of the padded
/// map: burn's `unfold4d` is a convolution with a one-hot kernel, which on
/// the CPU cost more than the rest of the update block's elementwise work.
pub fn disparity_features(disp: Tensor<4>) -> Tensor<4> {
    let [b, _, h, w] = disp.dims();
    let device = disp.device();
    let r = 3;
    let rows = Tensor::<4>::zeros([b, 1, r, w], &device);
    let tall = Tensor::cat(vec![rows.clone(), disp.clone(), rows], 2);
    let cols = Tensor::<4>::zeros([b, 1, h + 2 * r, r], &device);
    let padded = Tensor::cat(vec![cols.clone(), tall, cols], 3);
    let shifted = (0..2 * r + 1)
        .flat_map(|i| (0..2 * r + 1).map(move |j| (i, j)))
        .map(|(i, j)| padded.clone().narrow(2, i, h).narrow(3, j, w))
        .collect();
    (Tensor::cat(shifted, 1) - disp) * DISP_FEATURE_SCALE
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;
    use burn::tensor::module::unfold4d;
    use burn::tensor::ops::UnfoldOptions;

    /// `unfold4d`, the direct transcription of the reference's `F.unfold`.
    fn disparity_features_unfold(disp: Tensor<4>) -> Tensor<4> {
        let [b, _, h, w] = disp.dims();
        let patches = unfold4d(
            disp.clone(),
            [7, 7],
            UnfoldOptions::new([1, 1], [3, 3], [1, 1]),
        );
        (patches.reshape([b, DISP_FEATURES, h, w]) - disp) * DISP_FEATURE_SCALE
    }

    #[test]
    fn split_gru_matches_composition() {
        let device = Device::flex();
        // The context's 64 channels and 20 more.
        let gru = ConvGru::new(&device, HIDDEN + 20);
        let h = Tensor::<4>::random([1, HIDDEN, 7, 9], Distribution::Uniform(-1.0, 1.0), &device);
        let x = Tensor::<4>::random(
            [1, HIDDEN + 20, 7, 9],
            Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        assert!(host_ops::available(&h));
        let reference = gru.forward_composed(h.clone(), x.clone()).into_data();
        let context = gru.context(x.clone().narrow(1, 0, HIDDEN));
        let rest = x.narrow(1, HIDDEN, 20);
        for (path, ours) in [
            (
                "fused",
                gru.forward_fused(h.clone(), rest.clone(), &context),
            ),
            ("composed", gru.forward_split_composed(h, rest, &context)),
        ] {
            let worst = crate::tensor::max_abs_difference(&ours.into_data(), &reference);
            // The gates' sums split in two (the context's 64 channels and
            // the rest, each its own Winograd convolution) and sigmoid
            // composed differently: rounding, 1e-6 at these magnitudes; a
            // wrong channel split or layout is off by 1e-2 and more.
            assert!(worst < 5e-6, "{path}: worst difference {worst}");
        }
    }

    #[test]
    fn disparity_features_match_unfold() {
        let device = Device::flex();
        // Smaller than the window in one axis, so every border case shows.
        for [b, h, w] in [[2, 9, 13], [1, 2, 5]] {
            let disp = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.0, 0.1), &device);
            let ours = disparity_features(disp.clone()).into_data();
            let reference = disparity_features_unfold(disp).into_data();
            assert_eq!(ours.shape(), reference.shape());
            // Same subtractions and products of the same values: exact.
            assert_eq!(
                ours.try_to_vec::<f32>().unwrap(),
                reference.try_to_vec::<f32>().unwrap()
            );
        }
    }
}
