//! The CPU kernels of the fused correlation sampling (flex): forward and both gradients, blocked over pixels, with run-time dispatched SIMD dot products and a portable fallback.

use super::*;

pub(super) fn tensor(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// The geometry shared by the three kernels.
#[derive(Clone, Copy)]
pub(super) struct Dims {
    pub(super) batch: usize,
    pub(super) hypotheses: usize,
    pub(super) pixels: usize,
    pub(super) channels: usize,
    pub(super) height: usize,
    pub(super) width: usize,
}

impl Dims {
    pub(super) fn new(reference: &[usize], neighbour: &[usize], x: &[usize]) -> Self {
        assert!(
            reference.len() == 3
                && neighbour.len() == 4
                && x.len() == 3
                && reference[0] == neighbour[0]
                && reference[0] == x[0]
                && reference[1] == x[2]
                && reference[2] == neighbour[3],
            "sampled_dot: reference {reference:?} (B, P, C), neighbour {neighbour:?} (B, H2, W2, C), positions {x:?} (B, K, P)"
        );
        Dims {
            batch: reference[0],
            hypotheses: x[1],
            pixels: reference[1],
            channels: reference[2],
            height: neighbour[1],
            width: neighbour[2],
        }
    }

    /// Index of `(b, k, p)` in a (B, K, P) tensor.
    pub(super) fn bkp(&self, b: usize, k: usize, p: usize) -> usize {
        (b * self.hypotheses + k) * self.pixels + p
    }
}

/// The four bilinear corners of `(x, y)` as (row in the neighbour map, weight),
/// `None` for a corner outside the map or a non-finite position.
#[inline(always)]
pub(super) fn corners(x: f32, y: f32, d: &Dims) -> [Option<(usize, f32)>; 4] {
    let mut out = [None; 4];
    if !(x.is_finite() && y.is_finite()) {
        return out;
    }
    let (x0, y0) = (x.floor(), y.floor());
    let (dx, dy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    for (i, (iy, ix)) in [(0i64, 0i64), (0, 1), (1, 0), (1, 1)]
        .into_iter()
        .enumerate()
    {
        let (cx, cy) = (x0 + ix, y0 + iy);
        if cx < 0 || cy < 0 || cx >= d.width as i64 || cy >= d.height as i64 {
            continue;
        }
        let wx = if ix == 0 { 1.0 - dx } else { dx };
        let wy = if iy == 0 { 1.0 - dy } else { dy };
        out[i] = Some((cy as usize * d.width + cx as usize, wy * wx));
    }
    out
}

/// Dots of recently used neighbour rows: consecutive hypotheses of one pixel
/// often share corners (fine cascade stages step well under a pixel).
pub(super) struct DotCache {
    pub(super) rows: [usize; 8],
    pub(super) dots: [f32; 8],
    pub(super) next: usize,
}

impl DotCache {
    pub(super) fn new() -> Self {
        DotCache {
            rows: [usize::MAX; 8],
            dots: [0.0; 8],
            next: 0,
        }
    }

    /// The dot of neighbour row `row`, computing it with `dot_portable(a,
    /// b)` on a miss. No closure: a closure called from the
    /// `multiversion!` wrappers is compiled for the baseline CPU and not
    /// inlined into them (perf showed the dot products in SSE, a fifth
    /// of a 640x480 scene's time), whereas this inlines into each
    /// wrapper's `target_feature` code.
    #[inline(always)]
    pub(super) fn dot(&mut self, row: usize, a: &[f32], b: &[f32]) -> f32 {
        if let Some(i) = self.rows.iter().position(|&r| r == row) {
            return self.dots[i];
        }
        let d = dot_portable(a, b);
        self.rows[self.next] = row;
        self.dots[self.next] = d;
        self.next = (self.next + 1) % 8;
        d
    }
}

/// Per-row coefficients of one pixel, merging repeats of recent rows.
pub(super) struct RowWeights {
    pub(super) entries: Vec<(usize, f32)>,
}

impl RowWeights {
    /// The neighbour rows pixel `p` of batch `b` samples over all
    /// hypotheses, each with its summed `grad * bilinear weight`.
    #[inline(always)]
    pub(super) fn collect(
        &mut self,
        d: &Dims,
        x: &[f32],
        y: &[f32],
        grad: &[f32],
        b: usize,
        p: usize,
    ) {
        self.entries.clear();
        for k in 0..d.hypotheses {
            let at = d.bkp(b, k, p);
            let g = grad[at];
            if g == 0.0 {
                continue;
            }
            for (row, w) in corners(x[at], y[at], d).into_iter().flatten() {
                self.add(row, g * w);
            }
        }
    }

    #[inline(always)]
    pub(super) fn add(&mut self, row: usize, w: f32) {
        let n = self.entries.len();
        for e in self.entries[n.saturating_sub(8)..].iter_mut().rev() {
            if e.0 == row {
                e.1 += w;
                return;
            }
        }
        self.entries.push((row, w));
    }
}

#[inline(always)]
pub(super) fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    // 32 independent sums: two AVX-512 or four AVX2 accumulators.
    let mut acc = [0.0f32; 32];
    let (ca, cb) = (a.chunks_exact(32), b.chunks_exact(32));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..32 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
pub(super) fn axpy_portable(acc: &mut [f32], a: f32, x: &[f32]) {
    for (o, v) in acc.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// Instruction sets the kernels are compiled for; chosen once per call.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Isa {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Isa {
    /// The best instruction set this CPU has.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }
}

/// Defines `$name(isa, args..)` that runs `$body` compiled for `isa`.
macro_rules! multiversion {
    ($name:ident, $generic:ident, ($($arg:ident : $ty:ty),*)) => {
        fn $name(isa: Isa, $($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $generic($($arg),*)
                }
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) {
                    $generic($($arg),*)
                }
                match isa {
                    // SAFETY: `Isa::detect` saw the CPU features these were compiled for.
                    Isa::Avx2 => return unsafe { avx2($($arg),*) },
                    Isa::Avx512 => return unsafe { avx512($($arg),*) },
                    Isa::Portable => {}
                }
            }
            let _ = isa;
            $generic($($arg),*)
        }
    };
}

