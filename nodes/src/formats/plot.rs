//! Every figure mvsflow draws, with `plotters` (axes, ticks, legends), on
//! either backend: SVG strings for the HTML report and RGB images for the
//! PNG files (`loss.png`, `io.metrics_png`, `results.png`, the key of
//! `io.error_png`). Text is set in DejaVu Sans, embedded (an ASCII subset,
//! `nodes/assets/`), so a PNG looks the same on a machine without fonts.

use std::error::Error;
use std::sync::Once;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::eval::{Metrics, Unit, format_value};

/// The figures' typeface (licence: `nodes/assets/DejaVuSans-LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans-subset.ttf");
/// The family name figures ask for.
pub const SANS: &str = "sans-serif";

/// Register the embedded font once; every chart calls it before drawing
/// (plotters measures text with it on both backends).
fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        for style in [FontStyle::Normal, FontStyle::Bold] {
            // The font is a constant of the build; a failure is a bug that
            // the tests of this module catch.
            let _ = plotters::style::register_font(SANS, style, FONT);
        }
    });
}

pub type DrawResult = Result<(), Box<dyn Error>>;

/// The running mean of a loss curve over a centred window of about 2 % of
/// the points on each side (at least 2), skipping values that are not
/// finite (NaN where a window holds none). One smoothing for `loss.png` and
/// the report, so the two draw the same curve.
pub fn running_mean(v: &[f64]) -> Vec<f64> {
    let k = (v.len() / 50).max(2);
    // Prefix sums and counts of the finite values.
    let (mut sum, mut count) = (vec![0.0; v.len() + 1], vec![0usize; v.len() + 1]);
    for (i, &x) in v.iter().enumerate() {
        let finite = x.is_finite();
        sum[i + 1] = sum[i] + if finite { x } else { 0.0 };
        count[i + 1] = count[i] + usize::from(finite);
    }
    (0..v.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(k), (i + k + 1).min(v.len()));
            let n = count[b] - count[a];
            if n > 0 {
                (sum[b] - sum[a]) / n as f64
            } else {
                f64::NAN
            }
        })
        .collect()
}

/// Draw on a `w` x `h` SVG; `None` when drawing failed.
pub fn svg(
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> DrawResult,
) -> Option<String> {
    fonts();
    let mut out = String::new();
    let ok = {
        let root = SVGBackend::with_string(&mut out, (w, h)).into_drawing_area();
        draw(&root).and_then(|_| root.present().map_err(Into::into))
    };
    match ok {
        Ok(()) => Some(out),
        Err(e) => {
            tracing::warn!("cannot draw a figure: {e}");
            None
        }
    }
}

/// Draw on a `w` x `h` RGB image (white before drawing).
pub fn bitmap(
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> DrawResult,
) -> RgbImage {
    fonts();
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        if let Err(e) = draw(&root).and_then(|_| root.present().map_err(Into::into)) {
            tracing::warn!("cannot draw a figure: {e}");
        }
    }
    RgbImage::from_raw(w, h, buf).expect("the buffer has w*h*3 bytes")
}

/// Draw over an existing image (e.g. text on a picture).
pub fn draw_on(
    img: &mut RgbImage,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> DrawResult,
) {
    fonts();
    let (w, h) = img.dimensions();
    let root = BitMapBackend::with_buffer(img.as_mut(), (w, h)).into_drawing_area();
    if let Err(e) = draw(&root).and_then(|_| root.present().map_err(Into::into)) {
        tracing::warn!("cannot draw on a figure: {e}");
    }
}

/// Series colours, distinguishable for most colour-blind readers (Okabe–Ito).
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(230, 159, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(213, 94, 0),
];

/// One line of a line chart.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// Drawn thin and light (e.g. the raw loss under its running mean).
    pub faint: bool,
    pub color: RGBColor,
}

