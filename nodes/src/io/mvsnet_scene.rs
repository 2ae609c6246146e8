//! `io.mvsnet_scene`: a scene in the MVSNet folder layout (DTU, Tanks and
//! Temples, BlendedMVS): `images/%08d.jpg`, `cams/%08d_cam.txt`, `pair.txt`
//! (docs/formats.md), one item per `pair.txt` reference view, with the scene-scale
//! rule of docs/reproduction.md.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use mvsflow_core::param::InputDir;
use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs, Params,
    Port, RunCtx, SourceNode,
};

use super::view_select::{ItemPlan, ScenePlan, ViewSpec};
use crate::formats::mvsnet::{depth_file, extend_neighbours, parse_cam, parse_pair};
use crate::scene::{DepthMap, ScaleRule, ViewSet};

const VIEWS: Port<ViewSet> = Port::new("views", "A reference view and its neighbours");
const DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "Ground-truth depth of the reference view (only with `depth`; training, evaluation)",
);

pub const NODE_TYPE: &str = "io.mvsnet_scene";

/// Tanks-and-Temples scene scale: `s = TNT_SCALE_DEPTH / depth_min` of the
/// reference view (docs/reproduction.md).
const TNT_SCALE_DEPTH: f64 = 400.0;

/// Image extensions tried for `%08d`, in order (the datasets ship `.jpg`).
const IMAGE_EXTENSIONS: [&str; 3] = ["jpg", "png", "jpeg"];

mvsflow_core::node_params! {
    /// Parameters of this node type.
    pub struct MvsnetSceneParams {
        /// Scene folder holding images/, cams/ and pair.txt
        pub dir: InputDir;
        /// Neighbour views per reference view, in pair.txt order (fewer if its list is shorter)
        pub neighbours: usize = 10, in [1.0, 64.0];
        /// Scene scale s: `unit` s = 1 (DTU, mm); `tnt` s = 400 / DEPTH_MIN of the reference cam.txt
        pub scale: ScaleRule = ScaleRule::Unit;
        /// Image folder inside `dir` (%08d.jpg or .png)
        pub image_dir: String = "images";
        /// Camera folder inside `dir` (%08d_cam.txt)
        pub cam_dir: String = "cams";
        /// View-selection file inside `dir`
        pub pair_file: String = "pair.txt";
        /// When a pair.txt list is shorter than `neighbours` (T&T lists 10; the paper uses 15 and 25): none, or append the neighbours' own lists in rank order
        pub extend: Extend = Extend::None;
        /// Ground-truth depth PFM of a view inside `dir`, `{id}` = view id, `{id:04}` / `{id:08}` zero-padded (DTU training: `Depths/scan1_train/depth_map_{id:04}.pfm`; BlendedMVS: `rendered_depth_maps/{id:08}.pfm`); "" = none
        pub depth: String = "";
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            NODE_TYPE,
            NodeKind::Source,
            "Load an MVSNet-layout scene (images/, cams/, pair.txt)",
        )
        .params(MvsnetSceneParams::specs())
        .output(VIEWS.spec())
        .output(DEPTH.spec())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Source(Box::new(MvsnetScene::open(params)?)))
    }
}

mvsflow_core::param_enum! {
    /// What a `pair.txt` list shorter than `neighbours` becomes.
    pub enum Extend {
        None = "none",
        NeighboursOfNeighbours = "neighbours-of-neighbours",
    }
}

pub struct MvsnetScene {
    plan: ScenePlan,
    dir: std::path::PathBuf,
    /// The `depth` template ("" = none).
    depth: String,
}

