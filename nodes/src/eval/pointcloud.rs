//! `eval.pointcloud`: a predicted cloud against a ground-truth cloud, in the
//! shape of the DTU protocol (accuracy, completeness, overall) and of Tanks
//! and Temples (precision, recall, F-score at τ); formats.md "Evaluation
//! protocols".
//!
//! Steps, in order:
//! 1. Points with a non-finite coordinate are dropped (and counted).
//! 2. Both clouds are decimated to `spacing` (0 = not at all): `radius`
//!    keeps a point unless an already kept point lies closer than `spacing`,
//!    in file order (DTU's `reducePts`, deterministic instead of shuffled);
//!    `voxel` replaces the points of each voxel of side `spacing` by their
//!    mean (Open3D's `voxel_down_sample`, what the T&T script does at τ/2).
//! 3. Prediction points outside the observation mask are left out: an
//!    axis-aligned box, DTU's `ObsMask{scan}_10.mat` grid (indexed as
//!    `BaseEvalMain_web.m` does), and/or the voxels (side `mask_voxel`) that
//!    hold a point of a mask cloud. GT points on or below DTU's table plane
//!    (`Plane{scan}.mat`, P·[x y z 1] <= 0) are left out of completeness
//!    and recall (`BaseEvalMain_web.m` `StlAbovePlane`); they still count
//!    as the GT the prediction is measured against.
//! 4. Nearest-neighbour distances, prediction → GT and GT → prediction
//!    (KD-tree, queries in parallel).
//! 5. accuracy = mean prediction → GT distance, completeness = mean GT →
//!    prediction distance, overall = their mean. Distances ≥ `max_dist` are
//!    left out of the means (DTU; `outliers = "clamp"` counts them as
//!    `max_dist` instead); the shares left out are reported.
//!    precision = share of prediction points with distance < τ, recall =
//!    share of GT points with distance < τ, F = 2PR / (P + R) (0 when both
//!    are 0).
//!
//! An empty ground truth is an error. An empty prediction is evaluated:
//! every GT point is then infinitely far (recall 0, completeness undefined
//! or `max_dist` when clamped), accuracy and precision are undefined (NaN,
//! `null` in JSON), F = 0.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PathKind, PortSpec, RunCtx,
};
use rayon::prelude::*;
use serde::Serialize;

use crate::eval::{METRICS, Metrics, Unit};
use crate::io::ply::read_ply;
use crate::scene::{POINT_CLOUD, PointCloud};

pub type Point = [f64; 3];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Decimation {
    /// Keep a point unless a kept one is closer than the spacing (DTU).
    Radius,
    /// One mean point per voxel of side the spacing (Open3D, T&T).
    Voxel,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outliers {
    /// Distances ≥ max_dist are left out of the means (DTU).
    Exclude,
    /// Distances are capped at max_dist.
    Clamp,
}

/// Which prediction points are scored (DTU's observation mask).
#[derive(Clone, Debug, Default)]
pub struct ObservationMask {
    /// Inclusive axis-aligned box (min, max).
    pub bounds: Option<(Point, Point)>,
    /// Occupied voxels of side `voxel`; a point counts when its voxel is one.
    pub voxels: Option<VoxelSet>,
    /// DTU's `ObsMask{scan}_10.mat` grid.
    pub grid: Option<ObsGrid>,
}

/// DTU's observation mask: a logical 3-D grid `ObsMask` of voxels of side
/// `Res` from the corner `BB(1,:)`. As the DTU evaluation
/// (`BaseEvalMain_web.m`) indexes it, a point p is inside when
/// `round((p - BB(1,:)) / Res) + 1` is a true voxel (MATLAB `round`: half
/// away from zero; 1-based, column-major).
#[derive(Clone, Debug)]
pub struct ObsGrid {
    pub dims: [usize; 3],
    pub origin: Point,
    pub res: f64,
    /// Column-major, x fastest.
    pub occupied: Vec<bool>,
}

impl ObsGrid {
    /// Read `ObsMask`, `BB` and `Res` from a DTU MAT file.
    pub fn from_mat(path: &Path) -> Result<ObsGrid, NodeError> {
        let arrays = crate::io::matlab::read_mat(path)?;
        let find = |name: &str| {
            crate::io::matlab::variable(
                &arrays,
                path,
                name,
                "a DTU observation mask holds ObsMask, BB and Res",
            )
        };
        let (mask, bb, res) = (find("ObsMask")?, find("BB")?, find("Res")?);
        let bad = |m: String| NodeError::file(path, m);
        let dims: [usize; 3] = match mask.dims[..] {
            [x, y, z] => [x, y, z],
            [x, y] => [x, y, 1],
            _ => return Err(bad(format!("`ObsMask` is {:?}, expected 3-D", mask.dims))),
        };
        if bb.data.len() != 6 || bb.dims.first() != Some(&2) {
            return Err(bad(format!("`BB` is {:?}, expected 2x3", bb.dims)));
        }
        let res = match res.data.len() {
            1 => res.data.get(0),
            n => return Err(bad(format!("`Res` holds {n} numbers, expected 1"))),
        };
        if !(res.is_finite() && res > 0.0) {
            return Err(bad(format!(
                "`Res` = {res}, expected a positive voxel size"
            )));
        }
        // BB(1, :) is the minimum corner: elements 0, 2, 4 column-major.
        let origin = [bb.data.get(0), bb.data.get(2), bb.data.get(4)];
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("`BB` has a non-finite corner {origin:?}")));
        }
        let occupied = (0..mask.data.len())
            .map(|i| mask.data.get(i) != 0.0)
            .collect();
        Ok(ObsGrid {
            dims,
            origin,
            res,
            occupied,
        })
    }

    pub fn contains(&self, p: &Point) -> bool {
        let mut idx = [0usize; 3];
        for a in 0..3 {
            // f64::round is half away from zero, as MATLAB's.
            let v = ((p[a] - self.origin[a]) / self.res).round();
            if !(v >= 0.0 && v < self.dims[a] as f64) {
                return false;
            }
            idx[a] = v as usize;
        }
        self.occupied[idx[0] + self.dims[0] * (idx[1] + self.dims[1] * idx[2])]
    }
}

