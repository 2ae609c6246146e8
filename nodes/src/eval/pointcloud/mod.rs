//! `eval.pointcloud`: a predicted cloud against a ground-truth cloud, in the
//! shape of the DTU protocol (accuracy, completeness, overall) and of Tanks
//! and Temples (precision, recall, F-score at τ); docs/formats.md "Evaluation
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
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use mvsflow_core::param::{InputFile, OutputPath};
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, Problem, RunCtx, ValidateCtx,
};
use serde::Serialize;

use crate::eval::cloud::{Decimation, Point, decimate, finite_points, nearest_distances, voxel_of};
use crate::eval::{Metrics, Unit};
use crate::formats::ply::read_ply;
use crate::scene::{PointCloud, axis_box};

mod mask;
mod protocol;
#[cfg(test)]
mod tests;
pub use mask::*;
pub use protocol::*;

const POINTS: Port<PointCloud> = Port::new("points", "Predicted point cloud");
const GT: Port<PointCloud> = Port::new("gt", "Ground-truth cloud (else `gt_file`)").optional();
const METRICS: Port<Metrics> = Port::new(
    "metrics",
    "accuracy, completeness, overall (scene units), precision, recall, f_score",
);

mvsflow_core::param_enum! {
    #[derive(Serialize)]
    #[serde(rename_all = "snake_case")]
    pub enum Outliers {
        /// Distances ≥ max_dist are left out of the means (DTU).
        Exclude = "exclude",
        /// Distances are capped at max_dist.
        Clamp = "clamp",
    }
}

mvsflow_core::node_params! {
    /// Parameters of this node type.
    pub struct PointcloudParams {
        /// Ground-truth PLY, when the `gt` input is not connected
        pub gt_file: InputFile = "";
        /// Decimate both clouds to this spacing first (DTU: 0.2 mm; T&T: tau/2); 0 = off
        pub spacing: f64 = 0.2, in [0.0, 1e12];
        /// `radius`: drop points closer than `spacing` to a kept one (DTU); `voxel`: mean per voxel (T&T)
        pub decimation: Decimation = Decimation::Radius;
        /// Distances >= this are outliers (DTU: 20 mm)
        pub max_dist: f64 = 20.0, in [0.0, 1e300];
        /// `exclude`: outliers are left out of the means (DTU); `clamp`: counted as max_dist
        pub outliers: Outliers = Outliers::Exclude;
        /// Precision/recall threshold (T&T: per scene, e.g. Barn 0.01)
        pub tau: f64 = 1.0, in [0.0, 1e300];
        /// Observation mask box [xmin, ymin, zmin, xmax, ymax, zmax] for prediction points; [] = none
        pub mask_box: Vec<f64> = Vec::<f64>::new();
        /// Observation mask: DTU's ObsMask .mat (ObsMask, BB, Res), or a PLY whose points' voxels (side `mask_voxel`) count
        pub mask_file: InputFile = "";
        /// Voxel side of `mask_file`
        pub mask_voxel: f64 = 1.0, in [1e-12, 1e300];
        /// DTU table plane (`Plane{scan}.mat`, variable P): GT points below it are left out of completeness and recall
        pub plane_file: InputFile = "";
        /// T&T alignment: a 4x4 matrix in text (`<scene>_trans.txt`) applied to the prediction first
        pub align_file: InputFile = "";
        /// T&T: refine the alignment by the evaluation script's three ICP passes at `tau` (from `align_file` or the identity)
        pub refine: bool = false;
        /// T&T crop: an Open3D SelectionPolygonVolume JSON (`<scene>.json`); both clouds are cropped after alignment
        pub crop_file: InputFile = "";
        /// JSON report (metrics, point counts, protocol); "" = do not write
        pub file: OutputPath = "eval/pointcloud.json";
        /// Print the metrics on standard output
        pub print: bool = true;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "eval.pointcloud",
            NodeKind::Map,
            "Score a point cloud against GT: DTU accuracy/completeness (decimated, masked, capped) and T&T precision/recall/F-score at tau",
        )
        .input(POINTS.spec())
        .input(GT.spec())
        .output(METRICS.spec())
        .params(PointcloudParams::specs())
    }

    fn validate(&self, params: &Params, _ctx: &ValidateCtx) -> Vec<Problem> {
        match PointcloudParams::from_params(params).map(|p| axis_box(&p.mask_box)) {
            Ok(Err(message)) => vec![Problem::param("mask_box", message)],
            _ => vec![],
        }
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = PointcloudParams::from_params(params)?;
        let mut mask = ObservationMask::default();
        mask.bounds = axis_box(&p.mask_box)
            .map_err(|m| NodeError::msg(format!("parameter `mask_box`: {m}")))?;
        if let Some(file) = p.mask_file.given() {
            let is_mat = file
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("mat"));
            if is_mat {
                mask.grid = Some(ObsGrid::from_mat(file)?);
            } else {
                let cloud = read_ply(file)?;
                let (pts, _) = finite_points(&cloud);
                mask.voxels = Some(VoxelSet::from_points(&pts, p.mask_voxel));
            }
        }
        let eval = CloudEvalParams {
            spacing: p.spacing,
            decimation: p.decimation,
            max_dist: p.max_dist,
            outliers: p.outliers,
            tau: p.tau,
            mask,
            plane: params
                .opt_path("plane_file")?
                .map(GroundPlane::from_mat)
                .transpose()?,
            alignment: params
                .opt_path("align_file")?
                .map(crate::formats::tnt::read_alignment)
                .transpose()?,
            crop: params
                .opt_path("crop_file")?
                .map(crate::formats::tnt::CropVolume::read)
                .transpose()?,
            refine: p.refine,
        };
        Ok(NodeImpl::Map(Box::new(EvalPointcloud {
            eval,
            gt_file: p.gt_file.given().map(Path::to_path_buf),
            file: p.file.given().map(Path::to_path_buf),
            print: p.print,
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
        let pred = inputs.get(POINTS)?;
        let from_file;
        let gt = if inputs.has(GT.name()) {
            inputs.get(GT)?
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
        Ok(Outputs::new().with(METRICS, m.to_metrics(title)))
    }
}
