//! Reader for COLMAP sparse models: `cameras`, `images` and `points3D`, text
//! or binary (formats.md). Like COLMAP's `Reconstruction::Read`, a folder
//! holding both is read as binary; errors name the file and line or byte.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use nalgebra::{Matrix4, Quaternion, UnitQuaternion};

use mvsflow_core::NodeError;

/// A COLMAP camera model: its id in binary files, its name in text files
/// and its parameter count (COLMAP `src/colmap/sensor/models.h`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CameraModel {
    pub id: i32,
    pub name: &'static str,
    pub param_count: usize,
}

impl CameraModel {
    pub const SIMPLE_PINHOLE: CameraModel = CameraModel {
        id: 0,
        name: "SIMPLE_PINHOLE",
        param_count: 3,
    };
    pub const PINHOLE: CameraModel = CameraModel {
        id: 1,
        name: "PINHOLE",
        param_count: 4,
    };

    const ALL: [CameraModel; 12] = [
        Self::SIMPLE_PINHOLE,
        Self::PINHOLE,
        CameraModel {
            id: 2,
            name: "SIMPLE_RADIAL",
            param_count: 4,
        },
        CameraModel {
            id: 3,
            name: "RADIAL",
            param_count: 5,
        },
        CameraModel {
            id: 4,
            name: "OPENCV",
            param_count: 8,
        },
        CameraModel {
            id: 5,
            name: "OPENCV_FISHEYE",
            param_count: 8,
        },
        CameraModel {
            id: 6,
            name: "FULL_OPENCV",
            param_count: 12,
        },
        CameraModel {
            id: 7,
            name: "FOV",
            param_count: 5,
        },
        CameraModel {
            id: 8,
            name: "SIMPLE_RADIAL_FISHEYE",
            param_count: 4,
        },
        CameraModel {
            id: 9,
            name: "RADIAL_FISHEYE",
            param_count: 5,
        },
        CameraModel {
            id: 10,
            name: "THIN_PRISM_FISHEYE",
            param_count: 12,
        },
        CameraModel {
            id: 11,
            name: "RAD_TAN_THIN_PRISM_FISHEYE",
            param_count: 16,
        },
    ];

    pub fn from_id(id: i32) -> Option<CameraModel> {
        Self::ALL.iter().copied().find(|m| m.id == id)
    }

    pub fn from_name(name: &str) -> Option<CameraModel> {
        Self::ALL.iter().copied().find(|m| m.name == name)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: CameraModel,
    pub width: u64,
    pub height: u64,
    /// In COLMAP's order for the model, e.g. PINHOLE `fx fy cx cy`, with
    /// COLMAP's pixel convention (centre of the top-left pixel at 0.5, 0.5).
    pub params: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Point2D {
    pub xy: [f64; 2],
    /// `None` for a feature without a 3D point (-1 in the files).
    pub point3d_id: Option<u64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// Hamilton quaternion (w, x, y, z) of the `cam_from_world` rotation.
    pub qvec: [f64; 4],
    /// Translation of `cam_from_world`.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    /// Path relative to the image folder.
    pub name: String,
    pub points2d: Vec<Point2D>,
}

impl ColmapImage {
    /// The pose as a 4x4 matrix; `None` for a zero or non-finite quaternion.
    /// The quaternion is normalised first, as COLMAP does on reading.
    pub fn cam_from_world(&self) -> Option<Matrix4<f64>> {
        let [w, x, y, z] = self.qvec;
        let q = Quaternion::new(w, x, y, z);
        let norm = q.norm();
        if !(norm > 1e-12 && norm.is_finite()) || self.tvec.iter().any(|t| !t.is_finite()) {
            return None;
        }
        let r = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        for (i, t) in self.tvec.iter().enumerate() {
            m[(i, 3)] = *t;
        }
        Some(m)
    }

    /// Ids of the 3D points this image observes.
    pub fn observed_points(&self) -> impl Iterator<Item = u64> + '_ {
        self.points2d.iter().filter_map(|p| p.point3d_id)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    /// (image id, index into that image's `points2d`).
    pub track: Vec<(u32, u32)>,
}

/// A sparse model, with ids as COLMAP assigned them (unordered, with gaps).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: BTreeMap<u32, ColmapImage>,
    pub points: BTreeMap<u64, ColmapPoint>,
}

const FILES: [&str; 3] = ["cameras", "images", "points3D"];

/// Whether `dir` holds a complete model, and in which format: binary when
/// all three `.bin` files exist (COLMAP prefers them), else text.
fn model_format(dir: &Path) -> Option<&'static str> {
    ["bin", "txt"].into_iter().find(|ext| {
        FILES
            .iter()
            .all(|f| dir.join(format!("{f}.{ext}")).is_file())
    })
}

