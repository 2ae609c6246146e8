//! The bisection on the consistency exponent over per-view histograms of first failing exponents, and the final pass that fuses the kept pixels (docs/decisions.md "DCC stitch").

use super::*;

/// Where the stitch computes the reprojections.
#[derive(Clone, Debug, Default)]
pub enum Geometry {
    /// On the CPU in f64, the reference's decisions bit for bit (default).
    #[default]
    Exact,
    /// With the f32 reprojection kernel on this burn device (wgpu on a
    /// GPU; `reproject.rs`); the bisection and the fusion stay on the CPU.
    Kernel(Device),
}

/// A reference view's reprojections into its sources: computed per pixel
/// (exact) or read from the kernel's planes.
pub(super) enum Reprojections<'p> {
    Exact(&'p [Pair<'p>]),
    Planes(&'p [Vec<f32>]),
}

impl Reprojections<'_> {
    /// Pixel `i` at (x, y) with depth `d`, into every source.
    #[inline]
    pub(super) fn fill(&self, i: usize, x: f64, y: f64, d: f64, reps: &mut [Reprojection]) {
        match self {
            Reprojections::Exact(pairs) => {
                for (rep, pair) in reps.iter_mut().zip(pairs.iter()) {
                    *rep = pair.reproject(x, y, d);
                }
            }
            Reprojections::Planes(planes) => {
                for (rep, p) in reps.iter_mut().zip(planes.iter()) {
                    let n = p.len() / 3;
                    *rep = Reprojection {
                        dist: p[i] as f64,
                        rel: p[n + i] as f64,
                        depth: p[2 * n + i] as f64,
                    };
                }
            }
        }
    }
}

/// A view's histogram over the bisection grid and its pixels' first failing
/// grid index minus one (see [`Prepared::grid_histograms`]).
pub(super) type ViewHistogram = (Vec<u64>, Vec<u16>);

/// Everything prepared once: frames, checks, and which views take part.
pub(super) struct Prepared<'a> {
    pub(super) inputs: &'a [StitchInput<'a>],
    pub(super) frames: Vec<Frame>,
    pub(super) geometry: Geometry,
}

pub(super) fn prepare<'a>(
    inputs: &'a [StitchInput<'a>],
    params: &StitchParams,
    geometry: Geometry,
) -> Result<Prepared<'a>, StitchError> {
    let mut frames = Vec::with_capacity(inputs.len());
    for inp in inputs {
        let f = frame(inp.view, inp.depth, params.rescale)
            .map_err(|e| format!("view `{}`: {e}", inp.view.name))?;
        invert(&f.cam_from_world, &inp.view.name)?;
        frames.push(f);
    }
    for inp in inputs {
        if let Some(&bad) = inp.sources.iter().find(|&&s| s >= inputs.len()) {
            return Err(format!(
                "view `{}`: source index {bad} is out of range ({} views)",
                inp.view.name,
                inputs.len()
            )
            .into());
        }
    }
    Ok(Prepared {
        inputs,
        frames,
        geometry,
    })
}

