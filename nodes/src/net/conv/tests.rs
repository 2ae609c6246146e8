use burn::nn::conv::Conv2dConfig;
use burn::tensor::Device;

use super::*;
use crate::tensor::parity::{Recorded, check};

fn values(t: Tensor<4>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("f32")
}

/// (x dims, c_out, kernel, stride, pad, dilation, bias)
type ConvCase = ([usize; 4], usize, usize, usize, usize, usize, bool);

/// The fast path against burn's convolution over kernel sizes, strides,
/// padding, dilation, bias and batch, including a tiled case.
#[test]
fn fast_conv_matches_burn() {
    let device = Device::flex();
    let cases: &[ConvCase] = &[
        // (x dims, c_out, kernel, stride, pad, dilation, bias)
        ([2, 3, 17, 23], 5, 7, 2, 3, 1, true),
        ([1, 8, 12, 10], 6, 3, 1, 1, 1, true),
        ([1, 8, 12, 10], 6, 3, 2, 1, 1, false),
        ([2, 5, 9, 11], 4, 1, 1, 0, 1, true),
        ([1, 4, 9, 11], 3, 1, 2, 0, 1, true),
        ([1, 3, 15, 13], 2, 3, 1, 2, 2, true),
        ([1, 2, 8, 9], 3, 5, 1, 0, 1, true),
        ([1, 300, 40, 50], 3, 3, 1, 1, 1, true), // k * pixels > one tile
        // Shapes the direct kernel takes (c_out >= 8): full and partial
        // channel blocks, row ends inside a pixel block, strides, dilation.
        ([1, 9, 13, 17], 16, 3, 1, 1, 1, true),
        ([2, 5, 11, 7], 20, 3, 1, 1, 1, false),
        ([1, 3, 23, 29], 32, 7, 2, 3, 1, true),
        ([1, 8, 40, 12], 16, 3, 1, 1, 1, true), // stride 1 in bands
        ([1, 6, 14, 19], 37, 3, 2, 1, 1, true),
        ([1, 4, 15, 13], 8, 3, 1, 2, 2, true),
        ([1, 12, 9, 10], 24, 1, 2, 0, 1, true),
        ([1, 241, 12, 16], 64, 3, 1, 1, 1, true),
        // Strides 2 and 3 with dilation, output rows past 8 pixels.
        ([1, 16, 13, 29], 32, 3, 2, 1, 2, true),
        ([1, 8, 14, 20], 16, 3, 3, 1, 1, true),
        // The pointwise kernel: a short last block of 6 channels, a short
        // last tile and pixel block, several tiles, a stride.
        ([2, 33, 7, 9], 64, 1, 1, 0, 1, true),
        ([1, 20, 12, 23], 13, 1, 1, 0, 1, false),
        ([1, 32, 15, 21], 64, 1, 2, 0, 1, true),
        // Winograd (3x3, stride 1, padding 1, >= 32 channels each side):
        // sizes that are not multiples of the tile (partial tiles at the ends), a 1x1 image,
        // several jobs along a tile row, a short last block of 6 channels.
        ([2, 49, 9, 11], 50, 3, 1, 1, 1, true),
        ([1, 48, 1, 1], 48, 3, 1, 1, 1, false),
        ([1, 48, 5, 150], 53, 3, 1, 1, 1, true),
        ([1, 64, 4, 34], 256, 3, 1, 1, 1, true),
        ([2, 32, 13, 10], 32, 3, 1, 1, 1, true),
        // Just under the Winograd threshold: the direct kernel.
        ([1, 31, 9, 10], 32, 3, 1, 1, 1, true),
    ];
    for &(dims, c_out, k, s, p, d, bias) in cases {
        let conv = Conv2dConfig::new([dims[1], c_out], [k, k])
            .with_stride([s, s])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_dilation([d, d])
            .with_bias(bias)
            .init(&device);
        let x = Tensor::<4>::random(
            dims,
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        assert!(fast_geometry(&conv, &x).is_some(), "{dims:?} k{k}");
        let expected = values(conv.forward(x.clone()));
        let expected = Recorded {
            shape: vec![expected.len()],
            data: expected,
            data_f64: None,
        };
        for path in [ConvPath::Auto, ConvPath::Direct, ConvPath::Gemm] {
            let got = values(conv2d_path(&conv, x.clone(), path));
            check(
                &format!("conv {path:?} {dims:?} -> {c_out}, k{k} s{s} p{p} d{d}"),
                &got,
                &expected,
                1e-5,
            );
        }
    }
}

/// Winograd's F(2x2, 3x3) and F(4x4, 3x3) on the network's gate, head and
/// motion shapes, called directly (so a change of the dispatch cannot route
/// around them), against burn's convolution.
#[test]
fn winograd_matches_burn() {
    if !direct::available() {
        eprintln!("winograd_matches_burn: skipped, this CPU has no AVX2 and FMA");
        return;
    }
    let device = Device::flex();
    let cases: &[([usize; 4], usize)] = &[
        ([1, 241, 7, 9], 128),
        ([2, 64, 6, 5], 256),
        ([1, 64, 11, 140], 64),
        // Jobs across tile rows (12 x 10 and 6 x 5 tiles, two images).
        ([2, 64, 23, 19], 64),
        // Sizes that are not multiples of 4 (partial tiles at the ends),
        // a tile row longer than a job.
        ([1, 64, 10, 150], 64),
        ([1, 48, 3, 2], 48),
    ];
    for &(dims, c_out) in cases {
        let conv = Conv2dConfig::new([dims[1], c_out], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let x = Tensor::<4>::random(
            dims,
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let g = fast_geometry(&conv, &x).expect("fast geometry");
        assert!(winograd::suits(&g), "{dims:?} -> {c_out}");
        let bias = conv.bias.as_ref().expect("bias").val().into_data();
        let bias = bias.try_into_vec::<f32>().expect("f32");
        let expected = values(conv.forward(x.clone()));
        let expected = Recorded {
            shape: vec![expected.len()],
            data: expected,
            data_f64: None,
        };
        let (input, weight) = (values(x.clone()), values(conv.weight.val()));
        for variant in [&winograd::F2, &winograd::F4] {
            let m = variant.m;
            let got = winograd::conv2d_winograd_with(variant, &input, &weight, Some(&bias), &g);
            check(
                &format!("winograd F({m}x{m}) {dims:?} -> {c_out}"),
                &got,
                &expected,
                1e-5,
            );
            let generic =
                winograd::conv2d_winograd_generic(variant, &input, &weight, Some(&bias), &g);
            check(
                &format!("winograd F({m}x{m}) generic {dims:?} -> {c_out}"),
                &generic,
                &expected,
                1e-5,
            );
        }
    }
}

/// Under autodiff the fast convolution's output and gradients (input,
/// weight, bias) equal burn's differentiable convolution.
#[test]
fn autodiff_conv_gradients_match_burn() {
    let device = Device::flex().autodiff();
    let cases: &[ConvCase] = &[
        ([2, 3, 17, 23], 5, 7, 2, 3, 1, true),
        ([1, 8, 12, 10], 6, 3, 1, 1, 1, true),
        ([1, 8, 12, 10], 6, 3, 2, 1, 1, false),
        ([2, 5, 9, 11], 4, 1, 1, 0, 1, true),
        ([1, 3, 15, 13], 2, 3, 1, 2, 2, true),
        ([1, 4, 8, 9], 3, 1, 2, 0, 1, true),
        // Stride 1 with at least 8 input channels: dX by the direct kernel.
        ([2, 16, 9, 11], 9, 3, 1, 2, 2, true),
        ([1, 20, 6, 7], 5, 1, 1, 0, 1, false),
        ([1, 12, 7, 10], 17, 3, 1, 1, 1, true),
        // A 1x1 whose dX is the pointwise kernel (Wᵀ · dY) with a tail.
        ([2, 20, 9, 13], 9, 1, 1, 0, 1, true),
        // Winograd forward and dX (both sides >= 32 channels), odd sizes.
        ([2, 56, 9, 13], 50, 3, 1, 1, 1, true),
        ([1, 32, 11, 9], 32, 3, 1, 1, 1, false),
    ];
    for &(dims, c_out, k, s, p, d, bias) in cases {
        let conv = Conv2dConfig::new([dims[1], c_out], [k, k])
            .with_stride([s, s])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .with_dilation([d, d])
            .with_bias(bias)
            .init(&device);
        let x0 = Tensor::<4>::random(
            dims,
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let run = |fast: bool| {
            let x = x0.clone().detach().require_grad();
            let y = if fast {
                assert!(fast_geometry(&conv, &x).is_some());
                conv2d(&conv, x.clone())
            } else {
                conv.forward(x.clone())
            };
            // A non-uniform output gradient.
            let wgt = Tensor::<4>::ones(y.dims(), &device).cumsum(3);
            let grads = (y.clone() * wgt).sum().backward();
            let mut out = vec![values(y.inner())];
            out.push(values(x.grad(&grads).expect("dx")));
            out.push(values(conv.weight.val().grad(&grads).expect("dw")));
            if let Some(b) = &conv.bias {
                let db = b.val().grad(&grads).expect("db");
                out.push(db.into_data().try_into_vec::<f32>().expect("f32"));
            }
            out
        };
        let (want, got) = (run(false), run(true));
        for (i, (w, g)) in want.into_iter().zip(got).enumerate() {
            let name = ["y", "dx", "dw", "db"][i];
            check(
                &format!("{name} {dims:?} -> {c_out}, k{k} s{s} p{p} d{d}"),
                &g,
                &Recorded {
                    shape: vec![w.len()],
                    data: w,
                    data_f64: None,
                },
                1e-5,
            );
        }
    }
}

/// Convolutions stacked into one (the GRU's z and r gates) give each
/// convolution's own output, and under autodiff each one's gradients.
#[test]
fn stacked_convs_equal_separate_ones() {
    for device in [Device::flex(), Device::flex().autodiff()] {
        let make = |c_out| {
            Conv2dConfig::new([7, c_out], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(&device)
        };
        let (a, b) = (make(4), make(5));
        let x0 = Tensor::<4>::random(
            [2, 7, 9, 11],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let run = |stacked: bool| {
            let x = if device.is_autodiff() {
                x0.clone().detach().require_grad()
            } else {
                x0.clone()
            };
            let ys = if stacked {
                conv2d_stacked(&[&a, &b], x.clone())
            } else {
                vec![a.forward(x.clone()), b.forward(x.clone())]
            };
            let mut out: Vec<Vec<f32>> = ys.iter().map(|y| values(y.clone())).collect();
            if device.is_autodiff() {
                // Different weights per output, so the two gradients differ.
                let loss = ys[0].clone().sum() + (ys[1].clone() * 2.0).powf_scalar(2.0).sum();
                let grads = loss.backward();
                out.push(values(x.grad(&grads).expect("dx")));
                out.push(values(a.weight.val().grad(&grads).expect("dwa")));
                out.push(values(b.weight.val().grad(&grads).expect("dwb")));
            }
            out
        };
        let (want, got) = (run(false), run(true));
        assert_eq!(want.len(), got.len());
        for (i, (w, g)) in want.into_iter().zip(got).enumerate() {
            check(
                &format!("stacked output {i} (autodiff {})", device.is_autodiff()),
                &g,
                &Recorded {
                    shape: vec![w.len()],
                    data: w,
                    data_f64: None,
                },
                1e-5,
            );
        }
    }
}

/// The direct weight gradient equals im2col + GEMM's (the reference) over
/// strides, dilation, padding, batch, channel counts that leave short
/// groups, blocks and item chunks, and a 241-channel input like the GRU's.
#[test]
fn direct_weight_gradient_matches_gemm() {
    if !direct_available() {
        eprintln!("skipped: this CPU has no AVX2+FMA, so the direct kernel never runs");
        return;
    }
    // (batch, c_in, height, width, c_out, kernel, stride, pad, dilation)
    let cases: &[[usize; 9]] = &[
        [1, 3, 17, 23, 32, 7, 2, 3, 1],
        [2, 9, 13, 17, 16, 3, 1, 1, 1],
        [1, 5, 11, 7, 20, 3, 1, 1, 1],
        [1, 6, 14, 19, 37, 3, 2, 1, 1],
        [2, 4, 15, 13, 8, 3, 1, 2, 2],
        [1, 12, 9, 10, 24, 1, 2, 0, 1],
        [1, 241, 12, 16, 128, 3, 1, 1, 1],
        [1, 64, 8, 9, 1, 3, 1, 1, 1],
        [1, 16, 13, 29, 24, 3, 2, 1, 2],
        [2, 8, 14, 20, 16, 3, 3, 1, 1],
    ];
    let mut seed = 7u32;
    let mut random = |n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| {
                seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (seed >> 8) as f32 / (1u32 << 23) as f32 - 1.0
            })
            .collect()
    };
    for &[batch, c_in, height, width, c_out, k, s, p, d] in cases {
        let g = square(batch, c_in, (height, width), c_out, k, s, p, d);
        let x = random(batch * c_in * height * width);
        let w = random(c_out * c_in * k * k);
        let dy = random(batch * c_out * g.out_h * g.out_w);
        let (_, want, _) = gemm::conv2d_grads_host(&x, &w, &dy, &g, false, false);
        let (_, got, _) = gemm::conv2d_grads_host(&x, &w, &dy, &g, false, true);
        check(
            &format!("dw {batch}x{c_in}x{height}x{width} -> {c_out}, k{k} s{s} p{p} d{d}"),
            &got,
            &Recorded {
                shape: vec![want.len()],
                data: want,
                data_f64: None,
            },
            1e-5,
        );
    }
}

/// The direct kernel's bands: the network's stride-2 encoder layers and a
/// long stride-1 image run in bands of output rows, a stride-1 3x3 on
/// short images or with rows too large for L2 blocks the whole image (its
/// bands would block more than 1.25 times the input).
#[test]
fn direct_bands_where_they_pay() {
    let g = |c_in, height, width, c_out, k: usize, stride| {
        square(1, c_in, (height, width), c_out, k, stride, k / 2, 1)
    };
    let bands = super::direct::band_rows;
    assert_eq!(bands(&g(3, 384, 512, 32, 7, 2)), Some(29));
    assert_eq!(bands(&g(32, 192, 256, 64, 3, 2)), Some(5));
    assert_eq!(bands(&g(8, 40, 12, 16, 3, 1)), Some(10));
    assert_eq!(bands(&g(32, 192, 256, 32, 3, 1)), Some(9));
    assert_eq!(bands(&g(8, 12, 10, 6, 3, 1)), None);
    assert_eq!(bands(&g(300, 40, 50, 3, 3, 1)), None);
}

/// The geometry of a square `k` x `k` convolution with `stride`, padding
/// `pad` and dilation `d` on both axes.
#[allow(clippy::too_many_arguments)]
fn square(
    batch: usize,
    c_in: usize,
    (height, width): (usize, usize),
    c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
    d: usize,
) -> Geometry {
    let out = |n: usize| (n + 2 * pad - d * (k - 1) - 1) / stride + 1;
    Geometry {
        batch,
        c_in,
        height,
        width,
        c_out,
        kh: k,
        kw: k,
        stride: [stride, stride],
        dilation: [d, d],
        pad: [pad, pad],
        out_h: out(height),
        out_w: out(width),
    }
}
