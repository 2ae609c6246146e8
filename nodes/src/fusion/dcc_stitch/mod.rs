//! `fusion.dcc_stitch`: the point-cloud stitch of CER-MVS — dynamic
//! consistency check with an adaptive threshold (paper Sec. 3.4; reference
//! `fusion.py`, after D2HC-RMVSNet). docs/reproduction.md lists the behaviour reproduced here.
//!
//! For reference view r and each source view s of its pair list, r's pixels
//! are projected with their depth into s, s's depth is sampled there
//! (bilinear, zero outside) and the point is projected back into r: `dist`
//! is the pixel distance to where it started, `rel` the relative depth
//! difference. With `m = 10^e`, source s passes level i (2..10) where
//! `dist < i/(4m)` and `rel < i/(1300m)`; a pixel is kept when for some
//! level i in 2..=min(n_src, 10) at least i sources pass it. The kept depth
//! is the mean of the pixel's own depth and the reprojected depths of the
//! sources passing level 10. `e` is found by a 10-step bisection on [-2, 2]
//! towards a mean kept fraction `p` (mean >= p: raise e, else lower it); the
//! points are those of the last step.
//!
//! How it is computed (docs/decisions.md "DCC stitch"): the geometry of a
//! pixel does not depend on `e`, and whether the pixel is kept falls
//! monotonically with `e`. Every exponent the bisection can visit lies on the
//! grid `-2 + 4j/2^steps`, so one pass finds, per pixel, the first grid
//! exponent at which it is no longer kept ([`first_failing`]: a bound from
//! the sorted source errors, settled by the exact comparisons above) and
//! adds it to a per-view histogram; the bisection then reads kept fractions
//! off the histograms, and the final pass reprojects only the pixels kept at
//! the final exponent, for their fused depth and points. About 1.25
//! geometry passes instead of ten, the same decisions bit for bit
//! ([`dcc_stitch_reference`] is the plain ten-pass transcription; a test
//! compares the two), and only the maps of the views in use are held at
//! stitching resolution.

use std::borrow::Cow;

use burn::tensor::Device;
use image::RgbImage;
use mvsflow_core::{
    BuildCtx, GatherInputs, GatherNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind,
    Outputs, Params, Placement, Port, Problem, RunCtx, ValidateCtx,
};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use rayon::prelude::*;

use crate::fusion::invalid_to_zero;
use crate::fusion::reproject::{COEFFICIENTS, SourceMap, reproject_sources};
use crate::fusion::resample::{resize_linear, resize_linear_channels, sample_bilinear_zero};
use crate::scene::{DepthMap, PointCloud, View, ViewSet, axis_box};

mod bisection;
mod consistency;
mod frame;
mod reference;
#[cfg(test)]
mod tests;
pub use bisection::*;
use consistency::*;
use frame::*;
pub use reference::*;

const DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "Depth map of the reference view (any resolution of its image; see `rescale`)",
);
const VIEWS: Port<ViewSet> = Port::new(
    "views",
    "Reference view (camera, colours) and its pair list",
);
const POINTS: Port<PointCloud> = Port::new(
    "points",
    "Consistent pixels of every view as world points, coloured from the reference images",
);

/// Levels of the check: i = 2..=10 (reference `range(2, 11)`).
const LEVELS: usize = 9;
/// The bisection interval of the exponent e (reference `thre_left/right`).
const EXPONENT_LOW: f64 = -2.0;
const EXPONENT_HIGH: f64 = 2.0;
/// The reference's distance and relative-depth scales: level i passes where
/// `dist < i / (4m)` and `rel < i / (1300m)`.
const DIST_SCALE: f64 = 4.0;
const REL_SCALE: f64 = 1300.0;

/// Parameters of the stitch (the node's parameters).
#[derive(Clone, Debug, PartialEq)]
pub struct StitchParams {
    /// Depth maps are resized by this factor before stitching (reference
    /// `rescale`: DTU 2 = native for fused maps at 1/2; T&T 1 = half native).
    pub rescale: f64,
    /// Target mean kept fraction `p` of the bisection.
    pub keep_fraction: f64,
    /// Bisection steps (reference: 10).
    pub steps: usize,
    /// `Some(e)`: no bisection, use this consistency exponent.
    pub fixed_exponent: Option<f64>,
    /// Keep only points inside (xmin, ymin, zmin, xmax, ymax, zmax), world units.
    pub bbox: Option<[f64; 6]>,
    /// Return every view's final mask and fused depth (tests, parity).
    pub keep_maps: bool,
}

impl Default for StitchParams {
    fn default() -> Self {
        StitchParams {
            rescale: 1.0,
            keep_fraction: 0.25,
            steps: 10,
            fixed_exponent: None,
            bbox: None,
            keep_maps: false,
        }
    }
}

