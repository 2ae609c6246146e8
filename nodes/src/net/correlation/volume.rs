//! The correlation volume: reference features dotted with bilinearly sampled neighbour features along each pixel's epipolar hypotheses (fused kernel or composed from burn ops).

use super::*;

/// `P` applied to the reference pixel grid, split by rows so each hypothesis
/// chunk costs three multiply-adds: row `r` of `P [x, y, 1, d]` is
/// `grid[r](x, y) + slope[r] * d`. The grid part is exact f64 rounded once.
pub(super) struct PixelMap {
    /// (B, 1, h, w) each.
    pub(super) grid: [Tensor<4>; 3],
    /// (B, 1, 1, 1) each: column 3 of P.
    pub(super) slope: [Tensor<4>; 3],
}

impl PixelMap {
    pub(super) fn new(
        projection: &Projection,
        batch: usize,
        height: usize,
        width: usize,
        device: &Device,
    ) -> Result<Self, CorrelationError> {
        let matrices = &projection.nbr_pixel_from_ref_pixel;
        if matrices.len() != batch {
            return Err(CorrelationError::Shape(format!(
                "projection has {} matrices for a batch of {batch}",
                matrices.len()
            )));
        }
        let row = |r: usize| {
            let mut grid = Vec::with_capacity(batch * height * width);
            for p in matrices {
                for y in 0..height {
                    for x in 0..width {
                        grid.push((p[(r, 0)] * x as f64 + p[(r, 1)] * y as f64 + p[(r, 2)]) as f32);
                    }
                }
            }
            let slope: Vec<f32> = matrices.iter().map(|p| p[(r, 3)] as f32).collect();
            (
                Tensor::<4>::from_data(TensorData::new(grid, [batch, 1, height, width]), device),
                Tensor::<4>::from_data(TensorData::new(slope, [batch, 1, 1, 1]), device),
            )
        };
        let (g0, s0) = row(0);
        let (g1, s1) = row(1);
        let (g2, s2) = row(2);
        Ok(PixelMap {
            grid: [g0, g1, g2],
            slope: [s0, s1, s2],
        })
    }

    /// (x, y), each (B, K, h, w), at disparities (B, K, h, w).
    pub(super) fn project(&self, disparity: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let row = |r: usize| self.grid[r].clone() + self.slope[r].clone() * disparity.clone();
        let depth = row(2);
        let x = (row(0) / depth.clone()).clamp(-PIXEL_CLAMP, PIXEL_CLAMP);
        let y = (row(1) / depth).clamp(-PIXEL_CLAMP, PIXEL_CLAMP);
        (x, y)
    }
}

/// Bilinear sampling of a neighbour feature map dotted with reference features,
/// with the semantics of the `alt_cuda_corr` kernel (radius 0): the four integer
/// corners around `(x, y)` with weights `(1-dy)(1-dx), (1-dy)dx, dy(1-dx), dy dx`,
/// a corner outside the map contributing 0. Composed from `select` (a gather of
/// rows), so autodiff gives the adjoints for both feature maps; the sampling
/// positions are treated as constants (the kernel never writes a coords gradient).
pub(super) struct SampledDot {
    /// Whether [`sampled_dot`](crate::net::sampled_dot) runs the op.
    pub(super) fused: bool,
    /// (B, P, C) reference features, one row per reference pixel.
    pub(super) reference: Tensor<3>,
    /// (B * H2 * W2, C) neighbour features, one row per neighbour pixel.
    pub(super) neighbour: Tensor<2>,
    /// (B, 1, 1) `b * H2 * W2`: the first row of each batch element.
    pub(super) batch_rows: Tensor<3, Int>,
    pub(super) height: usize,
    pub(super) width: usize,
}

impl SampledDot {
    /// `reference` (B, P, C), `neighbour` (B, H2, W2, C) channels-last; the
    /// fused kernel where the device has one and `kernel` allows it.
    pub(super) fn new(reference: Tensor<3>, neighbour: Tensor<4>, kernel: Kernel) -> Self {
        let fused = kernel == Kernel::Auto
            && sampled_dot::fused_available(&reference.device(), reference.dtype());
        let [batch, height, width, channels] = neighbour.dims();
        let batch_rows = Tensor::<1, Int>::arange(0..batch as i64, &neighbour.device())
            .mul_scalar((height * width) as i64)
            .reshape([batch, 1, 1]);
        SampledDot {
            fused,
            reference,
            neighbour: neighbour.reshape([batch * height * width, channels]),
            batch_rows,
            height,
            width,
        }
    }

