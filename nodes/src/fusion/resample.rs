//! Resampling shared by the fusion nodes: OpenCV's `resize` with
//! `INTER_LINEAR` (what the reference `multires.py` and `fusion.py` call on
//! depth maps and images) and torch's `grid_sample` with `align_corners=True`
//! and zero padding (what the reference consistency check samples with).

/// The two source taps and weights of one destination index, as OpenCV
/// computes them for `INTER_LINEAR`: pixel centres at +0.5 ("half pixel"),
/// source position `(d + 0.5) * scale - 0.5` in f32, clamped to the border
/// (a clamped tap takes the border pixel with weight 1).
#[derive(Clone, Copy, Debug)]
struct Tap {
    first: usize,
    second: usize,
    weight_first: f32,
    weight_second: f32,
}

fn taps(src_len: usize, dst_len: usize, scale: f64) -> Vec<Tap> {
    (0..dst_len)
        .map(|d| {
            let pos = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut first = pos.floor() as isize;
            let mut frac = pos - first as f32;
            if first < 0 {
                first = 0;
                frac = 0.0;
            }
            let last = src_len as isize - 1;
            if first >= last {
                first = last;
                frac = 0.0;
            }
            let first = first as usize;
            Tap {
                first,
                second: (first + 1).min(src_len - 1),
                weight_first: 1.0 - frac,
                weight_second: frac,
            }
        })
        .collect()
}

/// `cv2.resize(src, (dst_width, dst_height))` with `INTER_LINEAR` on a
/// single-channel f32 image stored row-major: horizontal pass, then vertical
/// pass, both in f32 like OpenCV's float path. The sampling scale is
/// `src/dst` per axis (OpenCV's rule when a destination size is given).
pub fn resize_linear(
    src: &[f32],
    src_width: usize,
    src_height: usize,
    dst_width: usize,
    dst_height: usize,
) -> Vec<f32> {
    resize_linear_channels(
        src,
        src_width,
        src_height,
        1,
        dst_width,
        dst_height,
        src_width as f64 / dst_width as f64,
        src_height as f64 / dst_height as f64,
    )
}

/// [`resize_linear`] on interleaved `channels`-channel data with explicit
/// sampling scales (OpenCV uses `1/fx`, `1/fy` when called with `fx`, `fy`).
#[allow(clippy::too_many_arguments)]
pub fn resize_linear_channels(
    src: &[f32],
    src_width: usize,
    src_height: usize,
    channels: usize,
    dst_width: usize,
    dst_height: usize,
    scale_x: f64,
    scale_y: f64,
) -> Vec<f32> {
    debug_assert_eq!(src.len(), src_width * src_height * channels);
    if (src_width, src_height) == (dst_width, dst_height) {
        // OpenCV copies when the sizes are equal.
        return src.to_vec();
    }
    let xs = taps(src_width, dst_width, scale_x);
    let ys = taps(src_height, dst_height, scale_y);
    let row_len = dst_width * channels;
    // Horizontal pass over every source row, then the vertical pass.
    let mut rows = Vec::with_capacity(row_len * src_height);
    for s in src.chunks_exact(src_width * channels) {
        for t in &xs {
            for c in 0..channels {
                rows.push(
                    s[t.first * channels + c] * t.weight_first
                        + s[t.second * channels + c] * t.weight_second,
                );
            }
        }
    }
    let mut dst = Vec::with_capacity(row_len * dst_height);
    for t in &ys {
        let ra = &rows[t.first * row_len..(t.first + 1) * row_len];
        let rb = &rows[t.second * row_len..(t.second + 1) * row_len];
        for (a, b) in ra.iter().zip(rb) {
            dst.push(a * t.weight_first + b * t.weight_second);
        }
    }
    dst
}