/// One view to stitch: its depth map (clean: no NaN, inf or negative
/// values, see [`invalid_to_zero`]), the view (camera, image) and the
/// indices of its source views in the input slice (pair-list order).
#[derive(Clone, Debug)]
pub struct StitchInput<'a> {
    pub view: &'a View,
    pub depth: &'a DepthMap,
    pub sources: Vec<usize>,
}

/// One step of the bisection.
#[derive(Clone, Debug, PartialEq)]
pub struct BisectionStep {
    /// The consistency exponent e tried (m = 10^e).
    pub exponent: f64,
    /// Kept fraction of each view (views without sources: `None`, left out
    /// of the mean).
    pub fractions: Vec<Option<f64>>,
    pub mean: f64,
    /// `mean >= p`: the next step raises e (stricter).
    pub raised: bool,
}

/// A view's final keep mask and fused depth at stitching resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewMaps {
    pub width: usize,
    pub height: usize,
    pub mask: Vec<bool>,
    /// Mean of the own and consistent reprojected depths (only meaningful
    /// where `mask`).
    pub depth: Vec<f32>,
}

/// What the stitch produced.
#[derive(Clone, Debug)]
pub struct Stitched {
    pub cloud: PointCloud,
    /// The bisection (empty with a fixed exponent).
    pub steps: Vec<BisectionStep>,
    /// The exponent of the points.
    pub exponent: f64,
    /// Kept fraction of each view at that exponent.
    pub fractions: Vec<Option<f64>>,
    /// With `keep_maps`: every view's mask and fused depth.
    pub maps: Option<Vec<ViewMaps>>,
}

/// Why the stitch could not run: a view whose image, camera or depth map
/// do not fit together, or a source the kernel could not reproject.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct StitchError(pub String);

impl From<String> for StitchError {
    fn from(m: String) -> Self {
        StitchError(m)
    }
}

impl From<&str> for StitchError {
    fn from(m: &str) -> Self {
        StitchError(m.to_string())
    }
}

mvsflow_core::node_params! {
    /// Parameters of `fusion.dcc_stitch`.
    pub struct DccStitchParams {
        /// Resize the depth maps by this factor first (DTU: 2 = native from 1/2-res maps; T&T: 1 = half native)
        pub rescale: f64 = 1.0, in [0.125, 8.0];
        /// Target mean kept fraction p of the bisection
        pub keep_fraction: f64 = 0.25, in [0.0, 1.0];
        /// Search the consistency exponent e by bisection on [-2, 2]; false: use `consistency_exponent`
        pub bisection: bool = true;
        /// Bisection steps (reference: 10)
        pub bisection_steps: usize = 10, in [1, 16];
        /// Fixed exponent e (thresholds scale with 1/10^e) when `bisection = false`
        pub consistency_exponent: f64 = 0.0, in [-8.0, 8.0];
        /// Source views per reference view: the first of its pair list (reference: 10)
        pub sources: usize = 10, in [1, 64];
        /// Keep points inside [xmin, ymin, zmin, xmax, ymax, zmax] (world units); [] = no crop
        pub bbox: Vec<f64> = Vec::<f64>::new();
    }
}

/// The crop box of a `bbox` list: none for `[]` (see [`axis_box`]).
fn crop_box(bbox: &[f64]) -> Result<Option<[f64; 6]>, String> {
    Ok(axis_box(bbox)?.map(|(lo, hi)| [lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]]))
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "fusion.dcc_stitch",
            NodeKind::Gather,
            "Stitch all views' depth maps into one coloured point cloud (CER-MVS dynamic consistency check)",
        )
        .with_gpu()
        .input(DEPTH.spec())
        .input(VIEWS.spec())
        .output(POINTS.spec())
        .params(DccStitchParams::specs())
    }

    fn validate(&self, params: &Params, _ctx: &ValidateCtx) -> Vec<Problem> {
        match DccStitchParams::from_params(params).map(|p| crop_box(&p.bbox)) {
            Ok(Err(message)) => vec![Problem::param("bbox", message)],
            _ => vec![],
        }
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        // On a GPU the reprojections run in the f32 kernel there; the CPU
        // keeps the exact f64 path.
        let geometry = match ctx.placement {
            Placement::Gpu(_) => {
                let device = crate::tensor::device::burn_device(ctx.placement);
                if crate::tensor::device::on_cpu(&device) {
                    Geometry::Exact
                } else {
                    Geometry::Kernel(device)
                }
            }
            Placement::Cpu => Geometry::Exact,
        };
        let p = DccStitchParams::from_params(params)?;
        let bbox =
            crop_box(&p.bbox).map_err(|m| NodeError::msg(format!("parameter `bbox`: {m}")))?;
        Ok(NodeImpl::Gather(Box::new(DccStitch {
            params: StitchParams {
                rescale: p.rescale,
                keep_fraction: p.keep_fraction,
                steps: p.bisection_steps,
                fixed_exponent: (!p.bisection).then_some(p.consistency_exponent),
                bbox,
                keep_maps: false,
            },
            sources: p.sources,
            geometry,
        })))
    }
}

