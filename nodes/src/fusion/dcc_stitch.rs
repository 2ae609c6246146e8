//! `fusion.dcc_stitch`: the point-cloud stitch of CER-MVS — dynamic
//! consistency check with an adaptive threshold (paper Sec. 3.4; reference
//! `fusion.py`, after D2HC-RMVSNet). cer-mvs-reference.md "Point-cloud
//! stitching" lists the behaviour reproduced here.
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
    Outputs, ParamSpec, Params, Placement, PortSpec, RunCtx,
};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use rayon::prelude::*;

use crate::fusion::invalid_to_zero;
use crate::fusion::reproject::{COEFFICIENTS, SourceMap, reproject_sources};
use crate::fusion::resample::{resize_linear, resize_linear_channels, sample_bilinear_zero};
use crate::scene::{DEPTH_MAP, DepthMap, POINT_CLOUD, PointCloud, VIEW_SET, View, ViewSet};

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

/// A view's camera at stitching resolution: the reference resizes the image
/// by one factor so that it covers the depth map, crops the excess
/// symmetrically and scales K to match (`fusion.py` `modify_camera_parameters`).
#[derive(Clone, Debug)]
struct Frame {
    width: usize,
    height: usize,
    /// K at stitching resolution.
    pixel_from_cam: Matrix3<f64>,
    cam_from_world: Matrix4<f64>,
    /// Image scale factor and crop (columns when `crop_cols`, else rows).
    scale: f64,
    crop: usize,
    crop_cols: bool,
}

fn frame(view: &View, depth: &DepthMap, rescale: f64) -> Result<Frame, String> {
    let cam = &view.camera;
    if view.image.dimensions() != (cam.width, cam.height) {
        let (w, h) = view.image.dimensions();
        return Err(format!(
            "image is {w}x{h} but the camera is {}x{}",
            cam.width, cam.height
        ));
    }
    if depth.width == 0
        || depth.height == 0
        || depth.data.len() != depth.width as usize * depth.height as usize
    {
        return Err(format!(
            "depth map of {}x{} holds {} values",
            depth.width,
            depth.height,
            depth.data.len()
        ));
    }
    // Python `int(w * rescale)`.
    let width = (depth.width as f64 * rescale) as usize;
    let height = (depth.height as f64 * rescale) as usize;
    if width == 0 || height == 0 {
        return Err(format!(
            "depth map of {}x{} rescaled by {rescale} is empty",
            depth.width, depth.height
        ));
    }
    let (iw, ih) = (cam.width as f64, cam.height as f64);
    let mut scale = height as f64 / ih;
    let mut crop_cols = true;
    if width as f64 / iw > scale {
        scale = width as f64 / iw;
        crop_cols = false;
    }
    // OpenCV's destination size for fx = fy = scale: rounded.
    let rw = (iw * scale).round_ties_even() as usize;
    let rh = (ih * scale).round_ties_even() as usize;
    let (excess, total) = if crop_cols {
        (rw as f64 - width as f64, rw as f64)
    } else {
        (rh as f64 - height as f64, rh as f64)
    };
    // The reference crops the network's rounding of odd sizes; a larger
    // difference means the map is not of this camera.
    if excess < 0.0 || excess > 0.05 * total {
        return Err(format!(
            "depth map is {}x{} (stitched at {width}x{height}) but the camera is {}x{}: \
             the aspect ratios differ",
            depth.width, depth.height, cam.width, cam.height
        ));
    }
    let crop = (excess / 2.0).ceil() as usize;
    let mut k = cam.pixel_from_cam;
    for c in 0..3 {
        k[(0, c)] *= scale;
        k[(1, c)] *= scale;
    }
    if crop_cols {
        k[(0, 2)] -= crop as f64;
    } else {
        k[(1, 2)] -= crop as f64;
    }
    Ok(Frame {
        width,
        height,
        pixel_from_cam: k,
        cam_from_world: cam.cam_from_world,
        scale,
        crop,
        crop_cols,
    })
}

/// The depth map of a view at stitching resolution (resized with OpenCV's
/// INTER_LINEAR like the reference; borrowed when no resize is needed).
fn stitch_depth<'a>(depth: &'a DepthMap, f: &Frame) -> Cow<'a, [f32]> {
    if (depth.width as usize, depth.height as usize) == (f.width, f.height) {
        Cow::Borrowed(&depth.data)
    } else {
        Cow::Owned(resize_linear(
            &depth.data,
            depth.width as usize,
            depth.height as usize,
            f.width,
            f.height,
        ))
    }
}

/// The reference image's colours at stitching resolution, row-major RGB:
/// the reference scales the 8-bit image to [0, 1] in f32, resizes it (OpenCV
/// INTER_LINEAR, fx = fy = scale), crops, and writes `uint8(value * 255)`
/// (truncating, in f64).
fn stitch_colours(image: &RgbImage, f: &Frame) -> Vec<[u8; 3]> {
    let (iw, ih) = (image.width() as usize, image.height() as usize);
    let unit: Vec<f32> = image.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
    let (rw, rh) = (
        (iw as f64 * f.scale).round_ties_even() as usize,
        (ih as f64 * f.scale).round_ties_even() as usize,
    );
    let resized = if (rw, rh) == (iw, ih) {
        unit
    } else {
        resize_linear_channels(&unit, iw, ih, 3, rw, rh, 1.0 / f.scale, 1.0 / f.scale)
    };
    let (c0, r0) = if f.crop_cols {
        (f.crop, 0)
    } else {
        (0, f.crop)
    };
    let byte = |v: f32| (v as f64 * 255.0) as u8;
    let mut out = Vec::with_capacity(f.width * f.height);
    for row in 0..f.height {
        for col in 0..f.width {
            let i = ((row + r0).min(rh - 1) * rw + (col + c0).min(rw - 1)) * 3;
            out.push([byte(resized[i]), byte(resized[i + 1]), byte(resized[i + 2])]);
        }
    }
    out
}

fn invert(m: &Matrix4<f64>, name: &str) -> Result<Matrix4<f64>, String> {
    m.try_inverse()
        .ok_or_else(|| format!("view `{name}`: camera pose is not invertible"))
}

/// The reference's thresholds at exponent e: `i / (10^e · 4)` and
/// `i / (10^e · 1300)` for i = 2..=10, computed in the same order.
#[derive(Clone, Copy, Debug)]
struct Thresholds {
    dist: [f64; LEVELS],
    rel: [f64; LEVELS],
}

impl Thresholds {
    fn at(exponent: f64) -> Self {
        let m = 10f64.powf(exponent);
        let (t1, t2) = (m * DIST_SCALE, m * REL_SCALE);
        let mut t = Thresholds {
            dist: [0.0; LEVELS],
            rel: [0.0; LEVELS],
        };
        for l in 0..LEVELS {
            let i = (l + 2) as f64;
            t.dist[l] = i / t1;
            t.rel[l] = i / t2;
        }
        t
    }