/// `x.floor()` for finite `x` without a libm call (baseline x86-64 has no
/// rounding instruction): truncate, step down for negative fractions.
/// Beyond ±2^63 the saturated value is returned, which every caller treats
/// as outside the map, as it would the exact floor.
#[inline]
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// Bilinear sample of a row-major `width`x`height` map at pixel position
/// (`x`, `y`), pixel centres at integers, corners outside the map counting
/// as 0 — torch `grid_sample(align_corners=True, padding_mode="zeros")` on
/// pixel coordinates, as the reference's `bilinear_sampler` uses it.
#[inline]
pub fn sample_bilinear_zero(map: &[f32], width: usize, height: usize, x: f64, y: f64) -> f64 {
    if !(x.is_finite() && y.is_finite()) {
        return 0.0;
    }
    let (x0, y0) = (floor(x), floor(y));
    let (fx, fy) = (x - x0, y - y0);
    let (w, h) = (width as f64, height as f64);
    if x0 < -1.0 || y0 < -1.0 || x0 >= w || y0 >= h {
        return 0.0;
    }
    let (xi, yi) = (x0 as isize, y0 as isize);
    let at = |cx: isize, cy: isize| -> f64 {
        if cx < 0 || cy < 0 || cx >= width as isize || cy >= height as isize {
            0.0
        } else {
            map[cy as usize * width + cx as usize] as f64
        }
    };
    (1.0 - fy) * ((1.0 - fx) * at(xi, yi) + fx * at(xi + 1, yi))
        + fy * ((1.0 - fx) * at(xi, yi + 1) + fx * at(xi + 1, yi + 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_floor_equals_floor() {
        for x in [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            -1.0000001,
            2.9999999,
            -3.5,
            1e15 + 0.5,
            -1e15 - 0.5,
            4503599627370497.0,
            -4503599627370497.0,
            1e300,
            -1e300,
        ] {
            let (a, b) = (floor(x), x.floor());
            assert!(
                a == b || (x.abs() > 9.2e18 && (a.abs() >= 9.2e18)),
                "{x}: {a} vs {b}"
            );
        }
        let mut v = 0.123f64;
        for _ in 0..10000 {
            v = (v * 7919.0 + 0.3).fract() * 4000.0 - 2000.0;
            assert_eq!(floor(v), v.floor(), "{v}");
        }
    }

    #[test]
    fn upscale_by_two_uses_quarter_weights_and_clamps() {
        // 1-D along x: [0, 4] -> 4 samples at -0.25, 0.25, 0.75, 1.25.
        let out = resize_linear(&[0.0, 4.0], 2, 1, 4, 1);
        assert_eq!(out, vec![0.0, 1.0, 3.0, 4.0]);
        // Same size: a copy.
        assert_eq!(resize_linear(&[1.0, 2.0], 2, 1, 2, 1), vec![1.0, 2.0]);
        // Separable: a 2x2 map to 4x4, corners stay.
        let out = resize_linear(&[0.0, 4.0, 8.0, 12.0], 2, 2, 4, 4);
        assert_eq!(out[0], 0.0);
        assert_eq!(out[15], 12.0);
        assert_eq!(
            out[5],
            0.75 * (0.75 * 0.0 + 0.25 * 4.0) + 0.25 * (0.75 * 8.0 + 0.25 * 12.0)
        );
    }

    #[test]
    fn downscale_by_two_averages_pairs() {
        let out = resize_linear(&[0.0, 2.0, 4.0, 6.0], 4, 1, 2, 1);
        assert_eq!(out, vec![1.0, 5.0]);
        let rgb =
            resize_linear_channels(&[0.0, 10.0, 20.0, 2.0, 12.0, 22.0], 2, 1, 3, 1, 1, 2.0, 1.0);
        assert_eq!(rgb, vec![1.0, 11.0, 21.0]);
    }

    #[test]
    fn zero_padded_bilinear_sample() {
        let map = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(sample_bilinear_zero(&map, 2, 2, 0.0, 0.0), 1.0);
        assert_eq!(sample_bilinear_zero(&map, 2, 2, 0.5, 0.5), 2.5);
        assert_eq!(sample_bilinear_zero(&map, 2, 2, 1.0, 1.0), 4.0);
        // Half outside on the right: the missing corners count as 0.
        assert_eq!(sample_bilinear_zero(&map, 2, 2, 1.5, 0.0), 1.0);
        assert_eq!(sample_bilinear_zero(&map, 2, 2, -1.0, 0.0), 0.0);
        assert_eq!(sample_bilinear_zero(&map, 2, 2, 5.0, 0.0), 0.0);
        assert_eq!(sample_bilinear_zero(&map, 2, 2, f64::NAN, 0.0), 0.0);
    }
}
