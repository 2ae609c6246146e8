//! The metrics JSON the evaluators wrote (`eval.depth_summary`:
//! pooled and per-view depth metrics; `eval.pointcloud`: accuracy,
//! completeness, precision, recall, F-score), as tables and a figure.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::plots;
use super::{Section, esc};

fn num(v: &Value, k: &str) -> f64 {
    v.get(k).and_then(Value::as_f64).unwrap_or(f64::NAN)
}

fn floats(v: &Value, k: &str) -> Vec<f64> {
    v.get(k)
        .and_then(Value::as_array)
        .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
        .unwrap_or_default()
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:.2}%", x * 100.0)
    } else {
        "–".into()
    }
}

fn val(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.5}")
    } else {
        "–".into()
    }
}

pub(super) fn section(dir: &Path, files: &[PathBuf]) -> Option<Section> {
    let mut html = String::new();
    let mut found = 0;
    for rel in files {
        if rel.extension().is_none_or(|e| e != "json") || rel == Path::new("run.json") {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(dir.join(rel)) else {
            continue;
        };
        let Ok(v) = serde_json::from_str::<Value>(&text) else {
            continue;
        };
        let name = esc(&rel.display().to_string());
        if v.get("benchmark").is_some() && v.get("table").is_some() {
            found += 1;
            let _ = write!(html, "<h3>Benchmark: <code>{name}</code></h3>");
            html.push_str(&benchmark_table(&v));
        } else if v.get("summary").is_some() && v.get("per_view").is_some() {
            found += 1;
            let _ = write!(html, "<h3>Depth: <code>{name}</code></h3>");
            html.push_str(&depth_tables(&v));
        } else if v.get("fscore").is_some() {
            found += 1;
            let _ = write!(html, "<h3>Point cloud: <code>{name}</code></h3>");
            html.push_str(&cloud_table(&v));
        }
    }
    (found > 0).then(|| Section {
        id: "metrics",
        title: "Metrics".into(),
        html,
    })
}

/// A benchmark runner's table (`mvsflow bench`: `table` of dtu.json,
/// tnt.json), each scene linked to its own report.
fn benchmark_table(v: &Value) -> String {
    let t = &v["table"];
    let strs = |x: &Value| -> Vec<String> {
        x.as_array()
            .map(|a| {
                a.iter()
                    .map(|c| c.as_str().unwrap_or_default().to_string())
                    .collect()
            })
            .unwrap_or_default()
    };
    let mut html = String::new();
    if let Some(p) = v.get("protocol").and_then(Value::as_str) {
        let _ = write!(html, "<p class=\"protocol\">{}</p>", esc(p));
    }
    html.push_str("<table class=\"grid\"><tr>");
    for h in strs(&t["header"]) {
        let _ = write!(html, "<th>{}</th>", esc(&h));
    }
    html.push_str("</tr>");
    for row in t["rows"].as_array().map(Vec::as_slice).unwrap_or_default() {
        let strong = row["strong"].as_bool().unwrap_or(false);
        let link = row.get("link").and_then(Value::as_str);
        html.push_str(if strong {
            "<tr class=\"pooled\">"
        } else {
            "<tr>"
        });
        for (i, c) in strs(&row["cells"]).iter().enumerate() {
            // Numbers right-aligned; names, sets and words as text.
            let numeric = c.trim_start_matches('-').parse::<f64>().is_ok();
            let class = if i > 0 && numeric {
                " class=\"num\""
            } else {
                ""
            };
            match link {
                Some(l) if i == 0 => {
                    let _ = write!(
                        html,
                        "<td><a href=\"{}\">{}</a></td>",
                        esc(&url_path(l)),
                        esc(c)
                    );
                }
                _ => {
                    let _ = write!(html, "<td{class}>{}</td>", esc(c));
                }
            }
        }
        html.push_str("</tr>");
    }
    html.push_str("</table>");
    for n in strs(&t["notes"]) {
        let _ = write!(html, "<p>{}</p>", code_spans(&esc(&n)));
    }
    html
}

/// A relative path as a URL path: every byte outside the unreserved set
/// and `/` percent-encoded (a scene named `a#b` or with spaces links right).
fn url_path(p: &str) -> String {
    p.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' | b'/' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// Markdown's `code` spans of already escaped text as <code> elements.
fn code_spans(text: &str) -> String {
    let mut out = String::new();
    for (i, part) in text.split('`').enumerate() {
        if i % 2 == 1 {
            let _ = write!(out, "<code>{part}</code>");
        } else {
            out.push_str(part);
        }
    }
    // An unpaired backtick stays as it was.
    if text.matches('`').count() % 2 == 1 {
        return text.to_string();
    }
    out
}

#[cfg(test)]
mod benchmark_tests {
    use super::*;

    #[test]
    fn a_benchmark_table_links_scenes_encodes_paths_and_sets_code() {
        let v = serde_json::json!({
            "benchmark": "tnt",
            "table": {
                "header": ["scene", "set", "F (%)"],
                "rows": [
                    {"cells": ["My scene#1", "training", "50.00"], "strong": false, "link": "My scene#1/report.html"},
                    {"cells": ["mean", "", "-"], "strong": true}
                ],
                "notes": ["upload `submission/` <now>", "a ` alone"]
            }
        });
        let html = benchmark_table(&v);
        assert!(
            html.contains("<a href=\"My%20scene%231/report.html\">My scene#1</a>"),
            "{html}"
        );
        assert!(
            html.contains("<td>training</td><td class=\"num\">50.00</td>"),
            "{html}"
        );
        assert!(html.contains("<tr class=\"pooled\">"));
        assert!(
            html.contains("upload <code>submission/</code> &lt;now&gt;"),
            "{html}"
        );
        assert!(html.contains("<p>a ` alone</p>"), "{html}");
    }
}

fn depth_tables(v: &Value) -> String {
    let summary = &v["summary"];
    let thresholds = floats(summary, "thresholds");
    let mut html = String::new();
    if let Some(p) = v.get("protocol").and_then(Value::as_str) {
        let _ = write!(html, "<p class=\"protocol\">{}</p>", esc(p));
    }
    html.push_str("<table class=\"grid\"><tr><th>view</th><th>abs rel</th><th>rmse</th>");
    for t in &thresholds {
        let _ = write!(html, "<th>within {}%</th>", t * 100.0);
    }
    html.push_str("<th>completeness</th><th>pixels scored</th></tr>");
    let row = |html: &mut String, r: &Value, class: &str| {
        let _ = write!(
            html,
            "<tr class=\"{class}\"><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td>",
            esc(r.get("view").and_then(Value::as_str).unwrap_or("?")),
            val(num(r, "abs_rel")),
            val(num(r, "rmse"))
        );
        for w in floats(r, "within") {
            let _ = write!(html, "<td class=\"num\">{}</td>", pct(w));
        }
        let _ = write!(
            html,
            "<td class=\"num\">{}</td><td class=\"num\">{}</td></tr>",
            pct(num(r, "completeness")),
            num(r, "evaluated_pixels")
        );
    };
    row(&mut html, summary, "pooled");
    let per_view = v["per_view"].as_array().cloned().unwrap_or_default();
    for r in &per_view {
        row(&mut html, r, "");
    }
    html.push_str("</table>");
    if let Some(t) = thresholds.first()
        && per_view.len() > 1
    {
        let labels: Vec<String> = per_view
            .iter()
            .map(|r| {
                r.get("view")
                    .and_then(Value::as_str)
                    .unwrap_or("?")
                    .to_string()
            })
            .collect();
        let values: Vec<f64> = per_view
            .iter()
            .map(|r| floats(r, "within").first().copied().unwrap_or(f64::NAN) * 100.0)
            .collect();
        if let Some(svg) = plots::bar_chart(
            &format!("depth within {}% of the truth, per view", t * 100.0),
            "% of pixels",
            &labels,
            &values,
            Some(100.0),
        ) {
            let _ = write!(html, "<div class=\"figures\"><figure>{svg}</figure></div>");
        }
    }
    html
}

fn cloud_table(v: &Value) -> String {
    let mut html = String::from("<table class=\"kv\">");
    let rows = [
        ("accuracy (mean distance to GT)", val(num(v, "accuracy"))),
        (
            "completeness (mean distance from GT)",
            val(num(v, "completeness")),
        ),
        ("overall", val(num(v, "overall"))),
        ("precision (within τ)", pct(num(v, "precision"))),
        ("recall (within τ)", pct(num(v, "recall"))),
        ("F-score", pct(num(v, "fscore"))),
        ("τ", val(num(v, "tau"))),
        (
            "points scored",
            format!(
                "{} of {} predicted, {} of {} GT",
                num(v, "pred_points_scored"),
                num(v, "pred_points_input"),
                num(v, "gt_points_scored"),
                num(v, "gt_points_input")
            ),
        ),
    ];
    for (k, x) in rows {
        let _ = write!(
            html,
            "<tr><th>{}</th><td class=\"num\">{}</td></tr>",
            esc(k),
            esc(&x)
        );
    }
    html.push_str("</table>");
    html
}