    /// Source passes level `l + 2`.
    #[inline]
    fn passes(&self, l: usize, dist: f64, rel: f64) -> bool {
        dist < self.dist[l] && rel < self.rel[l]
    }
}

/// One source view's reprojection of a reference pixel.
#[derive(Clone, Copy, Debug, Default)]
struct Reprojection {
    dist: f64,
    rel: f64,
    depth: f64,
}

/// Whether a pixel with these per-source reprojections is kept: for some
/// level i in 2..=min(n_src, 10), at least i sources pass level i. Levels
/// are nested (thresholds grow with i), so each source counts from the
/// first level it passes.
#[inline]
fn kept(reprojections: &[Reprojection], t: &Thresholds) -> bool {
    let top = reprojections.len().min(LEVELS + 1);
    if top < 2 {
        return false;
    }
    let mut first_pass = [0u32; LEVELS];
    for r in reprojections {
        // The first level whose distance threshold exceeds `dist`, and the
        // same for `rel`: both threshold lists grow with the level, so the
        // first level passed is the later of the two (NaN passes none).
        // Counted rather than binary-searched: nine branch-free compares
        // (the thresholds ascend, so the count is the partition point).
        #[allow(clippy::neg_cmp_op_on_partial_ord)] // NaN must fail every level
        let by_dist: usize = t.dist.iter().map(|&x| !(r.dist < x) as usize).sum();
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        let by_rel: usize = t.rel.iter().map(|&x| !(r.rel < x) as usize).sum();
        let l = by_dist.max(by_rel);
        if l < top - 1 {
            first_pass[l] += 1;
        }
    }
    let mut passing = 0;
    for (l, n) in first_pass.iter().enumerate().take(top - 1) {
        passing += n;
        if passing as usize >= l + 2 {
            return true;
        }
    }
    false
}

/// Mean of the own depth and the reprojected depths passing level 10.
#[inline]
fn fused_depth(depth: f64, reprojections: &[Reprojection], t: &Thresholds) -> f32 {
    let (mut sum, mut n) = (0.0, 0.0);
    for r in reprojections {
        if t.passes(LEVELS - 1, r.dist, r.rel) {
            sum += r.depth;
            n += 1.0;
        }
    }
    ((sum + depth) / (n + 1.0)) as f32
}

/// The first grid index in `1..grid` at which a pixel with these
/// reprojections is no longer kept (`grid` when kept everywhere): what a
/// binary search with [`kept`] over `tables` finds, mostly without calling
/// [`kept`] at all (instead of `log2(grid)` times).
///
/// Source s passes level i at m = 10^e exactly when `m · u_s < i` with
/// `u_s = max(4·dist, 1300·rel)` (up to the rounding of the reference's
/// thresholds), so with the `u` sorted ascending, the pixel is kept while
/// `m < max_i i / u_(i)`. That bound gives the index up to rounding; near a
/// grid exponent the exact comparisons of [`kept`] at the guess and its
/// neighbour settle it.
/// `u` is a scratch buffer.
fn first_failing(
    reprojections: &[Reprojection],
    tables: &[Thresholds],
    grid: usize,
    u: &mut Vec<f64>,
) -> usize {
    let top = reprojections.len().min(LEVELS + 1);
    if top < 2 {
        return 1;
    }
    u.clear();
    u.extend(reprojections.iter().map(|r| {
        let v = (DIST_SCALE * r.dist).max(REL_SCALE * r.rel);
        // NaN fails every level.
        if r.dist.is_nan() || r.rel.is_nan() {
            f64::INFINITY
        } else {
            v
        }
    }));
    u.sort_unstable_by(f64::total_cmp);
    let bound = (2..=top)
        .map(|i| i as f64 / u[i - 1])
        .fold(0.0f64, f64::max);
    let span = EXPONENT_HIGH - EXPONENT_LOW;
    let guess = if bound.is_nan() || bound <= 0.0 {
        1.0
    } else {
        ((bound.log10() - EXPONENT_LOW) / span * grid as f64).ceil()
    };
    let mut c = if guess.is_nan() {
        1
    } else {
        guess.clamp(1.0, grid as f64) as usize
    };
    // Far from both neighbouring grid exponents, the exact comparisons
    // cannot decide otherwise: the reference's thresholds and `u` carry a
    // relative rounding error of a few 1e-16, a margin of 1e-9 in log10
    // is 2e-9 relative. (At the margin, and for an infinite or zero bound,
    // `kept` decides.)
    const MARGIN: f64 = 1e-9;
    let le = bound.log10();
    if le.is_finite() {
        let below = c == 1 || le - grid_exponent(c - 1, grid) > MARGIN;
        let above = c == grid || grid_exponent(c, grid) - le > MARGIN;
        if below && above {
            return c;
        }
    }
    // Invariant wanted: kept below c (from index 1), not kept at c.
    while c > 1 && !kept(reprojections, &tables[c - 1]) {
        c -= 1;
    }
    while c < grid && kept(reprojections, &tables[c]) {
        c += 1;
    }
    c
}

/// A (reference, source) pair with its projections folded into two
/// homographies and offsets: source pixel `p = d·A[x y 1] + a`, reprojected
/// reference pixel `q = ds·B[xs ys 1] + b`, reprojected depth
/// `ds·(c·[xs ys 1]) + c0`.
struct Pair<'a> {
    a: Matrix3<f64>,
    a0: Vector3<f64>,
    b: Matrix3<f64>,
    b0: Vector3<f64>,
    c: Vector3<f64>,
    c0: f64,
    map: &'a [f32],
    width: usize,
    height: usize,
}

impl<'a> Pair<'a> {
    fn new(r: &Frame, s: &Frame, map: &'a [f32], names: (&str, &str)) -> Result<Self, String> {
        let kr_inv = r
            .pixel_from_cam
            .try_inverse()
            .ok_or_else(|| format!("view `{}`: intrinsics are not invertible", names.0))?;
        let ks_inv = s
            .pixel_from_cam
            .try_inverse()
            .ok_or_else(|| format!("view `{}`: intrinsics are not invertible", names.1))?;
        let src_from_ref = s.cam_from_world * invert(&r.cam_from_world, names.0)?;
        let ref_from_src = r.cam_from_world * invert(&s.cam_from_world, names.1)?;
        let rot = |m: &Matrix4<f64>| m.fixed_view::<3, 3>(0, 0).into_owned();
        let tr = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
        let back = rot(&ref_from_src) * ks_inv;
        Ok(Pair {
            a: s.pixel_from_cam * rot(&src_from_ref) * kr_inv,
            a0: s.pixel_from_cam * tr(&src_from_ref),
            b: r.pixel_from_cam * back,
            b0: r.pixel_from_cam * tr(&ref_from_src),
            c: back.row(2).transpose(),
            c0: ref_from_src[(2, 3)],
            map,
            width: s.width,
            height: s.height,
        })
    }

