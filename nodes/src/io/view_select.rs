//! What the scene loaders share: the planned scene (cameras, image paths and
//! each reference view's neighbours, parsed once at build), image decoding
//! with a cache that keeps only views still in use, and the view-selection
//! math of the MVSNet converter (`colmap2mvsnet.py`, docs/formats.md).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Weak};

use image::{ImageReader, RgbImage};
use mvsflow_core::{ItemKey, NodeError};

use crate::scene::{Camera, View, ViewSet};

/// One view of a planned scene, before its image is decoded.
#[derive(Clone, Debug)]
pub(crate) struct ViewSpec {
    /// `View::index`: the MVSNet id, or the position in COLMAP name order.
    pub index: usize,
    pub name: String,
    pub image_path: PathBuf,
    /// Width and height are 0 when the scene description does not state
    /// them (MVSNet `cam.txt`); they are taken from the decoded image.
    pub camera: Camera,
    pub depth_range: Option<(f64, f64)>,
}

/// One item of the stream: a reference view and its neighbours, as
/// positions in `ScenePlan::views`.
#[derive(Clone, Debug)]
pub(crate) struct ItemPlan {
    pub reference: usize,
    pub neighbours: Vec<usize>,
    pub scale: f64,
}

/// Everything a loader parsed at build; `load_item` only decodes images.
pub(crate) struct ScenePlan {
    pub views: Vec<ViewSpec>,
    pub items: Vec<ItemPlan>,
    pub keys: Vec<ItemKey>,
    /// Decoded views by position in `views`. Weak, so a view is freed as
    /// soon as no in-flight item holds it, and decoded once while shared.
    cache: Mutex<HashMap<usize, Weak<View>>>,
}