impl MvsnetScene {
    /// Parse `pair.txt` and every camera it names, and check every image
    /// exists; images are decoded only by `load_item`.
    pub fn open(params: &Params) -> Result<Self, NodeError> {
        let p = MvsnetSceneParams::from_params(params)?;
        let dir = p.dir.path();
        let neighbour_count = p.neighbours;
        let scale_rule = p.scale;
        let image_dir = existing_dir(dir, p.image_dir.as_str(), "image_dir", "images/%08d.jpg")?;
        let cam_dir = existing_dir(dir, p.cam_dir.as_str(), "cam_dir", "cams/%08d_cam.txt")?;
        let pair_path = dir.join(p.pair_file.as_str());
        let pair_text = fs::read_to_string(&pair_path).map_err(|e| NodeError::io(&pair_path, e))?;
        let mut entries = parse_pair(&pair_path, &pair_text)?;
        if p.extend == Extend::NeighboursOfNeighbours {
            extend_neighbours(&mut entries, neighbour_count);
        }

        // Every view pair.txt names, with the first line naming it (for errors).
        let mut named: BTreeMap<usize, usize> = BTreeMap::new();
        for e in &entries {
            named.entry(e.reference).or_insert(e.line);
            for &(id, _) in e.neighbours.iter().take(neighbour_count) {
                named.entry(id).or_insert(e.line + 1);
            }
        }
        let mut views = Vec::with_capacity(named.len());
        let mut depth_min = Vec::with_capacity(named.len());
        let mut position = BTreeMap::new();
        for (&id, &line) in &named {
            let name = format!("{id:08}");
            let cam_path = cam_dir.join(format!("{name}_cam.txt"));
            if !cam_path.is_file() {
                return Err(NodeError::at_line(
                    &pair_path,
                    line,
                    format!("view {id} has no camera file {}", cam_path.display()),
                ));
            }
            let image_path = find_image(&image_dir, &name).ok_or_else(|| {
                NodeError::file(
                    image_dir.join(format!("{name}.jpg")),
                    format!(
                        "image of view {id} not found (also tried .png, .jpeg); {}:{line} names this view",
                        pair_path.display()
                    ),
                )
            })?;
            let cam_text =
                fs::read_to_string(&cam_path).map_err(|e| NodeError::io(&cam_path, e))?;
            let cam = parse_cam(&cam_path, &cam_text)?;
            position.insert(id, views.len());
            depth_min.push(cam.depth_min);
            views.push(ViewSpec {
                index: id,
                name,
                image_path,
                camera: cam.camera(),
                depth_range: Some(cam.depth_range),
            });
        }

        // `position` holds every reference and every neighbour taken (it was
        // filled from `named`), so the lookups below cannot miss.
        let items = entries
            .iter()
            .map(|e| {
                let reference = position[&e.reference];
                let neighbours = e
                    .neighbours
                    .iter()
                    .take(neighbour_count)
                    .map(|(id, _)| position[id])
                    .collect();
                let scale = match scale_rule {
                    ScaleRule::Unit => 1.0,
                    ScaleRule::TanksAndTemples => TNT_SCALE_DEPTH / depth_min[reference],
                };
                ItemPlan {
                    reference,
                    neighbours,
                    scale,
                }
            })
            .collect();
        tracing::info!(
            "{}: {} reference views, {} views in all",
            dir.display(),
            entries.len(),
            views.len()
        );
        let depth = p.depth.as_str().to_string();
        if !depth.is_empty() && !depth.contains("{id") {
            return Err(NodeError::msg(format!(
                "parameter `depth` = \"{depth}\" names no view: write `{{id}}`, `{{id:04}}` or `{{id:08}}` where the view id goes"
            )));
        }
        Ok(MvsnetScene {
            plan: ScenePlan::new(views, items),
            dir: dir.to_path_buf(),
            depth,
        })
    }

    /// The view set of one item (what `load` emits).
    pub fn load_item(&self, item: &ItemKey) -> Result<ViewSet, NodeError> {
        self.plan.load_item(item)
    }
}

impl SourceNode for MvsnetScene {
    fn items(&self) -> &[ItemKey] {
        &self.plan.keys
    }

    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        let views = self.load_item(item)?;
        if self.depth.is_empty() {
            return Ok(Outputs::new().with(VIEWS, views));
        }
        let path = self
            .dir
            .join(depth_file(&self.depth, views.reference.index));
        let depth = crate::formats::pfm::read_pfm(&path)?;
        let (w, h) = (views.reference.camera.width, views.reference.camera.height);
        if crate::scene::resolution_scale((depth.width, depth.height), (w, h)).is_none() {
            return Err(NodeError::file(
                &path,
                format!(
                    "ground-truth depth is {}x{} but image {} is {w}x{h}: not the same view at another resolution",
                    depth.width, depth.height, views.reference.name
                ),
            ));
        }
        Ok(Outputs::new().with(VIEWS, views).with(DEPTH, depth))
    }
}

fn existing_dir(dir: &Path, rel: &str, param: &str, layout: &str) -> Result<PathBuf, NodeError> {
    let path = dir.join(rel);
    if path.is_dir() {
        Ok(path)
    } else {
        Err(NodeError::file(
            &path,
            format!(
                "folder not found; an MVSNet scene has {layout} (set `{param}` if yours is named differently)"
            ),
        ))
    }
}

