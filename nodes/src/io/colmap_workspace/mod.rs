//! `io.colmap_workspace`: mvsflow's depth maps as a COLMAP dense workspace
//! (docs/formats.md "COLMAP dense workspace"), so `colmap stereo_fusion` and
//! COLMAP's meshers run on them unchanged: `images/`, a text sparse model,
//! `stereo/{depth,normal}_maps/NAME.geometric.bin`, `stereo/fusion.cfg`.
//!
//! Pixel convention: COLMAP's fusion back-projects depth-map pixel
//! (col, row) as K⁻¹[col, row, 1] with the K of `cameras.txt`, no half-pixel
//! shift — mvsflow's own convention — so K is written unchanged; only the 2D
//! observations of sparse points get COLMAP's +0.5 (checked by the fusion
//! test: the fused points land on the exact surface). Reading this
//! workspace back with `io.colmap_scene` therefore gives cx, cy 0.5 smaller
//! than the cameras that made it.
//!
//! Sparse points: fusion chooses which views to fuse from the points the
//! views share (fusion aborts or fuses nothing without them), so points are
//! sampled from the depth maps every `sparse_step` pixels and tracked into
//! every other view whose depth agrees within 1%.

use std::fmt::Write as _;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use image::RgbImage;
use mvsflow_core::param::OutputPath;
use mvsflow_core::{
    BuildCtx, GatherInputs, GatherNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind,
    Outputs, Params, Port, RunCtx,
};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::formats::colmap_dense::write_colmap_bin;
use crate::formats::colormap::write_png;
use crate::scene::{Camera, DepthMap, View, ViewSet};

#[cfg(test)]
mod tests;

const DEPTH: Port<DepthMap> = Port::new(
    "depth",
    "Depth of the reference view (any resolution of its image); not finite or <= 0 = no depth",
);
const VIEWS: Port<ViewSet> = Port::new("views", "Reference view (camera, colours, name)");

/// Relative depth agreement for a sparse observation in another view.
const TRACK_DEPTH_TOLERANCE: f64 = 0.01;

fn valid(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Unit normals in the camera frame from planar depth, facing the camera,
/// as 3 planes (x, y, z) of `width * height`; 0 where depth is invalid.
/// Tangents are one-sided differences toward the neighbour whose depth is
/// closer, so a depth edge does not bend the normals of the surface in
/// front of it; a pixel without a valid neighbour along an axis faces the
/// camera.
pub fn normals_from_depth(depth: &DepthMap, pixel_from_cam: &Matrix3<f64>) -> Vec<f32> {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let k = pixel_from_cam;
    let (fx, fy, cx, cy) = (k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]);
    let point = |col: usize, row: usize| -> Option<Vector3<f64>> {
        let d = depth.data[row * w + col];
        valid(d).then(|| {
            let d = d as f64;
            Vector3::new((col as f64 - cx) / fx * d, (row as f64 - cy) / fy * d, d)
        })
    };
    // The tangent along one axis: the difference to the closer-in-depth of
    // the two neighbours, always pointing in the axis' positive direction.
    let tangent = |p: &Vector3<f64>,
                   prev: Option<Vector3<f64>>,
                   next: Option<Vector3<f64>>|
     -> Option<Vector3<f64>> {
        match (prev, next) {
            (Some(a), Some(b)) => {
                if (b.z - p.z).abs() <= (p.z - a.z).abs() {
                    Some(b - p)
                } else {
                    Some(p - a)
                }
            }
            (Some(a), None) => Some(p - a),
            (None, Some(b)) => Some(b - p),
            (None, None) => None,
        }
    };
    let mut out = vec![0f32; 3 * w * h];
    let plane = w * h;
    for row in 0..h {
        for col in 0..w {
            let Some(p) = point(col, row) else {
                continue;
            };
            let left = (col > 0).then(|| point(col - 1, row)).flatten();
            let right = (col + 1 < w).then(|| point(col + 1, row)).flatten();
            let up = (row > 0).then(|| point(col, row - 1)).flatten();
            let down = (row + 1 < h).then(|| point(col, row + 1)).flatten();
            let n = match (tangent(&p, left, right), tangent(&p, up, down)) {
                (Some(u), Some(v)) => u.cross(&v),
                _ => -p,
            };
            let mut n = match n.try_normalize(1e-300) {
                Some(n) => n,
                None => -p.normalize(),
            };
            // x right, y down: (+x) x (+y) = +z points away; face the camera.
            if n.dot(&p) > 0.0 {
                n = -n;
            }
            let i = row * w + col;
            out[i] = n.x as f32;
            out[plane + i] = n.y as f32;
            out[2 * plane + i] = n.z as f32;
        }
    }
    out
}

