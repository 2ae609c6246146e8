//! The camera between scene radiance and the 8-bit image: exposure and
//! white balance that change from view to view, lens vignetting, a little
//! blur (focus, shake), a soft highlight shoulder, sRGB gamma, signal-
//! dependent sensor noise, quantisation and JPEG compression.

use std::io::Cursor;

use image::codecs::jpeg::JpegEncoder;
use image::{ImageFormat, RgbImage};

use mvsflow_core::rng::{SplitMix64, mix64};

use crate::synthetic::gaussian3;

/// One view's photometric settings, drawn per (scene, view).
#[derive(Clone, Debug, PartialEq)]
pub struct Sensor {
    /// Linear gain per channel: exposure times white balance.
    pub gain: [f32; 3],
    /// Vignetting strength v: gain `1 - v + v cos⁴θ`, θ the angle of the
    /// pixel's ray to the optical axis (natural vignetting, as strong in a
    /// crop as in the full frame).
    pub vignette: f32,
    /// Gaussian blur, pixels (0 = sharp).
    pub blur: f32,
    /// Noise variance `shot * x + read` on linear values in [0, 1].
    pub shot: f32,
    pub read: f32,
    /// JPEG quality, `None` = uncompressed.
    pub jpeg: Option<u8>,
    pub seed: u64,
}

impl Sensor {
    /// The sensor of `view`: `scene_gain` is the scene's exposure (the
    /// same camera settings for all views), jittered per view as auto-
    /// exposure and auto-white-balance do; `photometric = false` gives an
    /// ideal camera (exposure only), for tests and ablations.
    pub fn draw(scene_seed: u64, view: usize, scene_gain: f32, photometric: bool) -> Self {
        // Lens and sensor are the scene's; the rest is per view.
        let mut lens = SplitMix64::new(mix64(scene_seed ^ 0x6C65_6E73));
        let vignette = lens.range(0.0, 0.35) as f32;
        let shot = 10f64.powf(lens.range(-4.0, -2.6)) as f32;
        let read = 10f64.powf(lens.range(-6.0, -4.3)) as f32;
        let jpeg_scene = lens.unit() < 0.7;
        let mut rng = SplitMix64::new(mix64(scene_seed ^ mix64(view as u64 + 0x7669_6577)));
        let seed = rng.next_u64();
        if !photometric {
            return Sensor {
                gain: [scene_gain; 3],
                vignette: 0.0,
                blur: 0.0,
                shot: 0.0,
                read: 0.0,
                jpeg: None,
                seed,
            };
        }
        let ev = 2f64.powf(rng.range(-0.3, 0.3)) as f32;
        let wb = [
            rng.range(0.94, 1.06) as f32,
            1.0,
            rng.range(0.94, 1.06) as f32,
        ];
        let blur = if rng.unit() < 0.4 {
            rng.range(0.2, 0.7) as f32
        } else {
            0.0
        };
        let jpeg = jpeg_scene.then(|| rng.range(70.0, 96.0) as u8);
        Sensor {
            gain: wb.map(|w| w * ev * scene_gain),
            vignette,
            blur,
            shot,
            read,
            jpeg,
            seed,
        }
    }

    /// Develop a linear radiance image (`rgb`, w*h*3) into the 8-bit image;
    /// `optics` = (cx, cy, f): the principal point and focal length in this
    /// image's pixels (of a crop: where the full frame's axis falls).
    pub fn develop(
        &self,
        rgb: &mut [f32],
        width: usize,
        height: usize,
        optics: (f32, f32, f32),
    ) -> RgbImage {
        let (cx, cy, f) = optics;
        let f2 = (f * f).max(1e-6);
        for (i, px) in rgb.chunks_exact_mut(3).enumerate() {
            let (x, y) = ((i % width) as f32 - cx, (i / width) as f32 - cy);
            // cos²θ = f² / (f² + r²).
            let cos2 = f2 / (f2 + x * x + y * y);
            let v = 1.0 - self.vignette + self.vignette * cos2 * cos2;
            for c in 0..3 {
                px[c] *= self.gain[c] * v;
            }
        }
        if self.blur > 0.0 {
            gaussian_blur(rgb, width, height, self.blur);
        }
        let mut out = vec![0u8; rgb.len()];
        for (i, (px, o)) in rgb.chunks_exact(3).zip(out.chunks_exact_mut(3)).enumerate() {
            let noise = if self.shot > 0.0 || self.read > 0.0 {
                gaussian3(self.seed ^ mix64(i as u64), 1.0)
            } else {
                (0.0, 0.0, 0.0)
            };
            for (c, n) in [noise.0, noise.1, noise.2].into_iter().enumerate() {
                let x = shoulder(px[c].max(0.0));
                let x = x + n as f32 * (self.shot * x + self.read).sqrt();
                o[c] = (srgb(x.clamp(0.0, 1.0)) * 255.0).round() as u8;
            }
        }
        let image = RgbImage::from_raw(width as u32, height as u32, out)
            .expect("buffer is width * height * 3 by construction");
        match self.jpeg {
            Some(q) => jpeg_roundtrip(&image, q).unwrap_or(image),
            None => image,
        }
    }
}