/// A line chart; `log_y` draws the y axis logarithmically (non-positive
/// values are left out). With nothing to draw it says so in the plot.
pub fn line_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    (x_desc, y_desc): (&str, &str),
    series: &[Series],
    log_y: bool,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let keep = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!log_y || y > 0.0);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|p| keep(p))
    {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        let (w, h) = root.dim_in_pixel();
        root.draw(&Text::new(
            format!("{title}: nothing to plot yet"),
            (w as i32 / 2 - 120, h as i32 / 2),
            (SANS, 18).into_font().color(&RGBColor(120, 120, 120)),
        ))?;
        return Ok(());
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        let d = if y0 == 0.0 { 1.0 } else { y0.abs() * 0.1 };
        (y0, y1) = (y0 - d, y1 + d);
    }
    let mut builder = ChartBuilder::on(root);
    builder
        .caption(title, (SANS, 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(72);
    macro_rules! draw {
        ($chart:expr, $y_label:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .y_desc(y_desc)
                .x_label_formatter(&|v| short_number(*v))
                .y_label_formatter(&$y_label)
                .label_style((SANS, 12))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()?;
            for s in series {
                let style = if s.faint {
                    s.color.mix(0.3).stroke_width(1)
                } else {
                    s.color.stroke_width(2)
                };
                let color = s.color;
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().copied().filter(|p| keep(p)),
                        style,
                    ))?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                    });
            }
            if series.len() > 1 {
                chart
                    .configure_series_labels()
                    .label_font((SANS, 12))
                    .background_style(WHITE.mix(0.85))
                    .border_style(RGBColor(180, 180, 180))
                    .position(SeriesLabelPosition::UpperRight)
                    .draw()?;
            }
        }};
    }
    // Within one decade a log axis has no labelled ticks; a linear one reads better.
    if log_y && y1 >= 10.0 * y0 {
        draw!(
            builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())?,
            |v: &f64| log_tick_label(*v)
        );
    } else {
        let pad = (y1 - y0) * 0.05;
        draw!(
            builder.build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))?,
            |v: &f64| short_number(*v)
        );
    }
    Ok(())
}

/// A vertical bar chart of `values` labelled `labels`, y from 0 to `y_max`
/// (or a little above the largest value).
pub fn bar_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    y_desc: &str,
    labels: &[String],
    values: &[f64],
    y_max: Option<f64>,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let n = labels.len().min(values.len());
    if n == 0 {
        return Ok(());
    }
    let top = y_max.unwrap_or_else(|| {
        values
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max)
            * 1.15
    });
    let top = if top > 0.0 { top } else { 1.0 };
    let mut chart = ChartBuilder::on(root)
        .caption(title, (SANS, 18))
        .margin(12)
        .x_label_area_size(if n > 8 { 70 } else { 40 })
        .y_label_area_size(72)
        .build_cartesian_2d((0..n - 1).into_segmented(), 0f64..top)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => {
                labels.get(*i).cloned().unwrap_or_default()
            }
            SegmentValue::Last => String::new(),
        })
        .y_desc(y_desc)
        .y_label_formatter(&|v| short_number(*v))
        .label_style((SANS, 12))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    chart.draw_series(
        Histogram::vertical(&chart)
            .style(PALETTE[0].filled())
            .margin(6)
            .data(
                values[..n]
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(i, v)| (i, *v)),
            ),
    )?;
    Ok(())
}

/// Colour of a metric's bar by its unit.
pub fn unit_color(unit: Unit) -> RGBColor {
    match unit {
        Unit::Share => PALETTE[0],
        Unit::Length => PALETTE[1],
        Unit::Ratio => PALETTE[3],
    }
}