struct DccStitch {
    params: StitchParams,
    sources: usize,
    geometry: Geometry,
}

/// The node's work on gathered items: map pair lists to views, clean the
/// maps, stitch. Returns the result and the warnings to log (each naming
/// the node and view).
pub fn stitch_views(
    node: &str,
    sets: &[&ViewSet],
    depths: &[&DepthMap],
    sources: usize,
    params: &StitchParams,
    geometry: Geometry,
) -> Result<(Stitched, Vec<String>), NodeError> {
    let fail = |m: String| NodeError::msg(format!("{node}: {m}"));
    let mut warnings = Vec::new();
    let mut clean = Vec::with_capacity(depths.len());
    for (set, depth) in sets.iter().zip(depths) {
        let (depth, bad) = invalid_to_zero(depth);
        if bad > 0 {
            warnings.push(format!(
                "{node}: view `{}`: {bad} depth values are NaN, infinite or negative; \
                 treated as no depth",
                set.reference.name
            ));
        }
        clean.push(depth);
    }
    let index: std::collections::HashMap<&str, usize> = sets
        .iter()
        .enumerate()
        .map(|(i, v)| (v.reference.name.as_str(), i))
        .collect();
    let mut inputs = Vec::with_capacity(sets.len());
    for (r, set) in sets.iter().enumerate() {
        let name = &set.reference.name;
        let mut srcs = Vec::new();
        for nb in set.neighbours.iter().take(sources) {
            let s = *index.get(nb.name.as_str()).ok_or_else(|| {
                fail(format!(
                    "view `{name}`: its pair list names view `{}`, which is not among the {} \
                     stitched views",
                    nb.name,
                    sets.len()
                ))
            })?;
            if s != r {
                srcs.push(s);
            }
        }
        match srcs.len() {
            0 => warnings.push(format!(
                "{node}: view `{name}` has an empty pair list; it gives no points and is left \
                 out of the kept fraction"
            )),
            1 => warnings.push(format!(
                "{node}: view `{name}` has one source view; the check needs at least two \
                 consistent sources, so it gives no points"
            )),
            _ => {}
        }
        inputs.push(StitchInput {
            view: set.reference.as_ref(),
            depth: clean[r].as_ref(),
            sources: srcs,
        });
    }
    let out = dcc_stitch_with(&inputs, params, geometry)
        .map_err(|e| NodeError::from_source(e).context(node))?;
    if out.cloud.is_empty() {
        warnings.push(format!(
            "{node}: no point passed the consistency check (e = {}); kept fractions: {}; \
             the point cloud is empty",
            out.exponent,
            fraction_list(sets, &out.fractions)
        ));
    }
    Ok((out, warnings))
}

fn fraction_list(sets: &[&ViewSet], fractions: &[Option<f64>]) -> String {
    fractions
        .iter()
        .zip(sets)
        .map(|(f, v)| match f {
            Some(f) => format!("{} {f:.4}", v.reference.name),
            None => format!("{} -", v.reference.name),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

impl GatherNode for DccStitch {
    fn run(&self, ctx: &RunCtx, inputs: &GatherInputs) -> Result<Outputs, NodeError> {
        let node = ctx.node_id;
        let mut sets = Vec::with_capacity(inputs.items.len());
        let mut depths = Vec::with_capacity(inputs.items.len());
        for (_key, item) in &inputs.items {
            sets.push(item.get(VIEWS)?);
            depths.push(item.get(DEPTH)?);
        }
        let (out, warnings) = stitch_views(
            node,
            &sets,
            &depths,
            self.sources,
            &self.params,
            self.geometry.clone(),
        )?;
        for w in &warnings {
            tracing::warn!("{w}");
        }
        for (k, s) in out.steps.iter().enumerate() {
            tracing::info!(
                "{node}: bisection step {k}: e = {}, m = {:.6}, mean kept fraction {:.4} -> {}",
                s.exponent,
                10f64.powf(s.exponent),
                s.mean,
                if s.raised { "raise e" } else { "lower e" }
            );
        }
        if !out.cloud.is_empty() {
            tracing::info!(
                "{node}: {} points at e = {} (m = {:.6}); kept fractions: {}",
                out.cloud.len(),
                out.exponent,
                10f64.powf(out.exponent),
                fraction_list(&sets, &out.fractions)
            );
        }
        Ok(Outputs::new().with(POINTS, out.cloud))
    }
}