/// DTU's table plane `P` (`Plane{scan}.mat`): GT points with
/// `P·[x y z 1] > 0` are above it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundPlane(pub [f64; 4]);

impl GroundPlane {
    /// Read the 4-vector `P` from a DTU plane MAT file.
    pub fn from_mat(path: &Path) -> Result<GroundPlane, NodeError> {
        let arrays = crate::io::matlab::read_mat(path)?;
        let p = crate::io::matlab::variable(
            &arrays,
            path,
            "P",
            "a DTU plane file holds the 4-vector P",
        )?;
        if p.data.len() != 4 {
            return Err(NodeError::file(
                path,
                format!("`P` is {:?}, expected 4 numbers", p.dims),
            ));
        }
        let plane = [p.data.get(0), p.data.get(1), p.data.get(2), p.data.get(3)];
        if plane.iter().any(|v| !v.is_finite()) || plane[..3].iter().all(|v| *v == 0.0) {
            return Err(NodeError::file(
                path,
                format!("`P` = {plane:?} is not a plane"),
            ));
        }
        Ok(GroundPlane(plane))
    }

    pub fn above(&self, p: &Point) -> bool {
        let [a, b, c, d] = self.0;
        a * p[0] + b * p[1] + c * p[2] + d > 0.0
    }
}

#[derive(Clone, Debug)]
pub struct VoxelSet {
    pub voxel: f64,
    pub occupied: HashSet<[i64; 3]>,
}

fn voxel_of(p: &Point, side: f64) -> [i64; 3] {
    [
        (p[0] / side).floor() as i64,
        (p[1] / side).floor() as i64,
        (p[2] / side).floor() as i64,
    ]
}

impl VoxelSet {
    pub fn from_points(points: &[Point], voxel: f64) -> Self {
        VoxelSet {
            voxel,
            occupied: points.iter().map(|p| voxel_of(p, voxel)).collect(),
        }
    }
}

impl ObservationMask {
    pub fn contains(&self, p: &Point) -> bool {
        if let Some((lo, hi)) = &self.bounds
            && (0..3).any(|i| p[i] < lo[i] || p[i] > hi[i])
        {
            return false;
        }
        if let Some(v) = &self.voxels
            && !v.occupied.contains(&voxel_of(p, v.voxel))
        {
            return false;
        }
        if let Some(g) = &self.grid
            && !g.contains(p)
        {
            return false;
        }
        true
    }

    pub fn is_empty(&self) -> bool {
        self.bounds.is_none() && self.voxels.is_none() && self.grid.is_none()
    }
}

#[derive(Clone, Debug)]
pub struct CloudEvalParams {
    /// Decimation spacing; 0 = none.
    pub spacing: f64,
    pub decimation: Decimation,
    pub max_dist: f64,
    pub outliers: Outliers,
    /// The precision/recall threshold τ.
    pub tau: f64,
    pub mask: ObservationMask,
    /// DTU: only GT points above this plane count for completeness and recall.
    pub plane: Option<GroundPlane>,
    /// T&T: the prediction's alignment to the GT, applied first.
    pub alignment: Option<crate::eval::tnt::Alignment>,
    /// T&T: both clouds cropped to this volume after alignment.
    pub crop: Option<crate::eval::tnt::CropVolume>,
    /// T&T: refine the alignment (identity when none is given) with the
    /// script's three ICP passes at τ before scoring.
    pub refine: bool,
}

impl Default for CloudEvalParams {
    /// The DTU protocol in mm; τ = 1 mm.
    fn default() -> Self {
        CloudEvalParams {
            spacing: 0.2,
            decimation: Decimation::Radius,
            max_dist: 20.0,
            outliers: Outliers::Exclude,
            tau: 1.0,
            mask: ObservationMask::default(),
            plane: None,
            alignment: None,
            crop: None,
            refine: false,
        }
    }
}

/// The result, with the counts behind it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CloudMetrics {
    pub accuracy: f64,
    pub completeness: f64,
    pub overall: f64,
    pub precision: f64,
    pub recall: f64,
    pub fscore: f64,
    /// Share of scored prediction points at ≥ max_dist from the GT.
    pub accuracy_outliers: f64,
    /// Share of GT points at ≥ max_dist from the prediction.
    pub completeness_outliers: f64,
    /// Prediction points as given, after decimation, and inside the mask.
    pub pred_points_input: usize,
    pub pred_points_decimated: usize,
    pub pred_points_scored: usize,
    /// GT points as given and after decimation (and above the plane).
    pub gt_points_input: usize,
    pub gt_points_scored: usize,
    /// Points dropped for a non-finite coordinate (prediction, GT).
    pub non_finite_points: (usize, usize),
    pub tau: f64,
    pub max_dist: f64,
    pub spacing: f64,
    pub decimation: Decimation,
    pub outliers: Outliers,
    /// The alignment applied to the prediction (after refinement), if any.
    pub alignment: Option<crate::eval::tnt::Alignment>,
}

