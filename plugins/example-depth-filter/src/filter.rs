//! The filters themselves, on plain row-major slices (`0` = no depth).
//! The median keeps, for each pixel, only the neighbours on its own surface
//! (relative depth difference within `edge`), as a bilateral filter does with
//! a box range kernel, so it never mixes foreground and background.

/// Edge-aware median filter settings.
pub struct Median {
    /// Window radius: (2r+1)² pixels.
    pub radius: usize,
    /// Relative depth difference beyond which a neighbour is across an edge.
    pub edge: f32,
    /// A pixel whose surface covers less than this share of its window's
    /// valid pixels is an outlier and takes the window median.
    pub min_support: f32,
    /// Whether pixels without depth take the median of their window.
    pub fill_holes: bool,
}

fn valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// The median of `v` (upper median for even lengths); `v` is reordered.
fn median_of(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f32::total_cmp).1
}

impl Median {
    /// Filter a `width`×`height` depth map.
    pub fn apply(&self, depth: &[f32], width: usize, height: usize) -> Vec<f32> {
        let r = self.radius;
        let mut out = vec![0.0; depth.len()];
        let mut window = Vec::with_capacity((2 * r + 1) * (2 * r + 1));
        let mut surface = Vec::with_capacity(window.capacity());
        for row in 0..height {
            for col in 0..width {
                window.clear();
                for y in row.saturating_sub(r)..(row + r + 1).min(height) {
                    for x in col.saturating_sub(r)..(col + r + 1).min(width) {
                        let d = depth[y * width + x];
                        if valid(d) {
                            window.push(d);
                        }
                    }
                }
                let centre = depth[row * width + col];
                out[row * width + col] = if window.is_empty() {
                    0.0
                } else if !valid(centre) {
                    if self.fill_holes {
                        median_of(&mut window)
                    } else {
                        0.0
                    }
                } else {
                    surface.clear();
                    surface.extend(
                        window
                            .iter()
                            .copied()
                            .filter(|d| (d - centre).abs() <= self.edge * centre),
                    );
                    if (surface.len() as f32) < self.min_support * window.len() as f32 {
                        median_of(&mut window)
                    } else {
                        median_of(&mut surface)
                    }
                };
            }
        }
        out
    }
}

/// SplitMix64: a tiny, good-enough deterministic generator.
fn next(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn uniform(state: &mut u64) -> f32 {
    (next(state) >> 40) as f32 / (1u64 << 24) as f32
}

/// Replace a `fraction` of the valid pixels by depth·(1 ± u·amplitude),
/// u uniform in [0.5, 1]: far enough off the surface to be outliers.
pub fn speckle(depth: &mut [f32], fraction: f32, amplitude: f32, seed: u64) {
    let mut state = seed ^ 0x005e_ed0f_0de9;
    for d in depth.iter_mut() {
        let hit = uniform(&mut state) < fraction;
        let u = 0.5 + 0.5 * uniform(&mut state);
        let sign = if next(&mut state) & 1 == 0 { 1.0 } else { -1.0 };
        if hit && valid(*d) {
            *d *= 1.0 + sign * u * amplitude;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILTER: Median = Median {
        radius: 1,
        edge: 0.03,
        min_support: 0.2,
        fill_holes: false,
    };

    #[test]
    fn removes_an_isolated_outlier() {
        let mut d = vec![2.0f32; 25];
        d[12] = 3.0;
        let out = FILTER.apply(&d, 5, 5);
        assert!(out.iter().all(|&x| x == 2.0), "{out:?}");
    }

    #[test]
    fn keeps_a_depth_edge_sharp() {
        // Left half at depth 1, right half at depth 3: a plain median would
        // move the edge pixels; this one leaves the map unchanged.
        let (w, h) = (8, 6);
        let d: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 1.0 } else { 3.0 })
            .collect();
        assert_eq!(FILTER.apply(&d, w, h), d);
    }

    #[test]
    fn keeps_holes_unless_asked_to_fill() {
        let mut d = vec![2.0f32; 9];
        d[4] = 0.0;
        assert_eq!(FILTER.apply(&d, 3, 3)[4], 0.0);
        let fill = Median {
            fill_holes: true,
            ..FILTER
        };
        assert_eq!(fill.apply(&d, 3, 3)[4], 2.0);
    }

    #[test]
    fn undoes_most_speckle() {
        let (w, h) = (40, 30);
        let clean: Vec<f32> = (0..w * h).map(|i| 1.0 + (i % w) as f32 * 0.001).collect();
        let mut noisy = clean.clone();
        speckle(&mut noisy, 0.05, 0.5, 1);
        let err = |d: &[f32]| -> f32 {
            d.iter()
                .zip(&clean)
                .map(|(a, b)| (a - b).abs())
                .sum::<f32>()
                / clean.len() as f32
        };
        let filtered = FILTER.apply(&noisy, w, h);
        assert!(
            err(&noisy) > 0.01,
            "speckle changes the map: {}",
            err(&noisy)
        );
        assert!(
            err(&filtered) < 0.1 * err(&noisy),
            "{} vs {}",
            err(&filtered),
            err(&noisy)
        );
    }
}
