//! The correlation pyramid of a stage: levels pooled along the hypotheses, and the lookup around the current disparity.

use super::*;

/// The (B, C, h, w) maps of every view of a (B, V, C, h, w) batch.
pub fn per_view(features: &Tensor<5>) -> Vec<Tensor<4>> {
    let [batch, views, channels, height, width] = features.dims();
    (0..views)
        .map(|v| {
            features
                .clone()
                .narrow(1, v, 1)
                .reshape([batch, channels, height, width])
        })
        .collect()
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

    /// `features` the (B, C, h, w) feature maps of all views (view 0 the
    /// reference; [`per_view`] splits a (B, V, C, h, w) batch), `projections` from the reference into views 1..V (see
    /// [`pair_projections`]). With [`Neighbours::Mean`] the level-0 volume is
    /// the mean over neighbours, (B, 1, D, h, w): one neighbour's volume in
    /// memory at a time, whatever the neighbour count.
    pub fn build(
        features: &[Tensor<4>],
        projections: &[Projection],
        hypotheses: Hypotheses,
        pyramid_levels: usize,
        lookup_radius: usize,
        neighbours: Neighbours,
    ) -> Result<Self, CorrelationError> {
        let views = features.len();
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
        let view = |v: usize| features[v].clone();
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
        let [batch, _, height, width] = disparity.dims();
        let index = self.level0_index(disparity);
        if crate::net::host_ops::available(&index) {
            // The same values in one pass per level (CPU inference).
            let parts = (self.levels.iter().enumerate())
                .map(|(l, level)| {
                    crate::net::host_ops::pyramid_lookup(
                        index.clone(),
                        level.clone(),
                        l,
                        self.lookup_radius,
                    )
                })
                .collect();
            return Tensor::cat(parts, 2);
        }
        self.lookup_composed(index, batch, height, width)
    }

    /// `c = max((d - origin)/incr + D/2, 0)`, the level-0 hypothesis index
    /// of disparity `d` (B, 1, h, w).
    pub(crate) fn level0_index(&self, disparity: Tensor<4>) -> Tensor<4> {
        let h = &self.hypotheses;
        (disparity - h.origin.clone())
            .div_scalar(h.increment)
            .add_scalar((h.count / 2) as f64)
            .clamp_min(0.0)
    }

    /// The lookup of level-0 hypothesis `index` (B, 1, h, w) composed from
    /// burn ops: autodiff, wgpu, and the reference of the fused CPU path.
    pub(crate) fn lookup_composed(
        &self,
        index: Tensor<4>,
        batch: usize,
        height: usize,
        width: usize,
    ) -> Tensor<5> {
        let device = index.device();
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
