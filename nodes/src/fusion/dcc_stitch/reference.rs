//! The plain ten-pass transcription of the published `fusion.py`, kept as the reference the optimised stitch is tested against.

use super::*;

/// The plain reference: `fusion.py` transcribed — every bisection step
/// recomputes every view's reprojections step by step (inverse intrinsics,
/// relative poses, projections), builds the nine level masks, counts and
/// averages. Slow; the tests compare [`dcc_stitch`] with it.
#[allow(clippy::needless_range_loop)] // indexed like the reference's tensors
pub fn dcc_stitch_reference(
    inputs: &[StitchInput],
    params: &StitchParams,
) -> Result<Stitched, StitchError> {
    let prep = prepare(inputs, params, Geometry::Exact)?;
    let maps: Vec<Vec<f32>> = (0..inputs.len())
        .map(|r| stitch_depth(inputs[r].depth, &prep.frames[r]).into_owned())
        .collect();
    // One step: per view, the keep mask and fused depth at exponent e.
    let check = |e: f64| -> Vec<(Vec<bool>, Vec<f32>)> {
        let m = 10f64.powf(e);
        let (thre1, thre2) = (m * 4.0, m * 1300.0);
        (0..inputs.len())
            .map(|r| {
                let fr = &prep.frames[r];
                let n = fr.width * fr.height;
                let srcs = &inputs[r].sources;
                let n_views = 1 + srcs.len();
                let mut counts = vec![[0usize; LEVELS]; n];
                let mut sums = vec![0f64; n];
                let mut count10 = vec![0usize; n];
                for &s in srcs {
                    let fs = &prep.frames[s];
                    let kr_inv = fr
                        .pixel_from_cam
                        .try_inverse()
                        .unwrap_or_else(Matrix3::identity);
                    let ks_inv = fs
                        .pixel_from_cam
                        .try_inverse()
                        .unwrap_or_else(Matrix3::identity);
                    let src_from_ref = fs.cam_from_world
                        * fr.cam_from_world
                            .try_inverse()
                            .unwrap_or_else(Matrix4::identity);
                    let ref_from_src = fr.cam_from_world
                        * fs.cam_from_world
                            .try_inverse()
                            .unwrap_or_else(Matrix4::identity);
                    for (i, &d) in maps[r].iter().enumerate() {
                        let (x, y) = ((i % fr.width) as f64, (i / fr.width) as f64);
                        let d = d as f64;
                        let xyz_ref = kr_inv * Vector3::new(x * d, y * d, d);
                        let xyz_src = src_from_ref * xyz_ref.push(1.0);
                        let k_xyz_src = fs.pixel_from_cam * xyz_src.xyz();
                        let (xs, ys) = (k_xyz_src.x / k_xyz_src.z, k_xyz_src.y / k_xyz_src.z);
                        let ds = sample_bilinear_zero(&maps[s], fs.width, fs.height, xs, ys);
                        let xyz_src2 = ks_inv * Vector3::new(xs * ds, ys * ds, ds);
                        let xyz_rep = ref_from_src * xyz_src2.push(1.0);
                        let depth_rep = xyz_rep.z;
                        let k_xyz_rep = fr.pixel_from_cam * xyz_rep.xyz();
                        let (xr, yr) = (k_xyz_rep.x / k_xyz_rep.z, k_xyz_rep.y / k_xyz_rep.z);
                        let dist = ((xr - x).powi(2) + (yr - y).powi(2)).sqrt();
                        let rel = (depth_rep - d).abs() / d;
                        for l in 0..LEVELS {
                            let level = (l + 2) as f64;
                            if dist < level / thre1 && rel < level / thre2 {
                                counts[i][l] += 1;
                            }
                        }
                        if dist < 10.0 / thre1 && rel < 10.0 / thre2 {
                            sums[i] += depth_rep;
                            count10[i] += 1;
                        }
                    }
                }
                let mut mask = vec![false; n];
                let mut depth = vec![0f32; n];
                for i in 0..n {
                    // Levels i = 2..n-1 with n = 1 + sources, as far as the
                    // nine masks go.
                    mask[i] = (2..n_views.min(LEVELS + 2)).any(|lvl| counts[i][lvl - 2] >= lvl);
                    depth[i] = ((sums[i] + maps[r][i] as f64) / (count10[i] as f64 + 1.0)) as f32;
                }
                (mask, depth)
            })
            .collect()
    };
    let fractions_of = |masks: &[(Vec<bool>, Vec<f32>)]| -> Vec<Option<f64>> {
        masks
            .iter()
            .enumerate()
            .map(|(r, (m, _))| {
                (!inputs[r].sources.is_empty())
                    .then(|| fraction(m.iter().filter(|&&b| b).count(), m.len()))
            })
            .collect()
    };
    let mut steps = Vec::new();
    let (exponent, last) = match params.fixed_exponent {
        Some(e) => (e, check(e)),
        None => {
            let (mut lo, mut hi) = (EXPONENT_LOW, EXPONENT_HIGH);
            let mut last = None;
            for _ in 0..params.steps {
                let e = (lo + hi) / 2.0;
                let result = check(e);
                let fractions = fractions_of(&result);
                let mean = mean_fraction(&fractions);
                let raised = mean >= params.keep_fraction;
                if raised {
                    lo = e;
                } else {
                    hi = e;
                }
                steps.push(BisectionStep {
                    exponent: e,
                    fractions,
                    mean,
                    raised,
                });
                last = Some((e, result));
            }
            last.ok_or("bisection needs at least one step")?
        }
    };
    let views = last
        .into_iter()
        .enumerate()
        .map(|(r, (mask, depth))| {
            let f = &prep.frames[r];
            let mut out = ViewOutput::new(params.keep_maps, f);
            let kept: Vec<(usize, f32)> = mask
                .iter()
                .enumerate()
                .filter(|(_, k)| **k)
                .map(|(i, _)| (i, depth[i]))
                .collect();
            out.finish(&prep, r, &kept);
            out
        })
        .collect();
    Ok(assemble(&prep, views, exponent, steps, params))
}