impl ColmapModel {
    /// The model folder of a COLMAP workspace: `sparse/` (what
    /// `image_undistorter` writes), `sparse/0/` (what `mapper` writes), or
    /// the workspace itself.
    pub fn find(workspace: &Path) -> Result<PathBuf, NodeError> {
        let candidates = [
            workspace.join("sparse"),
            workspace.join("sparse").join("0"),
            workspace.to_path_buf(),
        ];
        candidates
            .iter()
            .find(|d| model_format(d).is_some())
            .cloned()
            .ok_or_else(|| {
                NodeError::file(
                    workspace,
                    "no COLMAP model found: looked for cameras, images and points3D (.bin or .txt) \
                 in sparse/, sparse/0/ and the folder itself",
                )
            })
    }

    /// Read the model in `dir` (binary if complete, else text).
    pub fn read(dir: &Path) -> Result<ColmapModel, NodeError> {
        let format = model_format(dir);
        let model = match format {
            Some("bin") => ColmapModel {
                cameras: read_cameras_bin(&dir.join("cameras.bin"))?,
                images: read_images_bin(&dir.join("images.bin"))?,
                points: read_points_bin(&dir.join("points3D.bin"))?,
            },
            Some(_) => ColmapModel {
                cameras: read_cameras_txt(&dir.join("cameras.txt"))?,
                images: read_images_txt(&dir.join("images.txt"))?,
                points: read_points_txt(&dir.join("points3D.txt"))?,
            },
            None => {
                return Err(NodeError::file(
                    dir,
                    "not a COLMAP model: needs cameras, images and points3D, all .bin or all .txt",
                ));
            }
        };
        let ext = format.unwrap_or("txt");
        for image in model.images.values() {
            if !model.cameras.contains_key(&image.camera_id) {
                return Err(NodeError::file(
                    dir.join(format!("images.{ext}")),
                    format!(
                        "image {} `{}` uses camera {}, which cameras.{ext} lacks",
                        image.id, image.name, image.camera_id
                    ),
                ));
            }
        }
        Ok(model)
    }
}

// ---- binary ----------------------------------------------------------------

/// A little-endian cursor whose reads fail (rather than panic) past the end.
struct Bytes<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Bytes<'a> {
    fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        let end = self.pos.checked_add(N)?;
        let bytes = self.data.get(self.pos..end)?.try_into().ok()?;
        self.pos = end;
        Some(bytes)
    }
    fn u8(&mut self) -> Option<u8> {
        self.take::<1>().map(|b| b[0])
    }
    fn u32(&mut self) -> Option<u32> {
        self.take().map(u32::from_le_bytes)
    }
    fn i32(&mut self) -> Option<i32> {
        self.take().map(i32::from_le_bytes)
    }
    fn u64(&mut self) -> Option<u64> {
        self.take().map(u64::from_le_bytes)
    }
    fn f64(&mut self) -> Option<f64> {
        self.take().map(f64::from_le_bytes)
    }
    fn f64s<const N: usize>(&mut self) -> Option<[f64; N]> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64()?;
        }
        Some(out)
    }
    /// A NUL-terminated string (COLMAP image names).
    fn cstr(&mut self) -> Option<String> {
        let rest = self.data.get(self.pos..)?;
        let len = rest.iter().position(|&b| b == 0)?;
        self.pos += len + 1;
        Some(String::from_utf8_lossy(&rest[..len]).into_owned())
    }
    fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }
}

