//! `eval.depth_summary`: the depth metrics of every view pooled into one
//! scene summary (each GT-valid pixel of every view weighs the same, so the
//! summary is the metric of all pixels at once, not a mean of per-view
//! means), printed and written as JSON with the per-view table.

use std::path::PathBuf;

use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, GatherInputs, GatherNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind,
    Outputs, Params, Port, RunCtx,
};
use serde::Serialize;

use crate::eval::Metrics;
use crate::eval::depth::DepthMetrics;

const IN_METRICS: Port<DepthMetrics> = Port::new("metrics", "Per-view metrics from eval.depth");
const OUT_METRICS: Port<Metrics> = Port::new("metrics", "The scene summary (for io.metrics_png)");

/// The JSON document `eval.depth_summary` writes.
#[derive(Serialize)]
pub struct DepthReport {
    pub protocol: &'static str,
    pub views: usize,
    pub summary: ViewReport,
    pub per_view: Vec<ViewReport>,
}

/// One row of the report: the metrics and the counts behind them.
#[derive(Serialize)]
pub struct ViewReport {
    pub view: String,
    pub abs_rel: f64,
    pub rmse: f64,
    /// Relative-error thresholds t, and the share of pixels within each.
    pub thresholds: Vec<f64>,
    pub within: Vec<f64>,
    pub completeness: f64,
    pub gt_pixels: u64,
    pub evaluated_pixels: u64,
    pub invalid_predictions: u64,
}

impl ViewReport {
    pub fn new(m: &DepthMetrics) -> Self {
        ViewReport {
            view: m.view.clone(),
            abs_rel: m.abs_rel(),
            rmse: m.rmse(),
            thresholds: m.thresholds.clone(),
            within: (0..m.thresholds.len()).map(|i| m.within(i)).collect(),
            completeness: m.completeness(),
            gt_pixels: m.gt_pixels,
            evaluated_pixels: m.evaluated_pixels,
            invalid_predictions: m.invalid_predictions,
        }
    }
}

const PROTOCOL: &str = "GT valid = finite and > 0; prediction present = finite and > 0; \
    abs_rel, rmse and within-t shares over pixels with valid GT and a present prediction; \
    completeness = those pixels / pixels with valid GT; summary pools the pixels of all views";

/// Pool `views` into the scene summary.
pub fn summarize(views: &[&DepthMetrics]) -> Result<DepthMetrics, NodeError> {
    let Some(first) = views.first() else {
        return Err(NodeError::msg("no view was evaluated"));
    };
    let mut all = DepthMetrics::empty("all", &first.thresholds);
    for v in views {
        all.merge(v)?;
    }
    Ok(all)
}

mvsflow_core::node_params! {
    /// Parameters of `eval.depth_summary`.
    pub struct DepthSummaryParams {
        /// JSON report (summary and per-view rows); "" = do not write
        pub file: OutputPath = "eval/depth.json";
        /// Print the summary on standard output
        pub print: bool = true;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "eval.depth_summary",
            NodeKind::Gather,
            "Pool every view's depth metrics into a scene summary (all GT-valid pixels weigh the same); print it and write JSON",
        )
        .input(IN_METRICS.spec())
        .output(OUT_METRICS.spec())
        .params(DepthSummaryParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = DepthSummaryParams::from_params(params)?;
        Ok(NodeImpl::Gather(Box::new(DepthSummary {
            file: p.file.given().map(|p| p.to_path_buf()),
            print: p.print,
        })))
    }
}

struct DepthSummary {
    file: Option<PathBuf>,
    print: bool,
}

impl GatherNode for DepthSummary {
    fn run(&self, ctx: &RunCtx, inputs: &GatherInputs) -> Result<Outputs, NodeError> {
        let views = inputs
            .items
            .iter()
            .map(|(_, item)| item.get(IN_METRICS))
            .collect::<Result<Vec<_>, _>>()?;
        let all = summarize(&views)?;
        let metrics = all.to_metrics(format!("depth evaluation ({} views)", views.len()));
        if let Some(file) = &self.file {
            let report = DepthReport {
                protocol: PROTOCOL,
                views: views.len(),
                summary: ViewReport::new(&all),
                per_view: views.iter().map(|v| ViewReport::new(v)).collect(),
            };
            ctx.write_atomic(file, |w| {
                serde_json::to_writer_pretty(&mut *w, &report).map_err(std::io::Error::other)?;
                w.write_all(b"\n")
            })?;
        }
        if self.print {
            print!("{}", metrics.render_text());
        }
        Ok(Outputs::new().with(OUT_METRICS, metrics))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::depth::{DEFAULT_THRESHOLDS, evaluate_depth};
    use crate::scene::DepthMap;

    #[test]
    fn summary_pools_pixels_and_serialises() {
        let gt = DepthMap {
            width: 2,
            height: 1,
            data: vec![1.0, 2.0],
        };
        let a = DepthMap {
            width: 2,
            height: 1,
            data: vec![1.0, 0.0],
        };
        let (ma, _) = evaluate_depth("a", &a, &gt, &DEFAULT_THRESHOLDS).unwrap();
        let (mb, _) = evaluate_depth("b", &gt, &gt, &DEFAULT_THRESHOLDS).unwrap();
        let all = summarize(&[&ma, &mb]).unwrap();
        assert_eq!((all.gt_pixels, all.evaluated_pixels), (4, 3));
        assert_eq!(all.completeness(), 0.75);
        let report = DepthReport {
            protocol: PROTOCOL,
            views: 2,
            summary: ViewReport::new(&all),
            per_view: vec![ViewReport::new(&ma), ViewReport::new(&mb)],
        };
        let json: serde_json::Value = serde_json::to_value(&report).unwrap();
        assert_eq!(json["summary"]["completeness"], 0.75);
        assert_eq!(json["per_view"][0]["completeness"], 0.5);
        assert_eq!(json["summary"]["thresholds"][0], 0.01);
        assert_eq!(json["summary"]["within"][0], 1.0);
        assert!(summarize(&[]).is_err());
    }
}
