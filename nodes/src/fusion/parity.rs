//! Parity of the fusion nodes with the published code on a vector directory
//! laid out like `shared/parity/public` (`fusion.safetensors`, `meta.json`;
//! parity README sections 3.1 and 4): multires, the bisection path, the
//! final keep mask, the fused depth and the points. Both the unit test and
//! `mvsflow-parity` run it; every comparison is one [`Line`].

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use image::RgbImage;
use nalgebra::{Matrix3, Matrix4};

use crate::fusion::dcc_stitch::{Geometry, StitchInput, StitchParams, dcc_stitch_with};
use crate::fusion::multires::{Multires, multires};
use crate::fusion::resample::resize_linear;
use crate::scene::{Camera, DepthMap, View};
use crate::tensor::parity::{Recorded, Vectors, compare};

/// Tolerances (parity README 4.1). Masks: share of differing pixels.
pub const TOL_RESIZE: f64 = 1e-6;
pub const TOL_MASK: f64 = 1e-3;
pub const TOL_DEPTH: f64 = 1e-4;
pub const TOL_POINTS: f64 = 1e-5;
/// Kept fraction of a bisection step, absolute (0.1 % of the pixels); the
/// decision of the step must be identical besides.
pub const TOL_FRACTION: f64 = 1e-3;

/// One comparison: errors as the README defines them (relative to the
/// reference's largest magnitude), and where the worst element is.
#[derive(Clone, Debug)]
pub struct Line {
    pub name: String,
    pub max_abs_err: f64,
    pub max_rel_err: f64,
    pub tol: f64,
    pub ok: bool,
    /// The worst element, or why the line failed.
    pub detail: String,
}

impl Line {
    fn values(name: &str, got: &[f32], expected: &Recorded, tol: f64) -> Line {
        if got.len() != expected.data.len() {
            return Line::failed(
                name,
                tol,
                format!(
                    "{} values, expected {} (shape {:?})",
                    got.len(),
                    expected.data.len(),
                    expected.shape
                ),
            );
        }
        let (abs, rel, i) = compare(got, &expected.data);
        Line {
            name: name.into(),
            max_abs_err: abs as f64,
            max_rel_err: rel as f64,
            tol,
            ok: (rel as f64) <= tol,
            detail: format!(
                "worst at flat index {i} (shape {:?}): expected {}, got {}",
                expected.shape, expected.data[i], got[i]
            ),
        }
    }

    /// Boolean maps: the error is the number (abs) and share (rel) of
    /// differing pixels.
    fn mask(name: &str, got: &[bool], expected: &Recorded, tol: f64) -> Line {
        if got.len() != expected.data.len() {
            return Line::failed(
                name,
                tol,
                format!("{} pixels, expected {}", got.len(), expected.data.len()),
            );
        }
        let differ: Vec<usize> = got
            .iter()
            .zip(&expected.data)
            .enumerate()
            .filter(|(_, (a, b))| (**a as u8 as f32) != **b)
            .map(|(i, _)| i)
            .collect();
        let rel = differ.len() as f64 / got.len().max(1) as f64;
        Line {
            name: name.into(),
            max_abs_err: differ.len() as f64,
            max_rel_err: rel,
            tol,
            ok: rel <= tol,
            detail: format!(
                "{} of {} pixels differ{}",
                differ.len(),
                got.len(),
                differ
                    .first()
                    .map(|i| format!(", first at flat index {i} (shape {:?})", expected.shape))
                    .unwrap_or_default()
            ),
        }
    }

    fn failed(name: &str, tol: f64, detail: String) -> Line {
        Line {
            name: name.into(),
            max_abs_err: f64::INFINITY,
            max_rel_err: f64::INFINITY,
            tol,
            ok: false,
            detail,
        }
    }
}

/// The bisection table of `meta.json` (`fusion.info`).
struct Meta {
    rescale: f64,
    keep_fraction: f64,
    pairs: Vec<Vec<usize>>,
    /// (exponent, per-view fractions, mean >= p)
    steps: Vec<(f64, Vec<f64>, bool)>,
    final_exponent: f64,
}

