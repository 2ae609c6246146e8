//! `io.colmap_scene`: a scene from an undistorted COLMAP workspace (`images/`
//! and a sparse model), one item per registered image in name order. Depth
//! ranges and neighbours follow the MVSNet converter `colmap2mvsnet.py`;
//! intrinsics are shifted by half a pixel to the MVSNet convention (docs/formats.md).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use mvsflow_core::param::InputDir;
use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs, Params,
    Port, RunCtx, SourceNode,
};
use nalgebra::{Matrix3, Vector3};

use super::view_select::{
    ItemPlan, ScenePlan, ViewSpec, percentile, top_neighbours, triangulation_weight,
};
use crate::formats::colmap::{CameraModel, ColmapCamera, ColmapImage, ColmapModel};
use crate::scene::{Camera, ScaleRule, ViewSet};

#[cfg(test)]
mod tests;

const VIEWS: Port<ViewSet> = Port::new("views", "A reference view and its neighbours");

pub const NODE_TYPE: &str = "io.colmap_scene";

/// Percentiles of the sparse depths a view sees that bound its depth range
/// (colmap2mvsnet: 1% and 99%, robust to a few outlier points).
const DEPTH_PERCENTILES: (f64, f64) = (1.0, 99.0);

/// Tanks-and-Temples scene scale `s = 400 / depth_min` (docs/reproduction.md
/// "Input preparation"); T&T's own depth_min came from COLMAP as here.
const TNT_SCALE_DEPTH: f64 = 400.0;

/// How deep `image_dir` is searched for files the model does not list.
const MAX_IMAGE_DIR_DEPTH: usize = 8;

mvsflow_core::node_params! {
    /// Parameters of this node type.
    pub struct ColmapSceneParams {
        /// COLMAP workspace: images/ and sparse/ (or sparse/0/, or the model files in the folder itself)
        pub dir: InputDir;
        /// Image folder inside `dir`; model image names are relative to it
        pub image_dir: String = "images";
        /// Neighbour views per reference view, best triangulation score first
        pub neighbours: usize = 10, in [1.0, 64.0];
        /// Sparse points two views must share to be neighbours (1: any, as colmap2mvsnet)
        pub min_shared: usize = 1, in [1.0, 1e9];
        /// Scene scale s: `unit` s = 1; `tnt` s = 400 / the reference view's minimum depth
        pub scale: ScaleRule = ScaleRule::Unit;
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            NODE_TYPE,
            NodeKind::Source,
            "Load an undistorted COLMAP workspace (images/ and a sparse model)",
        )
        .params(ColmapSceneParams::specs())
        .output(VIEWS.spec())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Source(Box::new(ColmapScene::open(params)?)))
    }
}

pub struct ColmapScene {
    plan: ScenePlan,
    /// Model images whose file is missing (skipped, with a warning).
    skipped: Vec<String>,
    /// Files in the image folder that the model does not list.
    unlisted: Vec<String>,
}

