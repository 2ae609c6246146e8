//! Fused elementwise ops of the network for CPU inference: each is one
//! multithreaded pass over its tensors where the burn composition it
//! replaces makes several single-threaded passes, each with a fresh output
//! buffer (instance norm alone is a mean, a variance, a subtraction, a
//! square root, a division and then a ReLU).
//!
//! They run on the CPU backend without autodiff (inference); under autodiff
//! (training) and on wgpu the burn compositions run, and they stay the
//! reference: the tests compare the two. Values are computed as the
//! compositions compute them (same operations in the same order, f32),
//! except instance norm's statistics, accumulated in f64 (the composition
//! accumulates in f32), and the GRU's sigmoid and tanh, vectorized
//! polynomials within a few ulp of libm's ([`crate::net::vmath`]); the
//! differences are within the parity tolerances.

use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;
use std::mem::MaybeUninit;

use crate::net::vmath::{sigmoid, tanh, vectorized_fn};
use crate::tensor::device::on_cpu;
use crate::tensor::flex::{contiguous_f32, slice};

/// Whether the fused ops run for `t`: f32 on the CPU, no autodiff, and
/// not turned off with `MVSFLOW_FUSED=0` (to compare against the
/// compositions in one session, or to rule the fused ops out).
pub fn available<const D: usize>(t: &Tensor<D>) -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let on = *ON.get_or_init(|| std::env::var("MVSFLOW_FUSED").as_deref() != Ok("0"));
    let device = t.device();
    on && t.dtype() == DType::F32 && on_cpu(&device) && !device.is_autodiff()
}