impl CloudMetrics {
    pub fn to_metrics(&self, title: impl Into<String>) -> Metrics {
        let mut m = Metrics::new(title);
        m.push("accuracy", self.accuracy, Unit::Length);
        m.push("completeness", self.completeness, Unit::Length);
        m.push("overall", self.overall, Unit::Length);
        m.push("precision", self.precision, Unit::Share);
        m.push("recall", self.recall, Unit::Share);
        m.push("f_score", self.fscore, Unit::Share);
        m
    }
}

/// Points of `cloud` as f64, without those with a non-finite coordinate;
/// returns the points and how many were dropped.
pub fn finite_points(cloud: &PointCloud) -> (Vec<Point>, usize) {
    let pts: Vec<Point> = cloud
        .positions
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect();
    let dropped = cloud.len() - pts.len();
    (pts, dropped)
}

/// Decimate to `spacing` (module docs, step 2); `spacing <= 0` returns the
/// points unchanged.
pub fn decimate(points: &[Point], spacing: f64, how: Decimation) -> Vec<Point> {
    // NaN counts as "off" too.
    if spacing.is_nan() || spacing <= 0.0 {
        return points.to_vec();
    }
    match how {
        Decimation::Radius => {
            let r2 = spacing * spacing;
            let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
            let mut kept: Vec<Point> = Vec::new();
            for p in points {
                let c = voxel_of(p, spacing);
                // A kept point closer than `spacing` lies in one of the 27
                // cells around p's cell (cells have side `spacing`).
                let mut near = false;
                'cells: for dx in -1..=1 {
                    for dy in -1..=1 {
                        for dz in -1..=1 {
                            let Some(ids) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                                continue;
                            };
                            for &i in ids {
                                let q = &kept[i as usize];
                                let d2 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
                                if d2 < r2 {
                                    near = true;
                                    break 'cells;
                                }
                            }
                        }
                    }
                }
                if !near {
                    grid.entry(c).or_default().push(kept.len() as u32);
                    kept.push(*p);
                }
            }
            kept
        }
        Decimation::Voxel => {
            let mut sums: HashMap<[i64; 3], ([f64; 3], usize)> = HashMap::new();
            for p in points {
                let e = sums.entry(voxel_of(p, spacing)).or_insert(([0.0; 3], 0));
                for (sum, x) in e.0.iter_mut().zip(p) {
                    *sum += x;
                }
                e.1 += 1;
            }
            let mut cells: Vec<_> = sums.into_iter().collect();
            cells.sort_unstable_by_key(|(key, _)| *key);
            cells
                .into_iter()
                .map(|(_, (s, n))| [s[0] / n as f64, s[1] / n as f64, s[2] / n as f64])
                .collect()
        }
    }
}