/// Read a binary model file: `u64 n`, then `n` records. `record` returns
/// `None` when the file ends inside a record. Counts come from the file, so
/// nothing is allocated from them beyond what the remaining bytes can hold.
fn read_bin<K: Ord, T>(
    path: &Path,
    what: &str,
    mut record: impl FnMut(&mut Bytes) -> Option<Result<(K, T), String>>,
) -> Result<BTreeMap<K, T>, NodeError> {
    let data = fs::read(path).map_err(|e| NodeError::io(path, e))?;
    let mut r = Bytes {
        data: &data,
        pos: 0,
    };
    let truncated =
        |ctx: String| NodeError::file(path, format!("truncated at byte {} ({ctx})", data.len()));
    let n = r
        .u64()
        .ok_or_else(|| truncated(format!("no {what} count")))?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let (key, value) = match record(&mut r) {
            None => return Err(truncated(format!("{what} {} of {n}", i + 1))),
            Some(Err(msg)) => {
                return Err(NodeError::file(
                    path,
                    format!("{what} {} of {n}: {msg}", i + 1),
                ));
            }
            Some(Ok(kv)) => kv,
        };
        if out.insert(key, value).is_some() {
            return Err(NodeError::file(
                path,
                format!("{what} {} of {n}: duplicate id", i + 1),
            ));
        }
    }
    if r.remaining() > 0 {
        tracing::warn!(
            "{}: {} bytes after the last {what} ignored",
            path.display(),
            r.remaining()
        );
    }
    Ok(out)
}

/// Capacity for `n` records of at least `record_bytes` each, capped by what
/// the rest of the file can hold (a corrupt count must not allocate).
fn capacity(r: &Bytes, n: u64, record_bytes: usize) -> usize {
    usize::try_from(n)
        .unwrap_or(usize::MAX)
        .min(r.remaining() / record_bytes)
}

fn read_cameras_bin(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>, NodeError> {
    read_bin(path, "camera", |r| {
        let id = r.u32()?;
        let model_id = r.i32()?;
        let width = r.u64()?;
        let height = r.u64()?;
        let Some(model) = CameraModel::from_id(model_id) else {
            // The parameter count depends on the model, so reading stops here.
            return Some(Err(format!("camera {id} has unknown model id {model_id}")));
        };
        let mut params = Vec::with_capacity(model.param_count);
        for _ in 0..model.param_count {
            params.push(r.f64()?);
        }
        Some(Ok((
            id,
            ColmapCamera {
                id,
                model,
                width,
                height,
                params,
            },
        )))
    })
}

/// `u64::MAX` (-1 as i64) marks a feature without a 3D point.
const NO_POINT3D: u64 = u64::MAX;

fn read_images_bin(path: &Path) -> Result<BTreeMap<u32, ColmapImage>, NodeError> {
    read_bin(path, "image", |r| {
        let id = r.u32()?;
        let qvec = r.f64s::<4>()?;
        let tvec = r.f64s::<3>()?;
        let camera_id = r.u32()?;
        let name = r.cstr()?;
        let n2d = r.u64()?;
        let mut points2d = Vec::with_capacity(capacity(r, n2d, 24));
        for _ in 0..n2d {
            let xy = r.f64s::<2>()?;
            let id3 = r.u64()?;
            points2d.push(Point2D {
                xy,
                point3d_id: (id3 != NO_POINT3D).then_some(id3),
            });
        }
        Some(Ok((
            id,
            ColmapImage {
                id,
                qvec,
                tvec,
                camera_id,
                name,
                points2d,
            },
        )))
    })
}

fn read_points_bin(path: &Path) -> Result<BTreeMap<u64, ColmapPoint>, NodeError> {
    read_bin(path, "point", |r| {
        let id = r.u64()?;
        let xyz = r.f64s::<3>()?;
        let rgb = [r.u8()?, r.u8()?, r.u8()?];
        let error = r.f64()?;
        let len = r.u64()?;
        let mut track = Vec::with_capacity(capacity(r, len, 8));
        for _ in 0..len {
            track.push((r.u32()?, r.u32()?));
        }
        Some(Ok((
            id,
            ColmapPoint {
                id,
                xyz,
                rgb,
                error,
                track,
            },
        )))
    })
}

// ---- text ------------------------------------------------------------------

fn read_text(path: &Path) -> Result<String, NodeError> {
    fs::read_to_string(path).map_err(|e| NodeError::io(path, e))
}

/// Lines that carry data: 1-based line number and trimmed text, without
/// comments (`#`) and blank lines.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn field<T: FromStr>(path: &Path, line: usize, tok: &str, what: &str) -> Result<T, NodeError> {
    tok.parse()
        .map_err(|_| NodeError::at_line(path, line, format!("expected {what}, found `{tok}`")))
}