impl Prepared<'_> {
    /// The reprojections of reference view `r` into its sources, with the
    /// maps at stitching resolution (held only while `r` is processed).
    pub(super) fn with_reprojections<T>(
        &self,
        r: usize,
        run: impl FnOnce(&[f32], &Reprojections) -> Result<T, StitchError>,
    ) -> Result<T, StitchError> {
        let inp = &self.inputs[r];
        let ref_map = stitch_depth(inp.depth, &self.frames[r]);
        let maps: Vec<Cow<[f32]>> = inp
            .sources
            .iter()
            .map(|&s| stitch_depth(self.inputs[s].depth, &self.frames[s]))
            .collect();
        let pairs = inp
            .sources
            .iter()
            .zip(&maps)
            .map(|(&s, map)| {
                Pair::new(
                    &self.frames[r],
                    &self.frames[s],
                    map,
                    (&inp.view.name, &self.inputs[s].view.name),
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        match &self.geometry {
            Geometry::Exact => run(&ref_map, &Reprojections::Exact(&pairs)),
            Geometry::Kernel(device) => {
                let f = &self.frames[r];
                let sources: Vec<SourceMap> = pairs
                    .iter()
                    .map(|p| SourceMap {
                        map: p.map,
                        width: p.width,
                        height: p.height,
                        coefficients: p.coefficients(),
                    })
                    .collect();
                let planes = reproject_sources(device, &ref_map, f.width, f.height, &sources)
                    .map_err(|e| format!("view `{}`: {e}", inp.view.name))?;
                run(&ref_map, &Reprojections::Planes(&planes))
            }
        }
    }

    pub(super) fn pixels(&self, r: usize) -> usize {
        self.frames[r].width * self.frames[r].height
    }

    /// Per view, a histogram over the bisection grid `-2 + 4j/grid`
    /// (j = 1..grid-1): `hist[c]` counts the pixels kept exactly at the grid
    /// exponents j < c; and per pixel `c - 1` (u16: half a depth map per
    /// view), so the final pass knows which pixels are kept without
    /// checking them again.
    pub(super) fn grid_histograms(&self, grid: usize) -> Result<Vec<ViewHistogram>, StitchError> {
        let tables: Vec<Thresholds> = (0..grid)
            .map(|j| Thresholds::at(grid_exponent(j, grid)))
            .collect();
        (0..self.inputs.len())
            .into_par_iter()
            .map(|r| {
                let mut hist = vec![0u64; grid + 1];
                if self.inputs[r].sources.is_empty() {
                    return Ok((hist, Vec::new()));
                }
                let n_src = self.inputs[r].sources.len();
                self.with_reprojections(r, |ref_map, reprojections| {
                    let w = self.frames[r].width;
                    let mut reps = vec![Reprojection::default(); n_src];
                    let mut scratch = Vec::with_capacity(n_src);
                    let mut first = Vec::with_capacity(ref_map.len());
                    for (i, &d) in ref_map.iter().enumerate() {
                        let mut c = 1;
                        if d > 0.0 {
                            let (x, y) = ((i % w) as f64, (i / w) as f64);
                            reprojections.fill(i, x, y, d as f64, &mut reps);
                            c = first_failing(&reps, &tables, grid, &mut scratch);
                        }
                        hist[c] += 1;
                        // c <= grid <= 2^16 (at most 16 steps).
                        first.push((c - 1) as u16);
                    }
                    Ok((hist, first))
                })
            })
            .collect()
    }

    /// The final pass at one exponent: points, colours, kept counts and
    /// (with `keep_maps`) masks and fused depths.
    /// `known`: per view the `c - 1` of [`Self::grid_histograms`] and the
    /// grid index of `exponent`; a pixel is kept there when `c > j`, so only
    /// kept pixels are reprojected (for their fused depth).
    pub(super) fn final_pass(
        &self,
        exponent: f64,
        keep_maps: bool,
        known: Option<(&[Vec<u16>], usize)>,
    ) -> Result<Vec<ViewOutput>, StitchError> {
        let t = Thresholds::at(exponent);
        (0..self.inputs.len())
            .into_par_iter()
            .map(|r| {
                let f = &self.frames[r];
                let mut out = ViewOutput::new(keep_maps, f);
                if self.inputs[r].sources.is_empty() {
                    return Ok(out);
                }
                let n_src = self.inputs[r].sources.len();
                self.with_reprojections(r, |ref_map, reprojections| {
                    let mut reps = vec![Reprojection::default(); n_src];
                    let mut kept_pixels = Vec::new();
                    let first = known.map(|(f, j)| (&f[r], j));
                    for (i, &d) in ref_map.iter().enumerate() {
                        if d <= 0.0 {
                            continue;
                        }
                        if let Some((first, j)) = first
                            && (first[i] as usize) < j
                        {
                            continue;
                        }
                        let (x, y) = ((i % f.width) as f64, (i / f.width) as f64);
                        reprojections.fill(i, x, y, d as f64, &mut reps);
                        if first.is_some() || kept(&reps, &t) {
                            kept_pixels.push((i, fused_depth(d as f64, &reps, &t)));
                        }
                    }
                    out.finish(self, r, &kept_pixels);
                    Ok(out)
                })
            })
            .collect()
    }
}

/// A view's share of the result.
pub(super) struct ViewOutput {
    pub(super) kept: usize,
    pub(super) cloud: PointCloud,
    pub(super) maps: Option<ViewMaps>,
}

impl ViewOutput {
    pub(super) fn new(keep_maps: bool, f: &Frame) -> Self {
        let pixels = f.width * f.height;
        ViewOutput {
            kept: 0,
            cloud: PointCloud::default(),
            maps: keep_maps.then(|| ViewMaps {
                width: f.width,
                height: f.height,
                mask: vec![false; pixels],
                depth: vec![0.0; pixels],
            }),
        }
    }

    /// Back-project the kept pixels to world points coloured from the image
    /// (reference: `inv(K)·[x y 1]·depth`, then `inv(extrinsic)`).
    pub(super) fn finish(&mut self, prep: &Prepared, r: usize, kept: &[(usize, f32)]) {
        let f = &prep.frames[r];
        if let Some(m) = &mut self.maps {
            for &(i, d) in kept {
                m.mask[i] = true;
                m.depth[i] = d;
            }
        }
        self.kept = kept.len();
        if kept.is_empty() {
            return;
        }
        let colours = stitch_colours(&prep.inputs[r].view.image, f);
        // Checked invertible in `prepare`.
        let world_from_cam = f
            .cam_from_world
            .try_inverse()
            .unwrap_or_else(Matrix4::identity);
        let k_inv = f
            .pixel_from_cam
            .try_inverse()
            .unwrap_or_else(Matrix3::identity);
        self.cloud.positions.reserve(kept.len());
        self.cloud.colors.reserve(kept.len());
        for &(i, d) in kept {
            let (x, y) = ((i % f.width) as f64, (i / f.width) as f64);
            let p_cam = k_inv * Vector3::new(x, y, 1.0) * d as f64;
            let p = world_from_cam * Vector4::new(p_cam.x, p_cam.y, p_cam.z, 1.0);
            self.cloud
                .positions
                .push([p.x as f32, p.y as f32, p.z as f32]);
            self.cloud.colors.push(colours[i]);
        }
    }
}

/// The exponent of grid index j of the bisection grid with `grid` cells.
/// Bisection midpoints are exact dyadic numbers, so this equals the
/// reference's repeated `(left + right) / 2` bit for bit.
pub(super) fn grid_exponent(j: usize, grid: usize) -> f64 {
    EXPONENT_LOW + (EXPONENT_HIGH - EXPONENT_LOW) * (j as f64 / grid as f64)
}

/// Mean over views that have sources (a view without sources cannot be
/// checked; the reference would stop there).
pub(super) fn mean_fraction(fractions: &[Option<f64>]) -> f64 {
    let v: Vec<f64> = fractions.iter().flatten().copied().collect();
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Kept fraction as the reference computes it: a float32 mean, then f64.
pub(super) fn fraction(kept: usize, pixels: usize) -> f64 {
    (kept as f32 / pixels as f32) as f64
}

/// The stitch: bisection (or the fixed exponent), then the points of the
/// final exponent, cropped to the bounding box.
pub fn dcc_stitch(inputs: &[StitchInput], params: &StitchParams) -> Result<Stitched, StitchError> {
    dcc_stitch_with(inputs, params, Geometry::Exact)
}

/// [`dcc_stitch`] with the reprojections computed as `geometry` says.
pub fn dcc_stitch_with(
    inputs: &[StitchInput],
    params: &StitchParams,
    geometry: Geometry,
) -> Result<Stitched, StitchError> {
    let prep = prepare(inputs, params, geometry)?;
    let has_sources: Vec<bool> = inputs.iter().map(|i| !i.sources.is_empty()).collect();
    let mut steps = Vec::new();
    let mut firsts: Vec<Vec<u16>> = Vec::new();
    let mut final_index = None;
    let exponent = match params.fixed_exponent {
        Some(e) => e,
        None => {
            if params.steps > 16 {
                return Err(
                    format!("{} bisection steps: at most 16 are supported", params.steps).into(),
                );
            }
            let grid = 1usize << params.steps;
            let (hists, first): (Vec<Vec<u64>>, Vec<Vec<u16>>) =
                prep.grid_histograms(grid)?.into_iter().unzip();
            firsts = first;
            // Pixels kept at grid index j: those whose first failing index > j.
            let kept_at =
                |r: usize, j: usize| -> usize { hists[r][j + 1..].iter().sum::<u64>() as usize };
            let (mut lo, mut hi) = (EXPONENT_LOW, EXPONENT_HIGH);
            let (mut jlo, mut jhi) = (0, grid);
            for _ in 0..params.steps {
                let e = (lo + hi) / 2.0;
                let j = (jlo + jhi) / 2;
                debug_assert_eq!(e, grid_exponent(j, grid));
                let fractions: Vec<Option<f64>> = (0..inputs.len())
                    .map(|r| has_sources[r].then(|| fraction(kept_at(r, j), prep.pixels(r))))
                    .collect();
                let mean = mean_fraction(&fractions);
                let raised = mean >= params.keep_fraction;
                if raised {
                    (lo, jlo) = (e, j);
                } else {
                    (hi, jhi) = (e, j);
                }
                steps.push(BisectionStep {
                    exponent: e,
                    fractions,
                    mean,
                    raised,
                });
                final_index = Some(j);
            }
            steps.last().map_or(0.0, |s| s.exponent)
        }
    };
    let known = final_index.map(|j| (firsts.as_slice(), j));
    let views = prep.final_pass(exponent, params.keep_maps, known)?;
    Ok(assemble(&prep, views, exponent, steps, params))
}

pub(super) fn assemble(
    prep: &Prepared,
    views: Vec<ViewOutput>,
    exponent: f64,
    steps: Vec<BisectionStep>,
    params: &StitchParams,
) -> Stitched {
    let fractions = views
        .iter()
        .enumerate()
        .map(|(r, v)| {
            (!prep.inputs[r].sources.is_empty()).then(|| fraction(v.kept, prep.pixels(r)))
        })
        .collect();
    let total = views.iter().map(|v| v.cloud.len()).sum();
    let mut cloud = PointCloud {
        positions: Vec::with_capacity(total),
        colors: Vec::with_capacity(total),
    };
    let mut maps = params.keep_maps.then(Vec::new);
    for v in views {
        for (p, c) in v.cloud.positions.into_iter().zip(v.cloud.colors) {
            if let Some(b) = &params.bbox {
                let inside = (0..3).all(|a| (p[a] as f64) >= b[a] && (p[a] as f64) <= b[a + 3]);
                if !inside {
                    continue;
                }
            }
            cloud.positions.push(p);
            cloud.colors.push(c);
        }
        if let (Some(all), Some(m)) = (&mut maps, v.maps) {
            all.push(m);
        }
    }
    Stitched {
        cloud,
        steps,
        exponent,
        fractions,
        maps,
    }
}
