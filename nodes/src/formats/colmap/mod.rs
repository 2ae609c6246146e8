//! Reader for COLMAP sparse models: `cameras`, `images` and `points3D`, text
//! or binary (docs/formats.md). Like COLMAP's `Reconstruction::Read`, a folder
//! holding both is read as binary; errors name the file and line or byte.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use nalgebra::{Matrix4, Quaternion, UnitQuaternion};

mod binary;
#[cfg(test)]
mod tests;
mod text;
use binary::*;
use text::*;

super::format_error!(
    /// A COLMAP model file that cannot be read.
    ColmapError
);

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
    pub fn find(workspace: &Path) -> Result<PathBuf, ColmapError> {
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
                ColmapError::invalid(
                    workspace,
                    "no COLMAP model found: looked for cameras, images and points3D (.bin or .txt) \
                 in sparse/, sparse/0/ and the folder itself",
                )
            })
    }

    /// Read the model in `dir` (binary if complete, else text).
    pub fn read(dir: &Path) -> Result<ColmapModel, ColmapError> {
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
                return Err(ColmapError::invalid(
                    dir,
                    "not a COLMAP model: needs cameras, images and points3D, all .bin or all .txt",
                ));
            }
        };
        let ext = format.unwrap_or("txt");
        for image in model.images.values() {
            if !model.cameras.contains_key(&image.camera_id) {
                return Err(ColmapError::invalid(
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