impl ColmapScene {
    /// Read the model, select neighbours and depth ranges, and check the
    /// cameras; images are decoded only by `load_item`.
    pub fn open(params: &Params) -> Result<Self, NodeError> {
        let p = ColmapSceneParams::from_params(params)?;
        let dir = p.dir.path();
        let neighbour_count = p.neighbours;
        let min_shared = p.min_shared;
        let tnt_scale = p.scale == ScaleRule::TanksAndTemples;
        let image_dir = dir.join(p.image_dir.as_str());
        if !image_dir.is_dir() {
            return Err(NodeError::file(
                &image_dir,
                "image folder not found; a COLMAP workspace has images/ beside sparse/ (set `image_dir` if yours is named differently)",
            ));
        }
        let model_dir = ColmapModel::find(dir)?;
        let model = ColmapModel::read(&model_dir)?;

        let mut images: Vec<&ColmapImage> = model.images.values().collect();
        images.sort_by(|a, b| a.name.cmp(&b.name));
        let listed: BTreeSet<&str> = images.iter().map(|i| i.name.as_str()).collect();
        let mut skipped = vec![];
        images.retain(|image| {
            let present = image_dir.join(&image.name).is_file();
            if !present {
                tracing::warn!(
                    "{}: image {} `{}` has no file in {}; skipped",
                    model_dir.display(),
                    image.id,
                    image.name,
                    image_dir.display()
                );
                skipped.push(image.name.clone());
            }
            present
        });
        if images.is_empty() {
            return Err(NodeError::file(
                &image_dir,
                format!(
                    "none of the {} images of the model in {} is here",
                    model.images.len(),
                    model_dir.display()
                ),
            ));
        }
        let mut unlisted = vec![];
        list_files(&image_dir, "", MAX_IMAGE_DIR_DEPTH, &mut unlisted);
        unlisted.retain(|f| !listed.contains(f.as_str()));
        for f in &unlisted {
            tracing::warn!(
                "{}: `{f}` is not in the COLMAP model; ignored",
                image_dir.display()
            );
        }

        let mut names = BTreeMap::new();
        let mut views = Vec::with_capacity(images.len());
        for (index, image) in images.iter().enumerate() {
            let name = item_name(&image.name);
            if let Some(other) = names.insert(name.clone(), &image.name) {
                return Err(NodeError::file(
                    &image_dir,
                    format!(
                        "images `{other}` and `{}` would both write outputs named `{name}`",
                        image.name
                    ),
                ));
            }
            views.push(ViewSpec {
                index,
                name,
                image_path: image_dir.join(&image.name),
                camera: network_camera(&model_dir, &model, image)?,
                depth_range: None,
            });
        }
        let observed: Vec<Vec<u64>> = images
            .iter()
            .map(|image| {
                let mut ids: Vec<u64> = image
                    .observed_points()
                    .filter(|id| model.points.contains_key(id))
                    .collect();
                ids.sort_unstable();
                ids.dedup();
                ids
            })
            .collect();
        let dangling: usize = images
            .iter()
            .map(|i| {
                i.observed_points()
                    .filter(|id| !model.points.contains_key(id))
                    .count()
            })
            .sum();
        if dangling > 0 {
            tracing::warn!(
                "{}: {dangling} observations name 3D points the model lacks; ignored",
                model_dir.display()
            );
        }

        set_depth_ranges(&mut views, &observed, &model);
        let neighbours = select_neighbours(&views, &observed, &model, min_shared, neighbour_count);
        let mut items = Vec::with_capacity(views.len());
        for (reference, neighbours) in neighbours.into_iter().enumerate() {
            let view = &views[reference];
            if neighbours.is_empty() {
                tracing::warn!(
                    "{}: view `{}` shares no sparse points with any other view; it has no neighbours",
                    model_dir.display(),
                    view.name
                );
            }
            let scale = match (tnt_scale, view.depth_range) {
                (false, _) => 1.0,
                (true, Some((depth_min, _))) => TNT_SCALE_DEPTH / depth_min,
                (true, None) => {
                    return Err(NodeError::file(
                        &model_dir,
                        format!(
                            "scale = \"tnt\" needs a minimum depth, but no view of the model sees any sparse point (view `{}`)",
                            view.name
                        ),
                    ));
                }
            };
            items.push(ItemPlan {
                reference,
                neighbours,
                scale,
            });
        }
        tracing::info!(
            "{}: {} views ({} skipped)",
            model_dir.display(),
            views.len(),
            skipped.len()
        );
        Ok(ColmapScene {
            plan: ScenePlan::new(views, items),
            skipped,
            unlisted,
        })
    }

    /// The view set of one item (what `load` emits).
    pub fn load_item(&self, item: &ItemKey) -> Result<ViewSet, NodeError> {
        self.plan.load_item(item)
    }

    pub fn skipped_images(&self) -> &[String] {
        &self.skipped
    }

    pub fn unlisted_files(&self) -> &[String] {
        &self.unlisted
    }
}

impl SourceNode for ColmapScene {
    fn items(&self) -> &[ItemKey] {
        &self.plan.keys
    }

    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        Ok(Outputs::new().with(VIEWS, self.load_item(item)?))
    }
}

/// Output name of an image: its path relative to the image folder without
/// the extension, `/` replaced by `_` (the file stem for a flat folder).
fn item_name(image_name: &str) -> String {
    let path = Path::new(image_name);
    let stem = path.with_extension("");
    stem.to_string_lossy().replace(['/', '\\'], "_")
}

/// Relative paths (with `/`) of the files under `dir`, `depth` levels deep.
fn list_files(dir: &Path, prefix: &str, depth: usize, out: &mut Vec<String>) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for path in entries {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let rel = format!("{prefix}{name}");
        if path.is_dir() {
            if depth > 0 {
                list_files(&path, &format!("{rel}/"), depth - 1, out);
            }
        } else {
            out.push(rel);
        }
    }
}

/// The camera the network sees: COLMAP's K with the principal point moved
/// half a pixel (COLMAP puts pixel centres at +0.5, MVSNet at integers).
fn network_camera(
    model_dir: &Path,
    model: &ColmapModel,
    image: &ColmapImage,
) -> Result<Camera, NodeError> {
    let err = |msg: String| NodeError::file(model_dir, msg);
    let cam: &ColmapCamera = model.cameras.get(&image.camera_id).ok_or_else(|| {
        err(format!(
            "image {} `{}` uses camera {}, which the model lacks",
            image.id, image.name, image.camera_id
        ))
    })?;
    // Both readers check each camera has its model's parameter count.
    let p = &cam.params;
    let (fx, fy, cx, cy) = match cam.model {
        CameraModel::SIMPLE_PINHOLE => (p[0], p[0], p[1], p[2]),
        CameraModel::PINHOLE => (p[0], p[1], p[2], p[3]),
        other => {
            return Err(err(format!(
                "camera {} uses {} (distorted); undistort first with `colmap image_undistorter`",
                cam.id, other.name
            )));
        }
    };
    let size = |v: u64| u32::try_from(v).ok().filter(|&v| v > 0);
    let (Some(width), Some(height)) = (size(cam.width), size(cam.height)) else {
        return Err(err(format!(
            "camera {} has an impossible size {}x{}",
            cam.id, cam.width, cam.height
        )));
    };
    if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
        return Err(err(format!(
            "camera {} has invalid intrinsics {p:?}",
            cam.id
        )));
    }
    let cam_from_world = image.cam_from_world().ok_or_else(|| {
        err(format!(
            "image {} `{}` has an invalid pose (zero or non-finite quaternion or translation)",
            image.id, image.name
        ))
    })?;
    Ok(Camera {
        pixel_from_cam: Matrix3::new(fx, 0.0, cx - 0.5, 0.0, fy, cy - 0.5, 0.0, 0.0, 1.0),
        cam_from_world,
        width,
        height,
    })
}

