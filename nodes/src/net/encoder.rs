//! The feature and context encoders (docs/reproduction.md): RAFT's BasicEncoder at base width 32 in the "HR"
//! variant, (B,3,H,W) images in [-1,1] -> (B,C,H/4,W/4) maps.

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};

use crate::net::conv::conv2d;
use crate::net::host_ops;
use burn::tensor::activation::{relu, tanh};
use burn::tensor::{Device, Tensor};

/// Channels of the GRU state (`net`) and of the context input (`inp`) that
/// the context encoder's output is split into.
pub const CONTEXT_SPLIT: usize = 64;
/// Output channels of the feature encoder `fnet`.
pub const FEATURE_DIM: usize = 64;
/// Output channels of the context encoder `cnet` (net + inp).
pub const CONTEXT_DIM: usize = 2 * CONTEXT_SPLIT;

/// InstanceNorm2d epsilon (PyTorch default, used by the reference).
const INSTANCE_NORM_EPS: f64 = 1e-5;

mvsflow_core::param_enum! {
    /// The normalisation after each convolution. Neither kind has
    /// parameters, so it is not part of the module tree and is chosen per call.
    pub enum Norm {
        /// InstanceNorm2d without affine and running statistics (eps 1e-5,
        /// biased variance): the feature encoder.
        Instance = "instance",
        /// No normalisation: the context encoder.
        None = "none",
    }
}

impl Norm {
    /// (B,C,H,W) -> (B,C,H,W).
    pub fn forward(self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Norm::None => x,
            Norm::Instance if host_ops::available(&x) => {
                host_ops::instance_norm(x, INSTANCE_NORM_EPS, false)
            }
            Norm::Instance => instance_norm(x),
        }
    }

    /// `relu(self.forward(x))`, in one pass for instance norm on the CPU.
    pub fn forward_relu(self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Norm::Instance if host_ops::available(&x) => {
                host_ops::instance_norm(x, INSTANCE_NORM_EPS, true)
            }
            _ => relu(self.forward(x)),
        }
    }
}

/// Per-sample, per-channel normalisation over the spatial dims with the
/// biased variance, as `nn.InstanceNorm2d(affine=False)`.
pub(crate) fn instance_norm(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let flat = x.reshape([b, c, h * w]);
    let (var, mean) = flat.clone().var_mean_bias(2);
    ((flat - mean) / (var + INSTANCE_NORM_EPS).sqrt()).reshape([b, c, h, w])
}

