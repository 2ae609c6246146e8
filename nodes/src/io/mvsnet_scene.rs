//! `io.mvsnet_scene`: a scene in the MVSNet folder layout (DTU, Tanks and
//! Temples, BlendedMVS): `images/%08d.jpg`, `cams/%08d_cam.txt`, `pair.txt`
//! (formats.md), one item per `pair.txt` reference view, with the scene-scale
//! rule of cer-mvs-reference.md "Input preparation".

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use mvsflow_core::{
    BuildCtx, ItemKey, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, Params, PathKind, PortSpec, RunCtx, SourceNode,
};
use nalgebra::{Matrix3, Matrix4};

use super::view_select::{ItemPlan, ScenePlan, ViewSpec};
use crate::scene::{self, Camera, ViewSet};

pub const NODE_TYPE: &str = "io.mvsnet_scene";

/// Tanks-and-Temples scene scale: `s = TNT_SCALE_DEPTH / depth_min` of the
/// reference view (cer-mvs-reference.md "Input preparation").
const TNT_SCALE_DEPTH: f64 = 400.0;

/// Hypothesis count MVSNet assumes when a `cam.txt` gives no DEPTH_NUM
/// (its `max_d` default), used to turn DEPTH_INTERVAL into a maximum depth.
const DEFAULT_DEPTH_NUM: f64 = 192.0;

/// Image extensions tried for `%08d`, in order (the datasets ship `.jpg`).
const IMAGE_EXTENSIONS: [&str; 3] = ["jpg", "png", "jpeg"];

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(NODE_TYPE, NodeKind::Source, "Load an MVSNet-layout scene (images/, cams/, pair.txt)")
            .param(ParamSpec::input_path("dir", PathKind::InputDir, "Scene folder holding images/, cams/ and pair.txt"))
            .param(
                ParamSpec::int("neighbours", 10, "Neighbour views per reference view, in pair.txt order (fewer if its list is shorter)")
                    .range(1.0, 64.0),
            )
            .param(ParamSpec::choice(
                "scale",
                &["unit", "tnt"],
                "unit",
                "Scene scale s: `unit` s = 1 (DTU, mm); `tnt` s = 400 / DEPTH_MIN of the reference cam.txt",
            ))
            .param(ParamSpec::string("image_dir", "images", "Image folder inside `dir` (%08d.jpg or .png)"))
            .param(ParamSpec::string("cam_dir", "cams", "Camera folder inside `dir` (%08d_cam.txt)"))
            .param(ParamSpec::string("pair_file", "pair.txt", "View-selection file inside `dir`"))
            .param(ParamSpec::choice(
                "extend",
                &["none", "neighbours-of-neighbours"],
                "none",
                "When a pair.txt list is shorter than `neighbours` (T&T lists 10; the paper uses 15 and 25): none, or append the neighbours' own lists in rank order",
            ))
            .param(ParamSpec::string(
                "depth",
                "",
                "Ground-truth depth PFM of a view inside `dir`, `{id}` = view id, `{id:04}` / `{id:08}` zero-padded (DTU training: `Depths/scan1_train/depth_map_{id:04}.pfm`; BlendedMVS: `rendered_depth_maps/{id:08}.pfm`); \"\" = none",
            ))
            .output(PortSpec::new("views", scene::VIEW_SET, "A reference view and its neighbours"))
            .output(PortSpec::new(
                "depth",
                scene::DEPTH_MAP,
                "Ground-truth depth of the reference view (only with `depth`; training, evaluation)",
            ))
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Source(Box::new(MvsnetScene::open(params)?)))
    }
}

/// How the scene scale `s` of an item is chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
enum ScaleRule {
    Unit,
    TanksAndTemples,
}

pub struct MvsnetScene {
    plan: ScenePlan,
    dir: std::path::PathBuf,
    /// The `depth` template ("" = none).
    depth: String,
}

/// `template` with `{id}`, `{id:04}` and `{id:08}` replaced by `id`.
pub fn depth_file(template: &str, id: usize) -> String {
    template
        .replace("{id:08}", &format!("{id:08}"))
        .replace("{id:04}", &format!("{id:04}"))
        .replace("{id}", &id.to_string())
}