fn read_meta(path: &Path) -> Result<Meta, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let info = &json["fusion"]["info"];
    let bad = |what: &str| {
        format!(
            "{}: fusion.info.{what} missing or malformed",
            path.display()
        )
    };
    let num = |v: &serde_json::Value, what: &str| v.as_f64().ok_or_else(|| bad(what));
    let pairs = info["pairs"]
        .as_array()
        .ok_or_else(|| bad("pairs"))?
        .iter()
        .map(|p| {
            p.as_array()
                .ok_or_else(|| bad("pairs"))?
                .iter()
                .map(|i| i.as_u64().map(|i| i as usize).ok_or_else(|| bad("pairs")))
                .collect()
        })
        .collect::<Result<Vec<Vec<usize>>, String>>()?;
    let steps = info["bisection"]
        .as_array()
        .ok_or_else(|| bad("bisection"))?
        .iter()
        .map(|s| {
            let fractions = s["mask_fraction_per_view"]
                .as_array()
                .ok_or_else(|| bad("bisection.mask_fraction_per_view"))?
                .iter()
                .map(|f| num(f, "bisection.mask_fraction_per_view"))
                .collect::<Result<Vec<f64>, String>>()?;
            let raised = s["mean_ge_glb"]
                .as_bool()
                .ok_or_else(|| bad("bisection.mean_ge_glb"))?;
            Ok((num(&s["thre"], "bisection.thre")?, fractions, raised))
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(Meta {
        rescale: num(&info["rescale"], "rescale")?,
        keep_fraction: num(&info["glb"], "glb")?,
        pairs,
        steps,
        final_exponent: num(
            &info["final_threshold_exponent"],
            "final_threshold_exponent",
        )?,
    })
}

/// Split a (V, H, W) tensor into V depth maps.
fn maps(r: &Recorded) -> Result<Vec<DepthMap>, String> {
    let [v, h, w] = r.shape[..] else {
        return Err(format!(
            "expected a (V, H, W) tensor, found shape {:?}",
            r.shape
        ));
    };
    Ok((0..v)
        .map(|i| DepthMap {
            width: w as u32,
            height: h as u32,
            data: r.data[i * h * w..(i + 1) * h * w].to_vec(),
        })
        .collect())
}

fn views(v: &Vectors) -> Result<Vec<View>, String> {
    let images = v.get("fusion.images_u8");
    let [n, 3, h, w] = images.shape[..] else {
        return Err(format!("fusion.images_u8: shape {:?}", images.shape));
    };
    let poses = &v.get("fusion.poses").data;
    let ks = &v.get("fusion.intrinsics").data;
    (0..n)
        .map(|i| {
            let plane = |c: usize| &images.data[(i * 3 + c) * h * w..(i * 3 + c + 1) * h * w];
            let mut raw = Vec::with_capacity(h * w * 3);
            for p in 0..h * w {
                for c in 0..3 {
                    // The channels as the reference holds them (its colours
                    // are channels 0, 1, 2).
                    raw.push(plane(c)[p] as u8);
                }
            }
            let image = RgbImage::from_raw(w as u32, h as u32, raw).ok_or("image size")?;
            Ok(View {
                index: i,
                name: format!("{i:08}"),
                image: Arc::new(image),
                camera: Camera {
                    pixel_from_cam: Matrix3::from_fn(|r, c| ks[i * 9 + r * 3 + c] as f64),
                    cam_from_world: Matrix4::from_fn(|r, c| poses[i * 16 + r * 4 + c] as f64),
                    width: w as u32,
                    height: h as u32,
                },
                depth_range: None,
                gt_depth: None,
            })
        })
        .collect()
}

/// The stitch's inputs on the vectors in `dir` as the parity check builds
/// them (our multires of the recorded maps, the recorded cameras, images
/// and pair lists, the reference's parameters): what `mvsflow-bench`
/// times.
pub struct StitchCase {
    pub views: Vec<View>,
    /// Multires output per view (1/2 of the images; `params.rescale` = 2).
    pub depths: Vec<DepthMap>,
    pub pairs: Vec<Vec<usize>>,
    pub params: StitchParams,
}

/// The vectors in `dir` read once: the recorded tensors, `meta.json`, our
/// multires of the recorded maps and the recorded views, one pair list per
/// view.
struct Loaded {
    vectors: Vectors,
    meta: Meta,
    multires: Vec<Multires>,
    views: Vec<View>,
}

fn load(dir: &Path) -> Result<Loaded, String> {
    let vectors = Vectors::read(&dir.join("fusion.safetensors"))?;
    let meta = read_meta(&dir.join("meta.json"))?;
    let (low, high) = (
        maps(vectors.get("multires.im1"))?,
        maps(vectors.get("multires.im2"))?,
    );
    let multires = low
        .iter()
        .zip(&high)
        .map(|(l, h)| multires(l, h, 0.02))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    let views = views(&vectors)?;
    if meta.pairs.len() != views.len() || multires.len() != views.len() {
        return Err(format!(
            "meta.json lists {} pair lists for {} views",
            meta.pairs.len(),
            views.len()
        ));
    }
    Ok(Loaded {
        vectors,
        meta,
        multires,
        views,
    })
}

impl Meta {
    /// The reference's stitch parameters.
    fn params(&self) -> StitchParams {
        StitchParams {
            rescale: self.rescale,
            keep_fraction: self.keep_fraction,
            steps: self.steps.len(),
            ..StitchParams::default()
        }
    }
}

pub fn stitch_case(dir: &Path) -> Result<StitchCase, String> {
    let l = load(dir)?;
    Ok(StitchCase {
        views: l.views,
        depths: l.multires.into_iter().map(|m| m.depth).collect(),
        params: l.meta.params(),
        pairs: l.meta.pairs,
    })
}

/// Every fusion comparison on the vectors in `dir`, the stitch's
/// reprojections computed as `geometry` says.
pub fn check_fusion(dir: &Path, geometry: Geometry) -> Result<Vec<Line>, String> {
    let Loaded {
        vectors: v,
        meta,
        multires,
        views,
    } = load(dir)?;
    let mut lines = Vec::new();

    // Multires, view by view.
    let (mut resized, mut took, mut fused_flat, mut fused) = (vec![], vec![], vec![], vec![]);
    for out in multires {
        resized.extend(out.low_resized);
        took.extend(out.took_high);
        fused_flat.extend_from_slice(&out.depth.data);
        fused.push(out.depth);
    }
    let tensor = |n: &str| v.get(n);
    lines.push(Line::values(
        "multires.im1_resized_cv2",
        &resized,
        tensor("multires.im1_resized_cv2"),
        TOL_RESIZE,
    ));
    lines.push(Line::mask(
        "multires.mask",
        &took,
        tensor("multires.mask"),
        TOL_MASK,
    ));
    lines.push(Line::values(
        "multires.out",
        &fused_flat,
        tensor("multires.out"),
        TOL_RESIZE,
    ));

    // The stitch's resize of the reference multires output.
    let used = tensor("fusion.depth_used");
    let (uh, uw) = (used.shape[1], used.shape[2]);
    let mut resized_used = Vec::new();
    for m in maps(tensor("multires.out"))? {
        resized_used.extend(resize_linear(
            &m.data,
            m.width as usize,
            m.height as usize,
            uw,
            uh,
        ));
    }
    lines.push(Line::values(
        "fusion.depth_used",
        &resized_used,
        used,
        TOL_RESIZE,
    ));

    // The stitch, on our multires output.
    let inputs: Vec<StitchInput> = views
        .iter()
        .zip(&fused)
        .zip(&meta.pairs)
        .map(|((view, depth), pairs)| StitchInput {
            view,
            depth,
            sources: pairs.clone(),
        })
        .collect();
    let params = StitchParams {
        keep_maps: true,
        ..meta.params()
    };
    let out = dcc_stitch_with(&inputs, &params, geometry).map_err(|e| e.to_string())?;
    for (k, ((e, fractions, raised), step)) in meta.steps.iter().zip(&out.steps).enumerate() {
        let got: Vec<f64> = step
            .fractions
            .iter()
            .map(|f| f.unwrap_or(f64::NAN))
            .collect();
        #[allow(clippy::neg_cmp_op_on_partial_ord)] // NaN counts as the worst
        let worst = got
            .iter()
            .zip(fractions)
            .map(|(a, b)| (a - b).abs())
            .enumerate()
            .fold(
                (0, 0.0f64),
                |w, (i, d)| if !(d <= w.1) { (i, d) } else { w },
            );
        let max = fractions.iter().fold(0.0f64, |m, f| m.max(f.abs()));
        let same = step.exponent == *e && step.raised == *raised;
        lines.push(Line {
            name: format!("fusion.bisection.step{k}.kept_fraction"),
            max_abs_err: worst.1,
            max_rel_err: worst.1 / max.max(f64::MIN_POSITIVE),
            tol: TOL_FRACTION,
            ok: same && worst.1 <= TOL_FRACTION,
            detail: format!(
                "e = {} (reference {e}), mean {:.6} -> {} (reference {}); worst view {}: expected {}, got {}",
                step.exponent,
                step.mean,
                if step.raised { "raise" } else { "lower" },
                if *raised { "raise" } else { "lower" },
                worst.0,
                fractions.get(worst.0).copied().unwrap_or(f64::NAN),
                got.get(worst.0).copied().unwrap_or(f64::NAN),
            ),
        });
    }
    let de = (out.exponent - meta.final_exponent).abs();
    lines.push(Line {
        name: "fusion.final_exponent".into(),
        max_abs_err: de,
        max_rel_err: de / meta.final_exponent.abs().max(f64::MIN_POSITIVE),
        tol: 0.0,
        ok: de == 0.0 && out.steps.len() == meta.steps.len(),
        detail: format!("e = {}, reference {}", out.exponent, meta.final_exponent),
    });

    let view_maps = out.maps.as_ref().ok_or("the stitch kept no maps")?;
    let mask: Vec<bool> = view_maps
        .iter()
        .flat_map(|m| m.mask.iter().copied())
        .collect();
    let ref_mask = tensor("fusion.mask_final");
    lines.push(Line::mask("fusion.mask_final", &mask, ref_mask, TOL_MASK));

    // Fused depth and points on the common mask (README 4, step 5).
    let common: Vec<bool> = mask
        .iter()
        .zip(&ref_mask.data)
        .map(|(a, b)| *a && *b != 0.0)
        .collect();
    let depth: Vec<f32> = view_maps
        .iter()
        .flat_map(|m| m.depth.iter().copied())
        .collect();
    let ref_depth = tensor("fusion.depth_avg_final");
    let pick = |x: &[f32]| -> Vec<f32> {
        x.iter()
            .zip(&common)
            .filter(|(_, c)| **c)
            .map(|(d, _)| *d)
            .collect()
    };
    let ref_depth_common = Recorded {
        shape: vec![common.iter().filter(|c| **c).count()],
        data: pick(&ref_depth.data),
        data_f64: None,
    };
    lines.push(Line::values(
        "fusion.depth_avg_final",
        &pick(&depth),
        &ref_depth_common,
        TOL_DEPTH,
    ));
    // Row of each masked pixel in each cloud (view order, row-major).
    let rows = |m: &dyn Fn(usize) -> bool| -> HashMap<usize, usize> {
        (0..common.len())
            .filter(|&i| m(i))
            .enumerate()
            .map(|(row, i)| (i, row))
            .collect()
    };
    let ours = rows(&|i| mask[i]);
    let theirs = rows(&|i| ref_mask.data[i] != 0.0);
    let (ref_points, ref_colours) = (tensor("fusion.points_all"), tensor("fusion.colors_all"));
    let (mut p_got, mut p_ref, mut c_got, mut c_ref) = (vec![], vec![], vec![], vec![]);
    for i in (0..common.len()).filter(|&i| common[i]) {
        let (a, b) = (ours[&i], theirs[&i]);
        if a >= out.cloud.len() || b * 3 + 2 >= ref_points.data.len() {
            return Err(format!("point rows out of range ({a}, {b})"));
        }
        p_got.extend(out.cloud.positions[a]);
        p_ref.extend_from_slice(&ref_points.data[b * 3..b * 3 + 3]);
        c_got.extend(out.cloud.colors[a].map(|c| c as f32));
        c_ref.extend_from_slice(&ref_colours.data[b * 3..b * 3 + 3]);
    }
    let as_recorded = |data: Vec<f32>| Recorded {
        shape: vec![data.len() / 3, 3],
        data,
        data_f64: None,
    };
    let mut points = Line::values("fusion.points_all", &p_got, &as_recorded(p_ref), TOL_POINTS);
    if out.cloud.len() != ref_points.shape[0] {
        points.detail = format!(
            "{} points, reference {} (compared on the common mask); {}",
            out.cloud.len(),
            ref_points.shape[0],
            points.detail
        );
    }
    lines.push(points);
    lines.push(Line::values(
        "fusion.colors_all",
        &c_got,
        &as_recorded(c_ref),
        0.0,
    ));
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::parity::parity_dir;

    /// The whole fusion parity: every line within tolerance.
    #[test]
    fn fusion_matches_reference() {
        let Some(dir) = parity_dir() else {
            return;
        };
        assert_parity(&dir, Geometry::Exact);
    }

    /// The same with the stitch's f32 reprojection kernel on the CPU (its
    /// host loop): the README's fp32 tolerances, the same decisions.
    #[test]
    fn fusion_matches_reference_with_f32_kernel() {
        let Some(dir) = parity_dir() else {
            return;
        };
        assert_parity(&dir, Geometry::Kernel(burn::tensor::Device::flex()));
    }

    /// The same with the kernel on wgpu (lavapipe on CI).
    #[cfg(feature = "gpu")]
    #[test]
    fn fusion_matches_reference_on_wgpu() {
        let Some(dir) = parity_dir() else {
            return;
        };
        match crate::tensor::device::gpu_burn_device() {
            Ok(device) => assert_parity(&dir, Geometry::Kernel(device)),
            Err(e) => eprintln!("SKIPPED fusion parity on wgpu: {e}"),
        }
    }

    fn assert_parity(dir: &Path, geometry: Geometry) {
        let lines = check_fusion(dir, geometry).unwrap_or_else(|e| panic!("{e}"));
        for l in &lines {
            eprintln!(
                "parity {}: max_abs_err {:.3e}, max_rel_err {:.3e} (tol {:.0e}) {}; {}",
                l.name,
                l.max_abs_err,
                l.max_rel_err,
                l.tol,
                if l.ok { "ok" } else { "FAILED" },
                l.detail
            );
        }
        let failed: Vec<String> = lines
            .iter()
            .filter(|l| !l.ok)
            .map(|l| format!("{}: {}", l.name, l.detail))
            .collect();
        assert!(
            failed.is_empty(),
            "out of tolerance:\n{}",
            failed.join("\n")
        );
    }
}