fn point(model: &ColmapModel, id: u64) -> Vector3<f64> {
    // `observed` holds only ids present in the model.
    let [x, y, z] = model.points[&id].xyz;
    Vector3::new(x, y, z)
}

/// Each view's depth range: the 1st and 99th percentile of the depths of
/// the sparse points it sees. Views that see none get the scene-wide range
/// (the lowest minimum and highest maximum of the other views).
fn set_depth_ranges(views: &mut [ViewSpec], observed: &[Vec<u64>], model: &ColmapModel) {
    for (view, ids) in views.iter_mut().zip(observed) {
        let mut depths: Vec<f64> = ids
            .iter()
            .map(|&id| view.camera.point_in_cam(&point(model, id)).z)
            .filter(|z| *z > 0.0 && z.is_finite())
            .collect();
        depths.sort_by(f64::total_cmp);
        let lo = percentile(&depths, DEPTH_PERCENTILES.0);
        let hi = percentile(&depths, DEPTH_PERCENTILES.1);
        if let (Some(lo), Some(hi)) = (lo, hi)
            && hi > lo
        {
            tracing::info!(
                "view `{}`: depth range {lo:.4} .. {hi:.4} from {} sparse points",
                view.name,
                depths.len()
            );
            view.depth_range = Some((lo, hi));
        }
    }
    let scene = views
        .iter()
        .filter_map(|v| v.depth_range)
        .reduce(|(lo, hi), (l, h)| (lo.min(l), hi.max(h)));
    for view in views.iter_mut().filter(|v| v.depth_range.is_none()) {
        match scene {
            Some((lo, hi)) => tracing::warn!(
                "view `{}` sees too few sparse points for a depth range; using the scene's {lo:.4} .. {hi:.4}",
                view.name
            ),
            None => tracing::warn!(
                "view `{}`: no view sees sparse points, so there is no depth range",
                view.name
            ),
        }
        view.depth_range = scene;
    }
}

/// colmap2mvsnet's view selection: a pair's score is the sum, over the 3D
/// points both views see, of the triangulation-angle prior of the angle
/// between the rays from the two camera centres to the point.
fn select_neighbours(
    views: &[ViewSpec],
    observed: &[Vec<u64>],
    model: &ColmapModel,
    min_shared: usize,
    count: usize,
) -> Vec<Vec<usize>> {
    let centers: Vec<Vector3<f64>> = views.iter().map(|v| v.camera.center()).collect();
    let mut seen_by: HashMap<u64, Vec<usize>> = HashMap::new();
    for (i, ids) in observed.iter().enumerate() {
        for &id in ids {
            seen_by.entry(id).or_default().push(i);
        }
    }
    // (score, shared point count) per ordered pair.
    let mut pairs: Vec<HashMap<usize, (f64, usize)>> = vec![HashMap::new(); views.len()];
    for (&id, viewers) in &seen_by {
        let p = point(model, id);
        for (k, &a) in viewers.iter().enumerate() {
            for &b in &viewers[k + 1..] {
                let (ra, rb) = (centers[a] - p, centers[b] - p);
                let cos = ra.dot(&rb) / (ra.norm() * rb.norm());
                // Rounding can push |cos| past 1 for parallel rays.
                let angle_deg = cos.clamp(-1.0, 1.0).acos().to_degrees();
                let w = if angle_deg.is_finite() {
                    triangulation_weight(angle_deg)
                } else {
                    0.0
                };
                for (x, y) in [(a, b), (b, a)] {
                    let e = pairs[x].entry(y).or_insert((0.0, 0));
                    e.0 += w;
                    e.1 += 1;
                }
            }
        }
    }
    let scores: Vec<HashMap<usize, f64>> = pairs
        .into_iter()
        .map(|row| {
            row.into_iter()
                .filter(|(_, (_, n))| *n >= min_shared)
                .map(|(j, (s, _))| (j, s))
                .collect()
        })
        .collect();
    top_neighbours(&scores, count)
}
