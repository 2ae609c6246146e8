//! Per-view thumbnails side by side: one row per view, one column per
//! per-view image folder (the photo, the predicted and GT depth previews,
//! the error map), each thumbnail linking to the full image beside the
//! report.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use image::codecs::jpeg::JpegEncoder;
use mvsflow_core::executor::manifest::RunManifest;

use super::{ReportOptions, Section, data_url, esc};

/// Writer node types that write one image per view into `dir`, in the
/// order their columns appear.
const PER_VIEW_WRITERS: [&str; 3] = ["io.photo_png", "io.depth_png", "io.error_png"];

struct Column {
    dir: PathBuf,
    /// The writer node, when the run's record names it.
    node: Option<(String, String)>,
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

fn columns(manifest: Option<&RunManifest>, files: &[PathBuf]) -> Vec<Column> {
    let mut per_dir: BTreeMap<PathBuf, usize> = BTreeMap::new();
    for f in files.iter().filter(|f| is_image(f)) {
        if let Some(d) = f.parent().filter(|d| !d.as_os_str().is_empty()) {
            *per_dir.entry(d.to_path_buf()).or_default() += 1;
        }
    }
    if let Some(m) = manifest {
        let mut cols = Vec::new();
        for ty in PER_VIEW_WRITERS {
            for n in m.graph.nodes.iter().filter(|n| n.type_name == ty) {
                if let Some(dir) = n.str_param("dir").map(PathBuf::from)
                    && per_dir.contains_key(&dir)
                {
                    cols.push(Column {
                        dir,
                        node: Some((n.id.clone(), n.type_name.clone())),
                    });
                }
            }
        }
        if !cols.is_empty() {
            return cols;
        }
    }
    // No record: folders of several images are taken as per-view folders.
    per_dir
        .into_iter()
        .filter(|(_, n)| *n >= 2)
        .map(|(dir, _)| Column { dir, node: None })
        .collect()
}

/// The section and the number of views shown.
pub(super) fn section(
    dir: &Path,
    manifest: Option<&RunManifest>,
    files: &[PathBuf],
    opts: &ReportOptions,
) -> Option<(Section, usize)> {
    let cols = columns(manifest, files);
    if cols.is_empty() {
        return None;
    }
    // view name -> column -> file
    let mut views: BTreeMap<String, BTreeMap<usize, PathBuf>> = BTreeMap::new();
    for f in files.iter().filter(|f| is_image(f)) {
        let Some(parent) = f.parent() else { continue };
        if let Some(c) = cols.iter().position(|c| c.dir == parent)
            && let Some(stem) = f.file_stem()
        {
            views
                .entry(stem.to_string_lossy().into_owned())
                .or_default()
                .insert(c, f.clone());
        }
    }
    let total = views.len();
    let shown: BTreeSet<&String> = views.keys().take(opts.max_views).collect();
    let mut html = String::new();
    if total > shown.len() {
        let _ = write!(
            html,
            "<p class=\"note\">Showing the first {} of {total} views (by name); every image is in the folders listed below.</p>",
            shown.len()
        );
    }
    html.push_str("<div class=\"scroll\"><table class=\"thumbs\"><tr><th>view</th>");
    for c in &cols {
        let sub = c
            .node
            .as_ref()
            .map(|(id, ty)| format!("<br><small>{} · {}</small>", esc(id), esc(ty)))
            .unwrap_or_default();
        let _ = write!(
            html,
            "<th><code>{}/</code>{sub}</th>",
            esc(&c.dir.display().to_string())
        );
    }
    html.push_str("</tr>");
    for (name, row) in views.iter().filter(|(n, _)| shown.contains(n)) {
        let _ = write!(html, "<tr><th>{}</th>", esc(name));
        for c in 0..cols.len() {
            match row.get(&c) {
                Some(rel) => match thumbnail(&dir.join(rel), opts.thumb_width) {
                    Ok(url) => {
                        let href = esc(&rel.to_string_lossy());
                        let _ = write!(
                            html,
                            "<td><a href=\"{href}\"><img class=\"thumb\" src=\"{url}\" alt=\"{href}\"></a></td>"
                        );
                    }
                    Err(e) => {
                        let _ = write!(html, "<td class=\"missing\">cannot read: {}</td>", esc(&e));
                    }
                },
                None => html.push_str("<td class=\"missing\">–</td>"),
            }
        }
        html.push_str("</tr>");
    }
    html.push_str("</table></div>");
    Some((
        Section {
            id: "views",
            title: format!("Views ({total})"),
            html,
        },
        shown.len(),
    ))
}

/// A JPEG thumbnail at most `width` pixels wide, as a `data:` URL.
fn thumbnail(path: &Path, width: u32) -> Result<String, String> {
    let img = image::open(path).map_err(|e| e.to_string())?.to_rgb8();
    let (w, h) = img.dimensions();
    let img = if w > width {
        let th = ((h as u64 * width as u64) / w as u64).max(1) as u32;
        image::imageops::thumbnail(&img, width, th)
    } else {
        img
    };
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut bytes, 88)
        .encode_image(&img)
        .map_err(|e| e.to_string())?;
    Ok(data_url("image/jpeg", &bytes))
}
