//! The DTU training set as MVSNet distributes it (`dtu_training`):
//!
//! ```text
//! Cameras/pair.txt                          neighbours of the 49 views
//! Cameras/train/{view:08}_cam.txt           cameras for the 160x128 depth maps
//! Cameras/{view:08}_cam.txt                 cameras at full resolution (1600x1200)
//! Depths/scan{N}_train/depth_map_{view:04}.pfm       160x128
//! Depths_raw/scan{N}/depth_map_{view:04}.pfm         1600x1200
//! Rectified/scan{N}_train/rect_{view+1:03}_{light}_r5000.png   640x512, lights 0-6
//! ```
//!
//! Scan folders are named `scan{N}_train` or `scan{N}`. The cameras are
//! for the depth maps' resolution, and the images a whole multiple of it
//! (4 for MVSNet's set, 1 for the full-resolution images with `Depths_raw`),
//! so the intrinsics are multiplied by that factor, as the reference does.
//! Every (scan, light) is a scene, so one sample sees one light.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use mvsflow_core::NodeError;

use super::{FileScene, FileView, SampleScale, camera_at, existing, list_entries, size_factor};
use crate::formats::mvsnet::{parse_cam, parse_pair};
use crate::scene::Camera;

/// MVSNet's training split (`lists/dtu/train.txt`).
const TRAIN: [u32; 79] = [
    2, 6, 7, 8, 14, 16, 18, 19, 20, 22, 30, 31, 36, 39, 41, 42, 44, 45, 46, 47, 50, 51, 52, 53, 55,
    57, 58, 60, 61, 63, 64, 65, 68, 69, 70, 71, 72, 74, 76, 83, 84, 85, 87, 88, 89, 90, 91, 92, 93,
    94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 107, 108, 109, 111, 112, 113, 115, 116,
    119, 120, 121, 122, 123, 124, 125, 126, 127, 128,
];
/// The scans the published CER-MVS code trains on besides MVSNet's split.
const CER_MVS_EXTRA: [u32; 5] = [25, 26, 27, 54, 73];
/// MVSNet's validation split.
const VAL: [u32; 18] = [
    3, 5, 17, 21, 28, 35, 37, 38, 40, 43, 56, 59, 66, 67, 82, 86, 106, 117,
];
/// The evaluation split (the paper's Table 2).
pub const TEST: [u32; 22] = [
    1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118,
];

/// The scans of a split name, or `None` for anything else.
pub(crate) fn split(name: &str) -> Option<Vec<String>> {
    let scans: Vec<u32> = match name {
        "train" => TRAIN.to_vec(),
        "val" => VAL.to_vec(),
        "test" => TEST.to_vec(),
        "cer-mvs" => {
            let mut v: Vec<u32> = TRAIN.iter().chain(&CER_MVS_EXTRA).copied().collect();
            v.sort_unstable();
            v
        }
        _ => return None,
    };
    Some(scans.iter().map(|n| format!("scan{n}")).collect())
}

pub(crate) struct Settings<'a> {
    pub root: &'a Path,
    pub scans: &'a [String],
    pub lights: &'a [f64],
    pub images: &'a str,
    pub depths: &'a str,
    pub cams: &'a str,
    pub neighbours: usize,
}

/// The scan folder `dir/scanN_train` or `dir/scanN`.
fn scan_dir(dir: &Path, scan: &str, what: &str) -> Result<PathBuf, NodeError> {
    let candidates = [dir.join(format!("{scan}_train")), dir.join(scan)];
    candidates
        .iter()
        .find(|p| p.is_dir())
        .cloned()
        .ok_or_else(|| {
            NodeError::file(
                &candidates[0],
                format!(
                    "DTU scan `{scan}` has no {what} folder (looked for {} and {})",
                    candidates[0].display(),
                    candidates[1].display()
                ),
            )
        })
}