/// One exported view: the camera at the depth map's resolution.
pub struct ExportView<'a> {
    /// Image file name inside `images/` (`NAME.png`).
    pub file_name: String,
    pub camera: Camera,
    pub depth: &'a DepthMap,
    pub image: std::borrow::Cow<'a, RgbImage>,
}

/// The camera and image of `view` at the resolution of `depth`: the
/// network predicts at a fraction of the image size with K scaled by the
/// same factor, so the exported camera describes the depth map's pixels.
pub fn export_view<'a>(depth: &'a DepthMap, view: &'a View) -> Result<ExportView<'a>, NodeError> {
    let cam = &view.camera;
    if depth.width == 0
        || depth.height == 0
        || depth.data.len() != depth.width as usize * depth.height as usize
    {
        return Err(NodeError::msg(format!(
            "view `{}`: depth map is {}x{} with {} values",
            view.name,
            depth.width,
            depth.height,
            depth.data.len()
        )));
    }
    let mut camera = cam.clone();
    let mut image = std::borrow::Cow::Borrowed(view.image.as_ref());
    if (depth.width, depth.height) != (cam.width, cam.height) {
        camera = cam.at_resolution(depth.width, depth.height).ok_or_else(|| {
            NodeError::msg(format!(
                "view `{}`: depth map is {}x{} but the camera is {}x{}: not the same image at another resolution",
                view.name, depth.width, depth.height, cam.width, cam.height
            ))
        })?;
        image = std::borrow::Cow::Owned(image::imageops::resize(
            view.image.as_ref(),
            depth.width,
            depth.height,
            image::imageops::FilterType::Triangle,
        ));
    }
    Ok(ExportView {
        file_name: format!("{}.png", view.name),
        camera,
        depth,
        image,
    })
}

/// Where the workspace files go: `sink(relative path, writer)`.
pub type Sink<'s> = dyn Fn(&Path, &mut dyn FnMut(&mut dyn Write) -> io::Result<()>) -> Result<(), NodeError>
    + Sync
    + 's;

/// Write the whole workspace through `sink`.
pub fn write_workspace(
    views: &[ExportView],
    sparse_step: u32,
    sink: &Sink,
) -> Result<(), NodeError> {
    let mut names = std::collections::BTreeSet::new();
    for v in views {
        if !names.insert(v.file_name.as_str()) {
            return Err(NodeError::msg(format!(
                "two views are both named `{}`",
                v.file_name
            )));
        }
    }
    views
        .par_iter()
        .try_for_each(|v| -> Result<(), NodeError> {
            let (w, h) = (v.depth.width, v.depth.height);
            sink(&Path::new("images").join(&v.file_name), &mut |out| {
                write_png(out, &v.image)
            })?;
            let depth: Vec<f32> = v
                .depth
                .data
                .iter()
                .map(|&d| if valid(d) { d } else { 0.0 })
                .collect();
            sink(
                &Path::new("stereo/depth_maps").join(format!("{}.geometric.bin", v.file_name)),
                &mut |out| write_colmap_bin(out, w, h, 1, &depth),
            )?;
            let normals = normals_from_depth(v.depth, &v.camera.pixel_from_cam);
            sink(
                &Path::new("stereo/normal_maps").join(format!("{}.geometric.bin", v.file_name)),
                &mut |out| write_colmap_bin(out, w, h, 3, &normals),
            )
        })?;
    let model = sparse_model(views, sparse_step)?;
    for (file, text) in [
        ("cameras.txt", &model.cameras),
        ("images.txt", &model.images),
        ("points3D.txt", &model.points),
    ] {
        sink(&Path::new("sparse").join(file), &mut |out| {
            out.write_all(text.as_bytes())
        })?;
    }
    let mut cfg = String::new();
    for v in views {
        cfg.push_str(&v.file_name);
        cfg.push('\n');
    }
    sink(Path::new("stereo/fusion.cfg"), &mut |out| {
        out.write_all(cfg.as_bytes())
    })
}