impl ScenePlan {
    pub fn new(views: Vec<ViewSpec>, items: Vec<ItemPlan>) -> Self {
        let keys = items
            .iter()
            .enumerate()
            .map(|(i, item)| ItemKey::new(i, views[item.reference].name.clone()))
            .collect();
        ScenePlan {
            views,
            items,
            keys,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// The view set of `item`: the reference view and its neighbours, decoded
    /// (or shared from the cache). Every neighbour must have the reference's
    /// image size: the network stacks them into one batch.
    pub fn load_item(&self, item: &ItemKey) -> Result<ViewSet, NodeError> {
        let plan = self
            .items
            .get(item.index)
            .filter(|_| self.keys[item.index].name == item.name)
            .ok_or_else(|| {
                NodeError::msg(format!("unknown item `{item}` (index {})", item.index))
            })?;
        let reference = self.view(plan.reference)?;
        let mut neighbours = Vec::with_capacity(plan.neighbours.len());
        for &n in &plan.neighbours {
            let view = self.view(n)?;
            if (view.camera.width, view.camera.height)
                != (reference.camera.width, reference.camera.height)
            {
                return Err(NodeError::file(
                    &self.views[n].image_path,
                    format!(
                        "image is {}x{}, but the reference view `{}` of this item is {}x{}; \
                         the neighbours of a view must have its size (resize the images, \
                         scaling fx, fy, cx, cy with them)",
                        view.camera.width,
                        view.camera.height,
                        reference.name,
                        reference.camera.width,
                        reference.camera.height
                    ),
                ));
            }
            neighbours.push(view);
        }
        Ok(ViewSet {
            reference,
            neighbours,
            scale: plan.scale,
        })
    }

    fn view(&self, i: usize) -> Result<Arc<View>, NodeError> {
        if let Some(v) = self.cached(i) {
            return Ok(v);
        }
        // Decode outside the lock so items load in parallel; two workers may
        // race to decode the same view, and the loser's copy is dropped.
        let spec = &self.views[i];
        let image = load_rgb(&spec.image_path)?;
        let mut camera = spec.camera.clone();
        if camera.width == 0 && camera.height == 0 {
            camera.width = image.width();
            camera.height = image.height();
        } else if (camera.width, camera.height) != image.dimensions() {
            return Err(NodeError::file(
                &spec.image_path,
                format!(
                    "image is {}x{}, but its camera says {}x{}; \
                     the images must be the ones the model was undistorted to",
                    image.width(),
                    image.height(),
                    camera.width,
                    camera.height
                ),
            ));
        }
        warn_far_principal_point(&spec.image_path, &camera);
        let view = Arc::new(View {
            index: spec.index,
            name: spec.name.clone(),
            image: Arc::new(image),
            camera,
            depth_range: spec.depth_range,
            gt_depth: None,
        });
        let mut cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(v) = cache.get(&i).and_then(Weak::upgrade) {
            return Ok(v);
        }
        cache.retain(|_, w| w.strong_count() > 0);
        cache.insert(i, Arc::downgrade(&view));
        Ok(view)
    }

    fn cached(&self, i: usize) -> Option<Arc<View>> {
        // A poisoned lock only means another worker panicked mid-insert; the
        // map of weak pointers is still valid.
        let cache = self.cache.lock().unwrap_or_else(|p| p.into_inner());
        cache.get(&i).and_then(Weak::upgrade)
    }
}

/// A principal point far outside the image usually means intrinsics for
/// another resolution; it is not an error (crops can do it), so only warn.
fn warn_far_principal_point(path: &Path, camera: &Camera) {
    let (w, h) = (f64::from(camera.width), f64::from(camera.height));
    let (cx, cy) = (camera.pixel_from_cam[(0, 2)], camera.pixel_from_cam[(1, 2)]);
    if !(-0.5 * w..=1.5 * w).contains(&cx) || !(-0.5 * h..=1.5 * h).contains(&cy) {
        tracing::warn!(
            "{}: principal point ({cx:.1}, {cy:.1}) is far outside the {}x{} image; \
             are the intrinsics for another resolution?",
            path.display(),
            camera.width,
            camera.height
        );
    }
}

/// Decode an image file as 8-bit true RGB. The format is sniffed from the
/// content, so a PNG named `.jpg` still loads.
pub(crate) fn load_rgb(path: &Path) -> Result<RgbImage, NodeError> {
    let reader = ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| NodeError::io(path, e))?;
    let image = reader
        .decode()
        .map_err(|e| NodeError::file(path, format!("cannot decode image: {e}")))?;
    Ok(image.into_rgb8())
}

/// The `p`-th percentile (0..=100) of `sorted` (ascending), interpolating
/// linearly between ranks as numpy's default does. `None` when empty.
pub(crate) fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    let rank = (p / 100.0).clamp(0.0, 1.0) * last as f64;
    let lo = rank.floor() as usize;
    let hi = rank.ceil() as usize;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (rank - lo as f64))
}

/// Peak of the triangulation-angle prior, degrees (colmap2mvsnet `theta0`).
const PRIOR_PEAK_DEG: f64 = 5.0;
/// Spread of the prior below and above the peak, degrees (`sigma1`, `sigma2`):
/// small angles (poor triangulation) are punished much harder than large.
const PRIOR_SIGMA_BELOW_DEG: f64 = 1.0;
const PRIOR_SIGMA_ABOVE_DEG: f64 = 10.0;

/// The weight one shared 3D point adds to a pair's score: a Gaussian in the
/// angle between the rays from the two camera centres to the point.
pub(crate) fn triangulation_weight(angle_deg: f64) -> f64 {
    let sigma = if angle_deg <= PRIOR_PEAK_DEG {
        PRIOR_SIGMA_BELOW_DEG
    } else {
        PRIOR_SIGMA_ABOVE_DEG
    };
    (-(angle_deg - PRIOR_PEAK_DEG).powi(2) / (2.0 * sigma * sigma)).exp()
}

/// The `count` best-scoring neighbours of every view, given the pair scores
/// `scores[i][&j]` (sparse: large scenes share points between few pairs);
/// only pairs with a positive score qualify. Ties keep the lower index
/// first, so the order is deterministic.
pub(crate) fn top_neighbours(scores: &[HashMap<usize, f64>], count: usize) -> Vec<Vec<usize>> {
    scores
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let mut cands: Vec<(usize, f64)> = row
                .iter()
                .filter(|&(&j, &s)| j != i && s > 0.0)
                .map(|(&j, &s)| (j, s))
                .collect();
            cands.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            cands.into_iter().take(count).map(|(j, _)| j).collect()
        })
        .collect()
}

