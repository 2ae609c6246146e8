//! Materials of the world: solid (3D) procedural patterns with
//! natural-image statistics at several scales — fractal noise, stripes,
//! bricks, cells, checkers, dot grids, sparse speckle, near-uniform paint
//! and mixtures —
//! under a fine multiplicative grain down to the pixel, plus a Blinn–Phong specular lobe.
//!
//! Every pattern is band-limited by the pixel footprint (the world size of
//! one pixel at the hit): edges are blurred over a pixel and periods under
//! two pixels fade to their mean. Unresolvable detail would alias
//! differently in each view, which no camera does and no stereo method can
//! match. An oblique footprint is averaged over taps along its long axis
//! ([`Footprint`]), so grazing floors keep their detail across the view.

use std::f64::consts::PI;

use nalgebra::{Rotation3, Vector3};

use mvsflow_core::rng::{GOLDEN_GAMMA, SplitMix64, mix64, unit_f64};

use crate::synthetic::texture::{fbm_lowpass as fbm, value_noise};

type V = Vector3<f64>;

/// A surface's look.
#[derive(Clone, Debug)]
pub(crate) struct Material {
    pattern: Pattern,
    /// Texture coordinates: `frame * world + offset`.
    frame: Rotation3<f64>,
    offset: V,
    grain: Grain,
    /// Blinn–Phong specular strength (0 = matte) and exponent.
    pub specular: f32,
    pub shininess: f32,
}

#[derive(Clone, Debug)]
enum Pattern {
    Noise {
        colors: [V; 3],
        freq: f64,
        seed: u64,
    },
    Stripes {
        colors: [V; 2],
        freq: f64,
        warp: f64,
        seed: u64,
    },
    /// Bricks, tiles or (long and thin, rows at random offsets) planks.
    Bricks {
        brick: V,
        mortar: V,
        size: (f64, f64),
        joint: f64,
        planks: bool,
        seed: u64,
    },
    Cells {
        palette: [V; 3],
        size: f64,
        seed: u64,
    },
    Checker {
        colors: [V; 2],
        size: f64,
    },
    Dots {
        ground: V,
        dot: V,
        spacing: f64,
        radius: f64,
    },
    /// Sparse dots at random places and sizes on a near-uniform ground
    /// (terrazzo, concrete, gravel, carpet): spheres jittered one per cell
    /// of a lattice, kept inside their cell, present with `density`; a
    /// surface cuts them into disks of many sizes.
    Speckle {
        ground: V,
        dot: V,
        spacing: f64,
        radius: f64,
        density: f64,
        seed: u64,
    },
    Plain {
        color: V,
        seed: u64,
    },
    Mix {
        a: Box<Pattern>,
        b: Box<Pattern>,
        freq: f64,
        seed: u64,
    },
}

/// A colour as photographed surfaces have them: mostly desaturated, earthy
/// or grey, sometimes vivid; linear reflectance in [0.03, 0.9].
fn natural_color(rng: &mut SplitMix64) -> V {
    let h = rng.unit() * 2.0 * PI;
    let s = if rng.unit() < 0.2 {
        rng.range(0.4, 0.9)
    } else {
        rng.range(0.0, 0.4)
    };
    let v = rng.range(0.06, 0.85);
    let tint = V::new(
        0.5 + 0.5 * h.cos(),
        0.5 + 0.5 * (h - 2.0 * PI / 3.0).cos(),
        0.5 + 0.5 * (h + 2.0 * PI / 3.0).cos(),
    );
    (V::repeat(1.0 - s) + tint * s) * v + V::repeat(0.03)
}