/// Distance from each query to its nearest reference point (KD-tree,
/// queries in parallel); `+inf` for every query when `reference` is empty.
pub fn nearest_distances(queries: &[Point], reference: &[Point]) -> Result<Vec<f64>, NodeError> {
    if reference.is_empty() {
        return Ok(vec![f64::INFINITY; queries.len()]);
    }
    if u32::try_from(reference.len()).is_err() {
        return Err(NodeError::msg(format!(
            "a cloud of {} points is more than the KD-tree holds (2^32)",
            reference.len()
        )));
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(reference)
        .map_err(|e| NodeError::msg(format!("cannot build the KD-tree: {e:?}")))?;
    Ok(queries
        .par_iter()
        .map(|q| {
            tree.query(q)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute()
                .distance
                .sqrt()
        })
        .collect())
}

/// Mean of `distances` under the outlier rule, and the share ≥ `max_dist`.
fn capped_mean(distances: &[f64], max_dist: f64, outliers: Outliers) -> (f64, f64) {
    if distances.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let far = distances.iter().filter(|d| **d >= max_dist).count();
    let (sum, n) = match outliers {
        Outliers::Exclude => distances
            .iter()
            .filter(|d| **d < max_dist)
            .fold((0.0, 0usize), |(s, n), d| (s + d, n + 1)),
        Outliers::Clamp => (
            distances.iter().map(|d| d.min(max_dist)).sum(),
            distances.len(),
        ),
    };
    let mean = if n == 0 { f64::NAN } else { sum / n as f64 };
    (mean, far as f64 / distances.len() as f64)
}

fn share_below(distances: &[f64], tau: f64) -> f64 {
    if distances.is_empty() {
        return f64::NAN;
    }
    distances.iter().filter(|d| **d < tau).count() as f64 / distances.len() as f64
}

/// Evaluate `pred` against `gt` (module docs).
pub fn evaluate_clouds(
    pred: &PointCloud,
    gt: &PointCloud,
    params: &CloudEvalParams,
) -> Result<CloudMetrics, NodeError> {
    let (mut pred_pts, pred_dropped) = finite_points(pred);
    let (mut gt_pts, gt_dropped) = finite_points(gt);
    // T&T order: align the prediction (refined first when asked), crop
    // both, then decimate.
    let alignment = if params.refine {
        let init = params.alignment.unwrap_or(crate::eval::tnt::IDENTITY);
        Some(crate::eval::tnt::refine_alignment(
            &pred_pts,
            &gt_pts,
            &init,
            params.crop.as_ref(),
            params.tau,
        )?)
    } else {
        params.alignment
    };
    if let Some(t) = &alignment {
        for p in &mut pred_pts {
            *p = crate::eval::tnt::apply(t, p);
        }
    }
    if let Some(c) = &params.crop {
        pred_pts.retain(|p| c.contains(p));
        gt_pts.retain(|p| c.contains(p));
    }
    if gt_pts.is_empty() {
        return Err(NodeError::msg(
            "the ground-truth cloud has no (finite) point; nothing to evaluate against",
        ));
    }
    let (pred_dec, gt_dec) = rayon::join(
        || decimate(&pred_pts, params.spacing, params.decimation),
        || decimate(&gt_pts, params.spacing, params.decimation),
    );
    let pred_scored: Cow<[Point]> = if params.mask.is_empty() {
        Cow::Borrowed(&pred_dec)
    } else {
        pred_dec
            .iter()
            .copied()
            .filter(|p| params.mask.contains(p))
            .collect()
    };
    let gt_scored: Cow<[Point]> = match &params.plane {
        None => Cow::Borrowed(&gt_dec),
        Some(plane) => gt_dec.iter().copied().filter(|p| plane.above(p)).collect(),
    };
    let to_gt = nearest_distances(&pred_scored, &gt_dec)?;
    let to_pred = nearest_distances(&gt_scored, &pred_scored)?;
    let (accuracy, accuracy_outliers) = capped_mean(&to_gt, params.max_dist, params.outliers);
    let (completeness, completeness_outliers) =
        capped_mean(&to_pred, params.max_dist, params.outliers);
    let precision = share_below(&to_gt, params.tau);
    let recall = share_below(&to_pred, params.tau);
    let fscore = if precision.is_nan() || precision + recall == 0.0 {
        0.0
    } else {
        2.0 * precision * recall / (precision + recall)
    };
    Ok(CloudMetrics {
        accuracy,
        completeness,
        overall: (accuracy + completeness) / 2.0,
        precision,
        recall,
        fscore,
        accuracy_outliers,
        completeness_outliers,
        pred_points_input: pred.len(),
        pred_points_decimated: pred_dec.len(),
        pred_points_scored: pred_scored.len(),
        gt_points_input: gt.len(),
        gt_points_scored: gt_scored.len(),
        non_finite_points: (pred_dropped, gt_dropped),
        tau: params.tau,
        max_dist: params.max_dist,
        spacing: params.spacing,
        decimation: params.decimation,
        outliers: params.outliers,
        alignment,
    })
}

/// A human report: the metrics, then the protocol and the point counts.
pub fn render_report(m: &CloudMetrics, title: &str) -> String {
    let mut s = m.to_metrics(title).render_text();
    s.push_str(&format!(
        "  ({} of {} predicted and {} of {} GT points scored; spacing {} ({:?}), max_dist {} ({:?}), tau {}; {:.2}% / {:.2}% beyond max_dist)\n",
        m.pred_points_scored,
        m.pred_points_input,
        m.gt_points_scored,
        m.gt_points_input,
        m.spacing,
        m.decimation,
        m.max_dist,
        m.outliers,
        m.tau,
        100.0 * m.accuracy_outliers,
        100.0 * m.completeness_outliers
    ));
    if let Some(t) = &m.alignment {
        s.push_str("  alignment applied to the prediction:\n");
        for row in t {
            s.push_str(&format!(
                "    {:>12.6} {:>12.6} {:>12.6} {:>12.6}\n",
                row[0], row[1], row[2], row[3]
            ));
        }
    }
    s
}

/// Write the JSON report of `m`.
pub fn write_json(w: &mut dyn std::io::Write, m: &CloudMetrics) -> std::io::Result<()> {
    serde_json::to_writer_pretty(&mut *w, m).map_err(std::io::Error::other)?;
    w.write_all(b"\n")
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "eval.pointcloud",
            NodeKind::Map,
            "Score a point cloud against GT: DTU accuracy/completeness (decimated, masked, capped) and T&T precision/recall/F-score at tau",
        )
        .input(PortSpec::new("points", POINT_CLOUD, "Predicted point cloud"))
        .input(
            PortSpec::new(
                "gt",
                POINT_CLOUD,
                "Ground-truth cloud (else `gt_file`)",
            )
            .optional(),
        )
        .output(PortSpec::new(
            "metrics",
            METRICS,
            "accuracy, completeness, overall (scene units), precision, recall, f_score",
        ))
        .param(ParamSpec::optional_input_path(
            "gt_file",
            PathKind::InputFile,
            "Ground-truth PLY, when the `gt` input is not connected",
        ))
        .param(
            ParamSpec::float(
                "spacing",
                0.2,
                "Decimate both clouds to this spacing first (DTU: 0.2 mm; T&T: tau/2); 0 = off",
            )
            .range(0.0, 1e12),
        )
        .param(ParamSpec::choice(
            "decimation",
            &["radius", "voxel"],
            "radius",
            "`radius`: drop points closer than `spacing` to a kept one (DTU); `voxel`: mean per voxel (T&T)",
        ))
        .param(
            ParamSpec::float(
                "max_dist",
                20.0,
                "Distances >= this are outliers (DTU: 20 mm)",
            )
            .range(0.0, 1e300),
        )
        .param(ParamSpec::choice(
            "outliers",
            &["exclude", "clamp"],
            "exclude",
            "`exclude`: outliers are left out of the means (DTU); `clamp`: counted as max_dist",
        ))
        .param(
            ParamSpec::float(
                "tau",
                1.0,
                "Precision/recall threshold (T&T: per scene, e.g. Barn 0.01)",
            )
            .range(0.0, 1e300),
        )
        .param(ParamSpec::float_list(
            "mask_box",
            &[],
            "Observation mask box [xmin, ymin, zmin, xmax, ymax, zmax] for prediction points; [] = none",
        ))
        .param(ParamSpec::optional_input_path(
            "mask_file",
            PathKind::InputFile,
            "Observation mask: DTU's ObsMask .mat (ObsMask, BB, Res), or a PLY whose points' voxels (side `mask_voxel`) count",
        ))
        .param(
            ParamSpec::float("mask_voxel", 1.0, "Voxel side of `mask_file`")
                .range(1e-12, 1e300),
        )
        .param(ParamSpec::optional_input_path(
            "plane_file",
            PathKind::InputFile,
            "DTU table plane (`Plane{scan}.mat`, variable P): GT points below it are left out of completeness and recall",
        ))
        .param(ParamSpec::optional_input_path(
            "align_file",
            PathKind::InputFile,
            "T&T alignment: a 4x4 matrix in text (`<scene>_trans.txt`) applied to the prediction first",
        ))
        .param(ParamSpec::bool(
            "refine",
            false,
            "T&T: refine the alignment by the evaluation script's three ICP passes at `tau` (from `align_file` or the identity)",
        ))
        .param(ParamSpec::optional_input_path(
            "crop_file",
            PathKind::InputFile,
            "T&T crop: an Open3D SelectionPolygonVolume JSON (`<scene>.json`); both clouds are cropped after alignment",
        ))
        .param(ParamSpec::output_path(
            "file",
            "eval/pointcloud.json",
            "JSON report (metrics, point counts, protocol); \"\" = do not write",
        ))
        .param(ParamSpec::bool("print", true, "Print the metrics on standard output"))
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let mut mask = ObservationMask::default();
        let b = params.float_list("mask_box")?;
        match b.len() {
            0 => {}
            6 => {
                let lo = [b[0], b[1], b[2]];
                let hi = [b[3], b[4], b[5]];
                if (0..3).any(|i| lo[i].is_nan() || hi[i].is_nan() || lo[i] > hi[i]) {
                    return Err(NodeError::msg(format!(
                        "parameter `mask_box`: min {lo:?} exceeds max {hi:?}"
                    )));
                }
                mask.bounds = Some((lo, hi));
            }
            n => {
                return Err(NodeError::msg(format!(
                    "parameter `mask_box` needs 6 numbers [xmin, ymin, zmin, xmax, ymax, zmax], got {n}"
                )));
            }
        }
        if let Some(file) = params.opt_path("mask_file")? {
            let is_mat = file
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("mat"));
            if is_mat {
                mask.grid = Some(ObsGrid::from_mat(file)?);
            } else {
                let cloud = read_ply(file)?;
                let (pts, _) = finite_points(&cloud);
                mask.voxels = Some(VoxelSet::from_points(&pts, params.float("mask_voxel")?));
            }
        }
        let eval = CloudEvalParams {
            spacing: params.float("spacing")?,
            decimation: match params.str("decimation")? {
                "voxel" => Decimation::Voxel,
                _ => Decimation::Radius,
            },
            max_dist: params.float("max_dist")?,
            outliers: match params.str("outliers")? {
                "clamp" => Outliers::Clamp,
                _ => Outliers::Exclude,
            },
            tau: params.float("tau")?,
            mask,
            plane: params
                .opt_path("plane_file")?
                .map(GroundPlane::from_mat)
                .transpose()?,
            alignment: params
                .opt_path("align_file")?
                .map(crate::eval::tnt::read_alignment)
                .transpose()?,
            crop: params
                .opt_path("crop_file")?
                .map(crate::eval::tnt::CropVolume::read)
                .transpose()?,
            refine: params.bool("refine")?,
        };
        Ok(NodeImpl::Map(Box::new(EvalPointcloud {
            eval,
            gt_file: params.opt_path("gt_file")?.map(Path::to_path_buf),
            file: params.opt_path("file")?.map(Path::to_path_buf),
            print: params.bool("print")?,
        })))
    }
}

