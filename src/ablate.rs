//! `mvsflow ablate`: train every graph of an ablation set, score each model
//! on held-out scenes with an evaluation graph, and write the comparison as
//! a Markdown table, a PNG bar plot and JSON.
//!
//! Each training graph trains into `<out>/<graph name>/` (a finished run is
//! reused, a stopped one resumed). Its evaluation runs the `--eval` graph
//! with `weights` set to the trained model and with every parameter the
//! ablation file itself sets (in its `[params]`) that the evaluation graph
//! also declares — so an aggregation ablation is scored with its own
//! aggregation — into `<out>/<graph name>/eval/`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use mvsflow_core::executor::{self, ExecOptions, TrainOptions};
use mvsflow_core::train::LossRow;
use mvsflow_nodes::eval::{Metrics, Unit};
use mvsflow_nodes::train::trainer::{BurnTrainer, CHECKPOINT, MODEL};

pub struct AblateArgs {
    pub graphs: Vec<PathBuf>,
    pub eval: PathBuf,
    pub out: PathBuf,
    pub sets: Vec<(String, String)>,
    pub eval_sets: Vec<(String, String)>,
    pub threads: usize,
    pub progress: bool,
    /// Write report.html for every run and for the ablation.
    pub report: bool,
}

/// One row of the results.
#[derive(serde::Serialize)]
struct Row {
    graph: String,
    file: String,
    steps: usize,
    train_seconds: f64,
    /// Mean loss of the last 5% of steps.
    final_loss: f64,
    abs_rel: f64,
    rmse: f64,
    thresholds: Vec<f64>,
    within: Vec<f64>,
    completeness: f64,
}

/// The `[params]` keys of a graph file (empty when it has none or cannot be read).
fn param_entries(path: &Path) -> Vec<(String, String)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return vec![];
    };
    let Ok(doc) = text.parse::<toml_edit::DocumentMut>() else {
        return vec![];
    };
    doc.get("params")
        .and_then(|p| p.as_table())
        .map(|t| {
            t.iter()
                .filter_map(|(k, v)| {
                    v.as_value()
                        .map(|v| (k.to_string(), v.clone().decorated("", "").to_string()))
                })
                .collect()
        })
        .unwrap_or_default()
}

fn fail(msg: String) -> ExitCode {
    eprintln!("error: {msg}");
    ExitCode::FAILURE
}

pub fn run(a: &AblateArgs, registry: &mvsflow_core::Registry) -> ExitCode {
    if a.graphs.is_empty() {
        return fail("give the training graphs of the ablation set".into());
    }
    let eval_params: Vec<String> = param_entries(&a.eval).into_iter().map(|(k, _)| k).collect();
    if !eval_params.iter().any(|k| k == "weights") {
        return fail(format!(
            "{}: the evaluation graph needs a `weights` parameter (the checkpoint it scores)",
            a.eval.display()
        ));
    }
    let mut rows = Vec::new();
    for path in &a.graphs {
        let Some(g) = crate::load(path, &a.sets, registry) else {
            return ExitCode::FAILURE;
        };
        let Some(settings) = g
            .train
            .as_ref()
            .and_then(|t| mvsflow_core::train::TrainLoop::from_params(t).ok())
        else {
            return fail(format!(
                "{}: no [train] table; not a training graph",
                path.display()
            ));
        };
        let dir = a.out.join(&g.name);
        let log_of = |dir: &Path| -> Vec<LossRow> {
            std::fs::read_to_string(dir.join(executor::LOSS_CSV))
                .map(|t| t.lines().filter_map(LossRow::parse).collect())
                .unwrap_or_default()
        };
        let done = log_of(&dir).last().map(|r| r.step + 1) == Some(settings.steps)
            && dir.join(MODEL).is_file();
        if done {
            println!(
                "{}: already trained ({} steps) in {}/",
                g.name,
                settings.steps,
                dir.display()
            );
        } else {
            println!(
                "{}: training {} steps into {}/",
                g.name,
                settings.steps,
                dir.display()
            );
            let opts = TrainOptions {
                out_dir: dir.clone(),
                threads: a.threads,
                resume: dir.join(CHECKPOINT).is_file(),
                progress: a.progress,
                max_steps: None,
            };
            let trained = executor::train(&g, &opts, &mut BurnTrainer::new());
            if a.report && g.report {
                crate::write_report(&dir);
            }
            if let Err(f) = trained {
                return fail(format!("{}: {}", g.name, crate::error_chain(&f.error)));
            }
        }
        // The evaluation: the model, the ablation's own overrides the
        // evaluation graph shares, then --eval-set.
        let mut sets = vec![(
            "weights".to_string(),
            std::path::absolute(dir.join(MODEL))
                .unwrap_or_else(|_| dir.join(MODEL))
                .display()
                .to_string(),
        )];
        for (k, v) in param_entries(path) {
            if k != "weights" && eval_params.contains(&k) {
                sets.push((k, v));
            }
        }
        sets.extend(a.eval_sets.iter().cloned());
        let Some(eg) = crate::load(&a.eval, &sets, registry) else {
            return ExitCode::FAILURE;
        };
        let eval_dir = dir.join("eval");
        let opts = ExecOptions {
            progress: a.progress,
            threads: a.threads,
            ..ExecOptions::new(&eval_dir)
        };
        println!("{}: scoring with {}", g.name, a.eval.display());
        let ran = executor::run(&eg, &opts);
        if a.report && eg.report {
            crate::write_report(&eval_dir);
        }
        let report = match ran {
            Ok(r) => r,
            Err(f) => {
                return fail(format!(
                    "{} (evaluation): {}",
                    g.name,
                    crate::error_chain(&f.error)
                ));
            }
        };
        let summary = report.files.iter().find_map(|f| {
            let text = std::fs::read_to_string(eval_dir.join(f)).ok()?;
            let v: serde_json::Value = serde_json::from_str(&text).ok()?;
            v.get("protocol")?;
            v.get("summary").cloned()
        });
        let Some(s) = summary else {
            return fail(format!(
                "{}: the evaluation graph wrote no depth summary (an eval.depth_summary node)",
                a.eval.display()
            ));
        };
        let num = |k: &str| s.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
        let list = |k: &str| -> Vec<f64> {
            s.get(k)
                .and_then(|v| v.as_array())
                .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
                .unwrap_or_default()
        };
        let log = log_of(&dir);
        let tail = (log.len() / 20).max(1).min(log.len());
        let final_loss = if log.is_empty() {
            f64::NAN
        } else {
            log[log.len() - tail..].iter().map(|r| r.loss).sum::<f64>() / tail as f64
        };
        rows.push(Row {
            graph: g.name.clone(),
            file: path.display().to_string(),
            steps: settings.steps,
            train_seconds: log.last().map_or(0.0, |r| r.seconds),
            final_loss,
            abs_rel: num("abs_rel"),
            rmse: num("rmse"),
            thresholds: list("thresholds"),
            within: list("within"),
            completeness: num("completeness"),
        });
    }
    match write_results(&a.out, &a.eval, &rows) {
        Ok(files) => {
            print!("{}", markdown(&a.eval, &rows));
            for f in files {
                println!("wrote {}", f.display());
            }
            if a.report {
                crate::write_report(&a.out);
            }
            ExitCode::SUCCESS
        }
        Err(e) => fail(e),
    }
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:.1}%", 100.0 * x)
    } else {
        "n/a".into()
    }
}

