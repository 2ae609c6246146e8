//! Training curves (`loss.csv` of `mvsflow train`) and an ablation's
//! comparison (`results.json` of `mvsflow ablate`).

use crate::formats::plot::running_mean;
use std::fmt::Write as _;
use std::path::Path;

use super::plots::{self, PALETTE, Series};
use super::{Section, esc, format_seconds};

/// The columns of `loss.csv` (`step,loss,lr,grad_norm,seconds`).
struct LossLog {
    step: Vec<f64>,
    loss: Vec<f64>,
    lr: Vec<f64>,
    grad_norm: Vec<f64>,
    seconds: Vec<f64>,
}

fn read_loss_csv(path: &Path) -> Option<LossLog> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').map(str::trim).collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let (s, l) = (col("step")?, col("loss")?);
    let (lr, g, t) = (col("lr"), col("grad_norm"), col("seconds"));
    let mut log = LossLog {
        step: vec![],
        loss: vec![],
        lr: vec![],
        grad_norm: vec![],
        seconds: vec![],
    };
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: Option<usize>| {
            i.and_then(|i| f.get(i))
                .and_then(|v| v.trim().parse::<f64>().ok())
                .unwrap_or(f64::NAN)
        };
        // A line cut short by a kill has fewer fields: it is left out.
        if f.len() < header.len() {
            continue;
        }
        log.step.push(num(Some(s)));
        log.loss.push(num(Some(l)));
        log.lr.push(num(lr));
        log.grad_norm.push(num(g));
        log.seconds.push(num(t));
    }
    (!log.step.is_empty()).then_some(log)
}

fn zip(x: &[f64], y: &[f64]) -> Vec<(f64, f64)> {
    x.iter().copied().zip(y.iter().copied()).collect()
}

/// `validation.csv` as (step, loss) points.
fn read_validation_csv(path: &Path) -> Vec<(f64, f64)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(mvsflow_core::train::ValidationRow::parse)
        .map(|r| (r.step as f64, r.loss))
        .collect()
}

pub(super) fn loss_section(dir: &Path) -> Option<Section> {
    let log = read_loss_csv(&dir.join("loss.csv"))?;
    let validation = read_validation_csv(&dir.join("validation.csv"));
    let mean = running_mean(&log.loss);
    let mut html = String::new();
    let last = log.step.len() - 1;
    let _ = write!(
        html,
        "<p>{} steps logged (step {} to {}); last loss {:.5} (running mean {:.5}); {} of training.</p>",
        log.step.len(),
        log.step[0],
        log.step[last],
        log.loss[last],
        mean[last],
        format_seconds(log.seconds[last])
    );
    if let Some(&(step, loss)) = validation.last() {
        let _ = write!(
            html,
            "<p>Validation on held-out samples: {} passes, the last after step {step} (loss {loss:.5}).</p>",
            validation.len()
        );
    }
    let mut series = vec![
        Series {
            name: "loss per step".into(),
            points: zip(&log.step, &log.loss),
            faint: true,
            color: PALETTE[0],
        },
        Series {
            name: "running mean".into(),
            points: zip(&log.step, &mean),
            faint: false,
            color: PALETTE[0],
        },
    ];
    if !validation.is_empty() {
        series.push(Series {
            name: "validation (held-out)".into(),
            points: validation,
            faint: false,
            color: PALETTE[3],
        });
    }
    let loss = plots::line_chart("training loss", "step", "loss", &series, true);
    let lr = plots::line_chart(
        "learning rate",
        "step",
        "lr",
        &[Series {
            name: "lr".into(),
            points: zip(&log.step, &log.lr),
            faint: false,
            color: PALETTE[1],
        }],
        false,
    );
    let grad = plots::line_chart(
        "gradient norm (before clipping)",
        "step",
        "norm",
        &[Series {
            name: "grad norm".into(),
            points: zip(&log.step, &running_mean(&log.grad_norm)),
            faint: false,
            color: PALETTE[2],
        }],
        true,
    );
    html.push_str("<div class=\"figures\">");
    for svg in [loss, lr, grad].into_iter().flatten() {
        let _ = write!(html, "<figure>{svg}</figure>");
    }
    html.push_str("</div>");
    Some(Section {
        id: "training",
        title: "Training".into(),
        html,
    })
}

