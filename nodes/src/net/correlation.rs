//! The epipolar cost volume of CER-MVS and its lookup (cer-mvs-reference.md
//! "Epipolar cost volume" and "Lookup"; reference `core/corr.py`: `CorrBlock`,
//! `DirectCorr`): cascade hypotheses, plane-sweep correlation per neighbour,
//! the hypothesis-axis pyramid, and the per-iteration lookup with aggregation.

use std::ops::Range;
use std::str::FromStr;

use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::net::sampled_dot;
use nalgebra::{Matrix3, Matrix4};

/// Largest disparity of the hypothesis ranges (minimum depth 400 scene units).
pub const MAX_DISPARITY: f64 = 0.0025;
/// Stage 1 of the cascade: 64 hypotheses of `0.0025 / 64`.
pub const FIRST_STAGE_HYPOTHESIS_COUNT: usize = 64;
pub const FIRST_STAGE_INCREMENT: f64 = MAX_DISPARITY / 64.0;
/// Stage 2 of the cascade: `(2R+1) * 2^(L-1)` hypotheses of `0.0025 / 320`.
pub const SECOND_STAGE_INCREMENT: f64 = MAX_DISPARITY / 320.0;
/// Default lookup radius R (11 samples per level) and pyramid depth L.
pub const LOOKUP_RADIUS: usize = 5;
pub const PYRAMID_LEVELS: usize = 3;
/// Feature maps are divided by this before correlating (so a value is `dot / 64`).
pub const FEATURE_SCALE: f64 = 8.0;
/// Projected neighbour pixels are clamped to `[-1e4, 1e4]` (reference `x1.clamp`).
pub const PIXEL_CLAMP: f64 = 1e4;
/// Values of the largest intermediate (`B x chunk x h x w x C` gathered
/// features) the composed correlation allows per hypothesis chunk: 64 MiB of f32.
pub const CHUNK_BUDGET_VALUES: usize = 1 << 24;

#[derive(Debug, thiserror::Error)]
pub enum CorrelationError {
    #[error(
        "camera of batch element {batch}, view {view} is not invertible (K or cam_from_world singular)"
    )]
    SingularCamera { batch: usize, view: usize },
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error("reading camera tensor: {0}")]
    Read(String),
    #[error("unknown aggregation `{0}`; expected one of `mean`, `max`, `std`")]
    UnknownAggregation(String),
    #[error("at least one aggregation is needed")]
    NoAggregation,
    #[error("the view set has no neighbour view: a cost volume needs at least one")]
    NoNeighbour,
}

/// Number of stage-2 hypotheses: `(2R+1) * 2^(L-1)` (44 for R=5, L=3), so the
/// coarsest level holds exactly the 2R+1 lookup samples.
pub fn cascade_hypothesis_count(lookup_radius: usize, pyramid_levels: usize) -> usize {
    (2 * lookup_radius + 1) << pyramid_levels.saturating_sub(1)
}

/// The disparity hypotheses of one cascade stage: `h_k = origin + (k - D/2) * increment`,
/// `k = 0..D` (integer `D/2`).
#[derive(Clone, Debug)]
pub struct Hypotheses {
    /// (B, 1, h, w) centre of the hypotheses (detached).
    pub origin: Tensor<4>,
    /// D.
    pub count: usize,
    pub increment: f64,
}

impl Hypotheses {
    /// Stage 1: the origin is shifted so the hypotheses are exactly `k * increment`
    /// (reference `shift=True`: `origin = max(disp, D/2 * incr)` with disp = 0).
    pub fn first_stage(
        device: &Device,
        batch: usize,
        height: usize,
        width: usize,
        count: usize,
        increment: f64,
    ) -> Self {
        let centre = ((count / 2) as f64 * increment) as f32;
        Hypotheses {
            origin: Tensor::full([batch, 1, height, width], centre, device),
            count,
            increment,
        }
    }

    /// Later stages: hypotheses centred on the current disparity (B, 1, h, w),
    /// which is detached (reference `disps_input=disp.detach()`).
    pub fn around(disparity: Tensor<4>, count: usize, increment: f64) -> Self {
        Hypotheses {
            origin: disparity.detach(),
            count,
            increment,
        }
    }

    /// `(k - D/2) * increment` in f32, as the reference computes it
    /// (`(arange(D) - D // 2) * incre` on a float32 tensor).
    pub fn offset(&self, k: usize) -> f32 {
        (k as f32 - (self.count / 2) as f32) * self.increment as f32
    }

