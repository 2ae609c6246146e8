//! `io.colmap_scene`: a scene from an undistorted COLMAP workspace (`images/`
//! and a sparse model), one item per registered image in name order. Depth
//! ranges and neighbours follow the MVSNet converter `colmap2mvsnet.py`;
//! intrinsics are shifted by half a pixel to the MVSNet convention (formats.md).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PathKind, PortSpec, RunCtx, SourceNode,
};
use nalgebra::{Matrix3, Vector3};

use super::colmap_model::{CameraModel, ColmapCamera, ColmapImage, ColmapModel};
use super::view_select::{
    ItemPlan, ScenePlan, ViewSpec, percentile, top_neighbours, triangulation_weight,
};
use crate::scene::{self, Camera, ViewSet};

pub const NODE_TYPE: &str = "io.colmap_scene";

/// Percentiles of the sparse depths a view sees that bound its depth range
/// (colmap2mvsnet: 1% and 99%, robust to a few outlier points).
const DEPTH_PERCENTILES: (f64, f64) = (1.0, 99.0);

/// Tanks-and-Temples scene scale `s = 400 / depth_min` (cer-mvs-reference.md
/// "Input preparation"); T&T's own depth_min came from COLMAP as here.
const TNT_SCALE_DEPTH: f64 = 400.0;