/// A colour near `base` (same family, other lightness).
fn variant(rng: &mut SplitMix64, base: &V) -> V {
    let k = rng.range(0.45, 1.6);
    let jitter = V::new(
        rng.range(0.9, 1.1),
        rng.range(0.9, 1.1),
        rng.range(0.9, 1.1),
    );
    (base.component_mul(&jitter) * k).map(|c| c.clamp(0.02, 0.92))
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// How well a period of `period` world units is resolved at `footprint`:
/// 0 below two pixels, 1 from four.
fn resolved(period: f64, footprint: f64) -> f64 {
    ((period / footprint.max(1e-12) - 2.0) / 2.0).clamp(0.0, 1.0)
}

/// Coverage of a band `|x| < half` around 0 of a coordinate blurred over
/// one pixel (`footprint`), for lines of mortar, stripes, dots.
fn band(x: f64, half: f64, footprint: f64) -> f64 {
    let w = footprint.max(1e-12);
    1.0 - smoothstep(half - w, half + w, x.abs())
}

impl Pattern {
    /// `scale` = typical object size in world units: pattern periods are
    /// drawn relative to it, over about two orders of magnitude.
    fn random(rng: &mut SplitMix64, scale: f64, depth: u32) -> Self {
        let period = |rng: &mut SplitMix64| scale * 10f64.powf(rng.range(-2.0, -0.3));
        let base = natural_color(rng);
        let kind = rng.unit();
        if depth == 0 && kind < 0.15 {
            return Pattern::Mix {
                a: Box::new(Pattern::random(rng, scale, 1)),
                b: Box::new(Pattern::random(rng, scale, 1)),
                freq: 1.0 / period(rng).max(scale * 0.05),
                seed: rng.next_u64(),
            };
        }
        match (kind * 100.0) as u32 {
            0..=25 => Pattern::Noise {
                colors: [base, variant(rng, &base), natural_color(rng)],
                freq: 1.0 / period(rng),
                seed: rng.next_u64(),
            },
            26..=37 => Pattern::Stripes {
                colors: [base, variant(rng, &base)],
                freq: 1.0 / period(rng),
                warp: rng.range(0.0, 0.5),
                seed: rng.next_u64(),
            },
            38..=51 => {
                let w = period(rng).max(scale * 0.03);
                let mortar = natural_color(rng);
                // A third are floorboards: 4-12 times as long as wide, each
                // row shifted at random.
                let planks = rng.unit() < 0.33;
                let aspect = if planks {
                    1.0 / rng.range(4.0, 12.0)
                } else {
                    rng.range(0.3, 0.6)
                };
                Pattern::Bricks {
                    brick: base,
                    mortar: variant(rng, &mortar),
                    size: (w, w * aspect),
                    joint: w * aspect * rng.range(0.06, 0.16),
                    planks,
                    seed: rng.next_u64(),
                }
            }
            52..=65 => Pattern::Cells {
                palette: [base, variant(rng, &base), variant(rng, &base)],
                size: period(rng),
                seed: rng.next_u64(),
            },
            66..=73 => Pattern::Checker {
                colors: [base, variant(rng, &base)],
                size: period(rng),
            },
            74..=80 => {
                let spacing = period(rng).max(scale * 0.02);
                Pattern::Dots {
                    ground: base,
                    dot: natural_color(rng),
                    spacing,
                    radius: spacing * rng.range(0.15, 0.4),
                }
            }
            81..=90 => {
                // Dots a few pixels apart at table and room distances, a
                // tenth to a third of their spacing across, darker than
                // the ground or (less often) another colour.
                let spacing = scale * 10f64.powf(rng.range(-2.3, -1.0));
                let dot = if rng.unit() < 0.7 {
                    base * rng.range(0.3, 0.75)
                } else {
                    natural_color(rng)
                };
                Pattern::Speckle {
                    ground: base,
                    dot,
                    spacing,
                    radius: spacing * rng.range(0.1, 0.3),
                    density: rng.range(0.25, 0.9),
                    seed: rng.next_u64(),
                }
            }
            _ => Pattern::Plain {
                color: base,
                seed: rng.next_u64(),
            },
        }
    }

    fn eval(&self, q: &V, fp: f64) -> V {
        match self {
            Pattern::Noise { colors, freq, seed } => {
                let n1 = fbm(*q, *freq, *seed, fp);
                let n2 = fbm(*q, freq * 2.7, seed ^ 0x9E37, fp);
                let c = colors[0].lerp(&colors[1], n1);
                c.lerp(&colors[2], smoothstep(0.55, 0.75, n2) * 0.8)
            }
            Pattern::Stripes {
                colors,
                freq,
                warp,
                seed,
            } => {
                let w = warp * (fbm(*q, freq * 0.3, *seed, fp) - 0.5);
                let s = (2.0 * PI * (q.x * freq + w)).sin();
                let r = resolved(1.0 / freq, fp);
                let mix = 0.5 + 0.5 * r * s;
                colors[0].lerp(&colors[1], mix)
            }
            Pattern::Bricks {
                brick,
                mortar,
                size,
                joint,
                planks,
                seed,
            } => {
                let row = (q.z / size.1).floor();
                let shift = if *planks {
                    unit_f64(mix64(seed ^ 0xB0A2D ^ (row as i64 as u64)))
                } else if (row as i64).rem_euclid(2) == 1 {
                    0.5
                } else {
                    0.0
                };
                let u = q.x / size.0 + shift;
                let col = u.floor();
                // Distance to the nearest joint, in world units.
                let du = (u - col - 0.5).abs();
                let dv = (q.z / size.1 - row - 0.5).abs();
                let ju = (0.5 - du) * size.0;
                let jv = (0.5 - dv) * size.1;
                let half = joint / 2.0;
                let m = band(ju, half, fp).max(band(jv, half, fp)) * resolved(size.1, fp);
                let cell = mix64(
                    seed ^ (row as i64 as u64).wrapping_mul(0x9E37_79B9) ^ (col as i64 as u64),
                );
                let tone = 0.75
                    + 0.5 * unit_f64(cell) * resolved(size.1, fp)
                    + 0.5 * (1.0 - resolved(size.1, fp)) * 0.5;
                (brick * tone).lerp(mortar, m)
            }
            Pattern::Cells {
                palette,
                size,
                seed,
            } => {
                let (id, edge) = worley(&(q / *size), *seed);
                let r = resolved(*size, fp);
                let pick = palette[(id % 3) as usize] * (0.8 + 0.4 * unit_f64(id));
                let mean = (palette[0] + palette[1] + palette[2]) / 3.0;
                let c = mean.lerp(&pick, r);
                c * (1.0 - 0.35 * band(edge * size, size * 0.03, fp) * r)
            }
            Pattern::Checker { colors, size } => {
                let f = |x: f64| {
                    // Signed distance to the nearest cell edge along one axis.
                    let t = x / size - (x / size).floor();
                    (t.min(1.0 - t) * size, (x / size).floor() as i64)
                };
                let (dx, ix) = f(q.x);
                let (dy, iy) = f(q.y);
                let (dz, iz) = f(q.z);
                let parity = (ix + iy + iz).rem_euclid(2) as f64;
                // Blurred over a pixel at every cell border.
                let r = resolved(*size, fp);
                let m = 0.5 + (parity - 0.5) * smoothstep(0.0, fp, dx.min(dy).min(dz)) * r;
                colors[0].lerp(&colors[1], m)
            }
            Pattern::Dots {
                ground,
                dot,
                spacing,
                radius,
            } => {
                let cell = q.map(|x| (x / spacing - (x / spacing).round()) * spacing);
                let d = cell
                    .x
                    .hypot(cell.z)
                    .min(cell.y.hypot(cell.z))
                    .min(cell.x.hypot(cell.y));
                let r = resolved(*spacing, fp);
                let cover = band(d, *radius, fp) * r
                    + (1.0 - r) * (PI * radius * radius / (spacing * spacing)).min(1.0);
                ground.lerp(dot, cover)
            }
            Pattern::Speckle {
                ground,
                dot,
                spacing,
                radius,
                density,
                seed,
            } => {
                let cell = (q / *spacing).map(f64::floor);
                let h = lattice_hash(*seed, &cell);
                // Sizes 0.5-1.5x the radius; centres a largest radius in
                // from the cell's faces, so only this cell's dot can cover q.
                let size = radius * (0.5 + unit_f64(mix64(h ^ 3)));
                let margin = 1.5 * radius / spacing;
                let jitter = |k: u64| margin + (1.0 - 2.0 * margin) * unit_f64(mix64(h ^ k));
                let centre = (cell + V::new(jitter(4), jitter(5), jitter(6))) * *spacing;
                // A dot under the footprint spreads over it with its own
                // share of the colour, as a pixel filter spreads it: the
                // ball `band` blurs over `half` has the volume 4/3 pi
                // half (half^2 + 0.6 fp^2), the dot's 4/3 pi size^3, and a
                // surface cuts either with its volume share.
                let spot = if unit_f64(h) < *density {
                    let half = size.max(fp);
                    band((q - centre).norm(), half, fp) * size.powi(3)
                        / (half * (half * half + 0.6 * fp * fp))
                } else {
                    0.0
                };
                // Unresolved, the mean cover: a plane cuts a field of
                // spheres with its volume fraction (E[(0.5 + U)^3] = 1.25).
                let mean = density * 4.0 / 3.0 * PI * 1.25 * (radius / spacing).powi(3);
                let r = resolved(*spacing, fp);
                ground.lerp(dot, r * spot + (1.0 - r) * mean.min(1.0))
            }
            Pattern::Plain { color, seed } => color * (0.93 + 0.14 * fbm(*q, 0.5, *seed, fp)),
            Pattern::Mix { a, b, freq, seed } => {
                let m = smoothstep(0.4, 0.6, fbm(*q, *freq, *seed, fp));
                a.eval(q, fp).lerp(&b.eval(q, fp), m)
            }
        }
    }
}

/// A hash of the lattice cell whose corner is `c` (integer coordinates).
fn lattice_hash(seed: u64, c: &V) -> u64 {
    mix64(
        seed ^ (c.x as i64 as u64).wrapping_mul(0x8CB9_2BA7_2F3D_8DD7)
            ^ (c.y as i64 as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
            ^ (c.z as i64 as u64).wrapping_mul(0xA076_1D64_78BD_642F),
    )
}

/// Worley noise on the unit lattice: the nearest feature point's cell hash
/// and the distance gap to the second nearest (0 on a cell border).
fn worley(p: &V, seed: u64) -> (u64, f64) {
    let base = p.map(f64::floor);
    let (mut d1, mut d2, mut id) = (f64::INFINITY, f64::INFINITY, 0u64);
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                let c = base + V::new(dx as f64, dy as f64, dz as f64);
                let h = lattice_hash(seed, &c);
                let f = c + V::new(unit_f64(h), unit_f64(mix64(h ^ 1)), unit_f64(mix64(h ^ 2)));
                let d = (f - p).norm();
                if d < d1 {
                    (d2, d1, id) = (d1, d, h);
                } else if d < d2 {
                    d2 = d;
                }
            }
        }
    }
    (id, (d2 - d1) / 2.0)
}