fn insert_unique<K: Ord + std::fmt::Display, T>(
    map: &mut BTreeMap<K, T>,
    key: K,
    value: T,
    path: &Path,
    line: usize,
    what: &str,
) -> Result<(), NodeError> {
    let msg = format!("duplicate {what} id {key}");
    match map.insert(key, value) {
        Some(_) => Err(NodeError::at_line(path, line, msg)),
        None => Ok(()),
    }
}

fn read_cameras_txt(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>, NodeError> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (line, l) in data_lines(&text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 4 {
            return Err(NodeError::at_line(
                path,
                line,
                format!(
                    "expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`, found {} fields",
                    toks.len()
                ),
            ));
        }
        let id = field(path, line, toks[0], "a camera id")?;
        let model = CameraModel::from_name(toks[1]).ok_or_else(|| {
            NodeError::at_line(path, line, format!("unknown camera model `{}`", toks[1]))
        })?;
        let width = field(path, line, toks[2], "a width")?;
        let height = field(path, line, toks[3], "a height")?;
        let params = toks[4..]
            .iter()
            .map(|t| field(path, line, t, "a camera parameter"))
            .collect::<Result<Vec<f64>, _>>()?;
        if params.len() != model.param_count {
            return Err(NodeError::at_line(
                path,
                line,
                format!(
                    "{} takes {} parameters, found {}",
                    model.name,
                    model.param_count,
                    params.len()
                ),
            ));
        }
        insert_unique(
            &mut out,
            id,
            ColmapCamera {
                id,
                model,
                width,
                height,
                params,
            },
            path,
            line,
            "camera",
        )?;
    }
    Ok(out)
}

fn read_images_txt(path: &Path) -> Result<BTreeMap<u32, ColmapImage>, NodeError> {
    let text = read_text(path)?;
    let lines: Vec<&str> = text.lines().collect();
    let mut out = BTreeMap::new();
    let mut i = 0;
    while i < lines.len() {
        let (line, l) = (i + 1, lines[i].trim());
        i += 1;
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 10 {
            return Err(NodeError::at_line(
                path,
                line,
                format!(
                    "expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, found {} fields",
                    toks.len()
                ),
            ));
        }
        let id = field(path, line, toks[0], "an image id")?;
        let mut pose = [0.0; 7];
        for (x, tok) in pose.iter_mut().zip(&toks[1..8]) {
            *x = field(path, line, tok, "a number")?;
        }
        let camera_id = field(path, line, toks[8], "a camera id")?;
        let name = toks[9..].join(" ");
        // The points line always follows, even when empty (an image
        // without features), so it is not skipped like blank lines.
        let mut points2d = vec![];
        if let Some(points_line) = lines.get(i) {
            let pline = i + 1;
            i += 1;
            let toks: Vec<&str> = points_line.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                return Err(NodeError::at_line(
                    path,
                    pline,
                    format!(
                        "expected `X Y POINT3D_ID` triples, found {} numbers",
                        toks.len()
                    ),
                ));
            }
            points2d.reserve(toks.len() / 3);
            for t in toks.chunks_exact(3) {
                let xy = [
                    field(path, pline, t[0], "a coordinate")?,
                    field(path, pline, t[1], "a coordinate")?,
                ];
                let id3: i64 = field(path, pline, t[2], "a point id (or -1)")?;
                points2d.push(Point2D {
                    xy,
                    point3d_id: u64::try_from(id3).ok(),
                });
            }
        }
        let image = ColmapImage {
            id,
            qvec: [pose[0], pose[1], pose[2], pose[3]],
            tvec: [pose[4], pose[5], pose[6]],
            camera_id,
            name,
            points2d,
        };
        insert_unique(&mut out, id, image, path, line, "image")?;
    }
    Ok(out)
}