struct EvalPointcloud {
    eval: CloudEvalParams,
    gt_file: Option<PathBuf>,
    file: Option<PathBuf>,
    print: bool,
}

impl MapNode for EvalPointcloud {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let pred = inputs.get::<PointCloud>("points")?;
        let from_file;
        let gt = if inputs.has("gt") {
            inputs.get::<PointCloud>("gt")?
        } else if let Some(path) = &self.gt_file {
            from_file = read_ply(path)?;
            &from_file
        } else {
            return Err(NodeError::msg(
                "no ground truth: connect the `gt` input or set `gt_file`",
            ));
        };
        if pred.is_empty() {
            tracing::warn!(node = ctx.node_id, "the predicted cloud is empty");
        }
        let m = evaluate_clouds(pred, gt, &self.eval)?;
        if let Some(file) = &self.file {
            ctx.write_atomic(file, |w| write_json(w, &m))?;
        }
        let title = "point-cloud evaluation";
        if self.print {
            print!("{}", render_report(&m, title));
        }
        Ok(Outputs::new().with("metrics", m.to_metrics(title)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An n x n x n grid with unit spacing.
    fn grid(n: usize) -> PointCloud {
        let mut c = PointCloud::default();
        for x in 0..n {
            for y in 0..n {
                for z in 0..n {
                    c.positions.push([x as f32, y as f32, z as f32]);
                    c.colors.push([0; 3]);
                }
            }
        }
        c
    }

    fn shifted(c: &PointCloud, d: [f32; 3]) -> PointCloud {
        let mut s = c.clone();
        for p in &mut s.positions {
            for k in 0..3 {
                p[k] += d[k];
            }
        }
        s
    }

    fn no_decimation() -> CloudEvalParams {
        CloudEvalParams {
            spacing: 0.0,
            ..Default::default()
        }
    }

    #[test]
    fn cloud_against_itself_shifted_by_a_known_offset() {
        let gt = grid(6);
        // |d| = 0.3, less than half the grid spacing: each point's nearest
        // neighbour is its own shifted twin.
        let pred = shifted(&gt, [0.1, 0.2, -0.2]);
        let m = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
        assert!((m.accuracy - 0.3).abs() < 1e-6, "{}", m.accuracy);
        assert!((m.completeness - 0.3).abs() < 1e-6, "{}", m.completeness);
        assert!((m.overall - 0.3).abs() < 1e-6);
        assert_eq!((m.precision, m.recall, m.fscore), (1.0, 1.0, 1.0));
        let strict = CloudEvalParams {
            tau: 0.29,
            ..no_decimation()
        };
        let m = evaluate_clouds(&pred, &gt, &strict).unwrap();
        assert_eq!((m.precision, m.recall, m.fscore), (0.0, 0.0, 0.0));
        let same = evaluate_clouds(&gt, &gt, &no_decimation()).unwrap();
        assert_eq!((same.accuracy, same.completeness), (0.0, 0.0));
    }

    #[test]
    fn partial_prediction_exact_precision_recall_and_outliers() {
        // GT: the 216-point grid. Prediction: its 36 points with x = 0, plus
        // 12 far points (at x = 50). Accuracy (outliers excluded) = 0;
        // completeness: GT points at x = k are k away.
        let gt = grid(6);
        let mut pred = PointCloud::default();
        for p in gt.positions.iter().filter(|p| p[0] == 0.0) {
            pred.positions.push(*p);
        }
        for i in 0..12 {
            pred.positions.push([50.0, i as f32, 0.0]);
        }
        pred.colors = vec![[0; 3]; pred.positions.len()];
        let m = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
        assert_eq!(m.accuracy, 0.0);
        assert_eq!(m.accuracy_outliers, 12.0 / 48.0);
        // x = 0..5 each 36 points: mean distance (0+1+2+3+4+5)/6 = 2.5.
        assert!((m.completeness - 2.5).abs() < 1e-12);
        assert_eq!(m.completeness_outliers, 0.0);
        // tau = 1: precision 36/48; recall: only x = 0 (distance 0 < 1).
        assert_eq!(m.precision, 0.75);
        assert!((m.recall - 1.0 / 6.0).abs() < 1e-12);
        let f = 2.0 * 0.75 * (1.0 / 6.0) / (0.75 + 1.0 / 6.0);
        assert!((m.fscore - f).abs() < 1e-12);

        // Clamped at max_dist = 3: completeness (0+1+2+3+3+3)/6 = 2.
        let clamp = CloudEvalParams {
            max_dist: 3.0,
            outliers: Outliers::Clamp,
            ..no_decimation()
        };
        let m = evaluate_clouds(&pred, &gt, &clamp).unwrap();
        assert!((m.completeness - 2.0).abs() < 1e-12);
        assert_eq!(m.completeness_outliers, 0.5);
        assert!((m.accuracy - 12.0 * 3.0 / 48.0).abs() < 1e-12);
        // Excluded at max_dist = 3: (0+1+2)/3 = 1.
        let excl = CloudEvalParams {
            max_dist: 3.0,
            ..no_decimation()
        };
        let m = evaluate_clouds(&pred, &gt, &excl).unwrap();
        assert!((m.completeness - 1.0).abs() < 1e-12);
    }

    #[test]
    fn mask_limits_scored_prediction_points() {
        let gt = grid(4);
        let mut pred = shifted(&gt, [0.25, 0.0, 0.0]);
        pred.positions.push([100.0, 0.0, 0.0]);
        pred.colors.push([0; 3]);
        let mut p = no_decimation();
        p.mask.bounds = Some(([-1.0; 3], [10.0; 3]));
        let m = evaluate_clouds(&pred, &gt, &p).unwrap();
        assert_eq!(m.pred_points_scored, 64);
        assert!((m.accuracy - 0.25).abs() < 1e-6);
        assert_eq!(m.precision, 1.0);
        // A voxel mask built from the GT itself (voxel 1) also drops it.
        let (gt_pts, _) = finite_points(&gt);
        let mut p = no_decimation();
        p.mask.voxels = Some(VoxelSet::from_points(&gt_pts, 1.0));
        let m = evaluate_clouds(&pred, &gt, &p).unwrap();
        assert_eq!(m.pred_points_scored, 64);
    }

    /// T&T: a prediction in its own frame, aligned by the matrix and cropped
    /// with the GT, scores as the GT itself.
    #[test]
    fn tnt_alignment_then_crop() {
        let gt = grid(4);
        // pred = T^-1 · gt with T a quarter turn about z plus a shift.
        let t = [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut pred = gt.clone();
        for p in &mut pred.positions {
            let (x, y, z) = (p[0] as f64 - 1.0, p[1] as f64 - 2.0, p[2] as f64 - 3.0);
            *p = [y as f32, -x as f32, z as f32];
        }
        let unaligned = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
        assert!(unaligned.accuracy > 0.5);
        let aligned = CloudEvalParams {
            alignment: Some(t),
            ..no_decimation()
        };
        let m = evaluate_clouds(&pred, &gt, &aligned).unwrap();
        assert!(m.accuracy < 1e-5 && m.completeness < 1e-5, "{m:?}");
        // Crop to x < 1.5 (z any): half of the 4x4x4 grid, both clouds.
        let cropped = CloudEvalParams {
            crop: Some(crate::eval::tnt::CropVolume {
                axis: 2,
                axis_min: -10.0,
                axis_max: 10.0,
                polygon: vec![[-10.0, -10.0], [1.5, -10.0], [1.5, 10.0], [-10.0, 10.0]],
            }),
            ..aligned
        };
        let m = evaluate_clouds(&pred, &gt, &cropped).unwrap();
        assert_eq!(
            (m.pred_points_scored, m.gt_points_scored),
            (32, 32),
            "{m:?}"
        );
        assert_eq!(m.fscore, 1.0);
    }

    /// A DTU ObsMask file written in code (compressed, as MATLAB -v7 saves
    /// it): indexed `round((p - BB(1,:)) / Res)` column-major, half away
    /// from zero; it masks the scored points.
    #[test]
    fn dtu_obs_mask_mat_file() {
        use crate::io::matlab::write::{compressed, doubles, file, matrix};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ObsMask1_10.mat");
        // 3 x 2 x 2 voxels of side 2 from (10, 20, 30); true at (1, 0, 0)
        // and (2, 1, 1).
        let mut occ = vec![0u8; 12];
        occ[1] = 1;
        occ[2 + 3 * (1 + 2)] = 1;
        let bb = [10.0, 16.0, 20.0, 24.0, 30.0, 34.0]; // BB column-major: [min; max]
        let bytes = file(&[
            compressed(&matrix("BB", &[2, 3], 6, false, 9, &doubles(&bb))),
            compressed(&matrix("Res", &[1, 1], 6, false, 9, &doubles(&[2.0]))),
            compressed(&matrix("ObsMask", &[3, 2, 2], 9, true, 2, &occ)),
        ]);
        std::fs::write(&path, bytes).unwrap();
        let g = ObsGrid::from_mat(&path).unwrap();
        assert_eq!(g.dims, [3, 2, 2]);
        assert!(g.contains(&[12.0, 20.0, 30.0]));
        assert!(
            g.contains(&[12.999, 20.9, 30.9]),
            "rounds to voxel (1, 0, 0)"
        );
        assert!(
            !g.contains(&[13.0, 20.0, 30.0]),
            "1.5 rounds away from zero: voxel 2"
        );
        assert!(g.contains(&[14.0, 22.0, 32.0]));
        assert!(!g.contains(&[10.0, 20.0, 30.0]));
        assert!(!g.contains(&[8.9, 20.0, 30.0]), "index -1 is outside");
        assert!(!g.contains(&[16.0, 22.0, 32.0]), "index 3 is outside");
        assert!(!g.contains(&[f64::NAN, 20.0, 30.0]));

        let gt = grid(4);
        let pred = shifted(&gt, [0.0; 3]);
        let mut p = no_decimation();
        let here = [
            gt.positions[5][0] as f64,
            gt.positions[5][1] as f64,
            gt.positions[5][2] as f64,
        ];
        p.mask.grid = Some(ObsGrid {
            dims: [1, 1, 1],
            origin: here,
            res: 0.5,
            occupied: vec![true],
        });
        let m = evaluate_clouds(&pred, &gt, &p).unwrap();
        assert_eq!(m.pred_points_scored, 1, "only the point in the one voxel");

        // A file without the variables, and a malformed BB, say so.
        std::fs::write(
            &path,
            file(&[matrix("Res", &[1, 1], 6, false, 9, &doubles(&[2.0]))]),
        )
        .unwrap();
        let e = ObsGrid::from_mat(&path).unwrap_err().to_string();
        assert!(
            e.contains("ObsMask1_10.mat") && e.contains("no numeric variable `ObsMask`"),
            "{e}"
        );
        assert!(e.contains("found: Res"), "{e}");
        std::fs::write(
            &path,
            file(&[
                matrix("BB", &[1, 3], 6, false, 9, &doubles(&[0.0; 3])),
                matrix("Res", &[1, 1], 6, false, 9, &doubles(&[2.0])),
                matrix("ObsMask", &[3, 2, 2], 9, true, 2, &occ),
            ]),
        )
        .unwrap();
        let e = ObsGrid::from_mat(&path).unwrap_err().to_string();
        assert!(e.contains("`BB` is [1, 3], expected 2x3"), "{e}");
    }

    /// DTU's table plane from a MAT file: GT points below it leave
    /// completeness and recall, not accuracy.
    #[test]
    fn dtu_plane_mat_file() {
        use crate::io::matlab::write::{compressed, doubles, file, matrix};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("Plane1.mat");
        // z > 1.5: the two upper layers of a 4x4x4 grid (z = 2, 3).
        let plane = [0.0, 0.0, 2.0, -3.0];
        std::fs::write(
            &path,
            file(&[compressed(&matrix(
                "P",
                &[4, 1],
                6,
                false,
                9,
                &doubles(&plane),
            ))]),
        )
        .unwrap();
        let gp = GroundPlane::from_mat(&path).unwrap();
        assert_eq!(gp, GroundPlane(plane));
        assert!(gp.above(&[0.0, 0.0, 2.0]) && !gp.above(&[0.0, 0.0, 1.5]));

        // The prediction covers only the upper half: complete above the
        // plane, incomplete without it; accuracy is the same either way.
        let gt = grid(4);
        let mut pred = PointCloud::default();
        for (p, c) in gt.positions.iter().zip(&gt.colors) {
            if p[2] >= 2.0 {
                pred.positions.push(*p);
                pred.colors.push(*c);
            }
        }
        let without = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
        assert!(without.completeness > 0.4 && without.recall < 0.6);
        let p = CloudEvalParams {
            plane: Some(gp),
            ..no_decimation()
        };
        let with = evaluate_clouds(&pred, &gt, &p).unwrap();
        assert_eq!(with.completeness, 0.0);
        assert_eq!(with.recall, 1.0);
        assert_eq!(with.gt_points_scored, 32);
        assert_eq!(with.accuracy, without.accuracy);

        // Wrong files say what they hold.
        std::fs::write(
            &path,
            file(&[matrix("Q", &[1, 1], 6, false, 9, &doubles(&[2.0]))]),
        )
        .unwrap();
        let e = GroundPlane::from_mat(&path).unwrap_err().to_string();
        assert!(
            e.contains("Plane1.mat")
                && e.contains("no numeric variable `P`")
                && e.contains("found: Q"),
            "{e}"
        );
        std::fs::write(
            &path,
            file(&[matrix(
                "P",
                &[3, 1],
                6,
                false,
                9,
                &doubles(&[0.0, 0.0, 1.0]),
            )]),
        )
        .unwrap();
        let e = GroundPlane::from_mat(&path).unwrap_err().to_string();
        assert!(e.contains("expected 4 numbers"), "{e}");
    }

    #[test]
    fn decimation_radius_and_voxel() {
        // Points 0.1 apart on a line: radius 0.25 keeps every third (0, 0.3, 0.6, 0.9).
        let line: Vec<Point> = (0..10).map(|i| [i as f64 * 0.1, 0.0, 0.0]).collect();
        let kept = decimate(&line, 0.25, Decimation::Radius);
        let xs: Vec<f64> = kept.iter().map(|p| (p[0] * 10.0).round() / 10.0).collect();
        assert_eq!(xs, vec![0.0, 0.3, 0.6, 0.9]);
        // No two kept points closer than the spacing, on a dense random-ish cloud.
        let dense: Vec<Point> = (0..2000)
            .map(|i| {
                let t = i as f64;
                [
                    (t * 0.618).fract(),
                    (t * 0.414).fract(),
                    (t * 0.732).fract(),
                ]
            })
            .collect();
        let kept = decimate(&dense, 0.1, Decimation::Radius);
        for (i, a) in kept.iter().enumerate() {
            for b in &kept[i + 1..] {
                let d = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
                assert!(d >= 0.1, "{a:?} {b:?} {d}");
            }
        }
        // Voxel: 10 points in [0, 1) with side 0.5 -> 2 means.
        let v = decimate(&line, 0.5, Decimation::Voxel);
        assert_eq!(v.len(), 2);
        assert!(
            (v[0][0] - 0.2).abs() < 1e-12 && (v[1][0] - 0.7).abs() < 1e-12,
            "{v:?}"
        );
        assert_eq!(decimate(&line, 0.0, Decimation::Radius).len(), 10);
    }

    #[test]
    fn nearest_distances_match_brute_force() {
        let reference: Vec<Point> = (0..500)
            .map(|i| {
                let t = i as f64;
                [
                    (t * 0.37).sin() * 3.0,
                    (t * 0.11).cos() * 2.0,
                    (t * 0.05).fract(),
                ]
            })
            .collect();
        let queries: Vec<Point> = (0..200)
            .map(|i| {
                let t = i as f64 + 0.5;
                [
                    (t * 0.21).cos() * 3.0,
                    (t * 0.3).sin() * 2.0,
                    (t * 0.07).fract(),
                ]
            })
            .collect();
        let fast = nearest_distances(&queries, &reference).unwrap();
        for (q, d) in queries.iter().zip(&fast) {
            let brute = reference
                .iter()
                .map(|r| (0..3).map(|k| (q[k] - r[k]).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!((brute - d).abs() < 1e-12, "{brute} {d}");
        }
    }

    #[test]
    fn empty_and_non_finite_clouds() {
        let gt = grid(3);
        let m = evaluate_clouds(&PointCloud::default(), &gt, &no_decimation()).unwrap();
        assert!(m.accuracy.is_nan() && m.precision.is_nan());
        assert_eq!(
            (m.recall, m.fscore, m.completeness_outliers),
            (0.0, 0.0, 1.0)
        );
        let err = evaluate_clouds(&gt, &PointCloud::default(), &no_decimation())
            .unwrap_err()
            .to_string();
        assert!(err.contains("ground-truth cloud has no"), "{err}");
        let mut pred = gt.clone();
        pred.positions.push([f32::NAN, 0.0, 0.0]);
        pred.colors.push([0; 3]);
        let m = evaluate_clouds(&pred, &gt, &no_decimation()).unwrap();
        assert_eq!(m.non_finite_points, (1, 0));
        assert_eq!(m.accuracy, 0.0);
    }
}
