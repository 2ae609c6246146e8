//! `io.metrics_png`: a labelled horizontal bar plot of an evaluation's
//! metrics (`eval.depth_summary`, `eval.pointcloud`). Shares are drawn on a
//! fixed 0–100% scale; lengths and ratios relative to the largest metric of
//! their unit in the table, with the value printed beside every bar.

use std::path::PathBuf;

use image::RgbImage;
use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::eval::Metrics;
use crate::formats::colormap::write_png;
use crate::formats::plot;

const METRICS: Port<Metrics> = Port::new(
    "metrics",
    "Metrics from eval.depth_summary or eval.pointcloud",
);

/// The bar plot of `metrics` ([`plot::metrics_chart`]).
pub fn render_metrics(metrics: &Metrics) -> RgbImage {
    let size = (640, plot::metrics_height(metrics.entries.len()));
    plot::bitmap(size, |root| plot::metrics_chart(root, metrics))
}

mvsflow_core::node_params! {
    /// Parameters of `io.metrics_png`.
    pub struct MetricsPngParams {
        /// Output file; per-item runs write `{stem}_{item}.png` beside it
        pub file: OutputPath = "eval/metrics.png";
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.metrics_png",
            NodeKind::Map,
            "Write an evaluation's metrics as a labelled bar plot (PNG)",
        )
        .input(METRICS.spec())
        .params(MetricsPngParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = MetricsPngParams::from_params(params)?;
        Ok(NodeImpl::Map(Box::new(MetricsPng {
            file: p.file.path().to_path_buf(),
        })))
    }
}

struct MetricsPng {
    file: PathBuf,
}

impl MetricsPng {
    fn rel_path(&self, ctx: &RunCtx) -> PathBuf {
        match ctx.item {
            None => self.file.clone(),
            Some(item) => {
                let stem = self
                    .file
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "metrics".into());
                self.file
                    .with_file_name(format!("{stem}_{}.png", item.name))
            }
        }
    }
}

impl MapNode for MetricsPng {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let metrics = inputs.get(METRICS)?;
        let img = render_metrics(metrics);
        ctx.write_atomic(&self.rel_path(ctx), |w| write_png(w, &img))?;
        Ok(Outputs::new())
    }

    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&self.rel_path(ctx)).exists()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Unit;

    #[test]
    fn every_metric_gets_a_bar_in_its_unit_colour() {
        let mut m = Metrics::new("test");
        m.push("within 1%", 0.5, Unit::Share);
        m.push("accuracy", 4.0, Unit::Length);
        m.push("abs rel", 0.02, Unit::Ratio);
        let img = render_metrics(&m);
        assert_eq!(img.height(), plot::metrics_height(3));
        for unit in [Unit::Share, Unit::Length, Unit::Ratio] {
            let c = plot::unit_color(unit);
            let n = img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
            assert!(n > 200, "{unit:?}: {n}");
        }
    }
}