impl Material {
    /// A random material for surfaces about `scale` world units in size.
    pub fn random(rng: &mut SplitMix64, scale: f64) -> Self {
        let pattern = Pattern::random(rng, scale, 0);
        let axis = V::new(
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
            rng.range(-1.0, 1.0),
        );
        let frame = if axis.norm() > 1e-3 {
            Rotation3::new(axis.normalize() * rng.range(0.0, PI))
        } else {
            Rotation3::identity()
        };
        Self::with_pattern(rng, pattern, frame, scale)
    }

    /// A random material whose pattern axes follow `frame` (bricks laid
    /// along a wall: pattern x along the wall, z up).
    pub fn aligned(rng: &mut SplitMix64, scale: f64, frame: Rotation3<f64>) -> Self {
        let pattern = Pattern::random(rng, scale, 0);
        Self::with_pattern(rng, pattern, frame, scale)
    }

    /// A plain, faintly grained material (painted walls, a smooth floor):
    /// one colour with [`Grain::faint`] detail, axes along `frame`.
    pub fn faint(rng: &mut SplitMix64, scale: f64, frame: Rotation3<f64>) -> Self {
        let pattern = Pattern::Plain {
            color: natural_color(rng),
            seed: rng.next_u64(),
        };
        let mut m = Self::with_pattern(rng, pattern, frame, scale);
        m.grain = Grain::faint(rng, scale);
        m
    }

