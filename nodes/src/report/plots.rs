//! The report's figures: the charts of [`crate::formats::plot`] as inline
//! SVG.

use crate::formats::plot;
pub use crate::formats::plot::{PALETTE, Series};

const SIZE: (u32, u32) = (760, 340);

/// A line chart as SVG; `None` when no series has a point to draw.
pub fn line_chart(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
    log_y: bool,
) -> Option<String> {
    let drawable = series
        .iter()
        .flat_map(|s| s.points.iter())
        .any(|&(x, y)| x.is_finite() && y.is_finite() && (!log_y || y > 0.0));
    if !drawable {
        return None;
    }
    plot::svg(SIZE, |r| {
        plot::line_chart(r, title, (x_desc, y_desc), series, log_y)
    })
}

/// A vertical bar chart as SVG; `None` without bars.
pub fn bar_chart(
    title: &str,
    y_desc: &str,
    labels: &[String],
    values: &[f64],
    y_max: Option<f64>,
) -> Option<String> {
    if labels.is_empty() || labels.len() != values.len() {
        return None;
    }
    plot::svg(SIZE, |r| {
        plot::bar_chart(r, title, y_desc, labels, values, y_max)
    })
}