impl MvsnetScene {
    /// Parse `pair.txt` and every camera it names, and check every image
    /// exists; images are decoded only by `load_item`.
    pub fn open(params: &Params) -> Result<Self, NodeError> {
        let dir = params.path("dir")?;
        let neighbour_count = params.usize("neighbours")?;
        let scale_rule = match params.str("scale")? {
            "unit" => ScaleRule::Unit,
            "tnt" => ScaleRule::TanksAndTemples,
            other => {
                return Err(NodeError::msg(format!(
                    "parameter `scale`: unknown rule \"{other}\""
                )));
            }
        };
        let image_dir = existing_dir(
            dir,
            params.str("image_dir")?,
            "image_dir",
            "images/%08d.jpg",
        )?;
        let cam_dir = existing_dir(dir, params.str("cam_dir")?, "cam_dir", "cams/%08d_cam.txt")?;
        let pair_path = dir.join(params.str("pair_file")?);
        let pair_text = fs::read_to_string(&pair_path).map_err(|e| NodeError::io(&pair_path, e))?;
        let mut entries = parse_pair(&pair_path, &pair_text)?;
        if params.str("extend")? == "neighbours-of-neighbours" {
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
                // cam.txt does not state the image size; the decoded image does.
                camera: Camera {
                    pixel_from_cam: cam.pixel_from_cam,
                    cam_from_world: cam.cam_from_world,
                    width: 0,
                    height: 0,
                },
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
        let depth = params.str("depth")?.to_string();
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
            return Ok(Outputs::new().with("views", views));
        }
        let path = self
            .dir
            .join(depth_file(&self.depth, views.reference.index));
        let depth = crate::io::pfm::read_pfm(&path)?;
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
        Ok(Outputs::new().with("views", views).with("depth", depth))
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

/// The contents of one `cam.txt`.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct CamFile {
    pub cam_from_world: Matrix4<f64>,
    pub pixel_from_cam: Matrix3<f64>,
    /// The first number of the depth line (the T&T scale rule reads it).
    pub depth_min: f64,
    pub depth_range: (f64, f64),
}

fn parse_number<T: FromStr>(
    path: &Path,
    line: usize,
    token: &str,
    what: &str,
) -> Result<T, NodeError> {
    token
        .parse()
        .map_err(|_| NodeError::at_line(path, line, format!("expected {what}, found `{token}`")))
}

/// Parse a `cam.txt`: `extrinsic` + 4x4, `intrinsic` + 3x3, then the depth
/// line `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]` (formats.md).
///
/// The depth range is read as follows:
/// - 4 numbers: (DEPTH_MIN, DEPTH_MAX), the T&T files.
/// - 3 numbers: DEPTH_MAX = DEPTH_MIN + (DEPTH_NUM - 1) * DEPTH_INTERVAL,
///   MVSNet's `depth_end`.
/// - 2 numbers: ambiguous, as some tools write `DEPTH_MIN DEPTH_MAX`. A
///   second number larger than the first is a maximum: as an interval it
///   would make a 192-plane sweep end beyond 193x its start, which no
///   dataset does. Otherwise it is an interval (DTU: `425 2.5`) and the
///   sweep has MVSNet's default 192 planes.
pub(crate) fn parse_cam(path: &Path, text: &str) -> Result<CamFile, NodeError> {
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    let header = |word: &str| {
        lines.iter().position(|(_, l)| l.eq_ignore_ascii_case(word)).ok_or_else(|| {
            NodeError::file(path, format!("no `{word}` line (cam.txt layout: `extrinsic`, 4x4, `intrinsic`, 3x3, depth line)"))
        })
    };
    let ext_at = header("extrinsic")?;
    let int_at = header("intrinsic")?;
    if int_at < ext_at {
        return Err(NodeError::at_line(
            path,
            lines[int_at].0,
            "`intrinsic` comes before `extrinsic`",
        ));
    }
    let numbers = |range: &[(usize, &str)]| -> Result<Vec<f64>, NodeError> {
        let mut out = vec![];
        for &(line, l) in range {
            for tok in l.split_whitespace() {
                out.push(parse_number::<f64>(path, line, tok, "a number")?);
            }
        }
        Ok(out)
    };
    let extrinsic = numbers(&lines[ext_at + 1..int_at])?;
    // The intrinsic matrix is the lines up to 9 numbers (3 lines of 3, or
    // one of 9); the next line is the depth line.
    let mut k_end = int_at + 1;
    let mut intrinsic = vec![];
    while k_end < lines.len() && intrinsic.len() < 9 {
        intrinsic.extend(numbers(&lines[k_end..k_end + 1])?);
        k_end += 1;
    }
    if extrinsic.len() != 16 || intrinsic.len() != 9 {
        let line = if extrinsic.len() != 16 {
            lines[ext_at].0
        } else {
            lines[int_at].0
        };
        return Err(NodeError::at_line(
            path,
            line,
            format!(
                "expected 16 extrinsic numbers + 9 intrinsic numbers, found {} + {} = {}",
                extrinsic.len(),
                intrinsic.len(),
                extrinsic.len() + intrinsic.len()
            ),
        ));
    }
    let cam_from_world = Matrix4::from_row_slice(&extrinsic);
    let pixel_from_cam = Matrix3::from_row_slice(&intrinsic);
    check_pose(path, lines[ext_at].0, &cam_from_world)?;
    check_intrinsics(path, lines[int_at].0, &pixel_from_cam)?;

    let Some(&(depth_line, _)) = lines.get(k_end) else {
        let last = lines.last().map_or(1, |(l, _)| *l);
        return Err(NodeError::at_line(
            path,
            last,
            "missing the depth line `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]` after the intrinsic matrix",
        ));
    };
    if let Some(&(extra, _)) = lines.get(k_end + 1) {
        return Err(NodeError::at_line(
            path,
            extra,
            "unexpected line after the depth line",
        ));
    }
    let depth = numbers(&lines[k_end..k_end + 1])?;
    let at = |msg: String| NodeError::at_line(path, depth_line, msg);
    let (min, max) = match depth[..] {
        [min, second] if second > min => (min, second),
        [min, interval] => (min, min + (DEFAULT_DEPTH_NUM - 1.0) * interval),
        [min, interval, num] => (min, min + (num - 1.0) * interval),
        [min, _, _, max] => (min, max),
        _ => {
            return Err(at(format!(
                "expected 2 to 4 numbers `DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]`, found {}",
                depth.len()
            )));
        }
    };
    if min <= 0.0 || !min.is_finite() {
        return Err(at(format!(
            "DEPTH_MIN must be a positive depth, found {min}"
        )));
    }
    if max <= min || !max.is_finite() {
        return Err(at(format!(
            "the depth range ({min}, {max}) is empty: the maximum must exceed DEPTH_MIN"
        )));
    }
    Ok(CamFile {
        cam_from_world,
        pixel_from_cam,
        depth_min: min,
        depth_range: (min, max),
    })
}

fn check_pose(path: &Path, line: usize, cam_from_world: &Matrix4<f64>) -> Result<(), NodeError> {
    if cam_from_world.iter().any(|x| !x.is_finite()) {
        return Err(NodeError::at_line(
            path,
            line,
            "extrinsic holds a non-finite number",
        ));
    }
    let last_row = cam_from_world.row(3);
    if (last_row - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0))
        .abs()
        .max()
        > 1e-6
    {
        return Err(NodeError::at_line(
            path,
            line,
            format!(
                "extrinsic last row must be `0 0 0 1`, found `{} {} {} {}`",
                last_row[0], last_row[1], last_row[2], last_row[3]
            ),
        ));
    }
    let rotation = cam_from_world.fixed_view::<3, 3>(0, 0).into_owned();
    let det = rotation.determinant();
    if det.abs() < 1e-9 {
        return Err(NodeError::at_line(
            path,
            line,
            format!("extrinsic rotation is singular (det = {det:e}): the pose cannot be inverted"),
        ));
    }
    // Files store 6 or so digits, so a true rotation is orthonormal to ~1e-6;
    // more means a scaled or sheared matrix. Usable, but likely a mistake.
    let off = (rotation * rotation.transpose() - Matrix3::identity())
        .abs()
        .max();
    if off > 1e-3 || det < 0.0 {
        tracing::warn!(
            "{}:{line}: extrinsic rotation is not a proper rotation (det = {det:.4}, |R Rᵀ - I| = {off:.1e})",
            path.display()
        );
    }
    Ok(())
}