fn find_image(image_dir: &Path, name: &str) -> Option<PathBuf> {
    IMAGE_EXTENSIONS
        .iter()
        .map(|ext| image_dir.join(format!("{name}.{ext}")))
        .find(|p| p.is_file())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::view_select::testing::{cam_text, params, write_image};
    use mvsflow_core::ParamValue;
    use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

    fn k() -> Matrix3<f64> {
        Matrix3::new(10.0, 0.0, 4.0, 0.0, 10.0, 3.0, 0.0, 0.0, 1.0)
    }

    fn pose(yaw: f64, tx: f64) -> Matrix4<f64> {
        let r = Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        m[(0, 3)] = tx;
        m[(2, 3)] = 2.0;
        m
    }

    const PAIR: &str = "3\n0\n2 2 10.0 1 5.0\n1\n2 0 9.0 2 3.0\n2\n1 0 4.0\n";

    /// A valid 3-view scene: views 0 and 1 as .jpg, view 2 as .png, 8x6.
    fn fixture() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        fs::create_dir_all(d.join("cams")).unwrap();
        for (id, depth) in [(0, "2.0 0.01 192 4.0"), (1, "425.0 2.5"), (2, "0.5 8.0")] {
            let ext = pose(0.1 * id as f64, -0.2 * id as f64);
            fs::write(
                d.join(format!("cams/{id:08}_cam.txt")),
                cam_text(&ext, &k(), depth),
            )
            .unwrap();
            let ext = if id == 2 { "png" } else { "jpg" };
            write_image(
                &d.join(format!("images/{id:08}.{ext}")),
                8,
                6,
                id as u8 * 50,
            );
        }
        fs::write(d.join("pair.txt"), PAIR).unwrap();
        dir
    }

    fn open(dir: &Path, set: &[(&str, ParamValue)]) -> Result<MvsnetScene, NodeError> {
        let mut all = vec![("dir", ParamValue::Path(dir.to_path_buf()))];
        all.extend(set.iter().cloned());
        MvsnetScene::open(&params(&Factory.descriptor(), &all))
    }

    fn err(dir: &Path) -> String {
        open(dir, &[]).err().expect("expected an error").to_string()
    }

    #[test]
    fn loads_cameras_neighbours_and_images() {
        let dir = fixture();
        let scene = open(dir.path(), &[]).unwrap();
        let names: Vec<&str> = scene.items().iter().map(|k| k.name.as_str()).collect();
        assert_eq!(names, ["00000000", "00000001", "00000002"]);

        let set = scene.load_item(&scene.items()[0]).unwrap();
        assert_eq!(set.scale, 1.0);
        assert_eq!(set.reference.index, 0);
        let order: Vec<usize> = set.neighbours.iter().map(|v| v.index).collect();
        assert_eq!(order, [2, 1], "pair.txt order");
        assert_eq!(set.reference.camera.pixel_from_cam, k());
        assert!(
            (set.reference.camera.cam_from_world - pose(0.0, 0.0))
                .abs()
                .max()
                < 1e-12
        );
        assert!(
            (set.neighbours[0].camera.cam_from_world - pose(0.2, -0.4))
                .abs()
                .max()
                < 1e-12
        );
        assert_eq!(
            (set.reference.camera.width, set.reference.camera.height),
            (8, 6)
        );
        assert_eq!(set.reference.depth_range, Some((2.0, 4.0)));
        // View 2 is a PNG: exact pixels.
        assert_eq!(set.neighbours[0].image.get_pixel(3, 2).0, [100, 3, 2]);

        // A neighbour in use is shared, not decoded again.
        let set1 = scene.load_item(&scene.items()[1]).unwrap();
        assert!(std::sync::Arc::ptr_eq(&set1.reference, &set.neighbours[1]));

        let one = open(dir.path(), &[("neighbours", ParamValue::Int(1))]).unwrap();
        let set = one.load_item(&one.items()[1]).unwrap();
        assert_eq!(
            set.neighbours.iter().map(|v| v.index).collect::<Vec<_>>(),
            [0]
        );
    }

    #[test]
    fn tnt_scale_is_400_over_reference_depth_min() {
        let dir = fixture();
        let scene = open(dir.path(), &[("scale", ParamValue::Str("tnt".into()))]).unwrap();
        let s: Vec<f64> = scene
            .items()
            .iter()
            .map(|i| scene.load_item(i).unwrap().scale)
            .collect();
        assert_eq!(s, [400.0 / 2.0, 400.0 / 425.0, 400.0 / 0.5]);
    }

    #[test]
    fn depth_line_variants() {
        let p = Path::new("cam.txt");
        let range = |depth: &str| {
            parse_cam(p, &cam_text(&pose(0.0, 0.0), &k(), depth)).map(|c| c.depth_range)
        };
        assert_eq!(range("2 0.01 192 4").unwrap(), (2.0, 4.0));
        assert_eq!(range("2 0.5 5").unwrap(), (2.0, 4.0));
        assert_eq!(
            range("425 2.5").unwrap(),
            (425.0, 425.0 + 191.0 * 2.5),
            "DTU: min + interval"
        );
        assert_eq!(range("0.5 8").unwrap(), (0.5, 8.0), "min + max");
        let e = range("0 1 2 3 4").unwrap_err().to_string();
        assert!(
            e.contains("cam.txt:12") && e.contains("expected 2 to 4 numbers"),
            "{e}"
        );
        let e = range("-1 5").unwrap_err().to_string();
        assert!(e.contains("DEPTH_MIN must be a positive depth"), "{e}");
        let e = range("2 1 1 1").unwrap_err().to_string();
        assert!(e.contains("is empty"), "{e}");
    }

    #[test]
    fn missing_image_folder() {
        let dir = fixture();
        fs::remove_dir_all(dir.path().join("images")).unwrap();
        let e = err(dir.path());
        assert!(
            e.contains("images: folder not found") && e.contains("image_dir"),
            "{e}"
        );
    }

    #[test]
    fn missing_image_of_a_view() {
        let dir = fixture();
        fs::remove_file(dir.path().join("images/00000002.png")).unwrap();
        let e = err(dir.path());
        assert!(
            e.contains("00000002.jpg: image of view 2 not found") && e.contains("pair.txt:3"),
            "{e}"
        );
    }

    #[test]
    fn cam_with_too_few_numbers() {
        let dir = fixture();
        let short = "extrinsic\n1 0 0 0\n0 1 0 0\n\nintrinsic\n10 0 4\n";
        fs::write(dir.path().join("cams/00000001_cam.txt"), short).unwrap();
        let e = err(dir.path());
        assert!(
            e.contains("00000001_cam.txt:1: expected 16 extrinsic numbers + 9 intrinsic numbers, found 8 + 3 = 11"),
            "{e}"
        );
    }

    #[test]
    fn cam_with_a_word_for_a_number() {
        let dir = fixture();
        let text = cam_text(&pose(0.0, 0.0), &k(), "2 4").replace("10 0 4", "10 zero 4");
        fs::write(dir.path().join("cams/00000000_cam.txt"), text).unwrap();
        let e = err(dir.path());
        assert!(
            e.contains("00000000_cam.txt:8: expected a number, found `zero`"),
            "{e}"
        );
    }

    #[test]
    fn singular_rotation() {
        let dir = fixture();
        let mut ext = pose(0.0, 0.0);
        ext.fixed_view_mut::<1, 3>(2, 0).fill(0.0);
        fs::write(
            dir.path().join("cams/00000002_cam.txt"),
            cam_text(&ext, &k(), "1 2"),
        )
        .unwrap();
        let e = err(dir.path());
        assert!(
            e.contains("00000002_cam.txt:1: extrinsic rotation is singular"),
            "{e}"
        );
    }

    #[test]
    fn corrupt_image_fails_at_load_naming_the_file() {
        let dir = fixture();
        fs::write(
            dir.path().join("images/00000001.jpg"),
            b"\xff\xd8\xff garbage",
        )
        .unwrap();
        let scene = open(dir.path(), &[]).unwrap();
        assert!(
            scene.load_item(&scene.items()[2]).is_ok(),
            "item 2 does not use view 1"
        );
        let e = scene.load_item(&scene.items()[0]).unwrap_err().to_string();
        assert!(e.contains("00000001.jpg: cannot decode image"), "{e}");
    }

    #[test]
    fn neighbour_of_another_size() {
        let dir = fixture();
        write_image(&dir.path().join("images/00000002.png"), 16, 12, 0);
        let scene = open(dir.path(), &[]).unwrap();
        let e = scene.load_item(&scene.items()[0]).unwrap_err().to_string();
        assert!(e.contains("00000002.png: image is 16x12, but the reference view `00000000` of this item is 8x6"), "{e}");
    }

    #[test]
    fn pair_names_a_missing_view() {
        let dir = fixture();
        fs::write(dir.path().join("pair.txt"), "2\n0\n1 7 3.0\n1\n1 0 2.0\n").unwrap();
        let e = err(dir.path());
        assert!(
            e.contains("pair.txt:3: view 7 has no camera file") && e.contains("00000007_cam.txt"),
            "{e}"
        );
    }
}
