use super::*;
use crate::tensor::parity::{Recorded, Vectors, check, host_f32};
use burn::tensor::Distribution;

fn tensor<const D: usize>(r: &Recorded, device: &Device) -> Tensor<D> {
    r.try_tensor(device).expect("rank of the recorded tensor")
}

/// Element `t` along the first axis of a recorded tensor.
fn index(r: &Recorded, t: usize) -> Recorded {
    let per = r.data.len() / r.shape[0];
    Recorded {
        shape: r.shape[1..].to_vec(),
        data: r.data[t * per..(t + 1) * per].to_vec(),
        data_f64: None,
    }
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    host_f32(t).expect("f32 data")
}

/// Deterministic values in [-1, 1).
fn noise(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn scene_projections(v: &Vectors, device: &Device) -> Vec<Projection> {
    pair_projections(
        tensor(v.get("internal.poses_scaled"), device),
        tensor(v.get("internal.intrinsics_quarter"), device),
    )
    .expect("invertible reference camera")
}

/// The stage-0 pyramid of the recorded scene (features from `fnet.out`).
fn stage0_pyramid(v: &Vectors, dev: &Device, neighbours: Neighbours) -> CorrelationPyramid {
    let hyp = Hypotheses::first_stage(
        dev,
        1,
        24,
        32,
        FIRST_STAGE_HYPOTHESIS_COUNT,
        FIRST_STAGE_INCREMENT,
    );
    CorrelationPyramid::build(
        &per_view(&tensor(v.get("fnet.out"), dev)),
        &scene_projections(v, dev),
        hyp,
        PYRAMID_LEVELS,
        LOOKUP_RADIUS,
        neighbours,
    )
    .expect("consistent shapes")
}

/// The wgpu device, or `None` (with a SKIPPED message) without an adapter.
#[cfg(feature = "gpu")]
fn wgpu_device() -> Option<Device> {
    match Device::wgpu_options()
        .device_kind(burn::tensor::DeviceKind::DefaultDevice)
        .init()
    {
        Ok(d) => Some(d),
        Err(e) => {
            eprintln!("SKIPPED wgpu: {e:?}");
            None
        }
    }
}

/// Level 0 (B=1, N, D, h, w) in the recorded (N, h, w, D) order.
fn recorded_order(level: Tensor<5>) -> Vec<f32> {
    host(level.permute([0, 1, 3, 4, 2]))
}

#[test]
fn direct_corr_forward_matches_reference() {
    let Some(v) = Vectors::load("directcorr") else {
        return;
    };
    let dev = Device::flex();
    for (name, kernel) in [("fused", Kernel::Auto), ("composed", Kernel::Composed)] {
        let corr = direct_corr_with(
            tensor(v.get("fmap1"), &dev),
            tensor(v.get("fmap2"), &dev),
            tensor(v.get("coords"), &dev),
            kernel,
        );
        check(
            &format!("directcorr.corr ({name})"),
            &host(corr),
            v.get("corr"),
            1e-5,
        );
    }
}

#[test]
fn direct_corr_backward_matches_reference_and_leaves_coords_alone() {
    let Some(v) = Vectors::load("directcorr") else {
        return;
    };
    let dev = Device::flex().autodiff();
    let fmap1 = tensor::<4>(v.get("fmap1"), &dev).require_grad();
    let fmap2 = tensor::<4>(v.get("fmap2"), &dev).require_grad();
    let coords = tensor::<5>(v.get("coords"), &dev).require_grad();
    let corr = direct_corr(fmap1.clone(), fmap2.clone(), coords.clone());
    let grads = (corr * tensor::<5>(v.get("grad_corr"), &dev))
        .sum()
        .backward();
    check(
        "directcorr.grad_fmap1",
        &host(fmap1.grad(&grads).expect("fmap1 gradient")),
        v.get("grad_fmap1"),
        1e-5,
    );
    check(
        "directcorr.grad_fmap2",
        &host(fmap2.grad(&grads).expect("fmap2 gradient")),
        v.get("grad_fmap2"),
        1e-5,
    );
    assert!(v.get("grad_coords").data.iter().all(|&g| g == 0.0));
    if let Some(g) = coords.grad(&grads) {
        assert!(
            host(g).iter().all(|&x| x == 0.0),
            "no gradient may flow into coords"
        );
    }
}

#[test]
fn projection_matches_stage0_coords() {
    let Some(v) = Vectors::load("test_scale1") else {
        return;
    };
    let dev = Device::flex();
    let projections = scene_projections(&v, &dev);
    let hyp = Hypotheses::first_stage(
        &dev,
        1,
        24,
        32,
        FIRST_STAGE_HYPOTHESIS_COUNT,
        FIRST_STAGE_INCREMENT,
    );
    assert_eq!(
        host(hyp.origin.clone()),
        v.get("stage0.disps_origin").data,
        "stage-0 origin is 32 * incr exactly"
    );
    let coords: Vec<Tensor<5>> = projections[..2]
        .iter()
        .map(|p| {
            let (x, y) = p
                .pixels(hyp.values(0..64))
                .expect("one matrix per batch element");
            Tensor::stack(vec![x, y], 4)
        })
        .collect();
    let expected = v.get("stage0.directcorr_coords");
    let got = host(Tensor::cat(coords, 0));
    check("stage0.directcorr_coords", &got, expected, 1e-5);
    // The clamped far-away points set max|ref|; also report the in-map error.
    let worst = got
        .iter()
        .zip(&expected.data)
        .filter(|(_, e)| e.abs() < 100.0)
        .map(|(a, e)| (a - e).abs())
        .fold(0f32, f32::max);
    eprintln!("stage0.directcorr_coords: max abs error over |ref| < 100 px: {worst:.3e} px");
    assert!(worst < 1e-3);
}

#[test]
fn stage0_pyramid_and_lookups_match_reference() {
    let Some(v) = Vectors::load("test_scale1") else {
        return;
    };
    let dev = Device::flex();
    let pyramid = stage0_pyramid(&v, &dev, Neighbours::Each);
    let sizes: Vec<usize> = pyramid.levels.iter().map(|l| l.dims()[2]).collect();
    assert_eq!(sizes, [64, 32, 16]);
    check(
        "stage0.corr_pyramid0",
        &recorded_order(pyramid.levels[0].clone()),
        v.get("stage0.corr_pyramid0"),
        1e-4,
    );

    let lookup0 = pyramid.lookup(Tensor::zeros([1, 1, 24, 32], &dev));
    assert_eq!(lookup0.dims(), [1, 4, 33, 24, 32]);
    check("lookup.iter0", &host(lookup0), v.get("lookup.iter0"), 1e-4);
    let disp3 = tensor::<4>(&index(v.get("iter.disp"), 3), &dev);
    check(
        "lookup.iter4",
        &host(pyramid.lookup(disp3)),
        v.get("lookup.iter4"),
        1e-4,
    );
}

#[test]
fn stage1_pyramid_and_lookup_match_reference() {
    let Some(v) = Vectors::load("test_scale1") else {
        return;
    };
    let dev = Device::flex();
    let disp7 = index(v.get("iter.disp"), 7);
    let origin = match v.tensors.get("stage1.disps_origin") {
        Some(o) => tensor::<5>(o, &dev).reshape([1, 1, 24, 32]),
        None => tensor::<4>(&disp7, &dev),
    };
    let count = cascade_hypothesis_count(LOOKUP_RADIUS, PYRAMID_LEVELS);
    assert_eq!(count, 44);
    let hyp = Hypotheses::around(origin, count, SECOND_STAGE_INCREMENT);
    let pyramid = CorrelationPyramid::build(
        &per_view(&tensor(v.get("fnet.out"), &dev)),
        &scene_projections(&v, &dev),
        hyp,
        PYRAMID_LEVELS,
        LOOKUP_RADIUS,
        Neighbours::Each,
    )
    .expect("consistent shapes");
    let sizes: Vec<usize> = pyramid.levels.iter().map(|l| l.dims()[2]).collect();
    assert_eq!(sizes, [44, 22, 11]);
    check(
        "stage1.corr_pyramid0",
        &recorded_order(pyramid.levels[0].clone()),
        v.get("stage1.corr_pyramid0"),
        1e-4,
    );
    check(
        "lookup.iter8",
        &host(pyramid.lookup(tensor(&disp7, &dev))),
        v.get("lookup.iter8"),
        1e-4,
    );
}

/// Building the mean over neighbours into the volume gives what the
/// reference's mean over the lookups gives.
#[test]
fn mean_volume_equals_mean_of_neighbour_lookups() {
    let Some(v) = Vectors::load("test_scale1") else {
        return;
    };
    let dev = Device::flex();
    let (each, mean) = (
        stage0_pyramid(&v, &dev, Neighbours::Each),
        stage0_pyramid(&v, &dev, Neighbours::Mean),
    );
    assert_eq!(mean.levels[0].dims(), [1, 1, 64, 24, 32]);
    check(
        "stage0.corr_pyramid0 (mean over neighbours)",
        &recorded_order(mean.levels[0].clone()),
        &v.get("stage0.corr_pyramid0").mean_over_axis(0),
        1e-4,
    );
    let agg = [Aggregation::Mean];
    for t in [0, 3, 7] {
        let disp = tensor::<4>(&index(v.get("iter.disp"), t), &dev);
        let per_neighbour = host(aggregate(each.lookup(disp.clone()), &agg).expect("mean"));
        let reduced = host(aggregate(mean.lookup(disp), &agg).expect("mean"));
        let expected = Recorded::flat(per_neighbour);
        check(
            &format!("mean lookup at iteration {t}"),
            &reduced,
            &expected,
            1e-5,
        );
    }
    assert!(matches!(
        CorrelationPyramid::build(
            &per_view(&tensor::<5>(v.get("fnet.out"), &dev).narrow(1, 0, 1)),
            &[],
            Hypotheses::first_stage(&dev, 1, 24, 32, 64, FIRST_STAGE_INCREMENT),
            3,
            5,
            Neighbours::Mean,
        ),
        Err(CorrelationError::NoNeighbour)
    ));
}

/// A neighbour that sees none of the reference's hypotheses: the volume
/// is exactly 0 (defined, finite), and so are its lookups.
#[test]
fn neighbour_seeing_nothing_gives_an_all_zero_volume() {
    let dev = Device::flex();
    let (fref, fnbr, _, hyp) = synthetic_pair(&dev);
    let k = Matrix3::new(5.0, 0.0, 3.1, 0.0, 5.5, 2.4, 0.0, 0.0, 1.0);
    let far = Matrix4::new(
        1.0, 0.0, 0.0, 1e7, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0,
    );
    let p = pixel_projection(&k, &Matrix4::identity(), &k, &far).expect("invertible");
    let projection = Projection {
        nbr_pixel_from_ref_pixel: vec![p, p],
    };
    for kernel in [Kernel::Auto, Kernel::Composed] {
        let v =
            correlation_volume_with(fref.clone(), fnbr.clone(), &projection, &hyp, kernel, None)
                .expect("shapes");
        assert!(host(v).iter().all(|&x| x == 0.0), "{kernel:?}");
    }
}

/// A small synthetic pair: a camera translated sideways and forwards, so the
/// sweep crosses the map border.
fn synthetic_pair(dev: &Device) -> (Tensor<4>, Tensor<4>, Projection, Hypotheses) {
    let (b, c, h, w) = (2, 5, 6, 7);
    let fref = Tensor::<4>::from_data(TensorData::new(noise(b * c * h * w, 1), [b, c, h, w]), dev);
    let fnbr = Tensor::<4>::from_data(TensorData::new(noise(b * c * h * w, 2), [b, c, h, w]), dev);
    let k = Matrix3::new(5.0, 0.0, 3.1, 0.0, 5.5, 2.4, 0.0, 0.0, 1.0);
    let pose_ref = Matrix4::new(
        1.0, 0.0, 0.0, 0.3, 0.0, 1.0, 0.0, -0.2, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0,
    );
    let matrices = [(300.0, 40.0), (-250.0, -30.0)]
        .iter()
        .map(|&(tx, tz)| {
            let pose = Matrix4::new(
                1.0, 0.0, 0.05, tx, 0.0, 1.0, 0.0, 10.0, -0.05, 0.0, 1.0, tz, 0.0, 0.0, 0.0, 1.0,
            );
            pixel_projection(&k, &pose_ref, &k, &pose).expect("invertible")
        })
        .collect();
    let origin = Tensor::<4>::from_data(
        TensorData::new(
            noise(b * h * w, 3)
                .iter()
                .map(|n| 0.004 + 0.001 * n)
                .collect::<Vec<f32>>(),
            [b, 1, h, w],
        ),
        dev,
    );
    (
        fref,
        fnbr,
        Projection {
            nbr_pixel_from_ref_pixel: matrices,
        },
        Hypotheses::around(origin, 12, 0.0003),
    )
}

/// Scalar f64 transcription of the reference: project, bilinear with zero
/// padding, dot of the features divided by 8.
#[test]
fn fused_and_composed_volumes_match_scalar_loop() {
    let dev = Device::flex();
    let (fref, fnbr, projection, hyp) = synthetic_pair(&dev);
    let [b, c, h, w] = fref.dims();
    assert!(sampled_dot::fused_available(&dev, fref.dtype()));
    let fused =
        host(correlation_volume(fref.clone(), fnbr.clone(), &projection, &hyp).expect("shapes"));
    let composed = host(
        correlation_volume_composed(fref.clone(), fnbr.clone(), &projection, &hyp, None)
            .expect("shapes"),
    );
    let (fr, fnb, origin) = (host(fref), host(fnbr), host(hyp.origin.clone()));
    let at = |f: &[f32], bi: usize, ci: usize, y: usize, x: usize| {
        f[((bi * c + ci) * h + y) * w + x] as f64 / 8.0
    };
    let mut expected = Vec::new();
    let mut inside = 0;
    for bi in 0..b {
        let p = projection.nbr_pixel_from_ref_pixel[bi];
        for k in 0..hyp.count {
            for y in 0..h {
                for x in 0..w {
                    let d = origin[(bi * h + y) * w + x] as f64 + hyp.offset(k) as f64;
                    let q = p * nalgebra::Vector4::new(x as f64, y as f64, 1.0, d);
                    let (u, v) = (
                        (q[0] / q[2]).clamp(-1e4, 1e4),
                        (q[1] / q[2]).clamp(-1e4, 1e4),
                    );
                    let (u0, v0) = (u.floor(), v.floor());
                    let mut sum = 0.0;
                    for (cy, wy) in [(v0, 1.0 - (v - v0)), (v0 + 1.0, v - v0)] {
                        for (cx, wx) in [(u0, 1.0 - (u - u0)), (u0 + 1.0, u - u0)] {
                            if cx < 0.0 || cy < 0.0 || cx > (w - 1) as f64 || cy > (h - 1) as f64 {
                                continue;
                            }
                            inside += 1;
                            let dot: f64 = (0..c)
                                .map(|ci| {
                                    at(&fr, bi, ci, y, x)
                                        * at(&fnb, bi, ci, cy as usize, cx as usize)
                                })
                                .sum();
                            sum += wy * wx * dot;
                        }
                    }
                    expected.push(sum as f32);
                }
            }
        }
    }
    let total = 4 * b * hyp.count * h * w;
    assert!(
        inside > total / 10 && inside < total,
        "the sweep should cross the border ({inside} of {total} corners inside)"
    );
    let expected = Recorded {
        shape: vec![b, hyp.count, h, w],
        data: expected,
        data_f64: None,
    };
    check("fused volume vs scalar loop", &fused, &expected, 1e-5);
    check("composed volume vs scalar loop", &composed, &expected, 1e-5);
}

/// The fused kernel's hand-written backward against autodiff through the
/// composed op, on a sweep that crosses the border.
#[test]
fn fused_gradients_match_composed() {
    let dev = Device::flex().autodiff();
    let (fref, fnbr, projection, hyp) = synthetic_pair(&dev);
    let [b, _, h, w] = fref.dims();
    let weights = Tensor::<4>::from_data(
        TensorData::new(noise(b * hyp.count * h * w, 9), [b, hyp.count, h, w]),
        &dev,
    );
    let grads_of = |kernel: Kernel| {
        let r = fref.clone().require_grad();
        let n = fnbr.clone().require_grad();
        let volume = correlation_volume_with(r.clone(), n.clone(), &projection, &hyp, kernel, None)
            .expect("shapes");
        let g = (volume.clone() * weights.clone()).sum().backward();
        (
            host(volume),
            host(r.grad(&g).expect("reference gradient")),
            host(n.grad(&g).expect("neighbour gradient")),
        )
    };
    let (fv, fr, fnb) = grads_of(Kernel::Auto);
    let (cv, cr, cnb) = grads_of(Kernel::Composed);
    let rec = Recorded::flat;
    check("fused vs composed volume (autodiff)", &fv, &rec(cv), 1e-5);
    check("fused vs composed d/d reference", &fr, &rec(cr), 1e-5);
    check("fused vs composed d/d neighbour", &fnb, &rec(cnb), 1e-5);
}

/// Positions that are not finite (a camera plane at depth 0) contribute 0.
#[test]
fn fused_kernel_treats_non_finite_positions_as_outside() {
    let dev = Device::flex();
    let reference = Tensor::<3>::ones([1, 2, 3], &dev);
    let neighbour = Tensor::<4>::ones([1, 2, 2, 3], &dev);
    let x = Tensor::<3>::from_data(
        TensorData::new(vec![f32::NAN, 0.5, f32::INFINITY, 0.0], [1, 2, 2]),
        &dev,
    );
    let y = Tensor::<3>::from_data(
        TensorData::new(vec![0.5, f32::NAN, 0.0, 0.0], [1, 2, 2]),
        &dev,
    );
    let out = host(sampled_dot::sampled_dot(reference, neighbour, x, y));
    assert_eq!(out, [0.0, 0.0, 0.0, 3.0]);
}

#[test]
fn chunking_does_not_change_the_volume() {
    let dev = Device::flex();
    let (fref, fnbr, projection, hyp) = synthetic_pair(&dev);
    let whole = host(
        correlation_volume_composed(fref.clone(), fnbr.clone(), &projection, &hyp, None)
            .expect("shapes"),
    );
    for chunk in [1, 5, 12, 100] {
        let chunked = host(
            correlation_volume_composed(fref.clone(), fnbr.clone(), &projection, &hyp, Some(chunk))
                .expect("shapes"),
        );
        assert_eq!(chunked, whole, "chunk {chunk}");
    }
}

#[test]
fn pyramid_pools_pairs_and_floors_odd_counts() {
    let dev = Device::flex();
    let (b, n, d, h, w) = (1, 2, 44, 2, 3);
    let values = noise(b * n * d * h * w, 4);
    let volume = Tensor::<5>::from_data(TensorData::new(values.clone(), [b, n, d, h, w]), &dev);
    let hyp = Hypotheses::first_stage(&dev, b, h, w, d, 1.0);
    let pyramid = CorrelationPyramid::from_volume(volume, hyp, 3, 5);
    let sizes: Vec<usize> = pyramid.levels.iter().map(|l| l.dims()[2]).collect();
    assert_eq!(sizes, [44, 22, 11]);
    let level1 = host(pyramid.levels[1].clone());
    let at = |ni: usize, k: usize, p: usize| values[(ni * d + k) * h * w + p];
    for ni in 0..n {
        for k in 0..22 {
            for p in 0..h * w {
                let want = (at(ni, 2 * k, p) + at(ni, 2 * k + 1, p)) / 2.0;
                assert!((level1[(ni * 22 + k) * h * w + p] - want).abs() < 1e-6);
            }
        }
    }
    assert_eq!(pyramid.levels[2].dims(), [1, 2, 11, 2, 3]);
    // 11 -> 5 floors.
    assert_eq!(pool_hypotheses(pyramid.levels[2].clone()).dims()[2], 5);
}

/// The fused CPU lookup equals the composed one exactly (same f32
/// operations), over images, neighbours, levels, borders and disparities
/// far outside the hypotheses.
#[test]
fn fused_lookup_matches_composed() {
    let dev = Device::flex();
    let (b, n, d, h, w) = (2, 3, 16, 5, 7);
    let volume = Tensor::<5>::random([b, n, d, h, w], Distribution::Uniform(-1.0, 1.0), &dev);
    let origin = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(0.0, 0.2), &dev);
    let hyp = Hypotheses {
        origin,
        count: d,
        increment: 0.013,
    };
    let pyramid = CorrelationPyramid::from_volume(volume, hyp, 3, 4);
    let disparity = Tensor::<4>::random([b, 1, h, w], Distribution::Uniform(-0.3, 0.5), &dev);
    assert!(crate::net::host_ops::available(&disparity));
    let fused = host(pyramid.lookup(disparity.clone()));
    let index = pyramid.level0_index(disparity);
    let composed = host(pyramid.lookup_composed(index, b, h, w));
    assert_eq!(fused.len(), b * n * 27 * h * w);
    assert_eq!(fused, composed);
}

