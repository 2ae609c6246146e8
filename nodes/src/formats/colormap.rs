//! Colour maps for previews: Turbo (Mikhailov 2019, polynomial fit by
//! Ruofei Du) for depth and error maps, and PNG encoding of the result.

use std::io::{self, Write};

use image::codecs::png::PngEncoder;
use image::{ExtendedColorType, ImageEncoder, RgbImage};

use crate::scene::DepthMap;

/// Turbo at `t` in [0, 1] (clamped), as 8-bit RGB.
pub fn turbo(t: f32) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0) as f64;
    let (x2, x3) = (x * x, x * x * x);
    let (x4, x5) = (x2 * x2, x2 * x3);
    let poly = |c: [f64; 6]| c[0] + c[1] * x + c[2] * x2 + c[3] * x3 + c[4] * x4 + c[5] * x5;
    let r = poly([
        0.13572138,
        4.61539260,
        -42.66032258,
        132.13108234,
        -152.94239396,
        59.28637943,
    ]);
    let g = poly([
        0.09140261,
        2.19418839,
        4.84296658,
        -14.18503333,
        4.27729857,
        2.82956604,
    ]);
    let b = poly([
        0.10667330,
        12.64194608,
        -60.58204836,
        110.36276771,
        -89.90310912,
        27.34824973,
    ]);
    let q = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [q(r), q(g), q(b)]
}

/// The share of valid depths left out at each end of a preview's colour
/// range: a few far-off pixels (sky edges, a wild prediction) then clamp to
/// the ends instead of squeezing every other depth into one colour.
pub const PREVIEW_TAIL: f64 = 0.01;

/// The colour range of a depth preview: the [`PREVIEW_TAIL`] and
/// 1 - [`PREVIEW_TAIL`] quantiles (nearest rank) of the valid (finite,
/// > 0) depths; the min and max of a map with few of them.
pub fn preview_range(depth: &DepthMap) -> Option<(f32, f32)> {
    let mut v: Vec<f32> = depth.valid_values().collect();
    if v.is_empty() {
        return None;
    }
    let last = v.len() - 1;
    let (i, j) = (
        (PREVIEW_TAIL * last as f64).round() as usize,
        ((1.0 - PREVIEW_TAIL) * last as f64).round() as usize,
    );
    let lo = *v.select_nth_unstable_by(i, f32::total_cmp).1;
    let hi = *v.select_nth_unstable_by(j, f32::total_cmp).1;
    Some((lo, hi))
}

/// The preview image: valid (finite, > 0) depths mapped linearly from the
/// map's [`preview_range`] onto turbo (clamped at its ends), everything
/// else black.
pub fn colorize_depth(depth: &DepthMap) -> RgbImage {
    let mut img = RgbImage::new(depth.width, depth.height);
    let Some((lo, hi)) = preview_range(depth) else {
        return img;
    };
    let span = hi - lo;
    for (px, &d) in img.pixels_mut().zip(&depth.data) {
        if !(d.is_finite() && d > 0.0) {
            continue;
        }
        let t = if span > 0.0 {
            ((d - lo) / span).clamp(0.0, 1.0)
        } else {
            0.5
        };
        // Turbo's ends are near-black; keep valid pixels off them so they
        // never read as "no depth".
        px.0 = turbo(0.04 + 0.92 * t);
    }
    img
}

/// Encode `img` as PNG; needs only `Write` (no `Seek`).
pub fn write_png(w: &mut dyn Write, img: &RgbImage) -> io::Result<()> {
    PngEncoder::new(w)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            ExtendedColorType::Rgb8,
        )
        .map_err(io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_endpoints_and_middle() {
        let lo = turbo(0.0);
        let hi = turbo(1.0);
        let mid = turbo(0.5);
        // Dark at both ends, bright green-yellow in the middle.
        assert!(lo.iter().all(|&c| c < 60), "{lo:?}");
        assert!(hi[0] > 100 && hi[1] < 40 && hi[2] < 40, "{hi:?}");
        assert!(mid[1] > 200, "{mid:?}");
        // Blue end is bluer than red, red end redder than blue.
        assert!(turbo(0.1)[2] > turbo(0.1)[0]);
        assert!(turbo(0.9)[0] > turbo(0.9)[2]);
        assert_eq!(turbo(-3.0), lo);
        assert_eq!(turbo(2.0), hi);
    }

    #[test]
    fn invalid_pixels_are_black_and_range_is_valid_only() {
        let mut d = DepthMap::new(4, 1);
        d.data = vec![0.0, 2.0, f32::INFINITY, 4.0];
        let img = colorize_depth(&d);
        assert_eq!(img.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(2, 0).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0, turbo(0.04));
        assert_eq!(img.get_pixel(3, 0).0, turbo(0.96));
        assert_ne!(img.get_pixel(1, 0).0, [0, 0, 0]);
        assert!(
            colorize_depth(&DepthMap::new(3, 2))
                .pixels()
                .all(|p| p.0 == [0, 0, 0])
        );
    }

    #[test]
    fn a_few_outliers_clamp_to_the_ends_instead_of_flattening_the_map() {
        let mut d = DepthMap::new(1000, 1);
        for (i, v) in d.data.iter_mut().enumerate() {
            *v = 1.0 + i as f32 / 999.0;
        }
        d.data[500] = 1e6;
        d.data[10] = 1e-6;
        let (lo, hi) = preview_range(&d).unwrap();
        assert!(lo > 1.0 && lo < 1.02 && hi > 1.98 && hi < 2.0, "{lo} {hi}");
        let img = colorize_depth(&d);
        // The outliers take the end colours; the ramp still spans the map.
        assert_eq!(img.get_pixel(500, 0).0, turbo(0.96));
        assert_eq!(img.get_pixel(10, 0).0, turbo(0.04));
        assert_eq!(
            img.get_pixel(499, 0).0,
            turbo(0.04 + 0.92 * ((d.data[499] - lo) / (hi - lo)))
        );
        assert_ne!(img.get_pixel(250, 0).0, img.get_pixel(750, 0).0);
        assert_eq!(preview_range(&DepthMap::new(2, 2)), None);
    }

    #[test]
    fn png_round_trip() {
        let mut d = DepthMap::new(7, 5);
        for (i, v) in d.data.iter_mut().enumerate() {
            *v = i as f32;
        }
        let img = colorize_depth(&d);
        let mut buf = Vec::new();
        write_png(&mut buf, &img).unwrap();
        let back = image::load_from_memory_with_format(&buf, image::ImageFormat::Png)
            .unwrap()
            .to_rgb8();
        assert_eq!(back, img);
    }
}