    /// Hypotheses per chunk: the composed op's memory is dominated by the
    /// (B, K, P, C) gathered rows; the fused op takes all at once.
    pub(super) fn chunk(&self) -> usize {
        if self.fused {
            return usize::MAX;
        }
        let [batch, pixels, channels] = self.reference.dims();
        (CHUNK_BUDGET_VALUES / (batch * pixels * channels).max(1)).max(1)
    }

    /// `x`, `y` (B, K, P) neighbour pixel positions of the P reference pixels under
    /// K hypotheses → (B, K, P) correlation.
    pub(super) fn eval(&self, x: Tensor<3>, y: Tensor<3>) -> Tensor<3> {
        if self.fused {
            let channels = self.reference.dims()[2];
            let neighbour = self.neighbour.clone().reshape([
                self.reference.dims()[0],
                self.height,
                self.width,
                channels,
            ]);
            return sampled_dot::sampled_dot(self.reference.clone(), neighbour, x, y);
        }
        self.eval_composed(x, y)
    }

    /// [`Self::eval`] from burn ops: the reference of the fused kernel.
    pub(super) fn eval_composed(&self, x: Tensor<3>, y: Tensor<3>) -> Tensor<3> {
        let [batch, k, pixels] = x.dims();
        let channels = self.reference.dims()[2];
        let (x, y) = (x.detach(), y.detach());
        let x0 = x.clone().floor();
        let y0 = y.clone().floor();
        let dx = x - x0.clone();
        let dy = y - y0.clone();
        let x0 = x0.int();
        let y0 = y0.int();
        let reference = self.reference.clone().unsqueeze_dim::<4>(1);
        let (w_max, h_max) = (self.width as i64 - 1, self.height as i64 - 1);
        let mut total: Option<Tensor<3>> = None;
        for (iy, ix) in [(0i64, 0i64), (0, 1), (1, 0), (1, 1)] {
            let cx = x0.clone().add_scalar(ix);
            let cy = y0.clone().add_scalar(iy);
            let outside = cx
                .clone()
                .lower_elem(0)
                .bool_or(cx.clone().greater_elem(w_max))
                .bool_or(cy.clone().lower_elem(0))
                .bool_or(cy.clone().greater_elem(h_max));
            let wx = if ix == 0 {
                dx.clone().neg().add_scalar(1.0)
            } else {
                dx.clone()
            };
            let wy = if iy == 0 {
                dy.clone().neg().add_scalar(1.0)
            } else {
                dy.clone()
            };
            let weight = (wy * wx).mask_fill(outside, 0.0);
            // Clamped rows of outside corners are read but weighted by 0.
            let rows = self.batch_rows.clone()
                + cy.clamp(0, h_max).mul_scalar(self.width as i64)
                + cx.clamp(0, w_max);
            let sampled = self
                .neighbour
                .clone()
                .select(0, rows.reshape([batch * k * pixels]))
                .reshape([batch, k, pixels, channels]);
            let dot = (sampled * reference.clone())
                .sum_dim(3)
                .reshape([batch, k, pixels]);
            let term = dot * weight;
            total = Some(match total {
                Some(t) => t + term,
                None => term,
            });
        }
        // The loop above runs four times, so `total` is always set.
        total.unwrap_or_else(|| Tensor::zeros([batch, k, pixels], &self.reference.device()))
    }
}

/// The `DirectCorr` op of the reference (`alt_cuda_corr`, radius 0), without
/// any feature scaling: `fmap1` (B, H1, W1, C) and `fmap2` (B, H2, W2, C)
/// channels-last, `coords` (B, N, H1, W1, 2) positions `(x, y)` in `fmap2` pixels
/// → (B, N, 1, H1, W1) `dot(fmap1[b, y, x], bilinear_zero_pad(fmap2[b], coords))`.
/// Gradients flow into both feature maps, never into `coords`. Processed in
/// chunks of N so the gathered features stay within [`CHUNK_BUDGET_VALUES`]
/// when composed; fused on devices with the kernel.
pub fn direct_corr(fmap1: Tensor<4>, fmap2: Tensor<4>, coords: Tensor<5>) -> Tensor<5> {
    direct_corr_with(fmap1, fmap2, coords, Kernel::Auto)
}

/// Which implementation of the correlation sampling to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// The fused kernel where the device has one, else composed.
    Auto,
    /// Always the composition of burn ops (the reference).
    Composed,
}