    fn with_pattern(
        rng: &mut SplitMix64,
        pattern: Pattern,
        frame: Rotation3<f64>,
        scale: f64,
    ) -> Self {
        let offset = V::new(
            rng.range(0.0, 97.0),
            rng.range(0.0, 97.0),
            rng.range(0.0, 97.0),
        ) * scale;
        let glossy = rng.unit();
        let (specular, shininess) = if glossy < 0.55 {
            (rng.range(0.0, 0.04) as f32, 8.0)
        } else if glossy < 0.9 {
            (rng.range(0.05, 0.25) as f32, rng.range(10.0, 60.0) as f32)
        } else {
            (rng.range(0.3, 0.7) as f32, rng.range(60.0, 300.0) as f32)
        };
        Material {
            pattern,
            frame,
            offset,
            grain: Grain::random(rng, scale),
            specular,
            shininess,
        }
    }

    /// Mean diffuse reflectance over a pixel's footprint on the surface.
    pub fn albedo_over(&self, footprint: &Footprint) -> V {
        let taps = footprint.taps.max(1);
        let mut sum = V::zeros();
        for i in 0..taps {
            let t = (i as f64 + 0.5) / taps as f64 - 0.5;
            sum += self.albedo(&(footprint.centre + footprint.along * t), footprint.tap);
        }
        sum / taps as f64
    }