    /// The pair as the f32 numbers of the reprojection kernel
    /// (`reproject.rs`: A row-major, a, B, b, c, c0).
    fn coefficients(&self) -> [f32; COEFFICIENTS] {
        let mut k = [0.0f32; COEFFICIENTS];
        for r in 0..3 {
            for c in 0..3 {
                k[r * 3 + c] = self.a[(r, c)] as f32;
                k[12 + r * 3 + c] = self.b[(r, c)] as f32;
            }
            k[9 + r] = self.a0[r] as f32;
            k[21 + r] = self.b0[r] as f32;
            k[24 + r] = self.c[r] as f32;
        }
        k[27] = self.c0 as f32;
        k
    }

    #[inline]
    fn reproject(&self, x: f64, y: f64, depth: f64) -> Reprojection {
        let v = Vector3::new(x, y, 1.0);
        let p = self.a * v * depth + self.a0;
        let (xs, ys) = (p.x / p.z, p.y / p.z);
        let ds = sample_bilinear_zero(self.map, self.width, self.height, xs, ys);
        let w = Vector3::new(xs, ys, 1.0);
        let q = self.b * w * ds + self.b0;
        let depth_rep = self.c.dot(&w) * ds + self.c0;
        let (xr, yr) = (q.x / q.z, q.y / q.z);
        Reprojection {
            dist: ((xr - x).powi(2) + (yr - y).powi(2)).sqrt(),
            rel: (depth_rep - depth).abs() / depth,
            depth: depth_rep,
        }
    }
}

/// Where the stitch computes the reprojections.
#[derive(Clone, Debug, Default)]
pub enum Geometry {
    /// On the CPU in f64, the reference's decisions bit for bit (default).
    #[default]
    Exact,
    /// With the f32 reprojection kernel on this burn device (wgpu on a
    /// GPU; `reproject.rs`); the bisection and the fusion stay on the CPU.
    Kernel(Device),
}

/// A reference view's reprojections into its sources: computed per pixel
/// (exact) or read from the kernel's planes.
enum Reprojections<'p> {
    Exact(&'p [Pair<'p>]),
    Planes(&'p [Vec<f32>]),
}

impl Reprojections<'_> {
    /// Pixel `i` at (x, y) with depth `d`, into every source.
    #[inline]
    fn fill(&self, i: usize, x: f64, y: f64, d: f64, reps: &mut [Reprojection]) {
        match self {
            Reprojections::Exact(pairs) => {
                for (rep, pair) in reps.iter_mut().zip(pairs.iter()) {
                    *rep = pair.reproject(x, y, d);
                }
            }
            Reprojections::Planes(planes) => {
                for (rep, p) in reps.iter_mut().zip(planes.iter()) {
                    let n = p.len() / 3;
                    *rep = Reprojection {
                        dist: p[i] as f64,
                        rel: p[n + i] as f64,
                        depth: p[2 * n + i] as f64,
                    };
                }
            }
        }
    }
}

/// A view's histogram over the bisection grid and its pixels' first failing
/// grid index minus one (see [`Prepared::grid_histograms`]).
type ViewHistogram = (Vec<u64>, Vec<u16>);

/// Everything prepared once: frames, checks, and which views take part.
struct Prepared<'a> {
    inputs: &'a [StitchInput<'a>],
    frames: Vec<Frame>,
    geometry: Geometry,
}

fn prepare<'a>(
    inputs: &'a [StitchInput<'a>],
    params: &StitchParams,
    geometry: Geometry,
) -> Result<Prepared<'a>, String> {
    let mut frames = Vec::with_capacity(inputs.len());
    for inp in inputs {
        let f = frame(inp.view, inp.depth, params.rescale)
            .map_err(|e| format!("view `{}`: {e}", inp.view.name))?;
        invert(&f.cam_from_world, &inp.view.name)?;
        frames.push(f);
    }
    for inp in inputs {
        if let Some(&bad) = inp.sources.iter().find(|&&s| s >= inputs.len()) {
            return Err(format!(
                "view `{}`: source index {bad} is out of range ({} views)",
                inp.view.name,
                inputs.len()
            ));
        }
    }
    Ok(Prepared {
        inputs,
        frames,
        geometry,
    })
}

