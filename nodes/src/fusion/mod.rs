//! Nodes that turn depth maps into point clouds: multi-resolution fusion of
//! the network's two depth maps, the dynamic-consistency stitch, and the
//! unfiltered back-projection.

use std::borrow::Cow;

use crate::scene::DepthMap;

pub mod backproject;
pub mod dcc_stitch;
pub mod multires;
#[cfg(any(test, feature = "parity"))]
pub mod parity;
pub mod reproject;
pub mod resample;

/// `depth` with every value that is not a depth (NaN, ±inf, negative) set
/// to 0, the "no depth" marker, and how many there were. Borrowed when the
/// map is clean, which is the usual case.
pub fn invalid_to_zero(depth: &DepthMap) -> (Cow<'_, DepthMap>, usize) {
    let bad = depth
        .data
        .iter()
        .filter(|d| !(d.is_finite() && **d >= 0.0))
        .count();
    if bad == 0 {
        return (Cow::Borrowed(depth), 0);
    }
    let mut clean = depth.clone();
    for d in &mut clean.data {
        if !(d.is_finite() && *d >= 0.0) {
            *d = 0.0;
        }
    }
    (Cow::Owned(clean), bad)
}
