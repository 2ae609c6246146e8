//! The stitch's geometry as a kernel: every pixel of a reference view
//! projected with its depth into one source view, the source depth sampled
//! there (bilinear, zero outside) and the point projected back. In f32, on
//! any burn device: wgpu (one GPU thread per pixel, `fusion.dcc_stitch` on
//! a GPU) and the CPU, whose host loop [`reproject_host`] is the plain
//! statement of the kernel's semantics that the GPU kernel is tested
//! against. The exact path of the stitch (f64, `dcc_stitch.rs`
//! `Pair::reproject`) stays the CPU default; the parity tests hold this f32
//! path to the README's tolerances for fp32 implementations.
//!
//! A pair is folded into [`COEFFICIENTS`] numbers (`dcc_stitch.rs` `Pair`):
//! source pixel `p = d·A[x y 1] + a`, reprojected reference pixel
//! `q = ds·B[xs ys 1] + b`, reprojected depth `ds·(c·[xs ys 1]) + c0`, laid
//! out as A (row-major), a, B, b, c, c0. The result holds three planes of
//! the reference's pixels: distance in pixels, relative depth difference,
//! reprojected depth. Pixels without depth (`d <= 0`) give values the
//! stitch never reads.

use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Device, Tensor, TensorData};

use crate::tensor::flex::{contiguous_f32, slice};

/// Numbers per (reference, source) pair: A (9), a (3), B (9), b (3), c (3), c0.
pub const COEFFICIENTS: usize = 28;

/// The reprojection on a backend: `reference` (H, W) depth, `source`
/// (Hs, Ws) depth, `coefficients` ([`COEFFICIENTS`]) → (3, H, W).
#[backend_extension(Flex, Cube: cfg(feature = "gpu"))]
pub trait ReprojectBackend: Backend {
    fn reproject(
        reference: FloatTensor<Self>,
        source: FloatTensor<Self>,
        coefficients: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

impl ReprojectBackend for Flex {
    fn reproject(
        reference: FloatTensor<Self>,
        source: FloatTensor<Self>,
        coefficients: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let [r, s, k] = [reference, source, coefficients].map(contiguous_f32);
        let (rd, sd) = (r.shape().to_vec(), s.shape().to_vec());
        let mut coeffs = [0.0f32; COEFFICIENTS];
        for (c, v) in coeffs.iter_mut().zip(slice(&k)) {
            *c = *v;
        }
        let out = reproject_host(slice(&r), rd[1], slice(&s), sd[1], sd[0], &coeffs);
        FlexTensor::from_data(TensorData::new(out, [3, rd[0], rd[1]]))
    }
}

#[cfg(feature = "gpu")]
impl ReprojectBackend for burn_cubecl::CubeBackend {
    fn reproject(
        reference: FloatTensor<Self>,
        source: FloatTensor<Self>,
        coefficients: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        gpu::reproject_cube(reference, source, coefficients)
    }
}

/// Bilinear sample of `map` at (x, y) with zero outside, in f32 (the
/// semantics of `resample::sample_bilinear_zero`; non-finite positions
/// sample 0).
#[inline]
fn sample(map: &[f32], width: usize, height: usize, x: f32, y: f32) -> f32 {
    // NaN fails both comparisons; so do the infinities.
    if !(x > -1.0e30 && x < 1.0e30 && y > -1.0e30 && y < 1.0e30) {
        return 0.0;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    if x0 < -1.0 || y0 < -1.0 || x0 >= width as f32 || y0 >= height as f32 {
        return 0.0;
    }
    let (xi, yi) = (x0 as isize, y0 as isize);
    let at = |cx: isize, cy: isize| -> f32 {
        if cx < 0 || cy < 0 || cx >= width as isize || cy >= height as isize {
            0.0
        } else {
            map[cy as usize * width + cx as usize]
        }
    };
    (1.0 - fy) * ((1.0 - fx) * at(xi, yi) + fx * at(xi + 1, yi))
        + fy * ((1.0 - fx) * at(xi, yi + 1) + fx * at(xi + 1, yi + 1))
}

/// The kernel's semantics on the host: `reference` is `width` wide,
/// `source` `source_width` x `source_height`; returns the three planes.
pub fn reproject_host(
    reference: &[f32],
    width: usize,
    source: &[f32],
    source_width: usize,
    source_height: usize,
    k: &[f32; COEFFICIENTS],
) -> Vec<f32> {
    let n = reference.len();
    let mut out = vec![0.0f32; 3 * n];
    let (dist, rest) = out.split_at_mut(n);
    let (rel, depth) = rest.split_at_mut(n);
    for (i, &d) in reference.iter().enumerate() {
        let (x, y) = ((i % width) as f32, (i / width) as f32);
        let px = (k[0] * x + k[1] * y + k[2]) * d + k[9];
        let py = (k[3] * x + k[4] * y + k[5]) * d + k[10];
        let pz = (k[6] * x + k[7] * y + k[8]) * d + k[11];
        let (xs, ys) = (px / pz, py / pz);
        let ds = sample(source, source_width, source_height, xs, ys);
        let qx = (k[12] * xs + k[13] * ys + k[14]) * ds + k[21];
        let qy = (k[15] * xs + k[16] * ys + k[17]) * ds + k[22];
        let qz = (k[18] * xs + k[19] * ys + k[20]) * ds + k[23];
        let rep = (k[24] * xs + k[25] * ys + k[26]) * ds + k[27];
        let (xr, yr) = (qx / qz, qy / qz);
        dist[i] = ((xr - x) * (xr - x) + (yr - y) * (yr - y)).sqrt();
        rel[i] = (rep - d).abs() / d;
        depth[i] = rep;
    }
    out
}

/// One source of a reference view: its depth map at stitching resolution
/// and the pair's coefficients.
pub struct SourceMap<'a> {
    pub map: &'a [f32],
    pub width: usize,
    pub height: usize,
    pub coefficients: [f32; COEFFICIENTS],
}

/// Reproject the reference map (`width` x `height`) into every source on
/// `device`: per source, the three planes (see the module doc), in one
/// transfer back.
pub fn reproject_sources(
    device: &Device,
    reference: &[f32],
    width: usize,
    height: usize,
    sources: &[SourceMap],
) -> Result<Vec<Vec<f32>>, String> {
    if sources.is_empty() {
        return Ok(Vec::new());
    }
    let tensor = |v: &[f32], shape: Vec<usize>| {
        Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), device).into_dispatch()
    };
    let r = tensor(reference, vec![height, width]);
    let planes: Vec<Tensor<3>> = sources
        .iter()
        .map(|s| {
            Tensor::from_dispatch(<Dispatch as ReprojectBackend>::reproject(
                r.clone(),
                tensor(s.map, vec![s.height, s.width]),
                tensor(&s.coefficients, vec![1, COEFFICIENTS]),
            ))
        })
        .collect();
    let all = Tensor::cat(planes, 0)
        .try_into_data()
        .map_err(|e| format!("reading the reprojections from the device: {e:?}"))?
        .try_into_vec::<f32>()
        .map_err(|e| format!("reading the reprojections from the device: {e:?}"))?;
    let n = 3 * width * height;
    Ok(all.chunks(n).map(<[f32]>::to_vec).collect())
}