/// With volume value = hypothesis index, a lookup returns its own sampling
/// position where both corners are inside and the zero-padded blend at the
/// border.
#[test]
fn lookup_interpolates_linearly_with_zero_padding() {
    let dev = Device::flex();
    let (d, radius) = (8usize, 2usize);
    let ramp: Vec<f32> = (0..d).map(|k| k as f32).collect();
    let volume = Tensor::<5>::from_data(TensorData::new(ramp, [1, 1, d, 1, 1]), &dev);
    let hyp = Hypotheses::first_stage(&dev, 1, 1, 1, d, 0.5);
    let pyramid = CorrelationPyramid::from_volume(volume, hyp, 2, radius);
    assert_eq!(pyramid.lookup_channels(), 10);
    // origin = 4 * 0.5 = 2; disparity 3.35 -> c = (3.35 - 2) / 0.5 + 4 = 6.7.
    let out = host(pyramid.lookup(Tensor::from_data(
        TensorData::new(vec![3.35f32], [1, 1, 1, 1]),
        &dev,
    )));
    let level = |p: f64, last: f64, value: &dyn Fn(f64) -> f64| {
        let (i0, f) = (p.floor(), p - p.floor());
        let v = |i: f64| if i < 0.0 || i > last { 0.0 } else { value(i) };
        v(i0) * (1.0 - f) + v(i0 + 1.0) * f
    };
    let c = 6.7;
    for (t, got) in out[..5].iter().enumerate() {
        let want = level(c + t as f64 - 2.0, 7.0, &|i| i);
        assert!(
            (*got as f64 - want).abs() < 1e-5,
            "level 0 tap {t}: {got} vs {want}"
        );
    }
    // Level 1 holds 0.5, 2.5, 4.5, 6.5 at 0..3.
    for (t, got) in out[5..].iter().enumerate() {
        let want = level(c / 2.0 + t as f64 - 2.0, 3.0, &|i| 2.0 * i + 0.5);
        assert!(
            (*got as f64 - want).abs() < 1e-5,
            "level 1 tap {t}: {got} vs {want}"
        );
    }
    // Below the origin the index is clamped at 0.
    let low = host(pyramid.lookup(Tensor::from_data(
        TensorData::new(vec![-5.0f32], [1, 1, 1, 1]),
        &dev,
    )));
    assert_eq!(&low[..5], &[0.0, 0.0, 0.0, 1.0, 2.0]);
}

