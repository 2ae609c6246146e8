//! Evaluation against ground truth: per-view depth metrics (`eval.depth`,
//! summarised by `eval.depth_summary`) and point-cloud accuracy,
//! completeness and F-score (`eval.pointcloud`, docs/formats.md "Evaluation
//! protocols"), with the values they hand to writers and figures.

use std::fmt::Write as _;

use mvsflow_core::{PortType, TypedValue};
use serde::Serialize;

pub mod cloud;
pub mod depth;
pub mod depth_summary;
pub mod pointcloud;
pub mod tnt;

/// What a metric's number is, so printers and figures scale it right.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Unit {
    /// A fraction in [0, 1] (printed as a percentage).
    Share,
    /// A length in the scene's units (DTU: mm).
    Length,
    /// A ratio that is not bounded by 1 (abs-rel).
    Ratio,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metric {
    pub name: String,
    /// `NaN` when undefined (nothing to average); JSON writes it as `null`.
    pub value: f64,
    pub unit: Unit,
}

/// A scene-level table of named numbers: what evaluators print, write as
/// JSON and what `io.metrics_png` plots.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    pub title: String,
    pub entries: Vec<Metric>,
}

impl Metrics {
    pub fn new(title: impl Into<String>) -> Self {
        Metrics {
            title: title.into(),
            entries: vec![],
        }
    }

    pub fn push(&mut self, name: impl Into<String>, value: f64, unit: Unit) {
        self.entries.push(Metric {
            name: name.into(),
            value,
            unit,
        });
    }

    pub fn get(&self, name: &str) -> Option<f64> {
        self.entries
            .iter()
            .find(|m| m.name == name)
            .map(|m| m.value)
    }

    /// A plain-text table, one metric a line: shares as percentages.
    pub fn render_text(&self) -> String {
        let width = self.entries.iter().map(|m| m.name.len()).max().unwrap_or(0);
        let mut s = format!("{}\n", self.title);
        for m in &self.entries {
            let _ = writeln!(s, "  {:<width$}  {}", m.name, format_value(m.value, m.unit));
        }
        s
    }
}

/// `93.12%` for shares, 6 significant digits otherwise, `n/a` for NaN.
pub fn format_value(value: f64, unit: Unit) -> String {
    if !value.is_finite() {
        return "n/a".into();
    }
    match unit {
        Unit::Share => format!("{:.2}%", 100.0 * value),
        Unit::Length | Unit::Ratio => {
            let digits = if value == 0.0 {
                0
            } else {
                (5 - value.abs().log10().floor() as i32).clamp(0, 9) as usize
            };
            format!("{value:.digits$}")
        }
    }
}

impl TypedValue for Metrics {
    const PORT_TYPE: PortType = PortType("Metrics");
    fn bytes(&self) -> usize {
        self.entries.len() * 48
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_table_formats_by_unit() {
        let mut m = Metrics::new("depth");
        m.push("within 1%", 0.93126, Unit::Share);
        m.push("rmse", 0.0123456789, Unit::Length);
        m.push("abs_rel", f64::NAN, Unit::Ratio);
        let text = m.render_text();
        assert_eq!(
            text,
            "depth\n  within 1%  93.13%\n  rmse       0.0123457\n  abs_rel    n/a\n"
        );
        assert_eq!(format_value(1234.5, Unit::Length), "1234.50");
        assert_eq!(format_value(0.0, Unit::Length), "0");
        let json = serde_json::to_string(&m).unwrap();
        assert!(json.contains("\"value\":null"), "{json}");
    }
}
