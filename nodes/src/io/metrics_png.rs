//! `io.metrics_png`: a labelled horizontal bar plot of an evaluation's
//! metrics (`eval.depth_summary`, `eval.pointcloud`). Shares are drawn on a
//! fixed 0–100% scale; lengths and ratios relative to the largest metric of
//! their unit in the table, with the value printed beside every bar.

use std::path::PathBuf;

use image::{Rgb, RgbImage};
use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    Params, Port, RunCtx,
};

use crate::eval::{Metrics, Unit, format_value};
use crate::formats::colormap::write_png;
use crate::formats::figure::{BLACK, GLYPH, GREY, draw_text, fill_rect, text_width};

const METRICS: Port<Metrics> = Port::new(
    "metrics",
    "Metrics from eval.depth_summary or eval.pointcloud",
);

const MARGIN: u32 = 12;
const ROW: u32 = 28;
const BAR: u32 = 240;
const SCALE: u32 = 2;

fn bar_color(unit: Unit) -> [u8; 3] {
    match unit {
        Unit::Share => [70, 130, 180],
        Unit::Length => [230, 140, 40],
        Unit::Ratio => [150, 100, 200],
    }
}

/// The bar plot of `metrics`.
pub fn render_metrics(metrics: &Metrics) -> RgbImage {
    let label_w = metrics
        .entries
        .iter()
        .map(|m| text_width(&m.name, SCALE))
        .max()
        .unwrap_or(0);
    let value_w = metrics
        .entries
        .iter()
        .map(|m| text_width(&format_value(m.value, m.unit), SCALE))
        .max()
        .unwrap_or(0);
    let footer = "shares: 0-100%; lengths, ratios: relative to the largest";
    let width = (MARGIN * 2 + label_w + 12 + BAR + 8 + value_w)
        .max(text_width(&metrics.title, SCALE) + 2 * MARGIN)
        .max(text_width(footer, 1) + 2 * MARGIN);
    let rows = metrics.entries.len() as u32;
    let top = MARGIN + GLYPH * SCALE + 12;
    let height = top + rows * ROW + GLYPH + 2 * MARGIN;
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    draw_text(&mut img, MARGIN, MARGIN, &metrics.title, SCALE, BLACK);
    let max_of = |unit: Unit| {
        metrics
            .entries
            .iter()
            .filter(|m| m.unit == unit && m.value.is_finite())
            .map(|m| m.value.abs())
            .fold(0.0f64, f64::max)
    };
    let bar_x = MARGIN + label_w + 12;
    for (i, m) in metrics.entries.iter().enumerate() {
        let y = top + i as u32 * ROW;
        let text_y = y + (ROW - GLYPH * SCALE) / 2;
        draw_text(&mut img, MARGIN, text_y, &m.name, SCALE, BLACK);
        // The axis of the bar, so a zero-length bar still reads as zero.
        fill_rect(&mut img, bar_x, y + 3, 1, ROW - 6, GREY);
        let full = match m.unit {
            Unit::Share => 1.0,
            unit => max_of(unit),
        };
        let len = if m.value.is_finite() && full > 0.0 {
            ((m.value.abs() / full).clamp(0.0, 1.0) * BAR as f64).round() as u32
        } else {
            0
        };
        fill_rect(&mut img, bar_x + 1, y + 5, len, ROW - 10, bar_color(m.unit));
        draw_text(
            &mut img,
            bar_x + BAR + 8,
            text_y,
            &format_value(m.value, m.unit),
            SCALE,
            BLACK,
        );
    }
    draw_text(
        &mut img,
        MARGIN,
        top + rows * ROW + MARGIN / 2,
        footer,
        1,
        GREY,
    );
    img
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

    #[test]
    fn bars_scale_by_unit() {
        let mut m = Metrics::new("test");
        m.push("half", 0.5, Unit::Share);
        m.push("full", 1.0, Unit::Share);
        m.push("big", 4.0, Unit::Length);
        m.push("small", 1.0, Unit::Length);
        m.push("none", f64::NAN, Unit::Ratio);
        let img = render_metrics(&m);
        let label_w = text_width("small", SCALE);
        let bar_x = MARGIN + label_w + 12;
        let top = MARGIN + GLYPH * SCALE + 12;
        // Bar length of row i: coloured pixels right of the axis.
        let bar_len = |i: u32| {
            let y = top + i * ROW + ROW / 2;
            (bar_x + 1..bar_x + 1 + BAR)
                .filter(|&x| img.get_pixel(x, y).0 != [255, 255, 255])
                .count() as u32
        };
        assert_eq!(bar_len(0), BAR / 2);
        assert_eq!(bar_len(1), BAR);
        assert_eq!(bar_len(2), BAR);
        assert_eq!(bar_len(3), BAR / 4);
        assert_eq!(bar_len(4), 0);
        assert_eq!(
            img.get_pixel(bar_x + 2, top + ROW / 2).0,
            bar_color(Unit::Share)
        );
    }
}