#[test]
fn aggregations_stack_in_the_given_order() {
    let dev = Device::flex();
    // N = 3 neighbours, 2 channels, 1 pixel.
    let frames = Tensor::<5>::from_data(
        TensorData::new(vec![1.0f32, -2.0, 3.0, 0.0, 5.0, 4.0], [1, 3, 2, 1, 1]),
        &dev,
    );
    let order: Vec<Aggregation> = ["mean", "max", "std"]
        .iter()
        .map(|s| s.parse().expect("known"))
        .collect();
    let out = aggregate(frames.clone(), &order).expect("non-empty");
    assert_eq!(out.dims(), [1, 6, 1, 1]);
    let got = host(out);
    let std = |x: [f64; 3]| {
        let m = x.iter().sum::<f64>() / 3.0;
        (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 3.0).sqrt()
    };
    let want = [
        3.0,
        2.0 / 3.0,
        5.0,
        4.0,
        std([1.0, 3.0, 5.0]),
        std([-2.0, 0.0, 4.0]),
    ];
    for (g, w) in got.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    // Neighbours that agree exactly (all zero: nobody sees the
    // hypothesis) still give finite gradients through the std.
    let ad = Device::flex().autodiff();
    let same = Tensor::<5>::zeros([1, 2, 2, 1, 1], &ad).require_grad();
    let grads = aggregate(same.clone(), &[Aggregation::Std])
        .expect("non-empty")
        .sum()
        .backward();
    let g = same.grad(&grads).expect("gradient");
    assert!(
        g.into_data().iter::<f32>().all(f32::is_finite),
        "std gradient at zero variance"
    );
    let two = aggregate(frames.clone(), &[Aggregation::Max, Aggregation::Mean]).expect("non-empty");
    for (g, w) in host(two).iter().zip([5.0, 4.0, 3.0, 2.0 / 3.0]) {
        assert!((*g as f64 - w).abs() < 1e-6);
    }
    assert_eq!(
        "median".parse::<Aggregation>().unwrap_err().to_string(),
        "unknown aggregation `median` (one of \"mean\", \"max\", \"std\")"
    );
    assert!(matches!(
        aggregate(frames, &[]),
        Err(CorrelationError::NoAggregation)
    ));
}

