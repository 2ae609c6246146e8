//! `report.html`: one self-contained page per run directory, built from what
//! the run left there — its record (`run.json`: graph, settings, timings),
//! the metrics JSON of its evaluators, the per-view PNGs of its writers, its
//! point clouds, the training log (`loss.csv`) and an ablation's
//! `results.json`. No network is needed to open it: images are embedded as
//! thumbnails, clouds as decimated quantised arrays drawn by a WebGL viewer
//! written for it (`viewer.js`), figures as SVG drawn with `plotters`.
//!
//! The same function serves the end of `mvsflow run`/`train`/`ablate` and
//! `mvsflow report DIR`, which rebuilds the page of a finished or an
//! interrupted run.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use mvsflow_core::executor::manifest::{MANIFEST, RunManifest};

mod clouds;
mod graph_svg;
mod metrics;
mod plots;
mod training;
mod views;

#[cfg(test)]
mod tests;

/// The report's file name inside the run directory.
pub const REPORT: &str = "report.html";

/// Bounds that keep the page quick to open for a large run.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// Views shown as thumbnail rows (the first ones by name).
    pub max_views: usize,
    /// Thumbnail width in pixels.
    pub thumb_width: u32,
    /// Points shown per cloud (a random subset beyond that).
    pub cloud_points: usize,
    /// Clouds shown in the viewer.
    pub max_clouds: usize,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            max_views: 48,
            thumb_width: 240,
            cloud_points: 150_000,
            max_clouds: 4,
        }
    }
}

/// What was written.
#[derive(Clone, Debug)]
pub struct ReportSummary {
    pub path: PathBuf,
    pub bytes: u64,
    pub views: usize,
    pub clouds: usize,
    pub points_shown: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{}: not a directory", .0.display())]
    NotADir(PathBuf),
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// One part of the page: a heading, its HTML, and a line for the contents.
struct Section {
    id: &'static str,
    title: String,
    html: String,
}

/// Build `DIR/report.html` from the run directory `dir`.
pub fn write_report(dir: &Path, opts: &ReportOptions) -> Result<ReportSummary, ReportError> {
    if !dir.is_dir() {
        return Err(ReportError::NotADir(dir.to_path_buf()));
    }
    let manifest = match RunManifest::read(dir) {
        Ok(m) => Some(m),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => {
            tracing::warn!("{e}; the report shows the files only");
            None
        }
    };
    let files = list_files(dir);
    let mut sections = Vec::new();
    let mut notes = Vec::new();
    if let Some(m) = &manifest {
        sections.push(run_section(m));
        sections.push(Section {
            id: "graph",
            title: format!("Graph ({} nodes)", m.graph.nodes.len()),
            html: graph_svg::render(&m.graph),
        });
        if !m.node_stats.is_empty() {
            sections.push(Section {
                id: "timings",
                title: "Time per node".into(),
                html: timings_table(m),
            });
        }
    } else if !dir.join("results.json").is_file() && !is_benchmark(dir) {
        notes.push(format!(
            "{} has no {MANIFEST} (not written by mvsflow run/train, or by a version before it): the graph, settings and timings are unknown",
            dir.display()
        ));
    }
    if let Some(s) = metrics::section(dir, &files) {
        sections.push(s);
    }
    if let Some(s) = training::ablation_section(dir) {
        sections.push(s);
    }
    if let Some(s) = training::loss_section(dir) {
        sections.push(s);
    }
    let views = views::section(dir, manifest.as_ref(), &files, opts);
    let n_views = views.as_ref().map_or(0, |v| v.1);
    if let Some((s, _)) = views {
        sections.push(s);
    }
    let clouds = clouds::section(dir, manifest.as_ref(), &files, opts);
    let (n_clouds, points_shown) = clouds.as_ref().map_or((0, 0), |c| (c.1, c.2));
    if let Some((s, _, _)) = clouds {
        sections.push(s);
    }
    sections.push(files_section(dir, &files));

    let title = manifest
        .as_ref()
        .map_or_else(|| dir.display().to_string(), |m| m.graph.name.clone());
    let html = assemble(&title, manifest.as_ref(), &sections, &notes);
    let path = dir.join(REPORT);
    mvsflow_core::output::write_atomic(&path, |w| w.write_all(html.as_bytes())).map_err(
        |source| ReportError::Write {
            path: path.clone(),
            source,
        },
    )?;
    Ok(ReportSummary {
        bytes: html.len() as u64,
        path,
        views: n_views,
        clouds: n_clouds,
        points_shown,
    })
}

/// Whether `dir` is a benchmark's results folder (`mvsflow bench`: a
/// top-level JSON with a `benchmark` and its `table`), which has no run record.
fn is_benchmark(dir: &Path) -> bool {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return false;
    };
    entries.flatten().any(|e| {
        let p = e.path();
        p.extension().is_some_and(|x| x == "json")
            && std::fs::read_to_string(&p)
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .is_some_and(|v| v.get("benchmark").is_some() && v.get("table").is_some())
    })
}

