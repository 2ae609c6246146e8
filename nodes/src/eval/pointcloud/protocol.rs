//! The evaluation itself (module docs of `eval.pointcloud`, steps 1 to 5): parameters, metrics, their text and JSON reports.

use super::*;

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
    pub alignment: Option<crate::formats::tnt::Alignment>,
    /// T&T: both clouds cropped to this volume after alignment.
    pub crop: Option<crate::formats::tnt::CropVolume>,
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
    pub alignment: Option<crate::formats::tnt::Alignment>,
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

/// Mean of `distances` under the outlier rule, and the share ≥ `max_dist`.
pub(super) fn capped_mean(distances: &[f64], max_dist: f64, outliers: Outliers) -> (f64, f64) {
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

pub(super) fn share_below(distances: &[f64], tau: f64) -> f64 {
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