/// Every (scan, light) of `s` as a scene, every file checked to exist.
pub(crate) fn scenes(s: &Settings) -> Result<Vec<FileScene>, NodeError> {
    let root = s.root;
    let pair_path = root.join("Cameras").join("pair.txt");
    let pair_text = fs::read_to_string(&pair_path).map_err(|e| {
        NodeError::file(
            &pair_path,
            format!("cannot read the DTU view pairs ({e}); `dtu` must be the folder holding Cameras/, Depths/ and Rectified/"),
        )
    })?;
    let entries = parse_pair(&pair_path, &pair_text)?;
    let cams_rel = match s.cams {
        "" if s.depths == "Depths" && root.join("Cameras/train").is_dir() => "Cameras/train",
        "" => "Cameras",
        other => other,
    };
    let cam_dir = root.join(cams_rel);
    let mut cameras: BTreeMap<usize, (Camera, (f64, f64))> = BTreeMap::new();
    for e in &entries {
        for id in std::iter::once(e.reference).chain(e.neighbours.iter().map(|n| n.0)) {
            if cameras.contains_key(&id) {
                continue;
            }
            let path = existing(
                &cam_dir,
                &format!("{id:08}_cam.txt"),
                &format!("camera of view {id} (named by {})", pair_path.display()),
            )?;
            let text = fs::read_to_string(&path).map_err(|e| NodeError::io(&path, e))?;
            let cam = parse_cam(&path, &text)?;
            cameras.insert(id, (cam.camera(), cam.depth_range));
        }
    }
    let mut lights = Vec::with_capacity(s.lights.len());
    for &l in s.lights {
        if l.fract() != 0.0 || !(0.0..=6.0).contains(&l) {
            return Err(NodeError::msg(format!(
                "dtu_lights: {l} is not a DTU lighting condition (0 to 6)"
            )));
        }
        lights.push(l as u32);
    }
    if lights.is_empty() {
        return Err(NodeError::msg(
            "dtu_lights is empty: name at least one of 0-6",
        ));
    }
    // Views in camera-id order; every (scan, light) has them all, so the
    // pairs are the same for every scene.
    let position: BTreeMap<usize, usize> =
        cameras.keys().enumerate().map(|(p, &id)| (id, p)).collect();
    let mut pairs = Vec::with_capacity(entries.len());
    for e in &entries {
        if e.neighbours.len() < s.neighbours {
            return Err(NodeError::at_line(
                &pair_path,
                e.line + 1,
                format!(
                    "view {} has {} neighbours, fewer than neighbours = {}",
                    e.reference,
                    e.neighbours.len(),
                    s.neighbours
                ),
            ));
        }
        let ns = e.neighbours[..s.neighbours]
            .iter()
            .map(|n| position[&n.0])
            .collect();
        pairs.push((position[&e.reference], ns));
    }
    let scans = list_entries(root, s.scans, "dtu_scans", split)?;
    let mut scenes = Vec::with_capacity(scans.len() * lights.len());
    for scan in &scans {
        let scan = match scan.parse::<u32>() {
            Ok(n) => format!("scan{n}"),
            Err(_) => scan.clone(),
        };
        let image_dir = scan_dir(&root.join(s.images), &scan, "image")?;
        let depth_dir = scan_dir(&root.join(s.depths), &scan, "depth")?;
        // One scan's images share a size (every light): read it once.
        let mut size: Option<((u32, u32), u32)> = None;
        for &light in &lights {
            let mut views = Vec::with_capacity(cameras.len());
            for (&id, (camera, range)) in &cameras {
                let image = existing(
                    &image_dir,
                    &format!("rect_{:03}_{light}_r5000.png", id + 1),
                    &format!("image of view {id} under light {light}"),
                )?;
                let depth = existing(
                    &depth_dir,
                    &format!("depth_map_{id:04}.pfm"),
                    &format!("depth map of view {id}"),
                )?;
                views.push(FileView::new(id, image, depth, camera.clone(), *range));
            }
            let (depth_size, factor) = match size {
                Some(s) => s,
                None => *size.insert(size_factor(&views[0])?),
            };
            for v in &mut views {
                v.camera = camera_at(v.camera.clone(), depth_size, factor);
            }
            scenes.push(FileScene {
                label: format!("dtu-{scan}-l{light}"),
                views,
                pairs: pairs.clone(),
                scale: SampleScale::Unit,
                depth_size,
                factor,
            });
        }
    }
    Ok(scenes)
}