    /// Diffuse reflectance at a world point, band-limited by `footprint`
    /// (isotropic, world units).
    pub fn albedo(&self, point: &V, footprint: f64) -> V {
        let q = self.frame * point + self.offset;
        let c = self.pattern.eval(&q, footprint);
        (c * self.grain.factor(&q, footprint)).map(|x| x.clamp(0.0, 1.0))
    }
}

/// Most taps an oblique footprint is averaged over.
const MAX_TAPS: u32 = 8;

/// Where a pixel's footprint lies on a surface: a strip `across` world
/// units wide (the pixel's size at the hit), stretched along the surface
/// by 1 / cos of the viewing angle. Textures are averaged over `taps`
/// points spaced along the long axis, each band-limited to its share of
/// it, as a lens integrates the pixel: an oblique surface keeps its detail
/// across the view (where the epipolar lines of a stereo rig run) instead
/// of blurring it by the long axis in every direction (an isotropic
/// footprint flattens grazing floors and ground to their mean colour).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Footprint {
    pub centre: V,
    /// The long axis on the surface, full length (zero when the view is
    /// head-on).
    pub along: V,
    /// Isotropic band limit of each tap, world units.
    pub tap: f64,
    pub taps: u32,
}

impl Footprint {
    /// The footprint at `centre` of a pixel `across` world units wide,
    /// seen along `view` (unit, towards the camera) on a surface of unit
    /// `normal`.
    pub fn new(centre: V, normal: &V, view: &V, across: f64) -> Self {
        let cos = normal.dot(view).abs().max(1e-3);
        let long = across / cos;
        let taps = ((1.0 / cos).round() as u32).clamp(1, MAX_TAPS);
        let tangent = view - normal * normal.dot(view);
        let along = if taps > 1 && tangent.norm() > 1e-9 {
            tangent.normalize() * long
        } else {
            V::zeros()
        };
        Footprint {
            centre,
            along,
            tap: (long / taps as f64).max(across),
            taps,
        }
    }
}

/// Octaves of the grain: ten factors of ~2 below its base period (1-12 %
/// of the surface's scale), so it still has detail at the pixel scale of
/// a view a few centimetres from the surface.
const GRAIN_OCTAVES: u32 = 10;

/// The fine multiplicative variation every real surface has (wear, dust,
/// pores, fibres, speckle), down to the pixel at any distance: fractal
/// value noise whose octaves keep `gain` of the previous one's amplitude
/// (0.55: smooth mottling; 0.85: near-white speckle).
#[derive(Clone, Copy, Debug)]
struct Grain {
    /// Amplitude of the coarsest octave (0 = no grain).
    amplitude: f64,
    /// Frequency of the coarsest octave, per world unit.
    freq: f64,
    gain: f64,
    seed: u64,
}

fn faint_amplitude(rng: &mut SplitMix64) -> f64 {
    10f64.powf(rng.range(-2.7, -1.3))
}

impl Grain {
    /// 5 % of surfaces bare, a fifth faint (see [`Grain::faint`]), the
    /// rest 5-25 %.
    fn random(rng: &mut SplitMix64, scale: f64) -> Self {
        let kind = rng.unit();
        let amplitude = if kind < 0.05 {
            0.0
        } else if kind < 0.25 {
            faint_amplitude(rng)
        } else {
            rng.range(0.05, 0.25)
        };
        Self::with_amplitude(rng, scale, amplitude)
    }

    /// A faint grain, 0.2-5 % (log-uniform): painted plaster, smooth
    /// stone, a worn floor seen from a few metres, whose detail is at the
    /// level of a camera's noise; matching finds little there, and the
    /// depth has to come from the surface's edges and shading.
    fn faint(rng: &mut SplitMix64, scale: f64) -> Self {
        let amplitude = faint_amplitude(rng);
        Self::with_amplitude(rng, scale, amplitude)
    }