/// Forward for pixels `q0..q0 + out.len() / K` (q = b * P + p); `out` is
/// (pixels, K) pixel-major.
#[inline(always)]
pub(super) fn forward_block(
    d: &Dims,
    reference: &[f32],
    neighbour: &[f32],
    x: &[f32],
    y: &[f32],
    q0: usize,
    out: &mut [f32],
) {
    let (k_count, c) = (d.hypotheses, d.channels);
    for (i, row_out) in out.chunks_exact_mut(k_count).enumerate() {
        let q = q0 + i;
        let (b, p) = (q / d.pixels, q % d.pixels);
        let r = &reference[q * c..][..c];
        let nbr = &neighbour[b * d.height * d.width * c..][..d.height * d.width * c];
        let mut cache = DotCache::new();
        for (k, o) in row_out.iter_mut().enumerate() {
            let at = d.bkp(b, k, p);
            let mut total: Option<f32> = None;
            for (row, w) in corners(x[at], y[at], d).into_iter().flatten() {
                let dot = cache.dot(row, r, &nbr[row * c..][..c]);
                let term = dot * w;
                total = Some(total.map_or(term, |t| t + term));
            }
            *o = total.unwrap_or(0.0);
        }
    }
}
multiversion!(
    forward_block_isa,
    forward_block,
    (d: &Dims, reference: &[f32], neighbour: &[f32], x: &[f32], y: &[f32], q0: usize, out: &mut [f32])
);

/// d/d reference for pixels `q0..`; `out` is (pixels, C).
#[inline(always)]
pub(super) fn grad_reference_block(
    d: &Dims,
    neighbour: &[f32],
    x: &[f32],
    y: &[f32],
    grad: &[f32],
    q0: usize,
    out: &mut [f32],
) {
    let c = d.channels;
    let mut weights = RowWeights {
        entries: Vec::new(),
    };
    for (i, acc) in out.chunks_exact_mut(c).enumerate() {
        let q = q0 + i;
        let (b, p) = (q / d.pixels, q % d.pixels);
        let nbr = &neighbour[b * d.height * d.width * c..][..d.height * d.width * c];
        weights.collect(d, x, y, grad, b, p);
        acc.fill(0.0);
        for &(row, w) in &weights.entries {
            axpy_portable(acc, w, &nbr[row * c..][..c]);
        }
    }
}
multiversion!(
    grad_reference_block_isa,
    grad_reference_block,
    (d: &Dims, neighbour: &[f32], x: &[f32], y: &[f32], grad: &[f32], q0: usize, out: &mut [f32])
);

/// d/d neighbour from pixels `qs`, accumulated into `acc` (B, H2, W2, C).
#[inline(always)]
pub(super) fn grad_neighbour_range(
    d: &Dims,
    reference: &[f32],
    x: &[f32],
    y: &[f32],
    grad: &[f32],
    q0: usize,
    q1: usize,
    acc: &mut [f32],
) {
    let c = d.channels;
    let mut weights = RowWeights {
        entries: Vec::new(),
    };
    for q in q0..q1 {
        let (b, p) = (q / d.pixels, q % d.pixels);
        let r = &reference[q * c..][..c];
        weights.collect(d, x, y, grad, b, p);
        let base = b * d.height * d.width;
        for &(row, w) in &weights.entries {
            axpy_portable(&mut acc[(base + row) * c..][..c], w, r);
        }
    }
}
multiversion!(
    grad_neighbour_range_isa,
    grad_neighbour_range,
    (d: &Dims, reference: &[f32], x: &[f32], y: &[f32], grad: &[f32], q0: usize, q1: usize, acc: &mut [f32])
);