fn check_intrinsics(path: &Path, line: usize, k: &Matrix3<f64>) -> Result<(), NodeError> {
    let last_row_ok = k[(2, 0)] == 0.0 && k[(2, 1)] == 0.0 && k[(2, 2)] == 1.0;
    // Written so that NaN fails every test.
    let focal_ok = k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0;
    if !last_row_ok || !focal_ok || k[(1, 0)] != 0.0 || k.iter().any(|x| !x.is_finite()) {
        return Err(NodeError::at_line(
            path,
            line,
            format!(
                "intrinsic must be `fx s cx / 0 fy cy / 0 0 1` with fx, fy > 0, found `{} {} {} / {} {} {} / {} {} {}`",
                k[(0, 0)],
                k[(0, 1)],
                k[(0, 2)],
                k[(1, 0)],
                k[(1, 1)],
                k[(1, 2)],
                k[(2, 0)],
                k[(2, 1)],
                k[(2, 2)]
            ),
        ));
    }
    Ok(())
}

/// Lengthen every list shorter than `count` with the neighbours of its
/// neighbours: for each neighbour in rank order, that view's own list in
/// rank order, skipping the reference and views already taken.
pub(crate) fn extend_neighbours(entries: &mut [PairEntry], count: usize) {
    let lists: BTreeMap<usize, Vec<(usize, f64)>> = entries
        .iter()
        .map(|e| (e.reference, e.neighbours.clone()))
        .collect();
    for e in entries.iter_mut() {
        let first: Vec<(usize, f64)> = e.neighbours.clone();
        for (j, _) in first {
            if e.neighbours.len() >= count {
                break;
            }
            for &(k, score) in lists.get(&j).into_iter().flatten() {
                if e.neighbours.len() >= count {
                    break;
                }
                if k != e.reference && !e.neighbours.iter().any(|(id, _)| *id == k) {
                    e.neighbours.push((k, score));
                }
            }
        }
    }
}