/// The ops, on the CPU backend.
#[backend_extension(Flex)]
pub trait HostOps: Backend {
    /// Instance norm of (B, C, H, W) over each plane (biased variance,
    /// `eps`), then ReLU when `relu`.
    fn instance_norm(x: FloatTensor<Self>, eps: f64, relu: bool) -> FloatTensor<Self>;
    /// The ConvGRU's gates: `zr` + `pre` (both (B, 2·N, H, W)) the
    /// pre-activations of z and r, `h` (B, N, H, W) the state, `hx` (B, N +
    /// C, H, W) the state and the input: (B, N + N + C, H, W) = [σ(z) |
    /// σ(r)·h | hx without h].
    fn gru_gates(
        zr: FloatTensor<Self>,
        pre: FloatTensor<Self>,
        h: FloatTensor<Self>,
        hx: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// The ConvGRU's new state `h + z·(tanh(q + pre) − h)`, all (B, N, H, W).
    fn gru_blend(
        h: FloatTensor<Self>,
        z: FloatTensor<Self>,
        q: FloatTensor<Self>,
        pre: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
    /// One pyramid level's lookup: `index` (B, 1, H, W) the hypothesis
    /// index at level 0, `level` (B, N, D, H, W); (B, N, 2R+1, H, W) with
    /// tap t sampled at `index / 2^l + t − R`, linear along D, zero outside.
    fn pyramid_lookup(
        index: FloatTensor<Self>,
        level: FloatTensor<Self>,
        level_index: usize,
        radius: usize,
    ) -> FloatTensor<Self>;
}

/// Values per parallel piece of the elementwise ops.
const PIECE: usize = 1 << 14;

fn output(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// A vector of `len` values written by `fill` (not zeroed first: the
/// outputs are tens of megabytes, and zeroing would be one more pass).
/// `fill` gets the whole uninitialised buffer and must write every value.
fn written(len: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    fill(&mut v.spare_capacity_mut()[..len]);
    // SAFETY: `fill` wrote all `len` values (each op below writes every
    // element of its output exactly once).
    unsafe { v.set_len(len) };
    v
}

impl HostOps for Flex {
    fn instance_norm(x: FloatTensor<Self>, eps: f64, relu: bool) -> FloatTensor<Self> {
        let x = contiguous_f32(x);
        let shape = x.shape().to_vec();
        let plane = shape[2] * shape[3];
        let src = slice(&x);
        let out = written(src.len(), |out| {
            if plane > 0 {
                out.par_chunks_mut(plane)
                    .zip(src.par_chunks(plane))
                    .for_each(|(dst, src)| instance_norm_plane(src, dst, eps, relu));
            }
        });
        output(out, shape)
    }

    fn gru_gates(
        zr: FloatTensor<Self>,
        pre: FloatTensor<Self>,
        h: FloatTensor<Self>,
        hx: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let [zr, pre, h, hx] = [zr, pre, h, hx].map(contiguous_f32);
        let (zs, hs, xs) = (zr.shape().to_vec(), h.shape().to_vec(), hx.shape().to_vec());
        let (b, n, c, plane) = (hs[0], hs[1], xs[1] - hs[1], hs[2] * hs[3]);
        assert!(
            zs[1] == 2 * n && xs[1] >= n && zs[0] == b && xs[0] == b && pre.shape().to_vec() == zs,
            "gru_gates: zr {zs:?}, pre {:?}, h {hs:?}, hx {xs:?}",
            pre.shape().to_vec()
        );
        let (zr, pre, h, hx) = (slice(&zr), slice(&pre), slice(&h), slice(&hx));
        let per_image = (2 * n + c) * plane;
        let out = written(b * per_image, |out| {
            for (i, image) in out.chunks_mut(per_image.max(1)).enumerate() {
                let (z, rest) = image.split_at_mut(n * plane);
                let (rh, x) = rest.split_at_mut(n * plane);
                let zr = &zr[i * 2 * n * plane..][..2 * n * plane];
                let pre = &pre[i * 2 * n * plane..][..2 * n * plane];
                let h = &h[i * n * plane..][..n * plane];
                let (zs, rs) = zr.split_at(n * plane);
                let (pz, pr) = pre.split_at(n * plane);
                z.par_chunks_mut(PIECE)
                    .zip(zs.par_chunks(PIECE).zip(pz.par_chunks(PIECE)))
                    .for_each(|(d, (s, p))| sigmoid_of_sum(d, s, p));
                rh.par_chunks_mut(PIECE)
                    .zip(rs.par_chunks(PIECE).zip(pr.par_chunks(PIECE)))
                    .zip(h.par_chunks(PIECE))
                    .for_each(|((d, (r, p)), h)| sigmoid_of_sum_times(d, r, p, h));
                let src = &hx[(i * (n + c) + n) * plane..][..c * plane];
                for (d, &s) in x.iter_mut().zip(src) {
                    d.write(s);
                }
            }
        });
        output(out, vec![b, 2 * n + c, hs[2], hs[3]])
    }

    fn gru_blend(
        h: FloatTensor<Self>,
        z: FloatTensor<Self>,
        q: FloatTensor<Self>,
        pre: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let [h, z, q, pre] = [h, z, q, pre].map(contiguous_f32);
        let shape = h.shape().to_vec();
        assert!(
            [&z, &q, &pre].iter().all(|t| t.shape().to_vec() == shape),
            "gru_blend: shapes differ"
        );
        let (h, z, q, pre) = (slice(&h), slice(&z), slice(&q), slice(&pre));
        let out = written(h.len(), |out| {
            out.par_chunks_mut(PIECE)
                .zip(h.par_chunks(PIECE).zip(pre.par_chunks(PIECE)))
                .zip(z.par_chunks(PIECE).zip(q.par_chunks(PIECE)))
                .for_each(|((d, (h, p)), (z, q))| blend(d, h, p, z, q));
        });
        output(out, shape)
    }

    fn pyramid_lookup(
        index: FloatTensor<Self>,
        level: FloatTensor<Self>,
        level_index: usize,
        radius: usize,
    ) -> FloatTensor<Self> {
        let [index, level] = [index, level].map(contiguous_f32);
        let s = level.shape().to_vec();
        let shape = [s[0], s[1], s[2], s[3], s[4]];
        let (i, l) = (slice(&index), slice(&level));
        assert_eq!(
            i.len(),
            s[0] * s[3] * s[4],
            "pyramid_lookup: index {:?}",
            index.shape()
        );
        let len = s[0] * s[1] * (2 * radius + 1) * s[3] * s[4];
        let out = written(len, |out| {
            lookup_level(i, l, shape, level_index, radius, out)
        });
        output(out, vec![s[0], s[1], 2 * radius + 1, s[3], s[4]])
    }
}

/// [`HostOps::pyramid_lookup`] on host slices: for every pixel the same
/// f32 operations as the composed lookup (`pyramid.rs`), in its order.
fn lookup_level(
    index: &[f32],
    level: &[f32],
    shape: [usize; 5],
    level_index: usize,
    radius: usize,
    out: &mut [MaybeUninit<f32>],
) {
    let [_, n, count, h, w] = shape;
    let plane = h * w;
    let samples = 2 * radius + 1;
    let scale = (1u64 << level_index) as f32;
    let last = count as i64 - 1;
    // One piece per (image, neighbour, tap): a plane of the output.
    out.par_chunks_mut(plane.max(1))
        .enumerate()
        .for_each(|(piece, dst)| {
            let (bn, t) = (piece / samples, piece % samples);
            let image = bn / n.max(1);
            let tap = t as f32 - radius as f32;
            let volume = &level[bn * count * plane..][..count * plane];
            let index = &index[image * plane..][..plane];
            for (p, d) in dst.iter_mut().enumerate() {
                let position = index[p] / scale + tap;
                let i0 = position.floor();
                let frac = position - i0;
                let i0 = i0 as i64;
                let at = |i: i64, weight: f32| {
                    let inside = (0..=last).contains(&i);
                    let v = volume[i.clamp(0, last) as usize * plane + p];
                    v * if inside { weight } else { 0.0 }
                };
                d.write(at(i0, -frac + 1.0) + at(i0 + 1, frac));
            }
        });
}

vectorized_fn! {
    /// `d = σ(s + p)`.
    fn sigmoid_of_sum(d: &mut [MaybeUninit<f32>], s: &[f32], p: &[f32]) {
        for ((d, &s), &p) in d.iter_mut().zip(s).zip(p) {
            d.write(sigmoid(s + p));
        }
    }
}

vectorized_fn! {
    /// `d = σ(r + p)·h`.
    fn sigmoid_of_sum_times(d: &mut [MaybeUninit<f32>], r: &[f32], p: &[f32], h: &[f32]) {
        for (((d, &r), &p), &h) in d.iter_mut().zip(r).zip(p).zip(h) {
            d.write(sigmoid(r + p) * h);
        }
    }
}

vectorized_fn! {
    /// The GRU's new state `d = h + z·(tanh(q + p) − h)`.
    fn blend(d: &mut [MaybeUninit<f32>], h: &[f32], p: &[f32], z: &[f32], q: &[f32]) {
        for ((((d, &h), &p), &z), &q) in d.iter_mut().zip(h).zip(p).zip(z).zip(q) {
            d.write(h + z * (tanh(q + p) - h));
        }
    }
}

fn instance_norm_plane(src: &[f32], dst: &mut [MaybeUninit<f32>], eps: f64, relu: bool) {
    let n = src.len() as f64;
    let mean = src.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = src
        .iter()
        .map(|&v| {
            let d = v as f64 - mean;
            d * d
        })
        .sum::<f64>()
        / n;
    let (mean, std) = (mean as f32, (var + eps).sqrt() as f32);
    for (d, &v) in dst.iter_mut().zip(src) {
        let y = (v - mean) / std;
        d.write(if relu { y.max(0.0) } else { y });
    }
}

/// Instance norm (then ReLU when `relu`) of `x`; call where [`available`].
pub fn instance_norm(x: Tensor<4>, eps: f64, relu: bool) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as HostOps>::instance_norm(
        x.into_dispatch(),
        eps,
        relu,
    ))
}

/// [`HostOps::gru_gates`]; call where [`available`].
pub fn gru_gates(zr: Tensor<4>, pre: Tensor<4>, h: Tensor<4>, hx: Tensor<4>) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as HostOps>::gru_gates(
        zr.into_dispatch(),
        pre.into_dispatch(),
        h.into_dispatch(),
        hx.into_dispatch(),
    ))
}