fn read_points_txt(path: &Path) -> Result<BTreeMap<u64, ColmapPoint>, NodeError> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (line, l) in data_lines(&text) {
        let toks: Vec<&str> = l.split_whitespace().collect();
        if toks.len() < 8 || !toks.len().is_multiple_of(2) {
            return Err(NodeError::at_line(
                path,
                line,
                format!(
                    "expected `POINT3D_ID X Y Z R G B ERROR` then `IMAGE_ID POINT2D_IDX` pairs, found {} fields",
                    toks.len()
                ),
            ));
        }
        let id = field(path, line, toks[0], "a point id")?;
        let xyz = [
            field(path, line, toks[1], "a coordinate")?,
            field(path, line, toks[2], "a coordinate")?,
            field(path, line, toks[3], "a coordinate")?,
        ];
        let rgb = [
            field(path, line, toks[4], "a colour byte")?,
            field(path, line, toks[5], "a colour byte")?,
            field(path, line, toks[6], "a colour byte")?,
        ];
        let error = field(path, line, toks[7], "a reprojection error")?;
        let track = toks[8..]
            .chunks_exact(2)
            .map(|t| {
                Ok((
                    field(path, line, t[0], "an image id")?,
                    field(path, line, t[1], "a 2D point index")?,
                ))
            })
            .collect::<Result<Vec<_>, NodeError>>()?;
        insert_unique(
            &mut out,
            id,
            ColmapPoint {
                id,
                xyz,
                rgb,
                error,
                track,
            },
            path,
            line,
            "point",
        )?;
    }
    Ok(out)
}

#[cfg(test)]
pub(crate) mod fixture {
    //! Writers for test models, in both formats, and a small model.

    use super::*;
    use std::fmt::Write as _;