#[cfg(feature = "gpu")]
mod gpu {
    use burn::backend::tensor::FloatTensor;
    use burn::tensor::DType;
    use burn_cubecl::CubeBackend;
    use burn_cubecl::cubecl;
    use burn_cubecl::kernel::into_contiguous;
    use burn_cubecl::ops::numeric::empty_device_dtype;
    use burn_cubecl::tensor::CubeTensor;
    use cubecl::{calculate_cube_count_elemwise, prelude::*};

    #[cube]
    fn depth_at(map: &Tensor<f32>, cx: i32, cy: i32) -> f32 {
        let height = i32::cast_from(map.shape(0));
        let width = i32::cast_from(map.shape(1));
        let mut v = 0.0f32;
        if cx >= 0 && cy >= 0 && cx < width && cy < height {
            v = map[usize::cast_from(cy) * map.shape(1) + usize::cast_from(cx)];
        }
        v
    }

    /// One thread per reference pixel; the statement of
    /// [`super::reproject_host`] (same operations in the same order).
    #[cube(launch)]
    fn reproject_kernel(
        reference: &Tensor<f32>, // (H, W)
        source: &Tensor<f32>,    // (Hs, Ws)
        k: &Tensor<f32>,         // (1, 28)
        out: &mut Tensor<f32>,   // (3, H, W)
    ) {
        let i = ABSOLUTE_POS;
        let n = reference.len();
        if i >= n {
            terminate!();
        }
        let width = reference.shape(1);
        let x = f32::cast_from(i % width);
        let y = f32::cast_from(i / width);
        let d = reference[i];
        let px = (k[0] * x + k[1] * y + k[2]) * d + k[9];
        let py = (k[3] * x + k[4] * y + k[5]) * d + k[10];
        let pz = (k[6] * x + k[7] * y + k[8]) * d + k[11];
        let xs = px / pz;
        let ys = py / pz;
        let mut ds = 0.0f32;
        // NaN fails every comparison, so a non-finite position samples 0.
        if xs > -1.0e30f32 && xs < 1.0e30f32 && ys > -1.0e30f32 && ys < 1.0e30f32 {
            let x0 = xs.floor();
            let y0 = ys.floor();
            let fx = xs - x0;
            let fy = ys - y0;
            if x0 >= -1.0f32
                && y0 >= -1.0f32
                && x0 < f32::cast_from(source.shape(1))
                && y0 < f32::cast_from(source.shape(0))
            {
                let xi = i32::cast_from(x0);
                let yi = i32::cast_from(y0);
                let v00 = depth_at(source, xi, yi);
                let v10 = depth_at(source, xi + 1, yi);
                let v01 = depth_at(source, xi, yi + 1);
                let v11 = depth_at(source, xi + 1, yi + 1);
                ds = (1.0f32 - fy) * ((1.0f32 - fx) * v00 + fx * v10)
                    + fy * ((1.0f32 - fx) * v01 + fx * v11);
            }
        }
        let qx = (k[12] * xs + k[13] * ys + k[14]) * ds + k[21];
        let qy = (k[15] * xs + k[16] * ys + k[17]) * ds + k[22];
        let qz = (k[18] * xs + k[19] * ys + k[20]) * ds + k[23];
        let rep = (k[24] * xs + k[25] * ys + k[26]) * ds + k[27];
        let xr = qx / qz;
        let yr = qy / qz;
        out[i] = ((xr - x) * (xr - x) + (yr - y) * (yr - y)).sqrt();
        out[n + i] = (rep - d).abs() / d;
        out[2 * n + i] = rep;
    }