/// [`HostOps::pyramid_lookup`]; call where [`available`].
pub fn pyramid_lookup(
    index: Tensor<4>,
    level: Tensor<5>,
    level_index: usize,
    radius: usize,
) -> Tensor<5> {
    Tensor::from_dispatch(<Dispatch as HostOps>::pyramid_lookup(
        index.into_dispatch(),
        level.into_dispatch(),
        level_index,
        radius,
    ))
}

/// [`HostOps::gru_blend`]; call where [`available`].
pub fn gru_blend(h: Tensor<4>, z: Tensor<4>, q: Tensor<4>, pre: Tensor<4>) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as HostOps>::gru_blend(
        h.into_dispatch(),
        z.into_dispatch(),
        q.into_dispatch(),
        pre.into_dispatch(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::activation::relu;
    use burn::tensor::{Device, Distribution};

    #[test]
    fn instance_norm_matches_composition() {
        let device = Device::flex();
        // A plane offset far from zero: the variance must not cancel.
        let x =
            Tensor::<4>::random([2, 3, 11, 17], Distribution::Uniform(-1.0, 1.0), &device) + 40.0;
        assert!(available(&x));
        for with_relu in [false, true] {
            let ours = instance_norm(x.clone(), 1e-5, with_relu).into_data();
            let mut reference = crate::net::encoder::instance_norm(x.clone());
            if with_relu {
                reference = relu(reference);
            }
            let worst = crate::tensor::max_abs_difference(&ours, &reference.into_data());
            let a = ours.try_to_vec::<f32>().unwrap();
            // f64 statistics against f32 ones of values near 40.
            assert!(worst < 1e-4, "relu {with_relu}: worst difference {worst}");
            if with_relu {
                assert!(a.iter().all(|&v| v >= 0.0));
            }
        }
    }

    #[test]
    fn gates_lay_out_z_rh_and_x() {
        let device = Device::flex();
        let t = |v: Vec<f32>, c| Tensor::<4>::from_data(TensorData::new(v, [1, c, 1, 2]), &device);
        // N = 1, C = 2: zr = [z | r] (its second half in `pre`), h, hx =
        // [h | x0 x1].
        let zr = t(vec![0.0, 100.0, -101.0, -1.0], 2);
        let pre = t(vec![0.0, 0.0, 1.0, 1.0], 2);
        let h = t(vec![3.0, 5.0], 1);
        let hx = t(vec![3.0, 5.0, 7.0, 8.0, 9.0, 10.0], 3);
        let out = gru_gates(zr, pre, h, hx).into_data();
        assert_eq!(out.shape().to_vec(), vec![1, 4, 1, 2]);
        let v = out.try_to_vec::<f32>().unwrap();
        assert_eq!(&v[..2], &[0.5, 1.0]); // σ(z)
        assert!(v[2].abs() < 1e-30 && v[3] == 2.5, "σ(r)·h: {:?}", &v[2..4]); // r = -100, 0
        assert_eq!(&v[4..], &[7.0, 8.0, 9.0, 10.0]); // x
    }
}
