//! Procedural textures of the synthetic scenes: value noise, fractal
//! Brownian motion and the texture kinds surfaces draw from.

use std::f64::consts::PI;

use nalgebra::Vector3;

use mvsflow_core::rng::{GOLDEN_GAMMA as GOLDEN, SplitMix64, mix64, unit_f64 as unit_from_hash};

/// Value noise on the integer lattice, smooth-step interpolated, in [0, 1].
pub(crate) fn value_noise(p: Vector3<f64>, seed: u64) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let fade = |t: f64| t * t * (3.0 - 2.0 * t);
    let (ux, uy, uz) = (fade(p.x - fx), fade(p.y - fy), fade(p.z - fz));
    let lattice = |dx: i64, dy: i64, dz: i64| {
        let h = seed
            ^ ((ix + dx) as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7)
            ^ ((iy + dy) as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
            ^ ((iz + dz) as u64).wrapping_mul(0xA076_1D64_78BD_642F);
        unit_from_hash(mix64(h))
    };
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(lattice(0, 0, 0), lattice(1, 0, 0), ux);
    let x10 = lerp(lattice(0, 1, 0), lattice(1, 1, 0), ux);
    let x01 = lerp(lattice(0, 0, 1), lattice(1, 0, 1), ux);
    let x11 = lerp(lattice(0, 1, 1), lattice(1, 1, 1), ux);
    lerp(lerp(x00, x10, uy), lerp(x01, x11, uy), uz)
}

/// Multi-scale value noise, contrast-stretched to [0, 1]. Octaves whose
/// wavelength is under ~2 pixels (`footprint` = world size of one pixel)
/// fade out: unresolvable detail would alias differently in each view and
/// break the photo-consistency stereo relies on.
pub(crate) fn fbm(p: Vector3<f64>, base_freq: f64, seed: u64, footprint: f64) -> f64 {
    octaves(p, base_freq, seed, footprint, false)
}

/// [`fbm`] normalised by every octave's amplitude, resolved or not: a faded
/// octave contributes its mean, so the coarse contrast does not change
/// with the footprint and a surface point has one albedo from near and
/// far (the photoreal world's; the toy world keeps [`fbm`], which its
/// fixtures and the demo model were made with).
pub(crate) fn fbm_lowpass(p: Vector3<f64>, base_freq: f64, seed: u64, footprint: f64) -> f64 {
    octaves(p, base_freq, seed, footprint, true)
}

const OCTAVES: u32 = 7;
const GAIN: f64 = 0.55;

fn octaves(p: Vector3<f64>, base_freq: f64, seed: u64, footprint: f64, fixed_norm: bool) -> f64 {
    let (mut sum, mut norm, mut freq, mut amp) = (0.0, 0.0, base_freq, 1.0);
    for o in 0..OCTAVES {
        let pixels_per_wave = 1.0 / (freq * footprint.max(1e-12));
        let w = ((pixels_per_wave - 2.0) / 2.0).clamp(0.0, 1.0);
        norm += amp;
        if w <= 0.0 {
            break;
        }
        sum += amp
            * w
            * (value_noise(p * freq, seed.wrapping_add((o as u64).wrapping_mul(GOLDEN))) - 0.5);
        freq *= 2.03;
        amp *= GAIN;
    }
    if fixed_norm {
        norm = (0..OCTAVES).map(|o| GAIN.powi(o as i32)).sum();
    }
    (0.5 + 2.2 * sum / norm).clamp(0.0, 1.0)
}

#[derive(Clone, Debug)]
pub(crate) struct Texture {
    colors: [Vector3<f64>; 3],
    /// Random shift of the texture coordinates, so cell boundaries of the
    /// checker never fall exactly on a face (z = 0 would flicker).
    offset: Vector3<f64>,
    noise_seed: u64,
    noise_freq: f64,
    checker_size: f64,
    stripe_dir: Vector3<f64>,
    stripe_freq: f64,
}

impl Texture {
    pub(crate) fn random(rng: &mut SplitMix64) -> Self {
        let color = |rng: &mut SplitMix64| {
            // Saturated but not extreme colours: hue around the wheel.
            let h = rng.unit() * 2.0 * PI;
            let v = rng.range(0.35, 0.95);
            Vector3::new(
                v * (0.55 + 0.45 * h.cos()),
                v * (0.55 + 0.45 * (h - 2.0 * PI / 3.0).cos()),
                v * (0.55 + 0.45 * (h + 2.0 * PI / 3.0).cos()),
            )
        };
        let colors = [color(rng), color(rng), color(rng)];
        let offset = Vector3::new(
            rng.range(0.0, 17.0),
            rng.range(0.0, 17.0),
            rng.range(0.0, 17.0),
        );
        let noise_seed = rng.next_u64();
        let noise_freq = rng.range(1.5, 3.0);
        let checker_size = rng.range(0.2, 0.45);
        let theta = rng.range(0.0, PI);
        let phi = rng.range(0.0, 2.0 * PI);
        let stripe_dir = Vector3::new(
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        );
        let stripe_freq = rng.range(4.0, 9.0);
        Texture {
            colors,
            offset,
            noise_seed,
            noise_freq,
            checker_size,
            stripe_dir,
            stripe_freq,
        }
    }

    /// Albedo at a world point, in [0, 1] per channel.
    pub(crate) fn albedo(&self, point_in_world: &Vector3<f64>, footprint: f64) -> Vector3<f64> {
        let p = point_in_world + self.offset;
        let n1 = fbm(p, self.noise_freq, self.noise_seed, footprint);
        let n2 = fbm(
            p,
            self.noise_freq * 1.7,
            self.noise_seed ^ 0x5555,
            footprint,
        );
        let mut c = self.colors[0].lerp(&self.colors[1], n1);
        let blotch = ((n2 - 0.45) / 0.2).clamp(0.0, 1.0);
        c = c.lerp(&self.colors[2], blotch);
        let s = self.checker_size;
        let cell = (p.x / s).floor() as i64 + (p.y / s).floor() as i64 + (p.z / s).floor() as i64;
        if cell.rem_euclid(2) == 1 {
            c *= 0.72;
        }
        // Stripes only where they are resolved (same reasoning as `fbm`).
        let stripe_px = 1.0 / (self.stripe_freq * footprint.max(1e-12));
        let stripe_w = ((stripe_px - 3.0) / 3.0).clamp(0.0, 1.0);
        let stripe = (2.0 * PI * self.stripe_freq * p.dot(&self.stripe_dir)).sin();
        c * (1.0 + 0.18 * stripe_w * stripe)
    }
}