/// One reference view of `pair.txt` with its ranked neighbours.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct PairEntry {
    pub reference: usize,
    /// Line of the reference id; the neighbour list is on the next line.
    pub line: usize,
    /// (view id, score), best first.
    pub neighbours: Vec<(usize, f64)>,
}

/// Parse `pair.txt`: `N`, then per reference view a line `ref_id` and a line
/// `K id0 score0 id1 score1 ...`. Blank lines are ignored.
pub(crate) fn parse_pair(path: &Path, text: &str) -> Result<Vec<PairEntry>, NodeError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let Some((first, count)) = lines.next() else {
        return Err(NodeError::file(
            path,
            "empty file; expected the view count N on line 1",
        ));
    };
    let count: usize = parse_number(path, first, count, "the view count N")?;
    let mut entries: Vec<PairEntry> = Vec::with_capacity(count.min(text.len()));
    let mut seen: HashMap<usize, usize> = HashMap::new();
    let mut last_line = first;
    while let Some((line, l)) = lines.next() {
        if entries.len() == count {
            return Err(NodeError::at_line(
                path,
                line,
                format!("line 1 declares {count} views, but more follow"),
            ));
        }
        let reference: usize = match l.split_whitespace().collect::<Vec<_>>()[..] {
            [id] => parse_number(path, line, id, "a reference view id")?,
            ref toks => {
                return Err(NodeError::at_line(
                    path,
                    line,
                    format!(
                        "expected one reference view id, found {} numbers",
                        toks.len()
                    ),
                ));
            }
        };
        if let Some(first) = seen.insert(reference, line) {
            return Err(NodeError::at_line(
                path,
                line,
                format!("view {reference} is listed twice (first on line {first})"),
            ));
        }
        let Some((nline, nl)) = lines.next() else {
            return Err(NodeError::at_line(
                path,
                line,
                format!("view {reference} has no neighbour line `K id0 score0 ...`"),
            ));
        };
        last_line = nline;
        // Blank lines were filtered out, so the line has a first token.
        let toks: Vec<&str> = nl.split_whitespace().collect();
        let k: usize = parse_number(path, nline, toks[0], "the neighbour count K")?;
        let expected = k.saturating_mul(2).saturating_add(1);
        if toks.len() != expected {
            return Err(NodeError::at_line(
                path,
                nline,
                format!(
                    "expected 1 + 2 x {k} = {expected} numbers (K = {k}, then K pairs `id score`), found {}",
                    toks.len()
                ),
            ));
        }
        let mut neighbours = Vec::with_capacity(k);
        for pair in toks[1..].chunks_exact(2) {
            let id: usize = parse_number(path, nline, pair[0], "a neighbour view id")?;
            let score: f64 = parse_number(path, nline, pair[1], "a score")?;
            neighbours.push((id, score));
        }
        entries.push(PairEntry {
            reference,
            line,
            neighbours,
        });
    }
    if entries.len() != count {
        return Err(NodeError::at_line(
            path,
            last_line,
            format!(
                "line 1 declares {count} views, but the file lists {}",
                entries.len()
            ),
        ));
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::view_select::testing::{params, write_image};
    use mvsflow_core::ParamValue;
    use nalgebra::{Rotation3, Vector3};

    #[test]
    fn neighbours_of_neighbours_fill_short_lists() {
        let entry = |reference: usize, ids: &[usize]| PairEntry {
            reference,
            line: 0,
            neighbours: ids.iter().map(|&i| (i, 1.0)).collect(),
        };
        let mut e = vec![
            entry(0, &[1, 2]),
            entry(1, &[0, 3, 2]),
            entry(2, &[4, 1]),
            entry(3, &[1]),
        ];
        extend_neighbours(&mut e, 4);
        let ids = |x: &PairEntry| x.neighbours.iter().map(|n| n.0).collect::<Vec<_>>();
        // 0: own [1, 2], then 1's list without 0 and 2 -> 3, then 2's -> 4.
        assert_eq!(ids(&e[0]), vec![1, 2, 3, 4]);
        // 3: own [1], then 1's list: 0, (3 is itself), 2.
        assert_eq!(ids(&e[3]), vec![1, 0, 2]);
        // Lists already long enough are unchanged.
        let before = ids(&e[1]);
        extend_neighbours(&mut e, 2);
        assert_eq!(ids(&e[1]), before);
    }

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

    fn cam_text(ext: &Matrix4<f64>, k: &Matrix3<f64>, depth: &str) -> String {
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

    #[test]
    fn malformed_pair_files() {
        let p = Path::new("pair.txt");
        let e = |text: &str| parse_pair(p, text).unwrap_err().to_string();
        assert_eq!(
            e("2\n0\n2 1 3.0\n1\n1 0 2.0\n"),
            "pair.txt:3: expected 1 + 2 x 2 = 5 numbers (K = 2, then K pairs `id score`), found 3"
        );
        assert_eq!(
            e("3\n0\n1 1 3.0\n1\n1 0 2.0\n"),
            "pair.txt:5: line 1 declares 3 views, but the file lists 2"
        );
        assert_eq!(
            e("1\n0\n1 1 3.0\n1\n1 0 2.0\n"),
            "pair.txt:4: line 1 declares 1 views, but more follow"
        );
        assert_eq!(
            e("2\n0\n1 1 3.0\n0\n1 1 2.0\n"),
            "pair.txt:4: view 0 is listed twice (first on line 2)"
        );
        assert_eq!(
            e("2\n0 1\n"),
            "pair.txt:2: expected one reference view id, found 2 numbers"
        );
        assert_eq!(
            e("1\n0\n"),
            "pair.txt:2: view 0 has no neighbour line `K id0 score0 ...`"
        );
        assert_eq!(e("x\n"), "pair.txt:1: expected the view count N, found `x`");
        assert_eq!(
            e("1\n0\n1 -3 1.0\n"),
            "pair.txt:3: expected a neighbour view id, found `-3`"
        );
    }
}
