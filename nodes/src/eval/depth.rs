//! `eval.depth`: per-view depth metrics against ground-truth depth — abs-rel,
//! RMSE, share of pixels within relative-error thresholds (1%, 2%, 5%) and
//! completeness — plus the per-pixel relative error map for figures.
//!
//! Which pixels count (the same rules in every metric):
//! - A GT pixel is **valid** when it is finite and > 0 (0 is "no depth" in
//!   mvsflow, and in the MVSNet/DTU GT maps). Pixels with invalid GT are
//!   left out of every metric, including completeness.
//! - A prediction is **present** when it is finite and > 0. Zero means "no
//!   prediction"; NaN, ±inf and negative values are counted as
//!   `invalid_predictions`, logged as a warning, and otherwise treated as no
//!   prediction.
//! - **completeness** = pixels with valid GT and a present prediction /
//!   pixels with valid GT. abs-rel = mean |pred − gt| / gt, RMSE =
//!   sqrt(mean (pred − gt)²) (scene units) and `within t` = share with
//!   |pred − gt| / gt < t are taken over those same pixels (valid GT and a
//!   present prediction), so a sparse prediction is not punished twice: its
//!   gaps show in completeness only. With no such pixel they are undefined
//!   (NaN, `null` in JSON).
//! - When the prediction and GT differ in size (the network predicts at 1/4
//!   resolution), the prediction's pixel (col, row) is compared with the GT
//!   pixel nearest to (col · s, row · s): pixel centres at integers, s the
//!   exact power of two the network scales K by (4 for a 1/4 map, whatever
//!   the rounding of its size), else W_gt / W_pred (`scene::resolution_scale`).

use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, PortType, RunCtx, TypedValue,
};
use serde::Serialize;

use crate::eval::{Metrics, Unit};
use crate::scene::DepthMap;

const DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "Predicted depth; 0 = no prediction (NaN/inf/negative: counted as invalid, no prediction)",
);
const GT: Port<DepthMap> = Port::new(
    "gt",
    "Ground-truth depth (any resolution with the same field of view); finite > 0 = valid",
);
const METRICS: Port<DepthMetrics> = Port::new(
    "metrics",
    "Pixel counts and error sums of the view (pooled by eval.depth_summary)",
);
const ERROR: Port<ErrorMap> = Port::new(
    "error",
    "|pred - gt| / gt per prediction pixel; NaN = no valid GT, inf = no prediction",
);

/// The default relative-error thresholds (1%, 2%, 5%).
pub const DEFAULT_THRESHOLDS: [f64; 3] = [0.01, 0.02, 0.05];

/// The counts and sums of one view (or of several, merged): every metric
/// is a ratio of these, so a summary over views pools pixels exactly.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DepthMetrics {
    /// View name (`all` for a merged summary).
    pub view: String,
    /// Pixels with valid GT (at the prediction's resolution).
    pub gt_pixels: u64,
    /// Pixels with valid GT and a present prediction.
    pub evaluated_pixels: u64,
    /// Pixels with valid GT whose prediction is NaN, ±inf or negative.
    pub invalid_predictions: u64,
    pub sum_abs_rel: f64,
    pub sum_squared_error: f64,
    /// Relative-error thresholds, ascending.
    pub thresholds: Vec<f64>,
    /// Evaluated pixels with relative error < each threshold.
    pub within_counts: Vec<u64>,
}

impl DepthMetrics {
    pub fn empty(view: impl Into<String>, thresholds: &[f64]) -> Self {
        DepthMetrics {
            view: view.into(),
            gt_pixels: 0,
            evaluated_pixels: 0,
            invalid_predictions: 0,
            sum_abs_rel: 0.0,
            sum_squared_error: 0.0,
            thresholds: thresholds.to_vec(),
            within_counts: vec![0; thresholds.len()],
        }
    }

    fn per_evaluated(&self, x: f64) -> f64 {
        if self.evaluated_pixels == 0 {
            f64::NAN
        } else {
            x / self.evaluated_pixels as f64
        }
    }

    pub fn abs_rel(&self) -> f64 {
        self.per_evaluated(self.sum_abs_rel)
    }

    pub fn rmse(&self) -> f64 {
        self.per_evaluated(self.sum_squared_error).sqrt()
    }