fn conv(device: &Device, c_in: usize, c_out: usize, kernel: usize, stride: usize) -> Conv2d {
    let p = kernel / 2;
    Conv2dConfig::new([c_in, c_out], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .init(device)
}

/// RAFT's ResidualBlock: conv3x3(stride) -> norm -> ReLU -> conv3x3 -> norm
/// -> ReLU, plus a 1x1 strided projection (+ norm) of the input when the
/// block downsamples.
#[derive(Module, Debug)]
pub struct ResidualBlock {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
    /// `downsample.0`: the 1x1 shortcut conv; empty for stride 1 (the
    /// reference's `nn.Sequential(conv, norm3)`, whose norm has no weights).
    pub downsample: Vec<Conv2d>,
}

impl ResidualBlock {
    pub fn new(device: &Device, c_in: usize, c_out: usize, stride: usize) -> Self {
        let downsample = if stride == 1 {
            vec![]
        } else {
            vec![conv(device, c_in, c_out, 1, stride)]
        };
        ResidualBlock {
            conv1: conv(device, c_in, c_out, 3, stride),
            conv2: conv(device, c_out, c_out, 3, 1),
            downsample,
        }
    }

    /// (B,C_in,H,W) -> (B,C_out,H/stride,W/stride).
    pub fn forward(&self, x: Tensor<4>, norm: Norm) -> Tensor<4> {
        let y = norm.forward_relu(conv2d(&self.conv1, x.clone()));
        let y = norm.forward_relu(conv2d(&self.conv2, y));
        let shortcut = match self.downsample.first() {
            Some(projection) => norm.forward(conv2d(projection, x)),
            None => x,
        };
        relu(shortcut + y)
    }
}

/// RAFT's BasicEncoder, base width 32, HR variant (output at 1/4 resolution).
#[derive(Module, Debug)]
pub struct BasicEncoder {
    /// 7x7 stride 2, 3 -> 32.
    pub conv1: Conv2d,
    /// Two blocks 32 -> 32, stride 1.
    pub layer1: Vec<ResidualBlock>,
    /// 32 -> 64 stride 2, then 64 -> 64 stride 1.
    pub layer2: Vec<ResidualBlock>,
    /// 1x1, 64 -> output_dim.
    pub conv2: Conv2d,
}

impl BasicEncoder {
    /// `output_dim`: 64 for `fnet` ([`FEATURE_DIM`]), 128 for `cnet`
    /// ([`CONTEXT_DIM`]).
    pub fn new(device: &Device, output_dim: usize) -> Self {
        BasicEncoder {
            conv1: conv(device, 3, 32, 7, 2),
            layer1: vec![
                ResidualBlock::new(device, 32, 32, 1),
                ResidualBlock::new(device, 32, 32, 1),
            ],
            layer2: vec![
                ResidualBlock::new(device, 32, 64, 2),
                ResidualBlock::new(device, 64, 64, 1),
            ],
            conv2: conv(device, 64, output_dim, 1, 1),
        }
    }

    /// (B,3,H,W) images in [-1,1] -> (B,output_dim,H/4,W/4). `norm` is
    /// [`Norm::Instance`] for the feature encoder, [`Norm::None`] for the
    /// context encoder.
    pub fn forward(&self, x: Tensor<4>, norm: Norm) -> Tensor<4> {
        let mut x = norm.forward_relu(conv2d(&self.conv1, x));
        for block in self.layer1.iter().chain(&self.layer2) {
            x = block.forward(x, norm);
        }
        conv2d(&self.conv2, x)
    }
}

/// Maps 8-bit image values (as f32, 0..255) to the network's [-1,1], in the
/// reference's order of operations (`2 * (images / 255.0) - 1.0`).
pub fn normalize_images<const D: usize>(images_0_255: Tensor<D>) -> Tensor<D> {
    (images_0_255 / 255.0) * 2.0 - 1.0
}

/// Splits the context encoder's output (B,128,h,w) into the initial GRU
/// state `net = tanh(first 64)` and the context input `inp = relu(last 64)`,
/// each (B,64,h,w).
pub fn split_context(out: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
    let c = out.dims()[1];
    let net = out.clone().narrow(1, 0, CONTEXT_SPLIT);
    let inp = out.narrow(1, CONTEXT_SPLIT, c - CONTEXT_SPLIT);
    (tanh(net), relu(inp))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::weights::load_checkpoint_prefix;
    use crate::tensor::parity::{Recorded, Vectors, check};
    use burn::tensor::TensorData;

    fn tensor4(r: &Recorded, shape: [usize; 4], device: &Device) -> Tensor<4> {
        Tensor::from_data(TensorData::new(r.data.clone(), shape), device)
    }

    fn to_vec(t: Tensor<4>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().expect("f32 tensor")
    }

    /// (1,V,3,H,W) u8 images of the vectors -> (V,3,H,W) in [-1,1].
    fn images(v: &Vectors, device: &Device) -> Tensor<4> {
        let r = v.get("input.images_u8");
        let [_, views, c, h, w] = [r.shape[0], r.shape[1], r.shape[2], r.shape[3], r.shape[4]];
        normalize_images(tensor4(r, [views, c, h, w], device))
    }

    fn encoders(device: &Device) -> (BasicEncoder, BasicEncoder) {
        let dir = crate::tensor::parity::parity_dir().expect("vectors were found");
        let path = dir.join("weights.safetensors");
        let mut fnet = BasicEncoder::new(device, FEATURE_DIM);
        let mut cnet = BasicEncoder::new(device, CONTEXT_DIM);
        load_checkpoint_prefix(&path, "module.fnet", &mut fnet).expect("fnet loads");
        load_checkpoint_prefix(&path, "module.cnet", &mut cnet).expect("cnet loads");
        (fnet, cnet)
    }

    #[test]
    fn residual_block_shapes() {
        let device = Device::flex();
        let block = ResidualBlock::new(&device, 32, 64, 2);
        assert_eq!(block.downsample.len(), 1);
        let y = block.forward(Tensor::zeros([2, 32, 9, 11], &device), Norm::Instance);
        assert_eq!(y.dims(), [2, 64, 5, 6]);
        let enc = BasicEncoder::new(&device, 64);
        assert_eq!(
            enc.forward(Tensor::zeros([1, 3, 16, 24], &device), Norm::None)
                .dims(),
            [1, 64, 4, 6]
        );
    }

    #[test]
    fn instance_norm_matches_definition() {
        let device = Device::flex();
        let x = Tensor::<4>::from_data(
            TensorData::new(
                (0..2 * 3 * 4 * 5)
                    .map(|i| ((i * 37) % 11) as f32)
                    .collect::<Vec<_>>(),
                [2, 3, 4, 5],
            ),
            &device,
        );
        let got = to_vec(Norm::Instance.forward(x.clone()));
        let data = to_vec(x);
        for (plane, chunk) in data.chunks(20).enumerate() {
            let mean = chunk.iter().map(|&v| v as f64).sum::<f64>() / 20.0;
            let var = chunk
                .iter()
                .map(|&v| (v as f64 - mean).powi(2))
                .sum::<f64>()
                / 20.0;
            for (i, &v) in chunk.iter().enumerate() {
                let want = (v as f64 - mean) / (var + 1e-5).sqrt();
                assert!(
                    (got[plane * 20 + i] as f64 - want).abs() < 1e-5,
                    "plane {plane} elem {i}"
                );
            }
        }
    }

    #[test]
    fn split_context_applies_tanh_and_relu() {
        let device = Device::flex();
        let out = Tensor::<4>::from_data(
            TensorData::new(
                (0..128).map(|i| i as f32 - 100.0).collect::<Vec<_>>(),
                [1, 128, 1, 1],
            ),
            &device,
        );
        let (net, inp) = split_context(out);
        let (net, inp) = (to_vec(net), to_vec(inp));
        assert_eq!((net.len(), inp.len()), (64, 64));
        assert!((net[0] - (-100f32).tanh()).abs() < 1e-7);
        assert_eq!(inp[0], 0.0); // -36 -> relu 0
        assert_eq!(inp[63], 27.0);
    }

    /// `fnet.out` for all 5 views and `cnet.out` on the reference view.
    fn encoder_parity(device: &Device, all_views: bool) {
        let Some(v) = Vectors::load("test_scale1") else {
            return;
        };
        let (fnet, cnet) = encoders(device);
        let x = images(&v, device);
        let expected = v.get("fnet.out");
        if all_views {
            check(
                "fnet.out",
                &to_vec(fnet.forward(x.clone(), Norm::Instance)),
                expected,
                1e-5,
            );
        } else {
            let per_view = expected.data.len() / expected.shape[1];
            let reference_view = Recorded {
                shape: vec![1, 64, 24, 32],
                data: expected.data[..per_view].to_vec(),
                data_f64: None,
            };
            check(
                "fnet.out[view 0]",
                &to_vec(fnet.forward(x.clone().narrow(0, 0, 1), Norm::Instance)),
                &reference_view,
                1e-5,
            );
        }
        check(
            "cnet.out",
            &to_vec(cnet.forward(x.narrow(0, 0, 1), Norm::None)),
            v.get("cnet.out"),
            1e-5,
        );
    }

    #[test]
    fn parity_encoders_flex() {
        encoder_parity(&Device::flex(), true);
    }

    #[cfg(feature = "gpu")]
    #[test]
    fn parity_encoders_wgpu() {
        use burn::tensor::DeviceKind;
        if crate::tensor::parity::parity_dir().is_none() {
            return;
        }
        let device = match Device::wgpu_options()
            .device_kind(DeviceKind::DefaultDevice)
            .init()
        {
            Ok(d) => d,
            // Another test of this binary already started the runtime (an adapter
            // was found then): reuse it.
            Err(burn::tensor::wgpu::WgpuInitError::Registration { .. }) => {
                Device::wgpu(DeviceKind::DefaultDevice)
            }
            Err(e) => {
                eprintln!("SKIPPED wgpu: {e}");
                return;
            }
        };
        eprintln!("wgpu device: {device:?}");
        encoder_parity(&device, false);
    }
}
