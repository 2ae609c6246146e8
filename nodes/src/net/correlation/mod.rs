//! The epipolar cost volume of CER-MVS and its lookup (docs/reproduction.md
//! "Epipolar cost volume" and "Lookup"; reference `core/corr.py`: `CorrBlock`,
//! `DirectCorr`): cascade hypotheses, plane-sweep correlation per neighbour,
//! the hypothesis-axis pyramid, and the per-iteration lookup with aggregation.

use std::ops::Range;

use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::net::sampled_dot;
use nalgebra::{Matrix3, Matrix4};

mod aggregation;
mod hypotheses;
mod projection;
mod pyramid;
#[cfg(test)]
mod tests;
mod volume;
pub use aggregation::*;
pub use hypotheses::*;
pub use projection::*;
pub use pyramid::*;
pub use volume::*;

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