    pub fn write_text(dir: &Path, m: &ColmapModel) {
        fs::create_dir_all(dir).unwrap();
        let mut s = String::from("# Camera list with one line of data per camera:\n");
        for c in m.cameras.values() {
            write!(s, "{} {} {} {}", c.id, c.model.name, c.width, c.height).unwrap();
            for p in &c.params {
                write!(s, " {p}").unwrap();
            }
            s.push('\n');
        }
        fs::write(dir.join("cameras.txt"), s).unwrap();
        let mut s = String::from("# Image list with two lines of data per image:\n");
        for i in m.images.values() {
            let [qw, qx, qy, qz] = i.qvec;
            let [tx, ty, tz] = i.tvec;
            writeln!(
                s,
                "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}",
                i.id, i.camera_id, i.name
            )
            .unwrap();
            let pts: Vec<String> = i
                .points2d
                .iter()
                .map(|p| {
                    format!(
                        "{} {} {}",
                        p.xy[0],
                        p.xy[1],
                        p.point3d_id.map_or(-1, |id| id as i64)
                    )
                })
                .collect();
            writeln!(s, "{}", pts.join(" ")).unwrap();
        }
        fs::write(dir.join("images.txt"), s).unwrap();
        let mut s = String::from("# 3D point list\n");
        for p in m.points.values() {
            let [x, y, z] = p.xyz;
            let [r, g, b] = p.rgb;
            write!(s, "{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error).unwrap();
            for (img, idx) in &p.track {
                write!(s, " {img} {idx}").unwrap();
            }
            s.push('\n');
        }
        fs::write(dir.join("points3D.txt"), s).unwrap();
    }

    pub fn write_binary(dir: &Path, m: &ColmapModel) {
        fs::create_dir_all(dir).unwrap();
        let mut b = (m.cameras.len() as u64).to_le_bytes().to_vec();
        for c in m.cameras.values() {
            b.extend(c.id.to_le_bytes());
            b.extend(c.model.id.to_le_bytes());
            b.extend(c.width.to_le_bytes());
            b.extend(c.height.to_le_bytes());
            c.params.iter().for_each(|p| b.extend(p.to_le_bytes()));
        }
        fs::write(dir.join("cameras.bin"), b).unwrap();
        let mut b = (m.images.len() as u64).to_le_bytes().to_vec();
        for i in m.images.values() {
            b.extend(i.id.to_le_bytes());
            i.qvec
                .iter()
                .chain(&i.tvec)
                .for_each(|x| b.extend(x.to_le_bytes()));
            b.extend(i.camera_id.to_le_bytes());
            b.extend(i.name.as_bytes());
            b.push(0);
            b.extend((i.points2d.len() as u64).to_le_bytes());
            for p in &i.points2d {
                b.extend(p.xy[0].to_le_bytes());
                b.extend(p.xy[1].to_le_bytes());
                b.extend(p.point3d_id.unwrap_or(NO_POINT3D).to_le_bytes());
            }
        }
        fs::write(dir.join("images.bin"), b).unwrap();
        let mut b = (m.points.len() as u64).to_le_bytes().to_vec();
        for p in m.points.values() {
            b.extend(p.id.to_le_bytes());
            p.xyz.iter().for_each(|x| b.extend(x.to_le_bytes()));
            b.extend(p.rgb);
            b.extend(p.error.to_le_bytes());
            b.extend((p.track.len() as u64).to_le_bytes());
            for (img, idx) in &p.track {
                b.extend(img.to_le_bytes());
                b.extend(idx.to_le_bytes());
            }
        }
        fs::write(dir.join("points3D.bin"), b).unwrap();
    }

    /// Build a model from cameras, images (without features) and points with
    /// the ids of the images observing them; features are the projections.
    pub fn model(
        cameras: Vec<ColmapCamera>,
        images: Vec<ColmapImage>,
        points: &[(u64, [f64; 3], &[u32])],
    ) -> ColmapModel {
        let mut m = ColmapModel {
            cameras: cameras.into_iter().map(|c| (c.id, c)).collect(),
            images: images.into_iter().map(|i| (i.id, i)).collect(),
            points: BTreeMap::new(),
        };
        for &(id, xyz, seen_by) in points {
            let mut track = vec![];
            for img_id in seen_by {
                let img = m.images.get_mut(img_id).unwrap();
                let pose = img.cam_from_world().unwrap();
                let pc = pose * nalgebra::Vector4::new(xyz[0], xyz[1], xyz[2], 1.0);
                let cam = &m.cameras[&img.camera_id];
                let p = &cam.params;
                // Pinhole models only (fx is used for fy: the tests' cameras are square).
                let (f, cx, cy) = if cam.model == CameraModel::SIMPLE_PINHOLE {
                    (p[0], p[1], p[2])
                } else {
                    (p[0], p[2], p[3])
                };
                let xy = [f * pc.x / pc.z + cx, f * pc.y / pc.z + cy];
                track.push((*img_id, img.points2d.len() as u32));
                img.points2d.push(Point2D {
                    xy,
                    point3d_id: Some(id),
                });
            }
            m.points.insert(
                id,
                ColmapPoint {
                    id,
                    xyz,
                    rgb: [id as u8, 2, 3],
                    error: 0.5,
                    track,
                },
            );
        }
        m
    }

    pub fn pinhole(id: u32, width: u64, height: u64, f: f64) -> ColmapCamera {
        let params = vec![f, f, width as f64 / 2.0, height as f64 / 2.0];
        ColmapCamera {
            id,
            model: CameraModel::PINHOLE,
            width,
            height,
            params,
        }
    }

    pub fn image(
        id: u32,
        camera_id: u32,
        name: &str,
        qvec: [f64; 4],
        tvec: [f64; 3],
    ) -> ColmapImage {
        ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name: name.into(),
            points2d: vec![],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fixture::*;
    use super::*;

    fn sample() -> ColmapModel {
        let mut cams = vec![pinhole(3, 8, 6, 10.0)];
        cams.push(ColmapCamera {
            id: 9,
            model: CameraModel::from_name("OPENCV").unwrap(),
            width: 8,
            height: 6,
            params: vec![10.0, 11.0, 4.0, 3.0, 0.1, -0.01, 0.0, 0.0],
        });
        let images = vec![
            image(5, 3, "b.jpg", [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
            image(2, 9, "sub dir/a.jpg", [0.9, 0.1, 0.0, 0.0], [1.0, 0.0, 0.0]),
            image(40, 3, "empty.jpg", [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ];
        let mut m = model(
            cams,
            images,
            &[(7, [0.0, 0.0, 5.0], &[5, 2]), (100, [0.5, 0.2, 6.0], &[2])],
        );
        m.images.get_mut(&5).unwrap().points2d.push(Point2D {
            xy: [1.0, 2.0],
            point3d_id: None,
        });
        m
    }

    #[test]
    fn text_and_binary_round_trip() {
        let m = sample();
        let dir = tempfile::tempdir().unwrap();
        write_text(&dir.path().join("t"), &m);
        write_binary(&dir.path().join("b"), &m);
        assert_eq!(ColmapModel::read(&dir.path().join("t")).unwrap(), m);
        assert_eq!(ColmapModel::read(&dir.path().join("b")).unwrap(), m);
    }

    #[test]
    fn binary_is_preferred_and_model_folder_is_found() {
        let m = sample();
        let mut other = m.clone();
        other.images.remove(&40);
        let dir = tempfile::tempdir().unwrap();
        let sparse = dir.path().join("sparse/0");
        write_text(&sparse, &other);
        write_binary(&sparse, &m);
        assert_eq!(ColmapModel::find(dir.path()).unwrap(), sparse);
        assert_eq!(ColmapModel::read(&sparse).unwrap(), m, "the .bin files win");
        // A half binary model is not binary.
        fs::remove_file(sparse.join("points3D.bin")).unwrap();
        assert_eq!(ColmapModel::read(&sparse).unwrap(), other);
        let empty = tempfile::tempdir().unwrap();
        let e = ColmapModel::find(empty.path()).unwrap_err().to_string();
        assert!(e.contains("no COLMAP model found"), "{e}");
    }

    #[test]
    fn pose_from_quaternion() {
        let img = image(1, 1, "x", [2.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]);
        let m = img.cam_from_world().unwrap();
        assert_eq!(
            m,
            Matrix4::new(
                1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 0.0, 1.0
            )
        );
        // 90 degrees about z: x axis goes to y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let m = image(1, 1, "x", [h, 0.0, 0.0, h], [0.0; 3])
            .cam_from_world()
            .unwrap();
        let v = m * nalgebra::Vector4::new(1.0, 0.0, 0.0, 1.0);
        assert!((v - nalgebra::Vector4::new(0.0, 1.0, 0.0, 1.0)).norm() < 1e-12);
        assert!(
            image(1, 1, "x", [0.0; 4], [0.0; 3])
                .cam_from_world()
                .is_none()
        );
    }

    #[test]
    fn truncated_binary_files() {
        let dir = tempfile::tempdir().unwrap();
        write_binary(dir.path(), &sample());
        let cams = dir.path().join("cameras.bin");
        let full = fs::read(&cams).unwrap();
        // 8 count bytes + a 56-byte PINHOLE record: byte 70 is inside camera 2.
        fs::write(&cams, &full[..70]).unwrap();
        let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
        assert!(
            e.ends_with("cameras.bin: truncated at byte 70 (camera 2 of 2)"),
            "{e}"
        );
        fs::write(&cams, &full[..5]).unwrap();
        let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
        assert!(
            e.ends_with("cameras.bin: truncated at byte 5 (no camera count)"),
            "{e}"
        );
        // A huge count must fail on the data, not allocate.
        let mut huge = u64::MAX.to_le_bytes().to_vec();
        huge.extend(&full[8..]);
        fs::write(&cams, &huge).unwrap();
        let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("truncated at byte") && e.contains(&format!("camera 3 of {}", u64::MAX)),
            "{e}"
        );
        fs::write(&cams, &full).unwrap();

        let images = dir.path().join("images.bin");
        let mut b = fs::read(&images).unwrap();
        // Point-count field of the first image set to 2^60.
        let name_end =
            8 + 4 + 56 + 4 + b[8 + 4 + 56 + 4..].iter().position(|&c| c == 0).unwrap() + 1;
        b[name_end..name_end + 8].copy_from_slice(&(1u64 << 60).to_le_bytes());
        fs::write(&images, &b).unwrap();
        let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("images.bin: truncated at byte") && e.contains("(image 1 of 3)"),
            "{e}"
        );
    }

    #[test]
    fn unknown_binary_camera_model() {
        let dir = tempfile::tempdir().unwrap();
        write_binary(dir.path(), &sample());
        let cams = dir.path().join("cameras.bin");
        let mut b = fs::read(&cams).unwrap();
        b[12..16].copy_from_slice(&99i32.to_le_bytes());
        fs::write(&cams, &b).unwrap();
        let e = ColmapModel::read(dir.path()).unwrap_err().to_string();
        assert!(
            e.ends_with("cameras.bin: camera 1 of 2: camera 3 has unknown model id 99"),
            "{e}"
        );
    }

    #[test]
    fn text_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let m = sample();
        let read = |file: &str, text: &str| {
            write_text(dir.path(), &m);
            fs::write(dir.path().join(file), text).unwrap();
            ColmapModel::read(dir.path()).unwrap_err().to_string()
        };
        let e = read("cameras.txt", "# c\n3 PINHOLE 8 6 10 10 4\n");
        assert!(
            e.ends_with("cameras.txt:2: PINHOLE takes 4 parameters, found 3"),
            "{e}"
        );
        let e = read(
            "cameras.txt",
            "3 PINHOLE 8 6 10 10 4 3\n3 PINHOLE 8 6 10 10 4 3\n",
        );
        assert!(e.ends_with("cameras.txt:2: duplicate camera id 3"), "{e}");
        let e = read("cameras.txt", "3 FISHEYE42 8 6 1\n");
        assert!(
            e.ends_with("cameras.txt:1: unknown camera model `FISHEYE42`"),
            "{e}"
        );
        let e = read("images.txt", "# i\n\n5 1 0 0 0 0 0 0 3 b.jpg\n1 2 -1 4 5\n");
        assert!(
            e.ends_with("images.txt:4: expected `X Y POINT3D_ID` triples, found 5 numbers"),
            "{e}"
        );
        let e = read("images.txt", "5 1 0 0 0 0 0 3 b.jpg\n\n");
        assert!(e.ends_with("images.txt:1: expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, found 9 fields"), "{e}");
        let e = read("images.txt", "5 1 0 0 0 0 0 0 4 b.jpg\n\n");
        assert!(
            e.ends_with("images.txt: image 5 `b.jpg` uses camera 4, which cameras.txt lacks"),
            "{e}"
        );
        let e = read("points3D.txt", "7 0 0 5 1 2 3 0.5 5\n");
        assert!(
            e.contains("points3D.txt:1: expected `POINT3D_ID X Y Z R G B ERROR`"),
            "{e}"
        );
        let e = read("points3D.txt", "7 0 0 5 1 2 300 0.5 5 0\n");
        assert!(
            e.ends_with("points3D.txt:1: expected a colour byte, found `300`"),
            "{e}"
        );
    }

    #[test]
    fn image_without_features_keeps_its_empty_points_line() {
        let dir = tempfile::tempdir().unwrap();
        write_text(dir.path(), &sample());
        let m = ColmapModel::read(dir.path()).unwrap();
        assert!(m.images[&40].points2d.is_empty());
        assert_eq!(m.images[&2].name, "sub dir/a.jpg");
        assert_eq!(m.images[&2].observed_points().collect::<Vec<_>>(), [7, 100]);
    }
}