/// Highlights roll off above 0.8 instead of clipping hard.
fn shoulder(x: f32) -> f32 {
    if x < 0.8 {
        x
    } else {
        0.8 + 0.2 * ((x - 0.8) / 0.2).tanh()
    }
}

fn srgb(x: f32) -> f32 {
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

/// Separable Gaussian blur of an interleaved RGB image, edges clamped.
fn gaussian_blur(rgb: &mut [f32], width: usize, height: usize, sigma: f32) {
    let radius = (2.5 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-radius..=radius)
        .map(|k| (-(k * k) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / norm).collect();
    let mut tmp = vec![0f32; rgb.len()];
    let pass = |src: &[f32], dst: &mut [f32], horizontal: bool| {
        for y in 0..height {
            for x in 0..width {
                let mut acc = [0f32; 3];
                for (k, w) in kernel.iter().enumerate() {
                    let o = k as isize - radius;
                    let (sx, sy) = if horizontal {
                        ((x as isize + o).clamp(0, width as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + o).clamp(0, height as isize - 1) as usize)
                    };
                    let s = (sy * width + sx) * 3;
                    for c in 0..3 {
                        acc[c] += w * src[s + c];
                    }
                }
                dst[(y * width + x) * 3..][..3].copy_from_slice(&acc);
            }
        }
    };
    pass(rgb, &mut tmp, true);
    pass(&tmp, rgb, false);
}

/// Encode as JPEG at `quality` and decode again: the blocks and ringing of
/// a compressed photo. `None` if the codec fails (the image stays as is).
fn jpeg_roundtrip(image: &RgbImage, quality: u8) -> Option<RgbImage> {
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut bytes, quality.clamp(1, 100))
        .encode_image(image)
        .ok()?;
    image::load(Cursor::new(bytes), ImageFormat::Jpeg)
        .ok()
        .map(|d| d.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ideal_sensor_is_gamma_only() {
        let s = Sensor::draw(1, 0, 1.0, false);
        let mut rgb = vec![0.0, 0.2158, 1.0, 0.5, 0.5, 0.5];
        let img = s.develop(&mut rgb, 2, 1, (0.5, 0.0, 100.0));
        assert_eq!(img.as_raw()[..3], [0, 128, 250]);
    }

    #[test]
    fn views_differ_photometrically_and_deterministically() {
        let a = Sensor::draw(7, 0, 1.0, true);
        assert_eq!(a, Sensor::draw(7, 0, 1.0, true));
        let b = Sensor::draw(7, 1, 1.0, true);
        assert_ne!(a.gain, b.gain);
        assert_eq!(a.vignette, b.vignette, "the lens is the scene's");
        let mut rgb = vec![0.3f32; 32 * 24 * 3];
        let img = a.develop(&mut rgb.clone(), 32, 24, (15.5, 11.5, 30.0));
        assert_eq!(img, a.develop(&mut rgb, 32, 24, (15.5, 11.5, 30.0)));
        let mean = img.as_raw().iter().map(|&v| v as f64).sum::<f64>() / (32.0 * 24.0 * 3.0);
        assert!(
            (100.0..190.0).contains(&mean),
            "mid-grey stays mid-grey: {mean}"
        );
    }

    #[test]
    fn blur_keeps_the_mean() {
        let mut rgb: Vec<f32> = (0..16 * 8 * 3)
            .map(|i| ((i * 7919) % 13) as f32 / 13.0)
            .collect();
        let before: f32 = rgb.iter().sum();
        gaussian_blur(&mut rgb, 16, 8, 0.6);
        let after: f32 = rgb.iter().sum();
        assert!((before - after).abs() / before < 0.02);
    }
}
