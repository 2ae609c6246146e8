//! BlendedMVS as downloaded:
//!
//! ```text
//! {scene}/blended_images/{view:08}.jpg      (and {view:08}_masked.jpg)
//! {scene}/cams/{view:08}_cam.txt
//! {scene}/cams/pair.txt
//! {scene}/rendered_depth_maps/{view:08}.pfm
//! ```
//!
//! The low-resolution set (768x576) has the scene folders at the top; the
//! full-resolution one nests them as `{scene}/{scene}/{scene}/` inside
//! subset folders (`dataset_full_res_0-29/`, ...), and both are found. The
//! scene scale is 600 / the median valid GT depth of the sample's views,
//! and references with fewer neighbours than asked are left out, as the
//! published code does.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use mvsflow_core::NodeError;

use super::{FileScene, FileView, SampleScale, camera_at, existing, list_entries, size_factor};
use crate::formats::mvsnet::{parse_cam, parse_pair};

/// The median GT depth a BlendedMVS sample is scaled to (cer-mvs-reference.md).
const MEDIAN_DEPTH: f64 = 600.0;

pub(crate) struct Settings<'a> {
    pub root: &'a Path,
    pub scenes: &'a [String],
    pub masked: bool,
    pub neighbours: usize,
}

/// The folder holding `blended_images/` of scene folder `dir`, if it is one.
fn scene_root(dir: &Path) -> Option<PathBuf> {
    let name = dir.file_name()?;
    [dir.to_path_buf(), dir.join(name).join(name)]
        .into_iter()
        .find(|d| d.join("blended_images").is_dir())
}

/// Every scene folder under `root` (and one level of subset folders), by name.
fn all_scenes(root: &Path) -> Result<BTreeMap<String, PathBuf>, NodeError> {
    let mut found = BTreeMap::new();
    let list = |dir: &Path| -> Result<Vec<PathBuf>, NodeError> {
        let mut dirs: Vec<PathBuf> = fs::read_dir(dir)
            .map_err(|e| NodeError::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        dirs.sort();
        Ok(dirs)
    };
    for dir in list(root)? {
        if let Some(scene) = scene_root(&dir) {
            found.insert(name_of(&dir), scene);
        } else {
            for sub in list(&dir)? {
                if let Some(scene) = scene_root(&sub) {
                    found.insert(name_of(&sub), scene);
                }
            }
        }
    }
    Ok(found)
}

fn name_of(dir: &Path) -> String {
    dir.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The scenes of `s`, every file checked to exist.
pub(crate) fn scenes(s: &Settings) -> Result<Vec<FileScene>, NodeError> {
    let found = all_scenes(s.root)?;
    let all = |e: &str| (e == "all").then(|| found.keys().cloned().collect());
    let names = list_entries(s.root, s.scenes, "blendedmvs_scenes", all)?;
    let mut scenes = Vec::with_capacity(names.len());
    let mut left_out = 0usize;
    for name in &names {
        let dir = found.get(name).ok_or_else(|| {
            NodeError::file(
                s.root.join(name),
                format!(
                    "BlendedMVS scene `{name}` not found: no {name}/blended_images (or {name}/{name}/{name}/blended_images) in {} or its subset folders",
                    s.root.display()
                ),
            )
        })?;
        let (scene, short) = scene(dir, name, s)?;
        left_out += short;
        match scene {
            Some(scene) => scenes.push(scene),
            None => tracing::info!(
                "blendedmvs: scene {name} left out: no reference view has {} neighbours",
                s.neighbours
            ),
        }
    }
    if left_out > 0 {
        tracing::info!(
            "blendedmvs: {left_out} reference views left out: fewer than {} neighbours in their pair.txt",
            s.neighbours
        );
    }
    Ok(scenes)
}

/// One scene (`None` when no reference has enough neighbours), and how
/// many references it left out for too few neighbours.
fn scene(dir: &Path, name: &str, s: &Settings) -> Result<(Option<FileScene>, usize), NodeError> {
    let cams = dir.join("cams");
    let pair_path = cams.join("pair.txt");
    let pair_text = fs::read_to_string(&pair_path).map_err(|e| NodeError::io(&pair_path, e))?;
    let entries = parse_pair(&pair_path, &pair_text)?;
    let suffix = if s.masked { "_masked" } else { "" };
    let mut position = BTreeMap::new();
    let mut views: Vec<FileView> = Vec::new();
    let mut view_of = |id: usize, line: usize| -> Result<usize, NodeError> {
        if let Some(&p) = position.get(&id) {
            return Ok(p);
        }
        let named = format!("view {id} ({}:{line})", pair_path.display());
        let cam_path = existing(
            &cams,
            &format!("{id:08}_cam.txt"),
            &format!("camera of {named}"),
        )?;
        let text = fs::read_to_string(&cam_path).map_err(|e| NodeError::io(&cam_path, e))?;
        let cam = parse_cam(&cam_path, &text)?;
        let image = existing(
            &dir.join("blended_images"),
            &format!("{id:08}{suffix}.jpg"),
            &format!("image of {named}"),
        )?;
        let depth = existing(
            &dir.join("rendered_depth_maps"),
            &format!("{id:08}.pfm"),
            &format!("depth map of {named}"),
        )?;
        position.insert(id, views.len());
        views.push(FileView::new(
            id,
            image,
            depth,
            cam.camera(),
            cam.depth_range,
        ));
        Ok(views.len() - 1)
    };
    let mut pairs = Vec::new();
    let mut short = 0;
    for e in &entries {
        if e.neighbours.len() < s.neighbours {
            short += 1;
            continue;
        }
        let r = view_of(e.reference, e.line)?;
        let ns = e.neighbours[..s.neighbours]
            .iter()
            .map(|n| view_of(n.0, e.line + 1))
            .collect::<Result<Vec<_>, _>>()?;
        pairs.push((r, ns));
    }
    if views.is_empty() {
        return Ok((None, short));
    }
    let (depth_size, factor) = size_factor(&views[0])?;
    for v in &mut views {
        v.camera = camera_at(v.camera.clone(), depth_size, factor);
    }
    Ok((
        Some(FileScene {
            label: format!("blendedmvs-{name}"),
            views,
            pairs,
            scale: SampleScale::Median(MEDIAN_DEPTH),
            depth_size,
            factor,
        }),
        short,
    ))
}