    /// (B, len, h, w) hypotheses `k` in `range`.
    pub fn values(&self, range: Range<usize>) -> Tensor<4> {
        let offsets: Vec<f32> = range.clone().map(|k| self.offset(k)).collect();
        let offsets = Tensor::<4>::from_data(
            TensorData::new(offsets, [1, range.len(), 1, 1]),
            &self.origin.device(),
        );
        self.origin.clone() + offsets
    }
}

/// `P = K4_nbr * T_nbr * inv(T_ref) * inv(K4_ref)`: maps the homogeneous reference
/// pixel `[x, y, 1, disparity]` to the neighbour's (before the division by the
/// third component). `K` is 3x3 pixel intrinsics at the resolution of the
/// feature maps, `T` is a 4x4 world-to-camera pose with scaled translation.
/// `None` when a matrix is singular.
pub fn pixel_projection(
    ref_pixel_from_cam: &Matrix3<f64>,
    ref_cam_from_world: &Matrix4<f64>,
    nbr_pixel_from_cam: &Matrix3<f64>,
    nbr_cam_from_world: &Matrix4<f64>,
) -> Option<Matrix4<f64>> {
    let pad = |k: &Matrix3<f64>| {
        let mut k4 = Matrix4::identity();
        k4.fixed_view_mut::<3, 3>(0, 0).copy_from(k);
        k4
    };
    let ref_cam_from_pixel = pad(ref_pixel_from_cam).try_inverse()?;
    let world_from_ref_cam = ref_cam_from_world.try_inverse()?;
    Some(pad(nbr_pixel_from_cam) * nbr_cam_from_world * world_from_ref_cam * ref_cam_from_pixel)
}

/// The pixel projection from the reference view into one neighbour, one 4x4
/// matrix per batch element (see [`pixel_projection`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Projection {
    pub nbr_pixel_from_ref_pixel: Vec<Matrix4<f64>>,
}

impl Projection {
    /// Neighbour pixel coordinates `(x, y)`, each (B, K, h, w), of the reference
    /// pixel grid at the disparities `disparity` (B, K, h, w), clamped to ±1e4.
    pub fn pixels(&self, disparity: Tensor<4>) -> Result<(Tensor<4>, Tensor<4>), CorrelationError> {
        let [batch, _, height, width] = disparity.dims();
        PixelMap::new(self, batch, height, width, &disparity.device()).map(|m| m.project(disparity))
    }
}

fn host_values(t: Tensor<4>, what: &str) -> Result<Vec<f64>, CorrelationError> {
    t.try_into_data()
        .map_err(|e| CorrelationError::Read(format!("{what}: {e:?}")))?
        .try_into_vec_as::<f64>()
        .map_err(|e| CorrelationError::Read(format!("{what}: {e}")))
}

/// One [`Projection`] per neighbour (views 1..V, view 0 is the reference) from
/// `cam_from_world` (B, V, 4, 4; translation already times the scene scale) and
/// `pixel_from_cam` (B, V, 3, 3; already at feature resolution, i.e. divided by 4).
/// The matrices are read to the host and composed in f64.
pub fn pair_projections(
    cam_from_world: Tensor<4>,
    pixel_from_cam: Tensor<4>,
) -> Result<Vec<Projection>, CorrelationError> {
    let [batch, views, r4, c4] = cam_from_world.dims();
    let [kb, kv, r3, c3] = pixel_from_cam.dims();
    if [r4, c4] != [4, 4] || [r3, c3] != [3, 3] || [kb, kv] != [batch, views] {
        return Err(CorrelationError::Shape(format!(
            "cam_from_world {:?} must be (B, V, 4, 4) and pixel_from_cam {:?} (B, V, 3, 3) with the same B, V",
            [batch, views, r4, c4],
            [kb, kv, r3, c3]
        )));
    }
    let poses = host_values(cam_from_world, "cam_from_world")?;
    let ks = host_values(pixel_from_cam, "pixel_from_cam")?;
    let pose = |b: usize, v: usize| Matrix4::from_row_slice(&poses[(b * views + v) * 16..][..16]);
    let k = |b: usize, v: usize| Matrix3::from_row_slice(&ks[(b * views + v) * 9..][..9]);
    (1..views)
        .map(|j| {
            let matrices = (0..batch)
                .map(|b| {
                    // Only the reference's K and pose are inverted, so a failure is view 0's.
                    pixel_projection(&k(b, 0), &pose(b, 0), &k(b, j), &pose(b, j))
                        .ok_or(CorrelationError::SingularCamera { batch: b, view: 0 })
                })
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Projection {
                nbr_pixel_from_ref_pixel: matrices,
            })
        })
        .collect()
}

