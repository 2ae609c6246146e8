//! The loss curve of a training run as a PNG (`loss.png` beside
//! `loss.csv`): loss per step on a log axis, faint, under its running
//! mean, and the validation loss on held-out samples (`validation.csv`).

use image::RgbImage;
use mvsflow_core::train::{LossRow, ValidationRow};

use crate::formats::plot::{self, PALETTE, Series};

const SIZE: (u32, u32) = (640, 360);

/// The curve of `log` and `validation` (every finite, positive loss)
/// titled `title`.
pub fn render(log: &[LossRow], validation: &[ValidationRow], title: &str) -> RgbImage {
    let points: Vec<(f64, f64)> = log
        .iter()
        .filter(|r| r.loss.is_finite() && r.loss > 0.0)
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let held_out: Vec<(f64, f64)> = validation
        .iter()
        .filter(|r| r.loss.is_finite() && r.loss > 0.0)
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let mut series = vec![
        Series {
            name: "loss per step".into(),
            points: points.clone(),
            faint: true,
            color: PALETTE[0],
        },
        Series {
            name: "running mean".into(),
            points: {
                let ys: Vec<f64> = points.iter().map(|p| p.1).collect();
                points
                    .iter()
                    .zip(plot::running_mean(&ys))
                    .map(|(p, m)| (p.0, m))
                    .collect()
            },
            faint: false,
            color: PALETTE[0],
        },
    ];
    if !held_out.is_empty() {
        series.push(Series {
            name: "validation (held-out samples)".into(),
            points: held_out,
            faint: false,
            color: PALETTE[1],
        });
    }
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
        let validation: Vec<ValidationRow> = (1..5)
            .map(|i| ValidationRow {
                step: i * 20,
                loss: 1.5 / (1.0 + (i * 20) as f64),
                samples: 4,
                seconds: i as f64,
            })
            .collect();
        let count = |img: &RgbImage, c: plotters::style::RGBColor| {
            img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count()
        };
        let img = render(&log, &[], "t");
        assert!(count(&img, PALETTE[0]) > 100, "{}", count(&img, PALETTE[0]));
        let without = count(&img, PALETTE[1]);
        let img = render(&log, &validation, "t");
        assert!(
            count(&img, PALETTE[1]) > without + 50,
            "the validation line is drawn"
        );
        let empty = render(&[], &[], "t");
        assert_eq!(empty.dimensions(), SIZE);
    }
}