    fn with_amplitude(rng: &mut SplitMix64, scale: f64, amplitude: f64) -> Self {
        Grain {
            amplitude,
            freq: 1.0 / (scale * 10f64.powf(rng.range(-2.0, -0.9))),
            gain: rng.range(0.55, 0.85),
            seed: rng.next_u64(),
        }
    }

    /// The albedo's factor at texture point `q`: 1 plus the octaves, each
    /// zero-mean and faded from four to two pixels per period as
    /// [`resolved`] does, so an unresolved octave leaves the mean albedo
    /// and a point has the same albedo in views with the same footprint.
    fn factor(&self, q: &V, footprint: f64) -> f64 {
        let (mut sum, mut freq, mut amp) = (0.0, self.freq, self.amplitude);
        if amp <= 0.0 {
            return 1.0;
        }
        for o in 0..GRAIN_OCTAVES {
            let w = resolved(1.0 / freq, footprint);
            if w <= 0.0 {
                break;
            }
            let seed = self
                .seed
                .wrapping_add(u64::from(o).wrapping_mul(GOLDEN_GAMMA));
            sum += amp * w * 2.0 * (value_noise(q * freq, seed) - 0.5);
            freq *= 2.03;
            amp *= self.gain;
        }
        (1.0 + sum).max(0.0)
    }
}