pub(super) fn ablation_section(dir: &Path) -> Option<Section> {
    let text = std::fs::read_to_string(dir.join("results.json")).ok()?;
    let rows: Vec<serde_json::Value> = serde_json::from_str(&text).ok()?;
    if rows.is_empty() || rows[0].get("graph").is_none() {
        return None;
    }
    let get =
        |r: &serde_json::Value, k: &str| r.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
    let thresholds: Vec<f64> = rows[0]
        .get("thresholds")
        .and_then(|t| t.as_array())
        .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
        .unwrap_or_default();
    let mut html = String::from(
        "<table class=\"grid\"><tr><th>graph</th><th>steps</th><th>training</th><th>final loss</th><th>abs rel</th><th>rmse</th>",
    );
    for t in &thresholds {
        let _ = write!(html, "<th>within {}%</th>", t * 100.0);
    }
    html.push_str("<th>completeness</th><th>runs</th></tr>");
    let mut labels = Vec::new();
    let mut first_within = Vec::new();
    for r in &rows {
        let name = r.get("graph").and_then(|v| v.as_str()).unwrap_or("?");
        labels.push(name.to_string());
        let within: Vec<f64> = r
            .get("within")
            .and_then(|t| t.as_array())
            .map(|a| a.iter().map(|v| v.as_f64().unwrap_or(f64::NAN)).collect())
            .unwrap_or_default();
        first_within.push(within.first().copied().unwrap_or(f64::NAN) * 100.0);
        let _ = write!(
            html,
            "<tr><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{:.5}</td><td class=\"num\">{:.4}</td><td class=\"num\">{:.4}</td>",
            esc(name),
            get(r, "steps"),
            format_seconds(get(r, "train_seconds")),
            get(r, "final_loss"),
            get(r, "abs_rel"),
            get(r, "rmse")
        );
        for w in &within {
            let _ = write!(html, "<td class=\"num\">{:.2}%</td>", w * 100.0);
        }
        // Each graph's own runs have their own reports.
        let _ = write!(
            html,
            "<td class=\"num\">{:.2}%</td><td><a href=\"{n}/report.html\">training</a> · <a href=\"{n}/eval/report.html\">evaluation</a></td></tr>",
            get(r, "completeness") * 100.0,
            n = esc(name)
        );
    }
    html.push_str("</table><div class=\"figures\">");
    if let Some(t) = thresholds.first()
        && let Some(svg) = plots::bar_chart(
            &format!("depth within {}% of the truth", t * 100.0),
            "% of pixels",
            &labels,
            &first_within,
            Some(100.0),
        )
    {
        let _ = write!(html, "<figure>{svg}</figure>");
    }
    // Every graph's loss, smoothed, on one chart.
    let series: Vec<Series> = rows
        .iter()
        .enumerate()
        .filter_map(|(i, r)| {
            let name = r.get("graph")?.as_str()?;
            let log = read_loss_csv(&dir.join(name).join("loss.csv"))?;
            Some(Series {
                name: name.to_string(),
                points: zip(&log.step, &running_mean(&log.loss)),
                faint: false,
                color: PALETTE[i % PALETTE.len()],
            })
        })
        .collect();
    if let Some(svg) = plots::line_chart(
        "training loss (running mean)",
        "step",
        "loss",
        &series,
        true,
    ) {
        let _ = write!(html, "<figure>{svg}</figure>");
    }
    html.push_str("</div>");
    Some(Section {
        id: "ablation",
        title: format!("Ablation ({} graphs)", rows.len()),
        html,
    })
}