/// How deep `image_dir` is searched for files the model does not list.
const MAX_IMAGE_DIR_DEPTH: usize = 8;

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(NODE_TYPE, NodeKind::Source, "Load an undistorted COLMAP workspace (images/ and a sparse model)")
            .param(ParamSpec::input_path(
                "dir",
                PathKind::InputDir,
                "COLMAP workspace: images/ and sparse/ (or sparse/0/, or the model files in the folder itself)",
            ))
            .param(ParamSpec::string("image_dir", "images", "Image folder inside `dir`; model image names are relative to it"))
            .param(
                ParamSpec::int("neighbours", 10, "Neighbour views per reference view, best triangulation score first")
                    .range(1.0, 64.0),
            )
            .param(
                ParamSpec::int("min_shared", 1, "Sparse points two views must share to be neighbours (1: any, as colmap2mvsnet)")
                    .range(1.0, 1e9),
            )
            .param(ParamSpec::choice(
                "scale",
                &["unit", "tnt"],
                "unit",
                "Scene scale s: `unit` s = 1; `tnt` s = 400 / the reference view's minimum depth",
            ))
            .output(PortSpec::new("views", scene::VIEW_SET, "A reference view and its neighbours"))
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
        let dir = params.path("dir")?;
        let neighbour_count = params.usize("neighbours")?;
        let min_shared = params.usize("min_shared")?;
        let tnt_scale = match params.str("scale")? {
            "unit" => false,
            "tnt" => true,
            other => {
                return Err(NodeError::msg(format!(
                    "parameter `scale`: unknown rule \"{other}\""
                )));
            }
        };
        let image_dir = dir.join(params.str("image_dir")?);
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
        Ok(Outputs::new().with("views", self.load_item(item)?))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::colmap_model::fixture::{image, model, write_binary, write_text};
    use crate::io::view_select::testing::{params, write_image};
    use mvsflow_core::ParamValue;
    use nalgebra::{Matrix4, Rotation3};

    const D_YAW: f64 = 0.3;

    /// Four views, names sorted a..d but ids not (7, 2, 11, 30): a at x=-1
    /// and b at 0 see 21 points at z = 10..12 (triangulation angle about
    /// 5 degrees, the prior's peak); c at x=6 sees the 11 farthest (about
    /// 30 degrees); d (rotated, SIMPLE_PINHOLE) sees none.
    fn scene_model(distorted: bool) -> ColmapModel {
        let c1 = ColmapCamera {
            id: 1,
            model: CameraModel::PINHOLE,
            width: 8,
            height: 6,
            params: vec![10.0, 10.0, 4.5, 3.5],
        };
        let c5 = if distorted {
            ColmapCamera {
                id: 5,
                model: CameraModel::from_name("OPENCV").unwrap(),
                width: 8,
                height: 6,
                params: vec![12.0, 12.0, 4.5, 3.5, 0.1, 0.0, 0.0, 0.0],
            }
        } else {
            ColmapCamera {
                id: 5,
                model: CameraModel::SIMPLE_PINHOLE,
                width: 8,
                height: 6,
                params: vec![12.0, 4.5, 3.5],
            }
        };
        let yaw = [(D_YAW / 2.0).cos(), 0.0, (D_YAW / 2.0).sin(), 0.0];
        let images = vec![
            image(7, 1, "a.png", [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0]),
            image(2, 1, "b.png", [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
            image(11, 5, "c.png", [1.0, 0.0, 0.0, 0.0], [-6.0, 0.0, 0.0]),
            image(30, 1, "d.png", yaw, [0.0, 0.0, 1.0]),
        ];
        let points: Vec<(u64, [f64; 3], &[u32])> = (0..=20u64)
            .map(|k| {
                let xyz = [
                    0.1 * (k % 3) as f64 - 0.1,
                    0.05 * (k % 2) as f64,
                    10.0 + 0.1 * k as f64,
                ];
                let seen: &[u32] = if k >= 10 { &[7, 2, 11] } else { &[7, 2] };
                (1000 + 3 * k, xyz, seen)
            })
            .collect();
        model(vec![c1, c5], images, &points)
    }

    enum Layout {
        Text(&'static str),
        Binary(&'static str),
    }

    fn workspace(layout: Layout, distorted: bool) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let m = scene_model(distorted);
        match layout {
            Layout::Text(sub) => write_text(&dir.path().join(sub), &m),
            Layout::Binary(sub) => write_binary(&dir.path().join(sub), &m),
        }
        for (i, name) in ["a", "b", "c", "d"].iter().enumerate() {
            write_image(
                &dir.path().join(format!("images/{name}.png")),
                8,
                6,
                i as u8,
            );
        }
        dir
    }

    fn open(dir: &Path, set: &[(&str, ParamValue)]) -> Result<ColmapScene, NodeError> {
        let mut all = vec![("dir", ParamValue::Path(dir.to_path_buf()))];
        all.extend(set.iter().cloned());
        ColmapScene::open(&params(&Factory.descriptor(), &all))
    }

    fn neighbour_names(scene: &ColmapScene, item: usize) -> Vec<String> {
        let set = scene.load_item(&scene.items()[item]).unwrap();
        set.neighbours.iter().map(|v| v.name.clone()).collect()
    }

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9
    }

    #[test]
    fn loads_cameras_depths_and_neighbours_in_every_layout() {
        for layout in [
            Layout::Text("sparse"),
            Layout::Binary("sparse"),
            Layout::Binary("sparse/0"),
            Layout::Text(""),
        ] {
            let dir = workspace(layout, false);
            let scene = open(dir.path(), &[]).unwrap();
            let names: Vec<&str> = scene.items().iter().map(|k| k.name.as_str()).collect();
            assert_eq!(names, ["a", "b", "c", "d"]);

            let a = scene.load_item(&scene.items()[0]).unwrap();
            let k = a.reference.camera.pixel_from_cam;
            assert_eq!(
                k,
                Matrix3::new(10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0),
                "cx, cy shifted by -0.5"
            );
            let mut pose = Matrix4::identity();
            pose[(0, 3)] = 1.0;
            assert_eq!(a.reference.camera.cam_from_world, pose);
            assert_eq!(
                (a.reference.camera.width, a.reference.camera.height),
                (8, 6)
            );
            assert_eq!(a.reference.index, 0);
            assert_eq!(a.scale, 1.0);
            // 21 depths 10.0, 10.1, ..., 12.0: numpy percentiles 1 and 99.
            assert!(
                close(a.reference.depth_range.unwrap(), (10.02, 11.98)),
                "{:?}",
                a.reference.depth_range
            );

            let c = scene.load_item(&scene.items()[2]).unwrap();
            assert_eq!(
                c.reference.camera.pixel_from_cam,
                Matrix3::new(12.0, 0.0, 4.0, 0.0, 12.0, 3.0, 0.0, 0.0, 1.0)
            );
            assert!(close(c.reference.depth_range.unwrap(), (11.01, 11.99)));

            let d = scene.load_item(&scene.items()[3]).unwrap();
            let r = Rotation3::from_axis_angle(&Vector3::y_axis(), D_YAW);
            let pose = d.reference.camera.cam_from_world;
            assert!((pose.fixed_view::<3, 3>(0, 0) - r.matrix()).abs().max() < 1e-12);
            assert_eq!(pose.fixed_view::<3, 1>(0, 3), Vector3::new(0.0, 0.0, 1.0));
            assert!(
                close(d.reference.depth_range.unwrap(), (10.02, 11.99)),
                "scene-wide range"
            );
            assert!(d.neighbours.is_empty());

            assert_eq!(neighbour_names(&scene, 0), ["b", "c"]);
            assert_eq!(neighbour_names(&scene, 1), ["a", "c"]);
            assert_eq!(
                neighbour_names(&scene, 2),
                ["b", "a"],
                "the smaller angle scores higher above 5 degrees"
            );
            assert!(scene.skipped_images().is_empty() && scene.unlisted_files().is_empty());
        }
    }

    #[test]
    fn neighbour_count_min_shared_and_tnt_scale() {
        let dir = workspace(Layout::Binary("sparse"), false);
        let scene = open(dir.path(), &[("neighbours", ParamValue::Int(1))]).unwrap();
        assert_eq!(neighbour_names(&scene, 0), ["b"]);
        // a and b share 21 points, each of them shares only 11 with c.
        let scene = open(dir.path(), &[("min_shared", ParamValue::Int(12))]).unwrap();
        assert_eq!(neighbour_names(&scene, 0), ["b"]);
        assert!(neighbour_names(&scene, 2).is_empty());
        let scene = open(dir.path(), &[("scale", ParamValue::Str("tnt".into()))]).unwrap();
        let a = scene.load_item(&scene.items()[0]).unwrap();
        assert!((a.scale - 400.0 / 10.02).abs() < 1e-9);
    }

    #[test]
    fn distorted_camera_is_rejected() {
        let dir = workspace(Layout::Text("sparse"), true);
        let e = open(dir.path(), &[]).err().unwrap().to_string();
        assert!(
            e.ends_with(
                "camera 5 uses OPENCV (distorted); undistort first with `colmap image_undistorter`"
            ),
            "{e}"
        );
    }

    #[test]
    fn missing_and_unlisted_images_are_skipped() {
        let dir = workspace(Layout::Binary("sparse"), false);
        fs::remove_file(dir.path().join("images/c.png")).unwrap();
        write_image(&dir.path().join("images/extra/e.png"), 8, 6, 9);
        let scene = open(dir.path(), &[]).unwrap();
        let names: Vec<&str> = scene.items().iter().map(|k| k.name.as_str()).collect();
        assert_eq!(names, ["a", "b", "d"]);
        assert_eq!(scene.skipped_images(), ["c.png"]);
        assert_eq!(scene.unlisted_files(), ["extra/e.png"]);
        assert_eq!(neighbour_names(&scene, 0), ["b"]);
        assert_eq!(
            scene.load_item(&scene.items()[2]).unwrap().reference.index,
            2
        );

        for n in ["a", "b", "d"] {
            fs::remove_file(dir.path().join(format!("images/{n}.png"))).unwrap();
        }
        let e = open(dir.path(), &[]).err().unwrap().to_string();
        assert!(e.contains("none of the 4 images of the model"), "{e}");
    }

    #[test]
    fn image_size_must_match_its_camera() {
        let dir = workspace(Layout::Text("sparse"), false);
        write_image(&dir.path().join("images/b.png"), 16, 12, 0);
        let scene = open(dir.path(), &[]).unwrap();
        let e = scene.load_item(&scene.items()[1]).unwrap_err().to_string();
        assert!(
            e.contains("b.png: image is 16x12, but its camera says 8x6"),
            "{e}"
        );
    }

    #[test]
    fn truncated_model_and_missing_folders() {
        let dir = workspace(Layout::Binary("sparse"), false);
        let cams = dir.path().join("sparse/cameras.bin");
        let b = fs::read(&cams).unwrap();
        fs::write(&cams, &b[..57]).unwrap();
        let e = open(dir.path(), &[]).err().unwrap().to_string();
        assert!(
            e.ends_with("cameras.bin: truncated at byte 57 (camera 1 of 2)"),
            "{e}"
        );

        fs::remove_dir_all(dir.path().join("images")).unwrap();
        let e = open(dir.path(), &[]).err().unwrap().to_string();
        assert!(e.contains("images: image folder not found"), "{e}");
    }

    #[test]
    fn output_names_from_image_paths() {
        assert_eq!(item_name("IMG_0001.JPG"), "IMG_0001");
        assert_eq!(item_name("cam0/0001.png"), "cam0_0001");
        assert_eq!(item_name("a.b.jpg"), "a.b");
    }
}