/// Every file under `dir` (relative paths, sorted), without the report
/// itself and the temporary and lock files of a run.
fn list_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let path = e.path();
            let name = e.file_name();
            if name.to_string_lossy().starts_with('.') {
                continue;
            }
            match e.file_type() {
                Ok(t) if t.is_dir() => stack.push(path),
                Ok(t) if t.is_file() => {
                    let rel = path.strip_prefix(dir).unwrap_or(&path).to_path_buf();
                    if rel != Path::new(REPORT) {
                        out.push(rel);
                    }
                }
                _ => {}
            }
        }
    }
    out.sort();
    out
}

fn run_section(m: &RunManifest) -> Section {
    let status = match m.status.as_str() {
        "running" if pid_alive(m.pid) => "still running (this page shows what it has written so far)".to_string(),
        "running" => "interrupted: the process ended before the run did (killed or crashed); `--resume` continues it".to_string(),
        "failed" => format!("failed: {}", m.error.as_deref().unwrap_or("unknown error")),
        other => other.to_string(),
    };
    let mut rows: Vec<(&str, String)> = vec![
        ("status", status),
        ("kind", m.kind.clone()),
        ("started", format_unix(m.started)),
        ("elapsed", format_seconds(m.elapsed())),
    ];
    if m.kind == "train" {
        rows.push(("steps done", m.items.to_string()));
    } else {
        let skipped = if m.items_skipped > 0 {
            format!(" ({} skipped by --resume)", m.items_skipped)
        } else {
            String::new()
        };
        rows.push(("views", format!("{}{skipped}", m.items)));
    }
    rows.push(("command", m.command.join(" ")));
    rows.push((
        "machine",
        format!(
            "{}; worker threads: {}",
            if m.cpu.is_empty() {
                "CPU unknown"
            } else {
                &m.cpu
            },
            if m.threads == 0 {
                "one per core".to_string()
            } else {
                m.threads.to_string()
            }
        ),
    ));
    rows.push(("mvsflow", m.mvsflow_version.clone()));
    let mut html = String::from("<table class=\"kv\">");
    for (k, v) in rows {
        let _ = write!(html, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(&v));
    }
    html.push_str("</table>");
    html.push_str("<details><summary>Settings of every node</summary><table class=\"grid\"><tr><th>node</th><th>type</th><th>device</th><th>parameters</th></tr>");
    for n in &m.graph.nodes {
        let params: Vec<String> = n
            .params
            .iter()
            .map(|(k, v)| format!("{}&nbsp;=&nbsp;{}", esc(k), esc(&v.to_string())))
            .collect();
        let _ = write!(
            html,
            "<tr><td>{}</td><td><code>{}</code></td><td>{}</td><td class=\"params\">{}</td></tr>",
            esc(&n.id),
            esc(&n.type_name),
            esc(&n.device),
            params.join(", ")
        );
    }
    html.push_str("</table></details>");
    Section {
        id: "run",
        title: "Run".into(),
        html,
    }
}