/// The text sparse model.
pub struct SparseText {
    pub cameras: String,
    pub images: String,
    pub points: String,
}

/// Cameras (PINHOLE, K unchanged), images (poses, observations at +0.5)
/// and sparse points sampled from the depth maps (module docs).
pub fn sparse_model(views: &[ExportView], sparse_step: u32) -> Result<SparseText, NodeError> {
    let step = sparse_step.max(1) as usize;
    let poses = views
        .iter()
        .map(|v| {
            v.camera.world_from_cam().ok_or_else(|| {
                NodeError::msg(format!(
                    "view `{}`: camera pose is not invertible",
                    v.file_name
                ))
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    // Per view: its sampled points (position, colour, observations as
    // (view, col, row)) in every view that agrees.
    type Track = Vec<(usize, f64, f64)>;
    type Sampled = Vec<(Vector3<f64>, [u8; 3], Track)>;
    let sampled: Vec<Sampled> = views
        .par_iter()
        .enumerate()
        .map(|(i, v)| {
            let mut out = Vec::new();
            let (w, h) = (v.depth.width as usize, v.depth.height as usize);
            for row in (step / 2..h).step_by(step) {
                for col in (step / 2..w).step_by(step) {
                    let d = v.depth.data[row * w + col];
                    if !valid(d) {
                        continue;
                    }
                    let p = v
                        .camera
                        .backproject(&poses[i], col as f64, row as f64, d as f64);
                    let mut track = vec![(i, col as f64, row as f64)];
                    for (j, o) in views.iter().enumerate() {
                        if j == i {
                            continue;
                        }
                        let Some((c, r, z)) = o.camera.project(&p) else {
                            continue;
                        };
                        let (ci, ri) = (c.round(), r.round());
                        if ci < 0.0
                            || ri < 0.0
                            || ci >= o.depth.width as f64
                            || ri >= o.depth.height as f64
                        {
                            continue;
                        }
                        let dz = o.depth.get(ci as u32, ri as u32);
                        if valid(dz) && ((dz as f64 - z) / z).abs() < TRACK_DEPTH_TOLERANCE {
                            track.push((j, c, r));
                        }
                    }
                    if track.len() >= 2 {
                        out.push((p, v.image.get_pixel(col as u32, row as u32).0, track));
                    }
                }
            }
            out
        })
        .collect();

    let mut cameras = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# written by mvsflow: PINHOLE fx fy cx cy, K of the depth maps (COLMAP dense convention)\n",
    );
    for (i, v) in views.iter().enumerate() {
        let k = &v.camera.pixel_from_cam;
        let _ = writeln!(
            cameras,
            "{} PINHOLE {} {} {:?} {:?} {:?} {:?}",
            i + 1,
            v.camera.width,
            v.camera.height,
            k[(0, 0)],
            k[(1, 1)],
            k[(0, 2)],
            k[(1, 2)]
        );
    }
    let mut observations: Vec<Vec<(f64, f64, u64)>> = vec![vec![]; views.len()];
    let mut points = String::from(
        "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# written by mvsflow: sampled from the depth maps\n",
    );
    let mut id = 0u64;
    for (p, rgb, track) in sampled.iter().flatten() {
        id += 1;
        let _ = write!(
            points,
            "{id} {:?} {:?} {:?} {} {} {} 0",
            p.x, p.y, p.z, rgb[0], rgb[1], rgb[2]
        );
        for &(j, c, r) in track {
            let _ = write!(points, " {} {}", j + 1, observations[j].len());
            // COLMAP's sparse convention: the top-left pixel's centre is 0.5.
            observations[j].push((c + 0.5, r + 0.5, id));
        }
        points.push('\n');
    }
    let mut images = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    for (i, v) in views.iter().enumerate() {
        let m = &v.camera.cam_from_world;
        let r = Rotation3::from_matrix(&Matrix3::from_fn(|a, b| m[(a, b)]));
        let mut q = UnitQuaternion::from_rotation_matrix(&r);
        if q.w < 0.0 {
            q = UnitQuaternion::new_unchecked(-q.into_inner());
        }
        let _ = writeln!(
            images,
            "{} {:?} {:?} {:?} {:?} {:?} {:?} {:?} {} {}",
            i + 1,
            q.w,
            q.i,
            q.j,
            q.k,
            m[(0, 3)],
            m[(1, 3)],
            m[(2, 3)],
            i + 1,
            v.file_name
        );
        let obs: Vec<String> = observations[i]
            .iter()
            .map(|(x, y, p)| format!("{x:?} {y:?} {p}"))
            .collect();
        let _ = writeln!(images, "{}", obs.join(" "));
    }
    Ok(SparseText {
        cameras,
        images,
        points,
    })
}

mvsflow_core::node_params! {
    /// Parameters of `io.colmap_workspace`.
    pub struct ColmapWorkspaceParams {
        /// Workspace directory; then `colmap stereo_fusion --workspace_path DIR --input_type geometric`
        pub dir: OutputPath = "colmap";
        /// Sample a sparse point every this many depth pixels (fusion picks overlapping views from them)
        pub sparse_step: usize = 16, in [1.0, 4096.0];
    }
}

pub struct Factory;

impl NodeFactory for Factory {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new(
            "io.colmap_workspace",
            NodeKind::Gather,
            "Write depth maps as a COLMAP dense workspace (images, sparse text model, geometric depth/normal maps, fusion.cfg) for `colmap stereo_fusion`",
        )
        .input(DEPTH.spec())
        .input(VIEWS.spec())
        .params(ColmapWorkspaceParams::specs())
    }

    fn build(&self, params: &Params, _ctx: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let p = ColmapWorkspaceParams::from_params(params)?;
        Ok(NodeImpl::Gather(Box::new(ColmapWorkspace {
            dir: p.dir.path().to_path_buf(),
            sparse_step: p.sparse_step.clamp(1, 4096) as u32,
        })))
    }
}

struct ColmapWorkspace {
    dir: PathBuf,
    sparse_step: u32,
}

impl GatherNode for ColmapWorkspace {
    fn run(&self, ctx: &RunCtx, inputs: &GatherInputs) -> Result<Outputs, NodeError> {
        let mut exported = Vec::with_capacity(inputs.items.len());
        for (_key, item) in &inputs.items {
            let depth = item.get(DEPTH)?;
            let views = item.get(VIEWS)?;
            exported.push(export_view(depth, &views.reference)?);
        }
        let sink = |rel: &Path, write: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>| {
            ctx.write_atomic(&self.dir.join(rel), |w| write(w))
                .map(|_| ())
        };
        write_workspace(&exported, self.sparse_step, &sink)?;
        tracing::info!(
            node = ctx.node_id,
            views = exported.len(),
            dir = %ctx.output_path(&self.dir).display(),
            "wrote COLMAP workspace"
        );
        Ok(Outputs::new())
    }
}