/// Each metric's bar length as a fraction of the axis: shares on a fixed
/// 0–100 % scale, lengths and ratios relative to the largest of their unit.
pub fn metric_fractions(metrics: &Metrics) -> Vec<f64> {
    let max_of = |unit: Unit| {
        metrics
            .entries
            .iter()
            .filter(|m| m.unit == unit && m.value.is_finite())
            .map(|m| m.value.abs())
            .fold(0.0f64, f64::max)
    };
    metrics
        .entries
        .iter()
        .map(|m| {
            let full = match m.unit {
                Unit::Share => 1.0,
                unit => max_of(unit),
            };
            if m.value.is_finite() && full > 0.0 {
                (m.value.abs() / full).clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// Height of the horizontal metrics chart of `n` entries.
pub fn metrics_height(n: usize) -> u32 {
    90 + 30 * n.max(1) as u32
}

/// A horizontal bar per metric, its value printed beside it (see
/// [`metric_fractions`] for the scale).
pub fn metrics_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    metrics: &Metrics,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let n = metrics.entries.len();
    if n == 0 {
        return Ok(());
    }
    let frac = metric_fractions(metrics);
    let label_w = metrics
        .entries
        .iter()
        .map(|m| m.name.chars().count())
        .max()
        .unwrap_or(4);
    let mut chart = ChartBuilder::on(root)
        .caption(&metrics.title, (SANS, 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size((label_w as u32 * 8 + 16).clamp(60, 360))
        .build_cartesian_2d(0f64..1.3, (0..n - 1).into_segmented())?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(n)
        .y_label_formatter(&|v| match v {
            SegmentValue::CenterOf(i) | SegmentValue::Exact(i) if *i < n => {
                metrics.entries[n - 1 - *i].name.clone()
            }
            _ => String::new(),
        })
        .x_labels(5)
        .x_label_formatter(&|v| {
            if *v <= 1.0 {
                format!("{:.0}%", v * 100.0)
            } else {
                String::new()
            }
        })
        .x_desc("shares: 0-100 %; lengths, ratios: relative to the largest")
        .label_style((SANS, 12))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    // plotters counts rows from the bottom; the table reads from the top.
    let row = |i: usize| n - 1 - i;
    let units: Vec<Unit> = metrics.entries.iter().map(|m| m.unit).collect();
    chart.draw_series(
        Histogram::horizontal(&chart)
            .style_func(|r: &SegmentValue<usize>, _| match r {
                SegmentValue::Exact(i) | SegmentValue::CenterOf(i) if *i < n => {
                    unit_color(units[n - 1 - *i]).filled()
                }
                _ => PALETTE[0].filled(),
            })
            .margin(5)
            .data((0..n).map(|i| (row(i), frac[i]))),
    )?;
    chart.draw_series(metrics.entries.iter().enumerate().map(|(i, m)| {
        Text::new(
            format_value(m.value, m.unit),
            (frac[i] + 0.02, SegmentValue::CenterOf(row(i))),
            TextStyle::from((SANS, 13).into_font()).pos(Pos::new(HPos::Left, VPos::Center)),
        )
    }))?;
    Ok(())
}

/// A log axis's tick label: only 1, 2 and 5 times a power of ten are
/// labelled (the axis ticks every integer multiple, and labels at 9e-4 and
/// 1e-3 would overlap); the other ticks stay unlabelled.
pub fn log_tick_label(v: f64) -> String {
    if !(v.is_finite() && v > 0.0) {
        return String::new();
    }
    let mantissa = v / 10f64.powf(v.log10().floor());
    if [1.0, 2.0, 5.0, 10.0]
        .iter()
        .any(|m| (mantissa - m).abs() < 1e-6 * m)
    {
        short_number(v)
    } else {
        String::new()
    }
}

/// A tick label that stays short over many magnitudes.
pub fn short_number(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.1e}").replace(".0e", "e")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.2}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    } else {
        format!("{v:.4}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_axis_labels_one_two_and_five_per_decade() {
        assert_eq!(log_tick_label(1e-3), "0.001");
        assert_eq!(log_tick_label(2e-4), "2e-4");
        assert_eq!(log_tick_label(5e-4), "5e-4");
        assert_eq!(log_tick_label(9e-4), "");
        assert_eq!(log_tick_label(3e-4), "");
        assert_eq!(log_tick_label(0.0), "");
        assert_eq!(log_tick_label(100.0), "100");
    }

    #[test]
    fn running_mean_is_centred_and_skips_non_finite_values() {
        // 10 points: a window of 2 on each side.
        let v: Vec<f64> = (0..10).map(f64::from).collect();
        let m = super::running_mean(&v);
        assert_eq!(m[5], 5.0); // 3..=7
        assert_eq!(m[0], 1.0); // 0..=2
        assert_eq!(m[9], 8.0); // 7..=9
        let m = super::running_mean(&[1.0, f64::NAN, 3.0, f64::INFINITY, 5.0]);
        assert_eq!(m[2], 3.0); // (1 + 3 + 5) / 3
        assert!(
            super::running_mean(&[f64::NAN; 3])
                .iter()
                .all(|x| x.is_nan())
        );
    }

    fn colored(img: &RgbImage, c: RGBColor) -> usize {
        img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count()
    }

    fn dark(img: &RgbImage) -> usize {
        img.pixels().filter(|p| p.0.iter().all(|&v| v < 80)).count()
    }

    #[test]
    fn the_embedded_font_sets_text_on_a_bitmap() {
        let img = bitmap((200, 40), |root| {
            root.fill(&WHITE)?;
            root.draw(&Text::new("abs rel 0.024", (4, 8), (SANS, 18).into_font()))?;
            Ok(())
        });
        assert!(dark(&img) > 60, "text drew {} dark pixels", dark(&img));
    }

    #[test]
    fn a_line_chart_draws_its_series_and_axes_on_both_backends() {
        let series = [Series {
            name: "loss".into(),
            points: (1..100).map(|i| (i as f64, 1.0 / i as f64)).collect(),
            faint: false,
            color: PALETTE[0],
        }];
        let img = bitmap((640, 360), |r| {
            line_chart(r, "t", ("step", "loss"), &series, true)
        });
        assert!(
            colored(&img, PALETTE[0]) > 300,
            "{}",
            colored(&img, PALETTE[0])
        );
        assert!(dark(&img) > 500, "axes and labels");
        let svg = svg((640, 360), |r| {
            line_chart(r, "t", ("step", "loss"), &series, true)
        })
        .unwrap();
        assert!(
            svg.contains("<polyline") && svg.contains("\nstep\n"),
            "{svg}"
        );
        // Nothing to plot: a message, not an error.
        let empty = bitmap((640, 360), |r| {
            line_chart(r, "t", ("step", "loss"), &[], true)
        });
        assert!(dark(&empty) > 0 || empty.pixels().any(|p| p.0 != [255; 3]));
    }

    #[test]
    fn metric_bars_scale_by_unit() {
        let mut m = Metrics::new("test");
        m.push("half", 0.5, Unit::Share);
        m.push("full", 1.0, Unit::Share);
        m.push("big", 4.0, Unit::Length);
        m.push("small", 1.0, Unit::Length);
        m.push("none", f64::NAN, Unit::Ratio);
        assert_eq!(metric_fractions(&m), vec![0.5, 1.0, 1.0, 0.25, 0.0]);
        let img = bitmap((640, metrics_height(5)), |r| metrics_chart(r, &m));
        let share = colored(&img, unit_color(Unit::Share));
        let length = colored(&img, unit_color(Unit::Length));
        // Share bars 1.5 units long, length bars 1.25: areas in that ratio.
        let ratio = share as f64 / length as f64;
        assert!((ratio - 1.5 / 1.25).abs() < 0.1, "{share} {length}");
    }

    #[test]
    fn short_numbers() {
        assert_eq!(short_number(0.0003), "3e-4");
        assert_eq!(short_number(0.00025), "2.5e-4");
        assert_eq!(short_number(0.25), "0.25");
        assert_eq!(short_number(2.5), "2.5");
        assert_eq!(short_number(1500.0), "1500");
    }
}