fn markdown(eval: &Path, rows: &[Row]) -> String {
    let thresholds = rows
        .first()
        .map(|r| r.thresholds.clone())
        .unwrap_or_default();
    let mut out = format!(
        "Depth on held-out scenes ({}), pooled over all evaluated pixels.\n\n| graph | steps | final loss |",
        eval.display()
    );
    for t in &thresholds {
        out.push_str(&format!(" < {}% |", 100.0 * t));
    }
    out.push_str(" abs-rel | RMSE | completeness |\n|---|---:|---:|");
    for _ in &thresholds {
        out.push_str("---:|");
    }
    out.push_str("---:|---:|---:|\n");
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {:.5} |",
            r.graph, r.steps, r.final_loss
        ));
        for w in &r.within {
            out.push_str(&format!(" {} |", pct(*w)));
        }
        out.push_str(&format!(
            " {:.4} | {:.4} | {} |\n",
            r.abs_rel,
            r.rmse,
            pct(r.completeness)
        ));
    }
    out
}

fn write_results(out: &Path, eval: &Path, rows: &[Row]) -> Result<Vec<PathBuf>, String> {
    use mvsflow_core::output::write_atomic;
    let err = |p: &Path, e: std::io::Error| format!("cannot write {}: {e}", p.display());
    let md = out.join("results.md");
    write_atomic(&md, |w| w.write_all(markdown(eval, rows).as_bytes())).map_err(|e| err(&md, e))?;
    let json = out.join("results.json");
    let text = serde_json::to_string_pretty(rows).map_err(|e| e.to_string())?;
    write_atomic(&json, |w| w.write_all(text.as_bytes())).map_err(|e| err(&json, e))?;
    let mut m = Metrics::new("ablation: depth on held-out scenes");
    for r in rows {
        if let (Some(t), Some(w)) = (r.thresholds.first(), r.within.first()) {
            m.push(format!("{} < {}%", r.graph, 100.0 * t), *w, Unit::Share);
        }
    }
    for r in rows {
        m.push(format!("{} abs-rel", r.graph), r.abs_rel, Unit::Ratio);
    }
    let img = mvsflow_nodes::io::metrics_png::render_metrics(&m);
    let png = out.join("results.png");
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| format!("cannot encode {}: {e}", png.display()))?;
    write_atomic(&png, |w| w.write_all(&bytes)).map_err(|e| err(&png, e))?;
    Ok(vec![md, json, png])
}