#[test]
fn singular_reference_camera_is_an_error() {
    let dev = Device::flex();
    let poses = Tensor::<4>::zeros([1, 2, 4, 4], &dev);
    let ks = Tensor::<4>::zeros([1, 2, 3, 3], &dev);
    assert!(matches!(
        pair_projections(poses, ks),
        Err(CorrelationError::SingularCamera { batch: 0, view: 0 })
    ));
    let bad = pair_projections(
        Tensor::zeros([1, 2, 3, 4], &dev),
        Tensor::zeros([1, 2, 3, 3], &dev),
    );
    assert!(matches!(bad, Err(CorrelationError::Shape(_))));
}

/// The wgpu kernel against the composed op on the same device, on a sweep
/// that crosses the border (lavapipe on CI).
#[cfg(feature = "gpu")]
#[test]
fn gpu_kernel_matches_composed() {
    let Some(dev) = wgpu_device() else {
        return;
    };
    assert!(sampled_dot::fused_available(&dev, burn::tensor::DType::F32));
    let (fref, fnbr, projection, hyp) = synthetic_pair(&dev);
    let fused =
        host(correlation_volume(fref.clone(), fnbr.clone(), &projection, &hyp).expect("shapes"));
    let composed =
        host(correlation_volume_composed(fref, fnbr, &projection, &hyp, None).expect("shapes"));
    let expected = Recorded::flat(composed);
    check("wgpu kernel vs composed", &fused, &expected, 1e-5);
    assert!(
        !sampled_dot::fused_available(&dev.autodiff(), burn::tensor::DType::F32),
        "autodiff on wgpu runs the composed op"
    );
}

/// The stage-0 pyramid and the iteration-0 lookup on wgpu (lavapipe on CI).
#[cfg(feature = "gpu")]
#[test]
fn stage0_pyramid_and_lookup_on_wgpu() {
    let Some(v) = Vectors::load("test_scale1") else {
        return;
    };
    let Some(dev) = wgpu_device() else {
        return;
    };
    let pyramid = stage0_pyramid(&v, &dev, Neighbours::Each);
    check(
        "wgpu stage0.corr_pyramid0",
        &recorded_order(pyramid.levels[0].clone()),
        v.get("stage0.corr_pyramid0"),
        1e-4,
    );
    check(
        "wgpu lookup.iter0",
        &host(pyramid.lookup(Tensor::zeros([1, 1, 24, 32], &dev))),
        v.get("lookup.iter0"),
        1e-4,
    );
}