/// [`direct_corr`] with a chosen [`Kernel`].
pub fn direct_corr_with(
    fmap1: Tensor<4>,
    fmap2: Tensor<4>,
    coords: Tensor<5>,
    kernel: Kernel,
) -> Tensor<5> {
    let [batch, h1, w1, channels] = fmap1.dims();
    let n = coords.dims()[1];
    let pixels = h1 * w1;
    let sampler = SampledDot::new(fmap1.reshape([batch, pixels, channels]), fmap2, kernel);
    let coords = coords.detach();
    let chunk = sampler.chunk().min(n.max(1));
    let parts: Vec<Tensor<3>> = (0..n)
        .step_by(chunk)
        .map(|k0| {
            let len = chunk.min(n - k0);
            let c = coords.clone().narrow(1, k0, len);
            let x = c.clone().narrow(4, 0, 1).reshape([batch, len, pixels]);
            let y = c.narrow(4, 1, 1).reshape([batch, len, pixels]);
            sampler.eval(x, y)
        })
        .collect();
    Tensor::cat(parts, 1).reshape([batch, n, 1, h1, w1])
}

/// The correlation volume of one reference/neighbour pair: `fref` and `fnbr`
/// (B, C, h, w) raw feature maps, → (B, D, h, w) with value
/// `dot(fref / 8, bilinear(fnbr / 8, P(x, y, h_k)))` at hypothesis k.
///
/// This is the one entry point the pyramid uses: the fused kernel where the
/// device has one, [`correlation_volume_composed`] otherwise.
pub fn correlation_volume(
    fref: Tensor<4>,
    fnbr: Tensor<4>,
    projection: &Projection,
    hypotheses: &Hypotheses,
) -> Result<Tensor<4>, CorrelationError> {
    correlation_volume_with(fref, fnbr, projection, hypotheses, Kernel::Auto, None)
}

/// [`correlation_volume`] composed from burn ops (row gathers), processing
/// `chunk` hypotheses at a time (default: as many as fit [`CHUNK_BUDGET_VALUES`]),
/// so memory stays O(C·h·w·chunk) in inference. Under autodiff every chunk's
/// gathered features are kept for the backward pass (O(C·h·w·D)); the fused
/// op is meant to remove that.
pub fn correlation_volume_composed(
    fref: Tensor<4>,
    fnbr: Tensor<4>,
    projection: &Projection,
    hypotheses: &Hypotheses,
    chunk: Option<usize>,
) -> Result<Tensor<4>, CorrelationError> {
    correlation_volume_with(fref, fnbr, projection, hypotheses, Kernel::Composed, chunk)
}

pub(super) fn correlation_volume_with(
    fref: Tensor<4>,
    fnbr: Tensor<4>,
    projection: &Projection,
    hypotheses: &Hypotheses,
    kernel: Kernel,
    chunk: Option<usize>,
) -> Result<Tensor<4>, CorrelationError> {
    let [batch, channels, height, width] = fref.dims();
    let [nb, nc, nh, nw] = fnbr.dims();
    let [ob, oc, oh, ow] = hypotheses.origin.dims();
    if nb != batch || nc != channels || [ob, oc, oh, ow] != [batch, 1, height, width] {
        return Err(CorrelationError::Shape(format!(
            "reference features {:?}, neighbour features {:?} and hypothesis origin {:?} must be (B, C, h, w), (B, C, H2, W2), (B, 1, h, w)",
            [batch, channels, height, width],
            [nb, nc, nh, nw],
            [ob, oc, oh, ow]
        )));
    }
    let map = PixelMap::new(projection, batch, height, width, &fref.device())?;
    let pixels = height * width;
    // Reference `direct_corr`: both maps divided by 8.0 in fp32, channels-last.
    let reference = fref
        .div_scalar(FEATURE_SCALE)
        .permute([0, 2, 3, 1])
        .reshape([batch, pixels, channels]);
    let neighbour = fnbr.div_scalar(FEATURE_SCALE).permute([0, 2, 3, 1]);
    let sampler = SampledDot::new(reference, neighbour, kernel);
    let count = hypotheses.count;
    let chunk = chunk
        .unwrap_or_else(|| sampler.chunk())
        .clamp(1, count.max(1));
    let parts: Vec<Tensor<4>> = (0..count)
        .step_by(chunk)
        .map(|k0| {
            let len = chunk.min(count - k0);
            let (x, y) = map.project(hypotheses.values(k0..k0 + len));
            sampler
                .eval(
                    x.reshape([batch, len, pixels]),
                    y.reshape([batch, len, pixels]),
                )
                .reshape([batch, len, height, width])
        })
        .collect();
    Ok(Tensor::cat(parts, 1))
}