/// `P` applied to the reference pixel grid, split by rows so each hypothesis
/// chunk costs three multiply-adds: row `r` of `P [x, y, 1, d]` is
/// `grid[r](x, y) + slope[r] * d`. The grid part is exact f64 rounded once.
struct PixelMap {
    /// (B, 1, h, w) each.
    grid: [Tensor<4>; 3],
    /// (B, 1, 1, 1) each: column 3 of P.
    slope: [Tensor<4>; 3],
}

impl PixelMap {
    fn new(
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
    fn project(&self, disparity: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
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
struct SampledDot {
    /// Whether [`sampled_dot`](crate::net::sampled_dot) runs the op.
    fused: bool,
    /// (B, P, C) reference features, one row per reference pixel.
    reference: Tensor<3>,
    /// (B * H2 * W2, C) neighbour features, one row per neighbour pixel.
    neighbour: Tensor<2>,
    /// (B, 1, 1) `b * H2 * W2`: the first row of each batch element.
    batch_rows: Tensor<3, Int>,
    height: usize,
    width: usize,
}

impl SampledDot {
    /// `reference` (B, P, C), `neighbour` (B, H2, W2, C) channels-last; the
    /// fused kernel where the device has one and `kernel` allows it.
    fn new(reference: Tensor<3>, neighbour: Tensor<4>, kernel: Kernel) -> Self {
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
    fn chunk(&self) -> usize {
        if self.fused {
            return usize::MAX;
        }
        let [batch, pixels, channels] = self.reference.dims();
        (CHUNK_BUDGET_VALUES / (batch * pixels * channels).max(1)).max(1)
    }

    /// `x`, `y` (B, K, P) neighbour pixel positions of the P reference pixels under
    /// K hypotheses → (B, K, P) correlation.
    fn eval(&self, x: Tensor<3>, y: Tensor<3>) -> Tensor<3> {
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
    fn eval_composed(&self, x: Tensor<3>, y: Tensor<3>) -> Tensor<3> {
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

fn correlation_volume_with(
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

/// One pyramid level from the previous: average of hypothesis pairs along
/// dim 2 of (B, N, D, h, w), flooring an odd count (64 → 32 → 16, 44 → 22 → 11;
/// reference `F.avg_pool2d(corr, [1, 2], stride=[1, 2])`).
pub fn pool_hypotheses(level: Tensor<5>) -> Tensor<5> {
    let [batch, n, count, height, width] = level.dims();
    let half = count / 2;
    level
        .narrow(2, 0, 2 * half)
        .reshape([batch, n, half, 2, height, width])
        .mean_dim(3)
        .reshape([batch, n, half, height, width])
}

/// The correlation pyramid of one cascade stage, over all neighbours.
#[derive(Clone, Debug)]
pub struct CorrelationPyramid {
    /// Level l: (B, N, D_l, h, w), N neighbours, `D_0 = hypotheses.count`.
    pub levels: Vec<Tensor<5>>,
    pub hypotheses: Hypotheses,
    /// R: the lookup takes 2R+1 samples per level.
    pub lookup_radius: usize,
}

impl CorrelationPyramid {
    /// From a level-0 volume (B, N, D, h, w): pools `pyramid_levels - 1` times.
    pub fn from_volume(
        volume: Tensor<5>,
        hypotheses: Hypotheses,
        pyramid_levels: usize,
        lookup_radius: usize,
    ) -> Self {
        let mut levels = vec![volume];
        for _ in 1..pyramid_levels {
            // `levels` starts non-empty and only grows.
            let coarser = pool_hypotheses(levels[levels.len() - 1].clone());
            levels.push(coarser);
        }
        CorrelationPyramid {
            levels,
            hypotheses,
            lookup_radius,
        }
    }

    /// `features` (B, V, C, h, w) feature maps of all views (view 0 the
    /// reference), `projections` from the reference into views 1..V (see
    /// [`pair_projections`]). With [`Neighbours::Mean`] the level-0 volume is
    /// the mean over neighbours, (B, 1, D, h, w): one neighbour's volume in
    /// memory at a time, whatever the neighbour count.
    pub fn build(
        features: Tensor<5>,
        projections: &[Projection],
        hypotheses: Hypotheses,
        pyramid_levels: usize,
        lookup_radius: usize,
        neighbours: Neighbours,
    ) -> Result<Self, CorrelationError> {
        let [batch, views, channels, height, width] = features.dims();
        if views != projections.len() + 1 {
            return Err(CorrelationError::Shape(format!(
                "{views} views need {} projections, got {}",
                views.saturating_sub(1),
                projections.len()
            )));
        }
        if projections.is_empty() {
            return Err(CorrelationError::NoNeighbour);
        }
        let view = |v: usize| {
            features
                .clone()
                .narrow(1, v, 1)
                .reshape([batch, channels, height, width])
        };
        let fref = view(0);
        let volume_of = |j: usize, p: &Projection| {
            correlation_volume(fref.clone(), view(j + 1), p, &hypotheses)
        };
        let volume = match neighbours {
            Neighbours::Each => {
                let volumes = projections
                    .iter()
                    .enumerate()
                    .map(|(j, p)| volume_of(j, p))
                    .collect::<Result<Vec<_>, _>>()?;
                Tensor::stack(volumes, 1)
            }
            Neighbours::Mean => {
                let mut sum = volume_of(0, &projections[0])?;
                for (j, p) in projections.iter().enumerate().skip(1) {
                    sum = sum + volume_of(j, p)?;
                }
                sum.div_scalar(projections.len() as f64)
                    .unsqueeze_dim::<5>(1)
            }
        };
        Ok(Self::from_volume(
            volume,
            hypotheses,
            pyramid_levels,
            lookup_radius,
        ))
    }

    /// Channels per neighbour of a lookup: levels x (2R + 1).
    pub fn lookup_channels(&self) -> usize {
        self.levels.len() * (2 * self.lookup_radius + 1)
    }

    /// The lookup at disparity `disparity` (B, 1, h, w) → (B, N, L·(2R+1), h, w),
    /// channel `level * (2R+1) + (t + R)`: with `c = max((d - origin)/incr + D/2, 0)`,
    /// level l is sampled at `c / 2^l + t`, t = -R..=R, linearly interpolated
    /// along the hypothesis axis, zero outside `[0, D_l - 1]` (reference
    /// `bilinear_sampler1`, i.e. `grid_sample` with align_corners and zero padding).
    pub fn lookup(&self, disparity: Tensor<4>) -> Tensor<5> {
        let h = &self.hypotheses;
        let [batch, _, height, width] = disparity.dims();
        let device = disparity.device();
        let index = (disparity - h.origin.clone())
            .div_scalar(h.increment)
            .add_scalar((h.count / 2) as f64)
            .clamp_min(0.0);
        let index = index.unsqueeze_dim::<5>(2);
        let samples = 2 * self.lookup_radius + 1;
        let taps: Vec<f32> = (0..samples)
            .map(|i| i as f32 - self.lookup_radius as f32)
            .collect();
        let taps = Tensor::<5>::from_data(TensorData::new(taps, [1, 1, samples, 1, 1]), &device);
        let parts: Vec<Tensor<5>> = self
            .levels
            .iter()
            .enumerate()
            .map(|(l, level)| {
                let [_, n, count, _, _] = level.dims();
                let shape = [batch, n, samples, height, width];
                let position = index.clone().div_scalar((1u64 << l) as f64) + taps.clone();
                let i0 = position.clone().floor();
                let frac = (position - i0.clone()).expand(shape);
                let i0 = i0.int().expand(shape);
                let i1 = i0.clone().add_scalar(1);
                let last = count as i64 - 1;
                let tap = |i: Tensor<5, Int>, weight: Tensor<5>| {
                    let outside = i
                        .clone()
                        .lower_elem(0)
                        .bool_or(i.clone().greater_elem(last));
                    level.clone().gather(2, i.clamp(0, last)) * weight.mask_fill(outside, 0.0)
                };
                tap(i0, frac.clone().neg().add_scalar(1.0)) + tap(i1, frac)
            })
            .collect();
        Tensor::cat(parts, 2)
    }
}

/// Whether a pyramid keeps one volume per neighbour or their mean. The
/// pyramid and the lookup are linear in the volume, so for mean aggregation
/// the mean can be taken when the volume is built (design.md "Performance
/// directions"): exact up to rounding, and memory independent of N. Max and
/// std are not linear and need every neighbour's volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Neighbours {
    Each,
    Mean,
}

impl Neighbours {
    /// `Mean` when every aggregation is the mean, else `Each`.
    pub fn for_aggregations(aggregations: &[Aggregation]) -> Self {
        if !aggregations.is_empty() && aggregations.iter().all(|a| *a == Aggregation::Mean) {
            Neighbours::Mean
        } else {
            Neighbours::Each
        }
    }
}

/// How the lookups of the N neighbours are combined (reference: mean; the
/// ablations stack several as extra channels).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Aggregation {
    Mean,
    Max,
    /// Population standard deviation `sqrt(mean((x - mean)^2) + 1e-12)`: the
    /// ablation code is not published, so this choice (not the N-1 sample
    /// form) is ours. The 1e-12 (at most 1e-6 on the value) keeps the
    /// gradient finite where all neighbours agree exactly (0 · ∞ = NaN
    /// there otherwise, e.g. where no neighbour sees a hypothesis).
    Std,
}

impl FromStr for Aggregation {
    type Err = CorrelationError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mean" => Ok(Aggregation::Mean),
            "max" => Ok(Aggregation::Max),
            "std" => Ok(Aggregation::Std),
            other => Err(CorrelationError::UnknownAggregation(other.to_string())),
        }
    }
}

/// Aggregates per-neighbour lookups (B, N, K, h, w) over N → (B, K·len, h, w),
/// one block of K channels per aggregation in the order given.
pub fn aggregate(
    frames: Tensor<5>,
    aggregations: &[Aggregation],
) -> Result<Tensor<4>, CorrelationError> {
    if aggregations.is_empty() {
        return Err(CorrelationError::NoAggregation);
    }
    let [batch, _, channels, height, width] = frames.dims();
    let out = [batch, channels, height, width];
    let mean = frames.clone().mean_dim(1);
    let blocks = aggregations
        .iter()
        .map(|a| match a {
            Aggregation::Mean => mean.clone().reshape(out),
            Aggregation::Max => frames.clone().max_dim(1).reshape(out),
            Aggregation::Std => {
                let deviation = frames.clone() - mean.clone();
                (deviation.clone() * deviation)
                    .mean_dim(1)
                    .add_scalar(1e-12)
                    .sqrt()
                    .reshape(out)
            }
        })
        .collect();
    Ok(Tensor::cat(blocks, 1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::parity::{Recorded, Vectors, check, host_f32};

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
            tensor(v.get("fnet.out"), dev),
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
            tensor(v.get("fnet.out"), &dev),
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
                tensor::<5>(v.get("fnet.out"), &dev).narrow(1, 0, 1),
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
            let v = correlation_volume_with(
                fref.clone(),
                fnbr.clone(),
                &projection,
                &hyp,
                kernel,
                None,
            )
            .expect("shapes");
            assert!(host(v).iter().all(|&x| x == 0.0), "{kernel:?}");
        }
    }

    /// A small synthetic pair: a camera translated sideways and forwards, so the
    /// sweep crosses the map border.
    fn synthetic_pair(dev: &Device) -> (Tensor<4>, Tensor<4>, Projection, Hypotheses) {
        let (b, c, h, w) = (2, 5, 6, 7);
        let fref =
            Tensor::<4>::from_data(TensorData::new(noise(b * c * h * w, 1), [b, c, h, w]), dev);
        let fnbr =
            Tensor::<4>::from_data(TensorData::new(noise(b * c * h * w, 2), [b, c, h, w]), dev);
        let k = Matrix3::new(5.0, 0.0, 3.1, 0.0, 5.5, 2.4, 0.0, 0.0, 1.0);
        let pose_ref = Matrix4::new(
            1.0, 0.0, 0.0, 0.3, 0.0, 1.0, 0.0, -0.2, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0,
        );
        let matrices = [(300.0, 40.0), (-250.0, -30.0)]
            .iter()
            .map(|&(tx, tz)| {
                let pose = Matrix4::new(
                    1.0, 0.0, 0.05, tx, 0.0, 1.0, 0.0, 10.0, -0.05, 0.0, 1.0, tz, 0.0, 0.0, 0.0,
                    1.0,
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
        let fused = host(
            correlation_volume(fref.clone(), fnbr.clone(), &projection, &hyp).expect("shapes"),
        );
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
                                if cx < 0.0
                                    || cy < 0.0
                                    || cx > (w - 1) as f64
                                    || cy > (h - 1) as f64
                                {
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
            let volume =
                correlation_volume_with(r.clone(), n.clone(), &projection, &hyp, kernel, None)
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
                correlation_volume_composed(
                    fref.clone(),
                    fnbr.clone(),
                    &projection,
                    &hyp,
                    Some(chunk),
                )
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
        let two =
            aggregate(frames.clone(), &[Aggregation::Max, Aggregation::Mean]).expect("non-empty");
        for (g, w) in host(two).iter().zip([5.0, 4.0, 3.0, 2.0 / 3.0]) {
            assert!((*g as f64 - w).abs() < 1e-6);
        }
        assert!(matches!(
            "median".parse::<Aggregation>(),
            Err(CorrelationError::UnknownAggregation(_))
        ));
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
        let fused = host(
            correlation_volume(fref.clone(), fnbr.clone(), &projection, &hyp).expect("shapes"),
        );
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
}