/// Value noise exported for the world's geometry (terrain, rocks).
pub(crate) fn noise3(p: V, seed: u64) -> f64 {
    value_noise(p, seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn albedo_is_deterministic_bounded_and_varied() {
        let mut rng = SplitMix64::new(3);
        let mut spreads = Vec::new();
        for _ in 0..60 {
            let m = Material::random(&mut rng, 1.0);
            let mut rng2 = SplitMix64::new(9);
            let samples: Vec<f64> = (0..200)
                .map(|_| {
                    let p = V::new(
                        rng2.range(-2.0, 2.0),
                        rng2.range(-2.0, 2.0),
                        rng2.range(-2.0, 2.0),
                    );
                    let a = m.albedo(&p, 1e-3);
                    assert_eq!(a, m.albedo(&p, 1e-3));
                    assert!(a.iter().all(|c| (0.0..=1.0).contains(c)));
                    a.sum() / 3.0
                })
                .collect();
            let mean = samples.iter().sum::<f64>() / 200.0;
            spreads.push((samples.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / 200.0).sqrt());
        }
        let textured = spreads.iter().filter(|&&s| s > 0.02).count();
        let plain = spreads.iter().filter(|&&s| s < 0.02).count();
        assert!(
            textured >= 35,
            "most materials are textured: {textured} of 60"
        );
        assert!(plain >= 1, "some are near-uniform: {plain} of 60");
    }

    /// A floor seen 81 degrees off its normal (cos 0.15): each pixel
    /// covers a strip `across` wide and 6.7 times as long. What a lens
    /// integrates is the mean over that strip; the tapped footprint comes
    /// close to it, an isotropic band limit by the long axis does not (it
    /// blurs the detail across the view too).
    #[test]
    fn an_oblique_footprint_keeps_the_detail_across_the_view() {
        let (normal, cos) = (V::z(), 0.15f64);
        let view = V::new(0.0, -(1.0 - cos * cos).sqrt(), cos);
        let (across, long) = (2e-3, 2e-3 / cos);
        let (cross, along) = (V::x(), -V::y());
        let mut rng = SplitMix64::new(11);
        let (mut taps_err, mut iso_err, mut detail) = (0.0, 0.0, 0.0);
        for _ in 0..20 {
            let m = Material::random(&mut rng, 1.0);
            let row: Vec<(f64, f64, f64)> = (0..50)
                .map(|i| {
                    let centre = V::new(i as f64 * across, 0.3, 0.0);
                    let taps = m.albedo_over(&Footprint::new(centre, &normal, &view, across));
                    let iso = m.albedo(&centre, long);
                    let mut truth = V::zeros();
                    for a in 0..6 {
                        for b in 0..30 {
                            let p = centre
                                + cross * across * ((a as f64 + 0.5) / 6.0 - 0.5)
                                + along * long * ((b as f64 + 0.5) / 30.0 - 0.5);
                            truth += m.albedo(&p, across / 4.0);
                        }
                    }
                    (taps.sum() / 3.0, iso.sum() / 3.0, truth.sum() / 540.0)
                })
                .collect();
            let mean = row.iter().map(|r| r.2).sum::<f64>() / row.len() as f64;
            for (t, i, truth) in row {
                taps_err += (t - truth).powi(2);
                iso_err += (i - truth).powi(2);
                detail += (truth - mean).powi(2);
            }
        }
        let n = 20.0 * 50.0;
        let (taps_err, iso_err, detail) = (
            (taps_err / n).sqrt(),
            (iso_err / n).sqrt(),
            (detail / n).sqrt(),
        );
        assert!(
            taps_err < 0.5 * iso_err && taps_err < 0.5 * detail,
            "rms error to the footprint's mean: taps {taps_err:.4}, isotropic {iso_err:.4} \
             (detail across the view {detail:.4})"
        );
    }

    /// Speckle covers the same share of a surface at every scale: dots
    /// resolved, dots under the footprint (spread over it) and the whole
    /// pattern unresolved (its mean).
    #[test]
    fn speckle_keeps_its_cover_at_every_scale() {
        let (spacing, radius, density) = (0.01, 0.001, 0.6);
        let speckle = Pattern::Speckle {
            ground: V::zeros(),
            dot: V::repeat(1.0),
            spacing,
            radius,
            density,
            seed: 7,
        };
        let expected = density * 4.0 / 3.0 * PI * 1.25 * (radius / spacing).powi(3);
        let mut rng = SplitMix64::new(13);
        let points: Vec<V> = (0..200_000)
            .map(|_| {
                V::new(
                    rng.range(0.0, 2.0),
                    rng.range(0.0, 2.0),
                    rng.range(0.0, 0.05),
                )
            })
            .collect();
        for fp in [radius / 20.0, 1.5 * radius, 100.0 * spacing] {
            let cover =
                points.iter().map(|q| speckle.eval(q, fp).x).sum::<f64>() / points.len() as f64;
            assert!(
                (cover / expected - 1.0).abs() < 0.1,
                "footprint {fp}: cover {cover:.5}, expected {expected:.5}"
            );
        }
    }

    /// Relative spread of a material's albedo (green) between neighbouring
    /// pixels `footprint` apart, along a line: the detail matching sees.
    fn pixel_contrast(m: &Material, footprint: f64) -> f64 {
        let albedo: Vec<f64> = (0..400)
            .map(|i| {
                m.albedo(&V::new(0.3 + i as f64 * footprint, 0.7, 0.2), footprint)
                    .y
            })
            .collect();
        let mean = albedo.iter().sum::<f64>() / albedo.len() as f64;
        let steps = albedo.windows(2).map(|w| (w[1] - w[0]).powi(2));
        (steps.sum::<f64>() / (albedo.len() - 1) as f64).sqrt() / mean
    }

    #[test]
    fn faint_materials_have_little_detail_at_the_pixel_scale() {
        // 0.2-5 % grain on one colour: pixel-to-pixel steps of a few per
        // cent at most, a fraction of what random materials have.
        let mut rng = SplitMix64::new(21);
        let fp = 0.004;
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let faint: Vec<f64> = (0..40)
            .map(|_| pixel_contrast(&Material::faint(&mut rng, 1.0, Rotation3::identity()), fp))
            .collect();
        let most = faint.iter().copied().fold(0.0, f64::max);
        let typical: Vec<f64> = (0..40)
            .map(|_| pixel_contrast(&Material::random(&mut rng, 1.0), fp))
            .collect();
        let (faint, typical) = (median(faint), median(typical));
        assert!(
            most < 0.05 && faint * 3.0 < typical,
            "pixel contrast: faint median {faint:.4} (most {most:.4}), random median {typical:.4}"
        );
    }

    #[test]
    fn unresolved_detail_fades_to_a_constant() {
        // Viewed from far away (a pixel covers 10 world units) every pattern
        // is a near-constant colour: nothing left to alias.
        let mut rng = SplitMix64::new(5);
        for _ in 0..40 {
            let m = Material::random(&mut rng, 1.0);
            let a = m.albedo(&V::new(0.1, 0.2, 0.3), 10.0);
            let b = m.albedo(&V::new(0.37, -0.21, 0.9), 10.0);
            assert!((a - b).norm() < 0.02, "{a} vs {b}");
        }
    }
}
