//! How the lookups of the neighbours combine: one volume per neighbour or their mean, and the mean / max / std aggregations.

use super::*;

/// Whether a pyramid keeps one volume per neighbour or their mean. The
/// pyramid and the lookup are linear in the volume, so for mean aggregation
/// the mean can be taken when the volume is built: exact up to rounding, and memory independent of N. Max and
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

mvsflow_core::param_enum! {
    /// How the lookups of the N neighbours are combined (reference: mean;
    /// the ablations stack several as extra channels).
    pub enum Aggregation {
        Mean = "mean",
        Max = "max",
        /// Population standard deviation `sqrt(mean((x - mean)^2) + 1e-12)`:
        /// the ablation code is not published, so this choice (not the N-1
        /// sample form) is ours. The 1e-12 (at most 1e-6 on the value) keeps
        /// the gradient finite where all neighbours agree exactly (0 · ∞ =
        /// NaN there otherwise, e.g. where no neighbour sees a hypothesis).
        Std = "std",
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