impl Prepared<'_> {
    /// The reprojections of reference view `r` into its sources, with the
    /// maps at stitching resolution (held only while `r` is processed).
    fn with_reprojections<T>(
        &self,
        r: usize,
        run: impl FnOnce(&[f32], &Reprojections) -> Result<T, String>,
    ) -> Result<T, String> {
        let inp = &self.inputs[r];
        let ref_map = stitch_depth(inp.depth, &self.frames[r]);
        let maps: Vec<Cow<[f32]>> = inp
            .sources
            .iter()
            .map(|&s| stitch_depth(self.inputs[s].depth, &self.frames[s]))
            .collect();
        let pairs = inp
            .sources
            .iter()
            .zip(&maps)
            .map(|(&s, map)| {
                Pair::new(
                    &self.frames[r],
                    &self.frames[s],
                    map,
                    (&inp.view.name, &self.inputs[s].view.name),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        match &self.geometry {
            Geometry::Exact => run(&ref_map, &Reprojections::Exact(&pairs)),
            Geometry::Kernel(device) => {
                let f = &self.frames[r];
                let sources: Vec<SourceMap> = pairs
                    .iter()
                    .map(|p| SourceMap {
                        map: p.map,
                        width: p.width,
                        height: p.height,
                        coefficients: p.coefficients(),
                    })
                    .collect();
                let planes = reproject_sources(device, &ref_map, f.width, f.height, &sources)
                    .map_err(|e| format!("view `{}`: {e}", inp.view.name))?;
                run(&ref_map, &Reprojections::Planes(&planes))
            }
        }
    }

    fn pixels(&self, r: usize) -> usize {
        self.frames[r].width * self.frames[r].height
    }

    /// Per view, a histogram over the bisection grid `-2 + 4j/grid`
    /// (j = 1..grid-1): `hist[c]` counts the pixels kept exactly at the grid
    /// exponents j < c; and per pixel `c - 1` (u16: half a depth map per
    /// view), so the final pass knows which pixels are kept without
    /// checking them again.
    fn grid_histograms(&self, grid: usize) -> Result<Vec<ViewHistogram>, String> {
        let tables: Vec<Thresholds> = (0..grid)
            .map(|j| Thresholds::at(grid_exponent(j, grid)))
            .collect();
        (0..self.inputs.len())
            .into_par_iter()
            .map(|r| {
                let mut hist = vec![0u64; grid + 1];
                if self.inputs[r].sources.is_empty() {
                    return Ok((hist, Vec::new()));
                }
                let n_src = self.inputs[r].sources.len();
                self.with_reprojections(r, |ref_map, reprojections| {
                    let w = self.frames[r].width;
                    let mut reps = vec![Reprojection::default(); n_src];
                    let mut scratch = Vec::with_capacity(n_src);
                    let mut first = Vec::with_capacity(ref_map.len());
                    for (i, &d) in ref_map.iter().enumerate() {
                        let mut c = 1;
                        if d > 0.0 {
                            let (x, y) = ((i % w) as f64, (i / w) as f64);
                            reprojections.fill(i, x, y, d as f64, &mut reps);
                            c = first_failing(&reps, &tables, grid, &mut scratch);
                        }
                        hist[c] += 1;
                        // c <= grid <= 2^16 (at most 16 steps).
                        first.push((c - 1) as u16);
                    }
                    Ok((hist, first))
                })
            })
            .collect()
    }

    /// The final pass at one exponent: points, colours, kept counts and
    /// (with `keep_maps`) masks and fused depths.
    /// `known`: per view the `c - 1` of [`Self::grid_histograms`] and the
    /// grid index of `exponent`; a pixel is kept there when `c > j`, so only
    /// kept pixels are reprojected (for their fused depth).
    fn final_pass(
        &self,
        exponent: f64,
        keep_maps: bool,
        known: Option<(&[Vec<u16>], usize)>,
    ) -> Result<Vec<ViewOutput>, String> {
        let t = Thresholds::at(exponent);
        (0..self.inputs.len())
            .into_par_iter()
            .map(|r| {
                let f = &self.frames[r];
                let mut out = ViewOutput::new(keep_maps, f);
                if self.inputs[r].sources.is_empty() {
                    return Ok(out);
                }
                let n_src = self.inputs[r].sources.len();
                self.with_reprojections(r, |ref_map, reprojections| {
                    let mut reps = vec![Reprojection::default(); n_src];
                    let mut kept_pixels = Vec::new();
                    let first = known.map(|(f, j)| (&f[r], j));
                    for (i, &d) in ref_map.iter().enumerate() {
                        if d <= 0.0 {
                            continue;
                        }
                        if let Some((first, j)) = first
                            && (first[i] as usize) < j
                        {
                            continue;
                        }
                        let (x, y) = ((i % f.width) as f64, (i / f.width) as f64);
                        reprojections.fill(i, x, y, d as f64, &mut reps);
                        if first.is_some() || kept(&reps, &t) {
                            kept_pixels.push((i, fused_depth(d as f64, &reps, &t)));
                        }
                    }
                    out.finish(self, r, &kept_pixels);
                    Ok(out)
                })
            })
            .collect()
    }
}

/// A view's share of the result.
struct ViewOutput {
    kept: usize,
    cloud: PointCloud,
    maps: Option<ViewMaps>,
}

impl ViewOutput {
    fn new(keep_maps: bool, f: &Frame) -> Self {
        let pixels = f.width * f.height;
        ViewOutput {
            kept: 0,
            cloud: PointCloud::default(),
            maps: keep_maps.then(|| ViewMaps {
                width: f.width,
                height: f.height,
                mask: vec![false; pixels],
                depth: vec![0.0; pixels],
            }),
        }
    }

    /// Back-project the kept pixels to world points coloured from the image
    /// (reference: `inv(K)·[x y 1]·depth`, then `inv(extrinsic)`).
    fn finish(&mut self, prep: &Prepared, r: usize, kept: &[(usize, f32)]) {
        let f = &prep.frames[r];
        if let Some(m) = &mut self.maps {
            for &(i, d) in kept {
                m.mask[i] = true;
                m.depth[i] = d;
            }
        }
        self.kept = kept.len();
        if kept.is_empty() {
            return;
        }
        let colours = stitch_colours(&prep.inputs[r].view.image, f);
        // Checked invertible in `prepare`.
        let world_from_cam = f
            .cam_from_world
            .try_inverse()
            .unwrap_or_else(Matrix4::identity);
        let k_inv = f
            .pixel_from_cam
            .try_inverse()
            .unwrap_or_else(Matrix3::identity);
        self.cloud.positions.reserve(kept.len());
        self.cloud.colors.reserve(kept.len());
        for &(i, d) in kept {
            let (x, y) = ((i % f.width) as f64, (i / f.width) as f64);
            let p_cam = k_inv * Vector3::new(x, y, 1.0) * d as f64;
            let p = world_from_cam * Vector4::new(p_cam.x, p_cam.y, p_cam.z, 1.0);
            self.cloud
                .positions
                .push([p.x as f32, p.y as f32, p.z as f32]);
            self.cloud.colors.push(colours[i]);
        }
    }
}

/// The exponent of grid index j of the bisection grid with `grid` cells.
/// Bisection midpoints are exact dyadic numbers, so this equals the
/// reference's repeated `(left + right) / 2` bit for bit.
fn grid_exponent(j: usize, grid: usize) -> f64 {
    EXPONENT_LOW + (EXPONENT_HIGH - EXPONENT_LOW) * (j as f64 / grid as f64)
}

/// Mean over views that have sources (a view without sources cannot be
/// checked; the reference would stop there).
fn mean_fraction(fractions: &[Option<f64>]) -> f64 {
    let v: Vec<f64> = fractions.iter().flatten().copied().collect();
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Kept fraction as the reference computes it: a float32 mean, then f64.
fn fraction(kept: usize, pixels: usize) -> f64 {
    (kept as f32 / pixels as f32) as f64
}

/// The stitch: bisection (or the fixed exponent), then the points of the
/// final exponent, cropped to the bounding box.
pub fn dcc_stitch(inputs: &[StitchInput], params: &StitchParams) -> Result<Stitched, String> {
    dcc_stitch_with(inputs, params, Geometry::Exact)
}

/// [`dcc_stitch`] with the reprojections computed as `geometry` says.
pub fn dcc_stitch_with(
    inputs: &[StitchInput],
    params: &StitchParams,
    geometry: Geometry,
) -> Result<Stitched, String> {
    let prep = prepare(inputs, params, geometry)?;
    let has_sources: Vec<bool> = inputs.iter().map(|i| !i.sources.is_empty()).collect();
    let mut steps = Vec::new();
    let mut firsts: Vec<Vec<u16>> = Vec::new();
    let mut final_index = None;
    let exponent = match params.fixed_exponent {
        Some(e) => e,
        None => {
            if params.steps > 16 {
                return Err(format!(
                    "{} bisection steps: at most 16 are supported",
                    params.steps
                ));
            }
            let grid = 1usize << params.steps;
            let (hists, first): (Vec<Vec<u64>>, Vec<Vec<u16>>) =
                prep.grid_histograms(grid)?.into_iter().unzip();
            firsts = first;
            // Pixels kept at grid index j: those whose first failing index > j.
            let kept_at =
                |r: usize, j: usize| -> usize { hists[r][j + 1..].iter().sum::<u64>() as usize };
            let (mut lo, mut hi) = (EXPONENT_LOW, EXPONENT_HIGH);
            let (mut jlo, mut jhi) = (0, grid);
            for _ in 0..params.steps {
                let e = (lo + hi) / 2.0;
                let j = (jlo + jhi) / 2;
                debug_assert_eq!(e, grid_exponent(j, grid));
                let fractions: Vec<Option<f64>> = (0..inputs.len())
                    .map(|r| has_sources[r].then(|| fraction(kept_at(r, j), prep.pixels(r))))
                    .collect();
                let mean = mean_fraction(&fractions);
                let raised = mean >= params.keep_fraction;
                if raised {
                    (lo, jlo) = (e, j);
                } else {
                    (hi, jhi) = (e, j);
                }
                steps.push(BisectionStep {
                    exponent: e,
                    fractions,
                    mean,
                    raised,
                });
                final_index = Some(j);
            }
            steps.last().map_or(0.0, |s| s.exponent)
        }
    };
    let known = final_index.map(|j| (firsts.as_slice(), j));
    let views = prep.final_pass(exponent, params.keep_maps, known)?;
    Ok(assemble(&prep, views, exponent, steps, params))
}

fn assemble(
    prep: &Prepared,
    views: Vec<ViewOutput>,
    exponent: f64,
    steps: Vec<BisectionStep>,
    params: &StitchParams,
) -> Stitched {
    let fractions = views
        .iter()
        .enumerate()
        .map(|(r, v)| {
            (!prep.inputs[r].sources.is_empty()).then(|| fraction(v.kept, prep.pixels(r)))
        })
        .collect();
    let total = views.iter().map(|v| v.cloud.len()).sum();
    let mut cloud = PointCloud {
        positions: Vec::with_capacity(total),
        colors: Vec::with_capacity(total),
    };
    let mut maps = params.keep_maps.then(Vec::new);
    for v in views {
        for (p, c) in v.cloud.positions.into_iter().zip(v.cloud.colors) {
            if let Some(b) = &params.bbox {
                let inside = (0..3).all(|a| (p[a] as f64) >= b[a] && (p[a] as f64) <= b[a + 3]);
                if !inside {
                    continue;
                }
            }
            cloud.positions.push(p);
            cloud.colors.push(c);
        }
        if let (Some(all), Some(m)) = (&mut maps, v.maps) {
            all.push(m);
        }
    }
    Stitched {
        cloud,
        steps,
        exponent,
        fractions,
        maps,
    }
}

/// The plain reference: `fusion.py` transcribed — every bisection step
/// recomputes every view's reprojections step by step (inverse intrinsics,
/// relative poses, projections), builds the nine level masks, counts and
/// averages. Slow; the tests compare [`dcc_stitch`] with it.
#[allow(clippy::needless_range_loop)] // indexed like the reference's tensors
pub fn dcc_stitch_reference(
    inputs: &[StitchInput],
    params: &StitchParams,
) -> Result<Stitched, String> {
    let prep = prepare(inputs, params, Geometry::Exact)?;
    let maps: Vec<Vec<f32>> = (0..inputs.len())
        .map(|r| stitch_depth(inputs[r].depth, &prep.frames[r]).into_owned())
        .collect();
    // One step: per view, the keep mask and fused depth at exponent e.
    let check = |e: f64| -> Vec<(Vec<bool>, Vec<f32>)> {
        let m = 10f64.powf(e);
        let (thre1, thre2) = (m * 4.0, m * 1300.0);
        (0..inputs.len())
            .map(|r| {
                let fr = &prep.frames[r];
                let n = fr.width * fr.height;
                let srcs = &inputs[r].sources;
                let n_views = 1 + srcs.len();
                let mut counts = vec![[0usize; LEVELS]; n];
                let mut sums = vec![0f64; n];
                let mut count10 = vec![0usize; n];
                for &s in srcs {
                    let fs = &prep.frames[s];
                    let kr_inv = fr
                        .pixel_from_cam
                        .try_inverse()
                        .unwrap_or_else(Matrix3::identity);
                    let ks_inv = fs
                        .pixel_from_cam
                        .try_inverse()
                        .unwrap_or_else(Matrix3::identity);
                    let src_from_ref = fs.cam_from_world
                        * fr.cam_from_world
                            .try_inverse()
                            .unwrap_or_else(Matrix4::identity);
                    let ref_from_src = fr.cam_from_world
                        * fs.cam_from_world
                            .try_inverse()
                            .unwrap_or_else(Matrix4::identity);
                    for (i, &d) in maps[r].iter().enumerate() {
                        let (x, y) = ((i % fr.width) as f64, (i / fr.width) as f64);
                        let d = d as f64;
                        let xyz_ref = kr_inv * Vector3::new(x * d, y * d, d);
                        let xyz_src = src_from_ref * xyz_ref.push(1.0);
                        let k_xyz_src = fs.pixel_from_cam * xyz_src.xyz();
                        let (xs, ys) = (k_xyz_src.x / k_xyz_src.z, k_xyz_src.y / k_xyz_src.z);
                        let ds = sample_bilinear_zero(&maps[s], fs.width, fs.height, xs, ys);
                        let xyz_src2 = ks_inv * Vector3::new(xs * ds, ys * ds, ds);
                        let xyz_rep = ref_from_src * xyz_src2.push(1.0);
                        let depth_rep = xyz_rep.z;
                        let k_xyz_rep = fr.pixel_from_cam * xyz_rep.xyz();
                        let (xr, yr) = (k_xyz_rep.x / k_xyz_rep.z, k_xyz_rep.y / k_xyz_rep.z);
                        let dist = ((xr - x).powi(2) + (yr - y).powi(2)).sqrt();
                        let rel = (depth_rep - d).abs() / d;
                        for l in 0..LEVELS {
                            let level = (l + 2) as f64;
                            if dist < level / thre1 && rel < level / thre2 {
                                counts[i][l] += 1;
                            }
                        }
                        if dist < 10.0 / thre1 && rel < 10.0 / thre2 {
                            sums[i] += depth_rep;
                            count10[i] += 1;
                        }
                    }
                }
                let mut mask = vec![false; n];
                let mut depth = vec![0f32; n];
                for i in 0..n {
                    // Levels i = 2..n-1 with n = 1 + sources, as far as the
                    // nine masks go.
                    mask[i] = (2..n_views.min(LEVELS + 2)).any(|lvl| counts[i][lvl - 2] >= lvl);
                    depth[i] = ((sums[i] + maps[r][i] as f64) / (count10[i] as f64 + 1.0)) as f32;
                }
                (mask, depth)
            })
            .collect()
    };
    let fractions_of = |masks: &[(Vec<bool>, Vec<f32>)]| -> Vec<Option<f64>> {
        masks
            .iter()
            .enumerate()
            .map(|(r, (m, _))| {
                (!inputs[r].sources.is_empty())
                    .then(|| fraction(m.iter().filter(|&&b| b).count(), m.len()))
            })
            .collect()
    };
    let mut steps = Vec::new();
    let (exponent, last) = match params.fixed_exponent {
        Some(e) => (e, check(e)),
        None => {
            let (mut lo, mut hi) = (EXPONENT_LOW, EXPONENT_HIGH);
            let mut last = None;
            for _ in 0..params.steps {
                let e = (lo + hi) / 2.0;
                let result = check(e);
                let fractions = fractions_of(&result);
                let mean = mean_fraction(&fractions);
                let raised = mean >= params.keep_fraction;
                if raised {
                    lo = e;
                } else {
                    hi = e;
                }
                steps.push(BisectionStep {
                    exponent: e,
                    fractions,
                    mean,
                    raised,
                });
                last = Some((e, result));
            }
            last.ok_or("bisection needs at least one step")?
        }
    };
    let views = last
        .into_iter()
        .enumerate()
        .map(|(r, (mask, depth))| {
            let f = &prep.frames[r];
            let mut out = ViewOutput::new(params.keep_maps, f);
            let kept: Vec<(usize, f32)> = mask
                .iter()
                .enumerate()
                .filter(|(_, k)| **k)
                .map(|(i, _)| (i, depth[i]))
                .collect();
            out.finish(&prep, r, &kept);
            out
        })
        .collect();
    Ok(assemble(&prep, views, exponent, steps, params))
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
        .input(PortSpec::new(
            "depth",
            DEPTH_MAP,
            "Depth map of the reference view (any resolution of its image; see `rescale`)",
        ))
        .input(PortSpec::new(
            "views",
            VIEW_SET,
            "Reference view (camera, colours) and its pair list",
        ))
        .output(PortSpec::new(
            "points",
            POINT_CLOUD,
            "Consistent pixels of every view as world points, coloured from the reference images",
        ))
        .param(
            ParamSpec::float(
                "rescale",
                1.0,
                "Resize the depth maps by this factor first (DTU: 2 = native from 1/2-res maps; T&T: 1 = half native)",
            )
            .range(0.125, 8.0),
        )
        .param(
            ParamSpec::float(
                "keep_fraction",
                0.25,
                "Target mean kept fraction p of the bisection",
            )
            .range(0.0, 1.0),
        )
        .param(ParamSpec::bool(
            "bisection",
            true,
            "Search the consistency exponent e by bisection on [-2, 2]; false: use `consistency_exponent`",
        ))
        .param(
            ParamSpec::int("bisection_steps", 10, "Bisection steps (reference: 10)").range(1.0, 16.0),
        )
        .param(
            ParamSpec::float(
                "consistency_exponent",
                0.0,
                "Fixed exponent e (thresholds scale with 1/10^e) when `bisection = false`",
            )
            .range(-8.0, 8.0),
        )
        .param(
            ParamSpec::int(
                "sources",
                10,
                "Source views per reference view: the first of its pair list (reference: 10)",
            )
            .range(1.0, 64.0),
        )
        .param(ParamSpec::float_list(
            "bbox",
            &[],
            "Keep points inside [xmin, ymin, zmin, xmax, ymax, zmax] (world units); [] = no crop",
        ))
    }

    fn build(&self, params: &Params, ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        // On a GPU the reprojections run in the f32 kernel there; the CPU
        // keeps the exact f64 path.
        let geometry = match ctx.placement {
            Placement::Gpu(_) => {
                let device = crate::net::device::burn_device(ctx.placement);
                if crate::net::sampled_dot::on_cpu(&device) {
                    Geometry::Exact
                } else {
                    Geometry::Kernel(device)
                }
            }
            Placement::Cpu => Geometry::Exact,
        };
        let bbox = params.float_list("bbox")?;
        let bbox = match bbox.len() {
            0 => None,
            6 => {
                let b: [f64; 6] = [bbox[0], bbox[1], bbox[2], bbox[3], bbox[4], bbox[5]];
                if (0..3).any(|a| b[a] > b[a + 3]) {
                    return Err(NodeError::msg(format!(
                        "parameter `bbox`: a minimum exceeds its maximum in {bbox:?}"
                    )));
                }
                Some(b)
            }
            n => {
                return Err(NodeError::msg(format!(
                    "parameter `bbox` needs 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {n}"
                )));
            }
        };
        Ok(NodeImpl::Gather(Box::new(DccStitch {
            params: StitchParams {
                rescale: params.float("rescale")?,
                keep_fraction: params.float("keep_fraction")?,
                steps: params.usize("bisection_steps")?,
                fixed_exponent: (!params.bool("bisection")?)
                    .then(|| params.float("consistency_exponent"))
                    .transpose()?,
                bbox,
                keep_maps: false,
            },
            sources: params.usize("sources")?,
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
    let out = dcc_stitch_with(&inputs, params, geometry).map_err(fail)?;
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
            sets.push(item.get::<ViewSet>("views")?);
            depths.push(item.get::<DepthMap>("depth")?);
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
        Ok(Outputs::new().with("points", out.cloud))
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::io::synthetic_scene::{SceneParams, SyntheticScene};

    /// A small synthetic scene: views, exact depth with deterministic noise
    /// (relative `noise`), an outlier patch on even views, and the pair lists.
    fn scene(width: u32, height: u32, noise: f32) -> (Vec<View>, Vec<DepthMap>, Vec<Vec<usize>>) {
        let s = SyntheticScene::new(SceneParams {
            width,
            height,
            views: 5,
            neighbours: 4,
            seed: 11,
            ..Default::default()
        });
        let views: Vec<View> = (0..5).map(|i| s.render(i).unwrap()).collect();
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut rand = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
        };
        let depths = views
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let mut d = (*v.gt_depth.clone().unwrap()).clone();
                for (p, x) in d.data.iter_mut().enumerate() {
                    *x *= 1.0 + noise * rand();
                    let (col, row) = (p as u32 % width, p as u32 / width);
                    if i % 2 == 0 && col < width / 4 && row < height / 4 {
                        *x *= 1.1;
                    }
                }
                d
            })
            .collect();
        (views, depths, s.neighbours.clone())
    }

    fn inputs<'a>(
        views: &'a [View],
        depths: &'a [DepthMap],
        pairs: &[Vec<usize>],
    ) -> Vec<StitchInput<'a>> {
        views
            .iter()
            .zip(depths)
            .zip(pairs)
            .map(|((view, depth), p)| StitchInput {
                view,
                depth,
                sources: p.clone(),
            })
            .collect()
    }

    fn assert_same(fast: &Stitched, plain: &Stitched) {
        assert_eq!(fast.steps, plain.steps);
        assert_eq!(fast.exponent, plain.exponent);
        assert_eq!(fast.fractions, plain.fractions);
        let (a, b) = (fast.maps.as_ref().unwrap(), plain.maps.as_ref().unwrap());
        for (r, (ma, mb)) in a.iter().zip(b).enumerate() {
            assert_eq!(ma.mask, mb.mask, "view {r}: masks differ");
            for (i, (da, db)) in ma.depth.iter().zip(&mb.depth).enumerate() {
                if ma.mask[i] {
                    assert!(
                        (da - db).abs() <= 1e-5 * db.abs(),
                        "view {r} pixel {i}: {da} vs {db}"
                    );
                }
            }
        }
        assert_eq!(fast.cloud.colors, plain.cloud.colors);
        for (p, q) in fast.cloud.positions.iter().zip(&plain.cloud.positions) {
            for a in 0..3 {
                assert!(
                    (p[a] - q[a]).abs() <= 1e-4 * q[a].abs().max(1.0),
                    "{p:?} vs {q:?}"
                );
            }
        }
    }

    /// `first_failing` finds what a binary search with `kept` finds, on
    /// random reprojections near the thresholds, with NaN, zero and huge
    /// errors, for every source count and several grids.
    #[test]
    fn first_failing_equals_the_binary_search() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rand = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut scratch = Vec::new();
        for steps in [1, 4, 10, 16] {
            let grid = 1usize << steps;
            let tables: Vec<Thresholds> = (0..grid)
                .map(|j| Thresholds::at(grid_exponent(j, grid)))
                .collect();
            for case in 0..4000 {
                let n = 1 + case % 12;
                let reps: Vec<Reprojection> = (0..n)
                    .map(|_| {
                        // Errors spanning the thresholds at e in [-2, 2]:
                        // dist in ~[5e-3, 500], rel in ~[1.5e-5, 1.5].
                        let pick = |lo: f64, hi: f64, r: f64| 10f64.powf(lo + (hi - lo) * r);
                        let special = rand();
                        let dist = if special < 0.03 {
                            f64::NAN
                        } else if special < 0.06 {
                            0.0
                        } else {
                            pick(-2.5, 2.8, rand())
                        };
                        let rel = if special > 0.97 {
                            f64::INFINITY
                        } else {
                            pick(-5.0, 0.3, rand())
                        };
                        Reprojection {
                            dist,
                            rel,
                            depth: 1.0,
                        }
                    })
                    .collect();
                let mut reps = reps;
                if case % 3 == 0 {
                    // Put sources exactly on, and one ulp beside, a grid
                    // threshold: where rounding decides.
                    let j = 1 + (rand() * (grid - 1) as f64) as usize;
                    let l = (rand() * LEVELS as f64) as usize;
                    for (k, r) in reps.iter_mut().enumerate() {
                        let ulp = [0i64, 1, -1][k % 3];
                        let t = tables[j.min(grid - 1)];
                        if k % 2 == 0 {
                            r.dist = f64::from_bits((t.dist[l].to_bits() as i64 + ulp) as u64);
                            r.rel = t.rel[l] * 0.5;
                        } else {
                            r.rel = f64::from_bits((t.rel[l].to_bits() as i64 + ulp) as u64);
                            r.dist = t.dist[l] * 0.5;
                        }
                    }
                }
                let (mut lo, mut hi) = (1, grid);
                while lo < hi {
                    let mid = (lo + hi) / 2;
                    if kept(&reps, &tables[mid]) {
                        lo = mid + 1;
                    } else {
                        hi = mid;
                    }
                }
                assert_eq!(
                    first_failing(&reps, &tables, grid, &mut scratch),
                    lo,
                    "grid {grid}, {reps:?}"
                );
            }
        }
    }

    /// The optimised stitch (grid histograms, two passes) makes exactly the
    /// reference transcription's decisions, at native and at 2x rescale,
    /// with and without bisection.
    #[test]
    fn optimised_equals_plain_reference() {
        let (views, depths, pairs) = scene(64, 48, 0.004);
        let inp = inputs(&views, &depths, &pairs);
        let params = StitchParams {
            keep_maps: true,
            ..StitchParams::default()
        };
        let fast = dcc_stitch(&inp, &params).unwrap();
        let plain = dcc_stitch_reference(&inp, &params).unwrap();
        assert_eq!(fast.steps.len(), 10);
        assert!(!fast.cloud.is_empty());
        assert_same(&fast, &plain);

        // Half-resolution maps stitched at 2x; fewer sources for view 0.
        let half: Vec<DepthMap> = depths
            .iter()
            .map(|d| DepthMap {
                width: 32,
                height: 24,
                data: resize_linear(&d.data, 64, 48, 32, 24),
            })
            .collect();
        let mut pairs3 = pairs.clone();
        pairs3[0].truncate(3);
        let inp = inputs(&views, &half, &pairs3);
        let params = StitchParams {
            rescale: 2.0,
            keep_fraction: 0.4,
            keep_maps: true,
            ..StitchParams::default()
        };
        let fast = dcc_stitch(&inp, &params).unwrap();
        assert_eq!(fast.maps.as_ref().unwrap()[0].width, 64);
        assert_same(&fast, &dcc_stitch_reference(&inp, &params).unwrap());

        let fixed = StitchParams {
            fixed_exponent: Some(0.3),
            keep_maps: true,
            ..StitchParams::default()
        };
        let fast = dcc_stitch(&inp, &fixed).unwrap();
        assert!(fast.steps.is_empty());
        assert_eq!(fast.exponent, 0.3);
        assert_same(&fast, &dcc_stitch_reference(&inp, &fixed).unwrap());
    }

    /// Exact depth: nearly every pixel that the sources see is kept, the
    /// bisection tightens the threshold, and the points lie on the surface.
    #[test]
    fn exact_depth_is_consistent_and_lands_on_the_surface() {
        let (views, depths, pairs) = scene(64, 48, 0.0);
        let inp = inputs(&views, &depths, &pairs);
        let out = dcc_stitch(&inp, &StitchParams::default()).unwrap();
        // Loose first step keeps well over p; the bisection raises e.
        assert!(
            out.steps[0].mean > 0.5 && out.steps[0].raised,
            "{:?}",
            out.steps[0]
        );
        assert!(out.exponent > 0.0, "{}", out.exponent);
        let frac = mean_fraction(&out.fractions);
        assert!((frac - 0.25).abs() < 0.05, "{frac}");
        // Every point projects into view 1 at its exact depth or is hidden there.
        let s = SyntheticScene::new(SceneParams {
            width: 64,
            height: 48,
            views: 5,
            neighbours: 4,
            seed: 11,
            ..Default::default()
        });
        let mut on_surface = 0;
        for p in &out.cloud.positions {
            let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let (u, v, z) = views[0].camera.project(&p).unwrap();
            let z0 = s.cast_depth(&views[0].camera, u, v).unwrap();
            if ((z - z0) / z0).abs() < 1e-3 {
                on_surface += 1;
            }
        }
        assert!(on_surface as f64 > 0.99 * out.cloud.len() as f64);
    }

    #[test]
    fn bbox_crops_points_only() {
        let (views, depths, pairs) = scene(64, 48, 0.004);
        let inp = inputs(&views, &depths, &pairs);
        let all = dcc_stitch(&inp, &StitchParams::default()).unwrap();
        let z: Vec<f32> = all.cloud.positions.iter().map(|p| p[2]).collect();
        let mid = (z.iter().cloned().fold(f32::INFINITY, f32::min)
            + z.iter().cloned().fold(f32::NEG_INFINITY, f32::max))
            / 2.0;
        let b = [-1e9, -1e9, -1e9, 1e9, 1e9, mid as f64];
        let cropped = dcc_stitch(
            &inp,
            &StitchParams {
                bbox: Some(b),
                ..StitchParams::default()
            },
        )
        .unwrap();
        assert_eq!(cropped.exponent, all.exponent);
        let expect = z.iter().filter(|&&z| z as f64 <= mid as f64).count();
        assert_eq!(cropped.cloud.len(), expect);
        assert!(expect > 0 && expect < all.cloud.len());
    }

    fn sets(views: &[View], pairs: &[Vec<usize>]) -> Vec<ViewSet> {
        let arcs: Vec<Arc<View>> = views.iter().cloned().map(Arc::new).collect();
        pairs
            .iter()
            .enumerate()
            .map(|(i, p)| ViewSet {
                reference: arcs[i].clone(),
                neighbours: p.iter().map(|&j| arcs[j].clone()).collect(),
                scale: 1.0,
            })
            .collect()
    }

    fn run(sets: &[ViewSet], depths: &[DepthMap]) -> Result<(Stitched, Vec<String>), NodeError> {
        let s: Vec<&ViewSet> = sets.iter().collect();
        let d: Vec<&DepthMap> = depths.iter().collect();
        stitch_views(
            "stitch",
            &s,
            &d,
            10,
            &StitchParams::default(),
            Geometry::Exact,
        )
    }

    #[test]
    fn bad_depth_values_are_no_depth_with_a_warning() {
        let (views, mut depths, pairs) = scene(64, 48, 0.004);
        let clean = run(&sets(&views, &pairs), &depths).unwrap().0;
        depths[2].data[0] = f32::NAN;
        depths[2].data[1] = f32::INFINITY;
        depths[2].data[2] = -3.0;
        let (out, warnings) = run(&sets(&views, &pairs), &depths).unwrap();
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("stitch: view `00000002`: 3 depth values are NaN")),
            "{warnings:?}"
        );
        assert!(out.cloud.positions.iter().flatten().all(|x| x.is_finite()));
        assert!(
            (out.cloud.len() as f64 - clean.cloud.len() as f64).abs()
                < 0.02 * clean.cloud.len() as f64
        );
    }

    #[test]
    fn empty_pair_list_and_single_source_warn() {
        let (views, depths, mut pairs) = scene(64, 48, 0.004);
        pairs[1].clear();
        pairs[3].truncate(1);
        let (out, warnings) = run(&sets(&views, &pairs), &depths).unwrap();
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("view `00000001` has an empty pair list")),
            "{warnings:?}"
        );
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("view `00000003` has one source view")),
            "{warnings:?}"
        );
        assert_eq!(out.fractions[1], None);
        assert_eq!(out.fractions[3], Some(0.0));
        assert!(!out.cloud.is_empty());
    }

    #[test]
    fn pair_list_naming_a_missing_view_is_an_error() {
        let (views, depths, pairs) = scene(64, 48, 0.004);
        // Stitch views 0..4 only; view 0's pair list names 00000004.
        let all = sets(&views, &pairs);
        let err = run(&all[..4], &depths[..4]).unwrap_err().to_string();
        assert!(
            err.contains("stitch: view `00000000`: its pair list names view `00000004`, which is not among the 4 stitched views"),
            "{err}"
        );
    }

    #[test]
    fn mismatched_map_and_camera_sizes_are_errors() {
        let (views, mut depths, pairs) = scene(64, 48, 0.004);
        depths[3] = DepthMap::new(64, 20);
        let err = run(&sets(&views, &pairs), &depths).unwrap_err().to_string();
        assert!(
            err.contains("stitch: view `00000003`: depth map is 64x20")
                && err.contains("camera is 64x48"),
            "{err}"
        );
        let (views, mut depths, pairs) = scene(64, 48, 0.004);
        depths[1].data.pop();
        let err = run(&sets(&views, &pairs), &depths).unwrap_err().to_string();
        assert!(
            err.contains("view `00000001`: depth map of 64x48 holds 3071 values"),
            "{err}"
        );
        let (mut views, depths, pairs) = scene(64, 48, 0.004);
        views[2].image = Arc::new(RgbImage::new(10, 10));
        let err = run(&sets(&views, &pairs), &depths).unwrap_err().to_string();
        assert!(
            err.contains("view `00000002`: image is 10x10 but the camera is 64x48"),
            "{err}"
        );
    }

    #[test]
    fn no_point_passing_is_an_empty_cloud_and_a_warning() {
        let (views, depths, pairs) = scene(64, 48, 0.004);
        let zero: Vec<DepthMap> = depths
            .iter()
            .map(|d| DepthMap::new(d.width, d.height))
            .collect();
        let (out, warnings) = run(&sets(&views, &pairs), &zero).unwrap();
        assert!(out.cloud.is_empty());
        assert!(
            warnings.iter().any(
                |w| w.contains("stitch: no point passed the consistency check")
                    && w.contains("kept fractions: 00000000 0.0000")
            ),
            "{warnings:?}"
        );
    }
}