fn timings_table(m: &RunManifest) -> String {
    let total: f64 = m.node_stats.iter().map(|s| s.seconds).sum();
    let mut stats: Vec<_> = m.node_stats.iter().filter(|s| s.runs > 0).collect();
    stats.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    let mut html = format!(
        "<p>Node time summed over views ({} in all; nodes run concurrently, so it exceeds the wall time of {}).</p><table class=\"grid\"><tr><th>node</th><th>type</th><th>runs</th><th>time</th><th>per run</th><th>share</th></tr>",
        format_seconds(total),
        format_seconds(m.elapsed())
    );
    for s in stats {
        let ty = m.graph.node(&s.id).map_or("", |n| n.type_name.as_str());
        let share = if total > 0.0 { s.seconds / total } else { 0.0 };
        let _ = write!(
            html,
            "<tr><td>{}</td><td><code>{}</code></td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td><span class=\"bar\" style=\"width:{:.1}%\"></span> {:.1}%</td></tr>",
            esc(&s.id),
            esc(ty),
            s.runs,
            format_seconds(s.seconds),
            format_seconds(s.seconds / s.runs.max(1) as f64),
            share * 100.0,
            share * 100.0
        );
    }
    html.push_str("</table>");
    html
}

fn files_section(dir: &Path, files: &[PathBuf]) -> Section {
    let abs: Vec<PathBuf> = files.iter().map(|f| dir.join(f)).collect();
    let summary = mvsflow_core::output::summarize(dir, &abs);
    Section {
        id: "files",
        title: format!("Files ({})", files.len()),
        html: format!(
            "<p>In <code>{}</code>:</p><pre>{}</pre>",
            esc(&dir.display().to_string()),
            esc(&summary)
        ),
    }
}

fn assemble(
    title: &str,
    manifest: Option<&RunManifest>,
    sections: &[Section],
    notes: &[String],
) -> String {
    let mut html = String::with_capacity(1 << 20);
    // The error hook comes first so that it sees every later script.
    let _ = write!(
        html,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>{} — mvsflow report</title>\
         <script>window.mvsflowErrors=[];window.addEventListener('error',function(e){{window.mvsflowErrors.push(String(e.message||e));}});</script>\
         <style>{}{}</style></head><body>",
        esc(title),
        include_str!("report.css"),
        include_str!("viewer.css")
    );
    let subtitle = manifest.map_or(String::new(), |m| m.graph.description.clone());
    let _ = write!(
        html,
        "<header><h1>{}</h1><p>{}</p><nav>",
        esc(title),
        esc(&subtitle)
    );
    for s in sections {
        let _ = write!(html, "<a href=\"#{}\">{}</a>", s.id, esc(&s.title));
    }
    html.push_str("</nav></header><main>");
    for n in notes {
        let _ = write!(html, "<p class=\"note\">{}</p>", esc(n));
    }
    for s in sections {
        let _ = write!(
            html,
            "<section id=\"{}\"><h2>{}</h2>{}</section>",
            s.id,
            esc(&s.title),
            s.html
        );
    }
    let _ = write!(
        html,
        "</main><footer>Written by mvsflow {} on {}. One self-contained file: it needs no network.</footer>\
         <pre id=\"mvsflow-selftest\" hidden></pre>\
         <script>{}</script><script>{}</script></body></html>\n",
        env!("CARGO_PKG_VERSION"),
        format_unix(now_unix()),
        include_str!("viewer.js"),
        include_str!("selftest.js")
    );
    html
}

fn pid_alive(pid: u32) -> bool {
    Path::new("/proc").join(pid.to_string()).exists() && pid != std::process::id()
}

fn now_unix() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Escape text for HTML content and attribute values.
pub(crate) fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// `2026-12-18 09:14:03 UTC` from seconds since the Unix epoch.
pub(crate) fn format_unix(t: f64) -> String {
    let secs = t.max(0.0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02} UTC",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// `0.42 s`, `3 min 12 s`, `2 h 05 min`.
pub(crate) fn format_seconds(s: f64) -> String {
    if !s.is_finite() || s < 0.0 {
        return "?".into();
    }
    if s < 10.0 {
        format!("{s:.2} s")
    } else if s < 120.0 {
        format!("{s:.1} s")
    } else if s < 7200.0 {
        format!("{} min {:02} s", (s / 60.0) as u64, (s % 60.0) as u64)
    } else {
        format!(
            "{} h {:02} min",
            (s / 3600.0) as u64,
            (s / 60.0 % 60.0) as u64
        )
    }
}

/// `data:` URL of `bytes` with MIME type `mime`.
pub(crate) fn data_url(mime: &str, bytes: &[u8]) -> String {
    use base64::Engine as _;
    format!(
        "data:{mime};base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    )
}