    pub fn reproject_cube(
        reference: FloatTensor<CubeBackend>,
        source: FloatTensor<CubeBackend>,
        coefficients: FloatTensor<CubeBackend>,
    ) -> FloatTensor<CubeBackend> {
        let [reference, source, k]: [CubeTensor; 3] =
            [reference, source, coefficients].map(into_contiguous);
        let dims = reference.meta.shape().clone();
        let (h, w) = (dims[0], dims[1]);
        let out = empty_device_dtype(
            reference.client.clone(),
            reference.device.clone(),
            [3, h, w].into(),
            DType::F32,
        );
        let n = h * w;
        let cube_dim = CubeDim::new(&reference.client, n);
        let cube_count = calculate_cube_count_elemwise(&reference.client, n, cube_dim);
        reproject_kernel::launch(
            &out.client,
            cube_count,
            cube_dim,
            reference.into_tensor_arg(),
            source.into_tensor_arg(),
            k.into_tensor_arg(),
            out.clone().into_tensor_arg(),
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A pair of a tilted plane seen from two cameras, with the reference's
    /// border pixels projecting outside the source.
    fn pair() -> (Vec<f32>, usize, usize, Vec<f32>, [f32; COEFFICIENTS]) {
        let (w, h) = (40usize, 30usize);
        let reference: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                if i % 97 == 5 {
                    0.0
                } else {
                    600.0 + 2.0 * x - 1.5 * y
                }
            })
            .collect();
        let source: Vec<f32> = (0..w * h)
            .map(|i| 610.0 + 1.9 * (i % w) as f32 - 1.4 * (i / w) as f32)
            .collect();
        let k = [
            1.01, 0.02, -3.0, -0.01, 0.99, 1.5, 1e-5, -2e-5, 1.0, 30.0, -20.0, 4.0, 0.98, -0.02,
            2.5, 0.01, 1.01, -1.0, -1e-5, 2e-5, 1.0, -28.0, 19.0, -3.5, -1e-5, 2e-5, 1.0, -4.0,
        ];
        (reference, w, h, source, k)
    }

    #[test]
    fn host_planes_hold_distance_relative_error_and_depth() {
        let (r, w, h, s, k) = pair();
        let out = reproject_host(&r, w, &s, w, h, &k);
        let n = w * h;
        assert_eq!(out.len(), 3 * n);
        // No depth: no finite relative difference.
        assert!(!out[n + 5].is_finite());
        // A pixel in the middle reprojects near itself and to a nearby depth.
        let i = 15 * w + 20;
        assert!(out[i].is_finite() && out[i] < 10.0, "dist {}", out[i]);
        assert!(out[n + i] < 0.1, "rel {}", out[n + i]);
        assert!((out[2 * n + i] - r[i]).abs() / r[i] < 0.1);
    }

    #[test]
    fn flex_device_runs_the_host_loop() {
        let (r, w, h, s, k) = pair();
        let expected = reproject_host(&r, w, &s, w, h, &k);
        let source = SourceMap {
            map: &s,
            width: w,
            height: h,
            coefficients: k,
        };
        let got = reproject_sources(&Device::flex(), &r, w, h, &[source]).expect("flex");
        assert_eq!(got.len(), 1);
        assert_eq!(
            got[0].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            expected.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    /// The wgpu kernel against the host loop (lavapipe on CI): the same
    /// operations, up to the GPU's rounding (fused multiply-adds).
    #[cfg(feature = "gpu")]
    #[test]
    fn gpu_kernel_matches_host_loop() {
        let dev = match crate::tensor::device::gpu_burn_device() {
            Ok(d) => d,
            Err(e) => {
                eprintln!("SKIPPED wgpu reprojection: {e}");
                return;
            }
        };
        let (r, w, h, s, k) = pair();
        let expected = reproject_host(&r, w, &s, w, h, &k);
        let sources: Vec<SourceMap> = (0..2)
            .map(|_| SourceMap {
                map: &s,
                width: w,
                height: h,
                coefficients: k,
            })
            .collect();
        let got = reproject_sources(&dev, &r, w, h, &sources).expect("wgpu");
        assert_eq!(got.len(), 2);
        for planes in &got {
            for (i, (a, b)) in planes.iter().zip(&expected).enumerate() {
                // Pixels without depth are never read.
                if r[i % (w * h)] <= 0.0 {
                    continue;
                }
                let tol = 1e-4 * b.abs().max(1.0);
                assert!((a - b).abs() <= tol, "element {i}: {a}, expected {b}");
            }
        }
    }
}
