//! The loss curve of a training run as a PNG (`loss.png` beside
//! `loss.csv`): loss per step on a log axis, with its running mean.

use image::{Rgb, RgbImage};
use mvsflow_core::train::LossRow;

use crate::formats::figure::{BLACK, GREY, WHITE, draw_text, fill_rect, text_width};

const W: u32 = 640;
const H: u32 = 360;
const LEFT: u32 = 70;
const RIGHT: u32 = 20;
const TOP: u32 = 36;
const BOTTOM: u32 = 40;

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }
}

/// Format an axis value compactly (`1e-3`, `0.25`, `12`).
fn tick(v: f64) -> String {
    if !(0.01..1000.0).contains(&v) {
        format!("{v:.0e}")
    } else if v >= 10.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// The curve of `log` (every finite, positive loss) titled `title`.
pub fn render(log: &[LossRow], title: &str) -> RgbImage {
    let mut img = RgbImage::from_pixel(W, H, Rgb(WHITE));
    draw_text(
        &mut img,
        LEFT,
        10,
        &format!("{title}: training loss"),
        2,
        BLACK,
    );
    let (pw, ph) = ((W - LEFT - RIGHT) as f64, (H - TOP - BOTTOM) as f64);
    fill_rect(&mut img, LEFT, TOP, 1, H - TOP - BOTTOM, GREY);
    fill_rect(&mut img, LEFT, H - BOTTOM, W - LEFT - RIGHT, 1, GREY);
    let pts: Vec<(usize, f64)> = log
        .iter()
        .filter(|r| r.loss.is_finite() && r.loss > 0.0)
        .map(|r| (r.step, r.loss.log10()))
        .collect();
    if pts.is_empty() {
        draw_text(&mut img, LEFT + 10, TOP + 10, "no steps yet", 2, GREY);
        return img;
    }
    let (s0, s1) = (
        pts[0].0 as f64,
        pts[pts.len() - 1].0.max(pts[0].0 + 1) as f64,
    );
    let lo = pts
        .iter()
        .map(|p| p.1)
        .fold(f64::INFINITY, f64::min)
        .floor();
    let hi = pts
        .iter()
        .map(|p| p.1)
        .fold(f64::NEG_INFINITY, f64::max)
        .ceil()
        .max(lo + 1.0);
    let x = |s: f64| LEFT as f64 + (s - s0) / (s1 - s0) * pw;
    let y = |l: f64| TOP as f64 + (hi - l) / (hi - lo) * ph;
    // Decades on the loss axis.
    let mut d = lo;
    while d <= hi + 1e-9 {
        let yy = y(d).round() as u32;
        fill_rect(&mut img, LEFT - 4, yy.min(H - 1), 4, 1, GREY);
        let label = tick(10f64.powf(d));
        let tx = LEFT.saturating_sub(8 + text_width(&label, 1));
        draw_text(&mut img, tx, yy.saturating_sub(4), &label, 1, BLACK);
        d += 1.0;
    }
    for (s, anchor) in [(s0, 0u32), (s1, 1)] {
        let label = format!("{}", s as usize);
        let xx = x(s) as u32;
        let tx = if anchor == 0 {
            xx
        } else {
            xx.saturating_sub(text_width(&label, 1))
        };
        draw_text(&mut img, tx, H - BOTTOM + 6, &label, 1, BLACK);
    }
    let label = "step";
    draw_text(
        &mut img,
        (W - text_width(label, 1)) / 2,
        H - BOTTOM + 18,
        label,
        1,
        BLACK,
    );
    for w in pts.windows(2) {
        line(
            &mut img,
            (x(w[0].0 as f64), y(w[0].1)),
            (x(w[1].0 as f64), y(w[1].1)),
            [170, 200, 230],
        );
    }
    // Running mean over ~2% of the steps (at least 1).
    let k = (pts.len() / 50).max(1);
    let mean: Vec<(f64, f64)> = (0..pts.len())
        .map(|i| {
            let a = i.saturating_sub(k);
            let b = (i + k + 1).min(pts.len());
            let m = pts[a..b].iter().map(|p| p.1).sum::<f64>() / (b - a) as f64;
            (pts[i].0 as f64, m)
        })
        .collect();
    for w in mean.windows(2) {
        line(
            &mut img,
            (x(w[0].0), y(w[0].1)),
            (x(w[1].0), y(w[1].1)),
            [30, 80, 160],
        );
    }
    img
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
        let blue = img.pixels().filter(|p| p.0 == [30, 80, 160]).count();
        assert!(blue > 100, "{blue}");
        let empty = render(&[], "t");
        assert_eq!(empty.dimensions(), (W, H));
    }
}