/// The parameters a node gets from its declared defaults, overridden by
/// `set` (a node building another node's settings; tests).
pub(crate) fn with_defaults(
    specs: &[mvsflow_core::ParamSpec],
    set: &[(&str, mvsflow_core::ParamValue)],
) -> mvsflow_core::Params {
    let mut p = mvsflow_core::Params::new();
    for spec in specs {
        if let Some(d) = &spec.default {
            p.insert(spec.name.clone(), d.clone());
        }
    }
    for (name, value) in set {
        p.insert(*name, value.clone());
    }
    p
}

#[cfg(test)]
pub(crate) mod testing {
    //! Helpers for the loaders' tests.

    use std::path::Path;

    use mvsflow_core::{NodeDescriptor, ParamValue, Params};

    /// The validated parameters a node would get: the descriptor's defaults,
    /// overridden by `set`.
    pub fn params(desc: &NodeDescriptor, set: &[(&str, ParamValue)]) -> Params {
        for (name, _) in set {
            assert!(desc.param_spec(name).is_some(), "no parameter `{name}`");
        }
        super::with_defaults(&desc.params, set)
    }

    /// An MVSNet `cam.txt` with `depth` as its depth line.
    pub fn cam_text(
        ext: &nalgebra::Matrix4<f64>,
        k: &nalgebra::Matrix3<f64>,
        depth: &str,
    ) -> String {
        let mut s = String::from("extrinsic\n");
        for r in 0..4 {
            s += &format!(
                "{} {} {} {}\n",
                ext[(r, 0)],
                ext[(r, 1)],
                ext[(r, 2)],
                ext[(r, 3)]
            );
        }
        s += "\nintrinsic\n";
        for r in 0..3 {
            s += &format!("{} {} {}\n", k[(r, 0)], k[(r, 1)], k[(r, 2)]);
        }
        s + "\n" + depth + "\n"
    }

    /// A small image whose pixel colours encode `seed`, saved by extension.
    pub fn write_image(path: &Path, width: u32, height: u32, seed: u8) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        let img =
            image::RgbImage::from_fn(width, height, |x, y| image::Rgb([seed, x as u8, y as u8]));
        img.save(path).unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_interpolates_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 50.0), Some(3.0));
        assert!((percentile(&v, 99.0).unwrap() - 4.96).abs() < 1e-12);
        assert_eq!(percentile(&[7.0], 1.0), Some(7.0));
        assert_eq!(percentile(&[], 1.0), None);
    }

    #[test]
    fn triangulation_prior_peaks_at_five_degrees() {
        assert_eq!(triangulation_weight(5.0), 1.0);
        // Asymmetric: 1 degree below the peak weighs like 10 degrees above.
        assert!((triangulation_weight(4.0) - triangulation_weight(15.0)).abs() < 1e-12);
        assert!(triangulation_weight(1.0) < 1e-3);
    }

    #[test]
    fn top_neighbours_orders_by_score_then_index() {
        let dense = [
            [0.0, 2.0, 2.0, 0.0],
            [2.0, 0.0, 5.0, 0.0],
            [2.0, 5.0, 0.0, 1.0],
            [0.0; 4],
        ];
        let s: Vec<HashMap<usize, f64>> = dense
            .iter()
            .map(|row| row.iter().copied().enumerate().collect())
            .collect();
        let n = top_neighbours(&s, 2);
        assert_eq!(n[0], vec![1, 2]);
        assert_eq!(n[1], vec![2, 0]);
        assert_eq!(n[2], vec![1, 0]);
        assert!(n[3].is_empty());
    }

    #[test]
    fn corrupt_image_error_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("00000000.jpg");
        std::fs::write(&path, b"this is not a jpeg at all").unwrap();
        let err = load_rgb(&path).unwrap_err().to_string();
        assert!(
            err.contains("00000000.jpg") && err.contains("cannot decode image"),
            "{err}"
        );
    }
}