    /// Share of evaluated pixels within `thresholds[i]`.
    pub fn within(&self, i: usize) -> f64 {
        self.per_evaluated(self.within_counts.get(i).copied().unwrap_or(0) as f64)
    }

    pub fn completeness(&self) -> f64 {
        if self.gt_pixels == 0 {
            f64::NAN
        } else {
            self.evaluated_pixels as f64 / self.gt_pixels as f64
        }
    }

    /// Pool the pixels of `other` into `self`; both must use the same thresholds.
    pub fn merge(&mut self, other: &DepthMetrics) -> Result<(), NodeError> {
        if self.thresholds != other.thresholds {
            return Err(NodeError::msg(format!(
                "view `{}` was evaluated at thresholds {:?}, view `{}` at {:?}; cannot pool them",
                self.view, self.thresholds, other.view, other.thresholds
            )));
        }
        self.gt_pixels += other.gt_pixels;
        self.evaluated_pixels += other.evaluated_pixels;
        self.invalid_predictions += other.invalid_predictions;
        self.sum_abs_rel += other.sum_abs_rel;
        self.sum_squared_error += other.sum_squared_error;
        for (a, b) in self.within_counts.iter_mut().zip(&other.within_counts) {
            *a += b;
        }
        Ok(())
    }

    /// Name of the `i`-th threshold metric: `within 1%`, `within 0.5%`.
    pub fn threshold_name(t: f64) -> String {
        let pct = format!("{:.3}", 100.0 * t);
        let pct = pct.trim_end_matches('0').trim_end_matches('.');
        format!("within {pct}%")
    }

    /// The metrics as a named table (what is printed and plotted).
    pub fn to_metrics(&self, title: impl Into<String>) -> Metrics {
        let mut m = Metrics::new(title);
        m.push("abs_rel", self.abs_rel(), Unit::Ratio);
        m.push("rmse", self.rmse(), Unit::Length);
        for (i, t) in self.thresholds.iter().enumerate() {
            m.push(Self::threshold_name(*t), self.within(i), Unit::Share);
        }
        m.push("completeness", self.completeness(), Unit::Share);
        m
    }
}

impl TypedValue for DepthMetrics {
    const PORT_TYPE: PortType = PortType("DepthMetrics");
    fn bytes(&self) -> usize {
        128 + self.view.len() + 16 * self.thresholds.len()
    }
}