/// Pixels per parallel task.
pub(super) const BLOCK: usize = 64;

/// The CPU forward on host slices (see [`SampledDotBackend::sampled_dot`]).
pub fn sampled_dot_host(
    reference: &[f32],
    reference_dims: &[usize],
    neighbour: &[f32],
    neighbour_dims: &[usize],
    x: &[f32],
    y: &[f32],
    position_dims: &[usize],
    isa: Isa,
) -> Vec<f32> {
    let d = Dims::new(reference_dims, neighbour_dims, position_dims);
    let k = d.hypotheses;
    let mut pixel_major = vec![0.0f32; d.batch * d.pixels * k];
    pixel_major
        .par_chunks_mut(BLOCK * k.max(1))
        .enumerate()
        .for_each(|(i, out)| {
            forward_block_isa(isa, &d, reference, neighbour, x, y, i * BLOCK, out)
        });
    // (B·P, K) → (B, K, P).
    let mut out = vec![0.0f32; pixel_major.len()];
    out.par_chunks_mut(d.pixels.max(1))
        .enumerate()
        .for_each(|(bk, row)| {
            let (b, kk) = (bk / k, bk % k);
            for (p, o) in row.iter_mut().enumerate() {
                *o = pixel_major[(b * d.pixels + p) * k + kk];
            }
        });
    out
}

/// The CPU adjoint for the reference features on host slices.
pub fn grad_reference_host(
    neighbour: &[f32],
    neighbour_dims: &[usize],
    x: &[f32],
    y: &[f32],
    grad: &[f32],
    reference_dims: &[usize],
    position_dims: &[usize],
    isa: Isa,
) -> Vec<f32> {
    let d = Dims::new(reference_dims, neighbour_dims, position_dims);
    let mut out = vec![0.0f32; d.batch * d.pixels * d.channels];
    out.par_chunks_mut(BLOCK * d.channels.max(1))
        .enumerate()
        .for_each(|(i, o)| grad_reference_block_isa(isa, &d, neighbour, x, y, grad, i * BLOCK, o));
    out
}

/// The CPU adjoint for the neighbour features on host slices: the scatter
/// runs in a few contiguous pixel ranges, each into its own accumulator.
pub fn grad_neighbour_host(
    reference: &[f32],
    reference_dims: &[usize],
    x: &[f32],
    y: &[f32],
    grad: &[f32],
    neighbour_dims: &[usize],
    position_dims: &[usize],
    isa: Isa,
) -> Vec<f32> {
    let d = Dims::new(reference_dims, neighbour_dims, position_dims);
    let len = d.batch * d.height * d.width * d.channels;
    let total = d.batch * d.pixels;
    let parts = (2 * rayon::current_num_threads()).clamp(1, total.max(1));
    let per = total.div_ceil(parts);
    (0..parts)
        .into_par_iter()
        .map(|i| {
            let mut acc = vec![0.0f32; len];
            let (q0, q1) = (i * per, ((i + 1) * per).min(total));
            if q0 < q1 {
                grad_neighbour_range_isa(isa, &d, reference, x, y, grad, q0, q1, &mut acc);
            }
            acc
        })
        .reduce(
            || vec![0.0f32; len],
            |mut a, b| {
                for (o, v) in a.iter_mut().zip(&b) {
                    *o += v;
                }
                a
            },
        )
}

impl SampledDotBackend for Flex {
    fn sampled_dot(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let [r, n, x, y] = [reference, neighbour, x, y].map(contiguous_f32);
        let xd = x.shape().to_vec();
        let out = sampled_dot_host(
            slice(&r),
            &r.shape(),
            slice(&n),
            &n.shape(),
            slice(&x),
            slice(&y),
            &xd,
            Isa::detect(),
        );
        tensor(out, xd)
    }
}

impl SampledDotGrads for Flex {
    fn sampled_dot_grad_reference(
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let [n, x, y, g] = [neighbour, x, y, grad].map(contiguous_f32);
        let (nd, xd) = (n.shape().to_vec(), x.shape().to_vec());
        let rd = vec![xd[0], xd[2], nd[3]];
        let out = grad_reference_host(
            slice(&n),
            &nd,
            slice(&x),
            slice(&y),
            slice(&g),
            &rd,
            &xd,
            Isa::detect(),
        );
        tensor(out, rd)
    }

    fn sampled_dot_grad_neighbour(
        reference: FloatTensor<Self>,
        neighbour: FloatTensor<Self>,
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        let nd = neighbour.shape().to_vec();
        let [r, x, y, g] = [reference, x, y, grad].map(contiguous_f32);
        let xd = x.shape().to_vec();
        let out = grad_neighbour_host(
            slice(&r),
            &r.shape(),
            slice(&x),
            slice(&y),
            slice(&g),
            &nd,
            &xd,
            Isa::detect(),
        );
        tensor(out, nd)
    }
}
