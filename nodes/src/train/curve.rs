//! The loss curve of a training run as a PNG (`loss.png` beside
//! `loss.csv`): loss per step on a log axis, faint, under its running mean.

use image::RgbImage;
use mvsflow_core::train::LossRow;

use crate::formats::plot::{self, PALETTE, Series};

const SIZE: (u32, u32) = (640, 360);

/// Running mean over ~2 % of the steps on each side (at least 1).
fn running_mean(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let k = (points.len() / 50).max(1);
    (0..points.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(k), (i + k + 1).min(points.len()));
            let m = points[a..b].iter().map(|p| p.1).sum::<f64>() / (b - a) as f64;
            (points[i].0, m)
        })
        .collect()
}

/// The curve of `log` (every finite, positive loss) titled `title`.
pub fn render(log: &[LossRow], title: &str) -> RgbImage {
    let points: Vec<(f64, f64)> = log
        .iter()
        .filter(|r| r.loss.is_finite() && r.loss > 0.0)
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let series = [
        Series {
            name: "loss per step".into(),
            points: points.clone(),
            faint: true,
            color: PALETTE[0],
        },
        Series {
            name: "running mean".into(),
            points: running_mean(&points),
            faint: false,
            color: PALETTE[0],
        },
    ];
    let title = format!("{title}: training loss");
    plot::bitmap(SIZE, |root| {
        plot::line_chart(root, &title, ("step", "loss"), &series, true)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curve_draws_the_loss() {
        let log: Vec<LossRow> = (0..100)
            .map(|i| LossRow {
                step: i,
                loss: 1.0 / (1.0 + i as f64),
                lr: 1e-4,
                grad_norm: 1.0,
                seconds: i as f64,
            })
            .collect();
        let img = render(&log, "t");
        let c = PALETTE[0];
        let line = img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
        assert!(line > 100, "{line}");
        let empty = render(&[], "t");
        assert_eq!(empty.dimensions(), SIZE);
    }
}
