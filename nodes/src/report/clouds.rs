//! The run's point clouds for the report's WebGL viewer (`viewer.js`): a
//! seeded random subset of each cloud (at most `cloud_points`), far
//! outliers left out of the view, positions quantised to 16 bits over the
//! box, RGB, and — where the run scored the cloud against another with
//! `eval.pointcloud` — each shown point's distance to the other cloud, so
//! the viewer can colour the points by error.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD;
use mvsflow_core::executor::manifest::RunManifest;

use super::{ReportOptions, Section, esc};
use crate::eval::cloud::nearest_distances;
use crate::formats::ply::read_ply;
use crate::scene::PointCloud;

/// A cloud file and, when known, the cloud it is scored against.
struct CloudFile {
    file: PathBuf,
    error: Option<ErrorRef>,
}

struct ErrorRef {
    against: PathBuf,
    tau: f64,
    /// The cloud is the eval's GT (distances measure completeness).
    is_gt: bool,
}

/// `(node, port)` feeding `port` of `node`.
type Source = (String, String);

fn cloud_files(dir: &Path, manifest: Option<&RunManifest>, files: &[PathBuf]) -> Vec<CloudFile> {
    let Some(m) = manifest else {
        return files
            .iter()
            .filter(|f| f.extension().is_some_and(|e| e == "ply"))
            .map(|f| CloudFile {
                file: f.clone(),
                error: None,
            })
            .collect();
    };
    let g = &m.graph;
    let source = |id: &str, port: &str| -> Option<Source> {
        g.source_of(id, port)
            .map(|(a, b)| (a.to_string(), b.to_string()))
    };
    // Which file holds the cloud from a given source: a writer's file, or
    // a .ply file the source node itself reads.
    let writers: Vec<(Source, PathBuf)> = g
        .nodes
        .iter()
        .filter(|n| n.type_name == "io.ply_writer")
        .filter_map(|n| {
            Some((
                source(&n.id, "points")?,
                PathBuf::from(n.str_param("file")?),
            ))
        })
        .filter(|(_, f)| dir.join(f).is_file())
        .collect();
    // A cloud is named by the node output it comes from, or (an
    // evaluation's `gt_file`) by its file.
    #[derive(PartialEq)]
    enum Cloud {
        Port(Source),
        File(PathBuf),
    }
    let file_of = |c: &Cloud| -> Option<PathBuf> {
        match c {
            Cloud::Port(s) => writers.iter().find(|(w, _)| w == s).map(|(_, f)| f.clone()),
            Cloud::File(f) => f.is_file().then(|| f.clone()),
        }
    };
    let evals: Vec<(Source, Cloud, f64)> = g
        .nodes
        .iter()
        .filter(|n| n.type_name == "eval.pointcloud")
        .filter_map(|n| {
            let tau = n.num_param("tau").unwrap_or(f64::NAN);
            let gt = match source(&n.id, "gt") {
                Some(s) => Cloud::Port(s),
                None => Cloud::File(PathBuf::from(
                    n.str_param("gt_file").filter(|f| !f.is_empty())?,
                )),
            };
            Some((source(&n.id, "points")?, gt, tau))
        })
        .collect();
    writers
        .iter()
        .map(|(src, file)| {
            let error = evals.iter().find_map(|(pred, gt, tau)| {
                let here = Cloud::Port(src.clone());
                let pred = Cloud::Port(pred.clone());
                let (other, is_gt) = if pred == here {
                    (gt, false)
                } else if *gt == here {
                    (&pred, true)
                } else {
                    return None;
                };
                Some(ErrorRef {
                    against: file_of(other)?,
                    tau: *tau,
                    is_gt,
                })
            });
            CloudFile {
                file: file.clone(),
                error,
            }
        })
        .collect()
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Indices of the finite points kept: all when there are at most `budget`,
/// else each with probability `budget / n` (seeded; no stride pattern).
pub(super) fn subset(cloud: &PointCloud, budget: usize) -> Vec<usize> {
    let finite = |i: &usize| cloud.positions[*i].iter().all(|c| c.is_finite());
    let n = cloud.len();
    if n <= budget {
        return (0..n).filter(finite).collect();
    }
    let threshold = (budget as f64 / n as f64 * u64::MAX as f64) as u64;
    (0..n)
        .filter(|&i| splitmix(i as u64) < threshold)
        .filter(finite)
        .collect()
}

/// The box the view frames: per axis the 0.5–99.5 % quantiles widened by
/// a quarter of their span on each side (a few far outliers would
/// otherwise shrink the cloud to a dot).
fn view_box(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [0f32; 3];
    let mut hi = [0f32; 3];
    for a in 0..3 {
        let mut v: Vec<f32> = points.iter().map(|p| p[a]).collect();
        let q = |v: &mut Vec<f32>, f: f64| {
            let k = ((v.len() - 1) as f64 * f).round() as usize;
            *v.select_nth_unstable_by(k, f32::total_cmp).1
        };
        let (l, h) = (q(&mut v, 0.005), q(&mut v, 0.995));
        let pad = (h - l) * 0.25;
        lo[a] = l - pad;
        hi[a] = h + pad;
    }
    (lo, hi)
}

#[derive(serde::Serialize)]
struct CloudJson {
    name: String,
    shown: usize,
    total: usize,
    bbox: [[f32; 3]; 2],
    positions: String,
    colors: String,
    error: Option<String>,
    error_label: Option<String>,
    error_max: Option<f64>,
}

/// The section, the number of clouds and the points shown in all.
pub(super) fn section(
    dir: &Path,
    manifest: Option<&RunManifest>,
    files: &[PathBuf],
    opts: &ReportOptions,
) -> Option<(Section, usize, usize)> {
    let mut all = cloud_files(dir, manifest, files);
    // The run's own (scored) clouds first: the viewer opens on the first.
    all.sort_by_key(|c| match &c.error {
        Some(e) if !e.is_gt => 0,
        None => 1,
        Some(_) => 2,
    });
    if all.is_empty() {
        return None;
    }
    let mut clouds = Vec::new();
    let mut notes = String::new();
    for cf in all.iter().take(opts.max_clouds) {
        match cloud_json(dir, cf, opts.cloud_points) {
            Ok(c) => clouds.push(c),
            Err(e) => {
                let _ = write!(
                    notes,
                    "<p class=\"note\">{}: {}</p>",
                    esc(&cf.file.display().to_string()),
                    esc(&e)
                );
            }
        }
    }
    if all.len() > opts.max_clouds {
        let _ = write!(
            notes,
            "<p class=\"note\">Showing {} of {} clouds.</p>",
            opts.max_clouds,
            all.len()
        );
    }
    let shown: usize = clouds.iter().map(|c| c.shown).sum();
    let n = clouds.len();
    let json = serde_json::json!({ "clouds": clouds })
        .to_string()
        .replace("</", "<\\/");
    let mut html = String::from(
        "<p>Drag to orbit, right-drag or shift-drag to pan, wheel to zoom, double-click to reset. \
         Colour by error shows each point's distance to the cloud it was scored against \
         (nearest point; the evaluation itself may also crop, mask or decimate).</p>",
    );
    html.push_str(&notes);
    let _ = write!(
        html,
        "<script type=\"application/json\" id=\"mvsflow-clouds\">{json}</script><div class=\"cloud-viewer\" data-clouds=\"mvsflow-clouds\"></div>"
    );
    Some((
        Section {
            id: "clouds",
            title: format!("Point clouds ({n})"),
            html,
        },
        n,
        shown,
    ))
}

fn cloud_json(dir: &Path, cf: &CloudFile, budget: usize) -> Result<CloudJson, String> {
    let cloud = read_ply(dir.join(&cf.file)).map_err(|e| e.to_string())?;
    let idx = subset(&cloud, budget);
    let mut pts: Vec<[f32; 3]> = idx.iter().map(|&i| cloud.positions[i]).collect();
    let mut cols: Vec<[u8; 3]> = idx
        .iter()
        .map(|&i| cloud.colors.get(i).copied().unwrap_or([200, 200, 200]))
        .collect();
    if !pts.is_empty() {
        let (lo, hi) = view_box(&pts);
        let inside = |p: &[f32; 3]| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]);
        let keep: Vec<bool> = pts.iter().map(inside).collect();
        let mut k = keep.iter();
        pts.retain(|_| *k.next().unwrap_or(&false));
        let mut k = keep.iter();
        cols.retain(|_| *k.next().unwrap_or(&false));
    }
    let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
    for p in &pts {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if pts.is_empty() {
        (lo, hi) = ([0.0; 3], [0.0; 3]);
    }
    let mut q = Vec::with_capacity(pts.len() * 6);
    for p in &pts {
        for a in 0..3 {
            let span = hi[a] - lo[a];
            let t = if span > 0.0 {
                (p[a] - lo[a]) / span
            } else {
                0.5
            };
            q.extend_from_slice(&((t * 65535.0).round().clamp(0.0, 65535.0) as u16).to_le_bytes());
        }
    }
    let colors: Vec<u8> = cols.iter().flatten().copied().collect();
    let (mut error, mut error_label, mut error_max) = (None, None, None);
    if let Some(er) = &cf.error {
        let other = read_ply(dir.join(&er.against)).map_err(|e| e.to_string())?;
        let (reference, _) = crate::eval::cloud::finite_points(&other);
        let queries: Vec<[f64; 3]> = pts.iter().map(|p| p.map(f64::from)).collect();
        let d = nearest_distances(&queries, &reference).map_err(|e| e.to_string())?;
        let max = if er.tau.is_finite() && er.tau > 0.0 {
            2.0 * er.tau
        } else {
            let mut s: Vec<f64> = d.iter().copied().filter(|x| x.is_finite()).collect();
            s.sort_by(f64::total_cmp);
            s.get(s.len() * 9 / 10).copied().unwrap_or(1.0).max(1e-12)
        };
        let bytes: Vec<u8> = d
            .iter()
            .map(|&x| {
                if x.is_finite() {
                    (x / max * 254.0).round().clamp(0.0, 254.0) as u8
                } else {
                    255
                }
            })
            .collect();
        error = Some(STANDARD.encode(bytes));
        error_label = Some(format!(
            "distance to the nearest point of {}{} (τ = {})",
            er.against.display(),
            if er.is_gt { ", i.e. completeness" } else { "" },
            er.tau
        ));
        error_max = Some(max);
    }
    Ok(CloudJson {
        name: cf.file.display().to_string(),
        shown: pts.len(),
        total: cloud.len(),
        bbox: [lo, hi],
        positions: STANDARD.encode(q),
        colors: STANDARD.encode(colors),
        error,
        error_label,
        error_max,
    })
}