/// Per-pixel relative error |pred − gt| / gt at the prediction's
/// resolution, row-major, top row first. `NaN`: no valid GT (not
/// evaluated); `+inf`: valid GT but no (or an invalid) prediction.
#[derive(Clone, Debug, PartialEq)]
pub struct ErrorMap {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl TypedValue for ErrorMap {
    const PORT_TYPE: PortType = PortType("ErrorMap");
    fn bytes(&self) -> usize {
        self.data.len() * 4
    }
}

fn is_present(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Evaluate `pred` against `gt` (rules in the module docs). `thresholds`
/// must be ascending and > 0 (the node validates them).
pub fn evaluate_depth(
    view: &str,
    pred: &DepthMap,
    gt: &DepthMap,
    thresholds: &[f64],
) -> Result<(DepthMetrics, ErrorMap), NodeError> {
    for (what, m) in [("prediction", pred), ("ground-truth", gt)] {
        if m.width == 0 || m.height == 0 || m.data.len() != m.width as usize * m.height as usize {
            return Err(NodeError::msg(format!(
                "view `{view}`: {what} depth map is {}x{} with {} values",
                m.width,
                m.height,
                m.data.len()
            )));
        }
    }
    let (w, h) = (pred.width as usize, pred.height as usize);
    // GT pixel coordinates of a prediction pixel (module docs).
    let Some((sx, sy)) =
        crate::scene::resolution_scale((pred.width, pred.height), (gt.width, gt.height))
    else {
        return Err(NodeError::msg(format!(
            "view `{view}`: prediction is {}x{} but ground truth is {}x{}: not the same image at another resolution",
            pred.width, pred.height, gt.width, gt.height
        )));
    };
    let gt_index = |col: usize, row: usize| -> usize {
        let gc = ((col as f64 * sx).round() as usize).min(gt.width as usize - 1);
        let gr = ((row as f64 * sy).round() as usize).min(gt.height as usize - 1);
        gr * gt.width as usize + gc
    };
    let mut m = DepthMetrics::empty(view, thresholds);
    let mut error = ErrorMap {
        width: pred.width,
        height: pred.height,
        data: vec![f32::NAN; w * h],
    };
    for row in 0..h {
        for col in 0..w {
            let g = gt.data[gt_index(col, row)];
            if !is_present(g) {
                continue;
            }
            m.gt_pixels += 1;
            let i = row * w + col;
            let p = pred.data[i];
            if !is_present(p) {
                if p != 0.0 {
                    m.invalid_predictions += 1;
                }
                error.data[i] = f32::INFINITY;
                continue;
            }
            let (p, g) = (p as f64, g as f64);
            let diff = p - g;
            let rel = diff.abs() / g;
            m.evaluated_pixels += 1;
            m.sum_abs_rel += rel;
            m.sum_squared_error += diff * diff;
            for (count, t) in m.within_counts.iter_mut().zip(thresholds) {
                if rel < *t {
                    *count += 1;
                }
            }
            error.data[i] = rel as f32;
        }
    }
    Ok((m, error))
}

mvsflow_core::node_params! {
    /// Parameters of `eval.depth`.
    pub struct EvalDepthParams {
        /// Relative-error thresholds t of the `within t` shares (|pred - gt| / gt < t)
        pub thresholds: Vec<f64> = DEFAULT_THRESHOLDS;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "eval.depth",
            NodeKind::Map,
            "Depth metrics of each view against GT: abs-rel, RMSE, within 1/2/5%, completeness (GT valid = finite > 0; metrics over pixels with valid GT and a prediction > 0)",
        )
        .input(DEPTH.spec())
        .input(GT.spec())
        .output(METRICS.spec())
        .output(ERROR.spec())
        .params(EvalDepthParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = EvalDepthParams::from_params(params)?;
        let thresholds = p.thresholds.as_slice().to_vec();
        if thresholds.iter().any(|t| !(t.is_finite() && *t > 0.0))
            || thresholds.windows(2).any(|w| w[0] >= w[1])
        {
            return Err(NodeError::msg(format!(
                "parameter `thresholds` must be ascending numbers > 0, got {thresholds:?}"
            )));
        }
        Ok(NodeImpl::Map(Box::new(EvalDepth { thresholds })))
    }
}

struct EvalDepth {
    thresholds: Vec<f64>,
}

impl MapNode for EvalDepth {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let pred = inputs.get(DEPTH)?;
        let gt = inputs.get(GT)?;
        let view = ctx.item.map_or("scene", |k| k.name.as_str());
        let (metrics, error) = evaluate_depth(view, pred, gt, &self.thresholds)?;
        if metrics.invalid_predictions > 0 {
            tracing::warn!(
                node = ctx.node_id,
                "view `{view}`: {} predicted depths are NaN, infinite or negative; counted as missing",
                metrics.invalid_predictions
            );
        }
        if metrics.gt_pixels == 0 {
            tracing::warn!(
                node = ctx.node_id,
                "view `{view}`: the ground truth has no valid pixel; nothing to evaluate"
            );
        }
        Ok(Outputs::new().with(METRICS, metrics).with(ERROR, error))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(width: u32, height: u32, data: &[f32]) -> DepthMap {
        DepthMap {
            width,
            height,
            data: data.to_vec(),
        }
    }

    #[test]
    fn exact_values_on_a_hand_made_map() {
        // GT: 8 pixels, one invalid (0) and one NaN -> 6 valid.
        let gt = map(4, 2, &[1.0, 2.0, 4.0, 0.0, 10.0, f32::NAN, 5.0, 8.0]);
        // Predictions: exact, +1.5% (0.03 off 2), -2.5% (0.1 off 4), (no GT),
        // missing (0), (no GT), NaN, +4% (0.32 off 8).
        let pred = map(4, 2, &[1.0, 2.03, 3.9, 7.0, 0.0, 3.0, f32::NAN, 8.32]);
        let (m, e) = evaluate_depth("v", &pred, &gt, &DEFAULT_THRESHOLDS).unwrap();
        assert_eq!(m.gt_pixels, 6);
        assert_eq!(m.evaluated_pixels, 4);
        assert_eq!(m.invalid_predictions, 1);
        assert!((m.completeness() - 4.0 / 6.0).abs() < 1e-12);
        let rels = [0.0, 0.015, 0.025, 0.04];
        let abs_rel = rels.iter().sum::<f64>() / 4.0;
        assert!((m.abs_rel() - abs_rel).abs() < 1e-6, "{}", m.abs_rel());
        let sq = [0.0f64, 0.03, 0.1, 0.32].iter().map(|d| d * d).sum::<f64>() / 4.0;
        assert!((m.rmse() - sq.sqrt()).abs() < 1e-6, "{}", m.rmse());
        // < 1%: 1 pixel; < 2%: 2; < 5%: 4.
        assert_eq!(m.within_counts, vec![1, 2, 4]);
        assert_eq!(m.within(0), 0.25);
        // The error map: NaN without GT, inf where the prediction is missing.
        assert!(e.data[3].is_nan() && e.data[5].is_nan());
        assert_eq!(e.data[4], f32::INFINITY);
        assert_eq!(e.data[6], f32::INFINITY);
        assert!((e.data[2] - 0.025).abs() < 1e-6);
    }

    #[test]
    fn perfect_prediction_and_no_gt() {
        let gt = map(3, 1, &[1.0, 2.0, 3.0]);
        let (m, _) = evaluate_depth("v", &gt, &gt, &DEFAULT_THRESHOLDS).unwrap();
        assert_eq!((m.abs_rel(), m.rmse(), m.completeness()), (0.0, 0.0, 1.0));
        assert_eq!(m.within_counts, vec![3, 3, 3]);
        let none = map(3, 1, &[0.0; 3]);
        let (m, _) = evaluate_depth("v", &gt, &none, &DEFAULT_THRESHOLDS).unwrap();
        assert_eq!(m.gt_pixels, 0);
        assert!(m.abs_rel().is_nan() && m.completeness().is_nan());
        let json = serde_json::to_string(&m.to_metrics("v")).unwrap();
        assert!(json.contains("null"), "{json}");
    }

    #[test]
    fn lower_resolution_prediction_samples_gt_at_integer_centres() {
        // GT 8x4 with value = 100 + col + 10 row; prediction 2x1 at 1/4.
        let gt_data: Vec<f32> = (0..32)
            .map(|i| 100.0 + (i % 8) as f32 + 10.0 * (i / 8) as f32)
            .collect();
        let gt = map(8, 4, &gt_data);
        // Pixel (1, 0) of the prediction sits on GT pixel (4, 0) = 104.
        let pred = map(2, 1, &[100.0, 104.0]);
        let (m, _) = evaluate_depth("v", &pred, &gt, &DEFAULT_THRESHOLDS).unwrap();
        assert_eq!(m.evaluated_pixels, 2);
        assert_eq!(m.abs_rel(), 0.0);
        let err = evaluate_depth("v", &map(3, 1, &[1.0; 3]), &gt, &DEFAULT_THRESHOLDS)
            .unwrap_err()
            .to_string();
        assert!(err.contains("3x1") && err.contains("8x4"), "{err}");
    }

    #[test]
    fn merge_pools_pixels() {
        let gt = map(2, 1, &[1.0, 1.0]);
        let (a, _) = evaluate_depth("a", &map(2, 1, &[1.0, 1.1]), &gt, &[0.05]).unwrap();
        let (b, _) = evaluate_depth("b", &map(2, 1, &[1.0, 0.0]), &gt, &[0.05]).unwrap();
        let mut all = DepthMetrics::empty("all", &[0.05]);
        all.merge(&a).unwrap();
        all.merge(&b).unwrap();
        assert_eq!((all.gt_pixels, all.evaluated_pixels), (4, 3));
        assert!((all.abs_rel() - 0.1 / 3.0).abs() < 1e-6);
        assert_eq!(all.within_counts, vec![2]);
        let other = DepthMetrics::empty("c", &[0.01]);
        assert!(all.merge(&other).is_err());
        assert_eq!(DepthMetrics::threshold_name(0.005), "within 0.5%");
        assert_eq!(DepthMetrics::threshold_name(0.01), "within 1%");
    }
}
