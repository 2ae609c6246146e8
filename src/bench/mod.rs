//! `mvsflow bench`: a public benchmark end to end. Every scene of the
//! benchmark goes through a reconstruction graph into `OUT/<scene>/`, its
//! cloud is scored with the benchmark's protocol (`OUT/<scene>/score.json`,
//! the full metrics in `OUT/<scene>/eval/cloud.json`, the scene's
//! report.html), and the table of every scene with the mean beside the
//! paper's goes to `OUT/<name>.md`, `OUT/<name>.json` and `OUT/report.html`.
//!
//! Shared by the benchmarks: resumable scene by scene (a scene with its
//! `score.json` is not run again; inside a scene, the views an interrupted
//! run finished are not recomputed), shardable over machines (`--shard I/N`
//! runs the scenes at positions k % N == I), and `--gather` writes the table
//! alone, refusing while a scene is unscored (the job after a Slurm array).

pub(crate) mod dtu;
pub(crate) mod tnt;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use mvsflow_core::executor::{self, ExecOptions};
use mvsflow_core::{Registry, Shard, output};
use mvsflow_nodes::eval::pointcloud::{CloudMetrics, write_json};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// How a benchmark runs its scenes: the reconstruction graph and the
/// options every benchmark shares.
pub(crate) struct Runner {
    /// The reconstruction graph: takes `scene` and `weights`, writes points.ply.
    pub graph: PathBuf,
    pub weights: Option<PathBuf>,
    pub sets: Vec<(String, String)>,
    pub out: PathBuf,
    pub shard: Option<Shard>,
    /// Write the table from the scores in `out` only; every scene must be scored.
    pub gather: bool,
    pub threads: usize,
    pub progress: bool,
}

impl Runner {
    /// The scenes this process runs: its shard of `names` (none when gathering).
    pub fn mine<'a>(&self, names: &'a [String]) -> Vec<&'a str> {
        if self.gather {
            return Vec::new();
        }
        names
            .iter()
            .enumerate()
            .filter(|(k, _)| self.shard.is_none_or(|s| s.owns(*k)))
            .map(|(_, n)| n.as_str())
            .collect()
    }

    /// Reconstruct `scene` into `dir`; the path of its cloud.
    pub fn reconstruct(&self, reg: &Registry, scene: &Path, dir: &Path) -> Result<PathBuf, String> {
        let mut sets = self.sets.clone();
        sets.push(("scene".into(), scene.display().to_string()));
        if let Some(w) = &self.weights {
            sets.push(("weights".into(), w.display().to_string()));
        }
        let Some(graph) = crate::load(&self.graph, &sets, reg) else {
            return Err(format!("{}: the graph does not load", self.graph.display()));
        };
        let opts = ExecOptions {
            out_dir: dir.to_path_buf(),
            threads: self.threads,
            max_in_flight: 4,
            memory_budget: None,
            feature_store: None,
            // Views finished by an interrupted run are not computed again.
            resume: true,
            progress: self.progress,
        };
        executor::run(&graph, &opts).map_err(|f| crate::error_chain(&f.error))?;
        let points = dir.join("points.ply");
        if !points.is_file() {
            return Err(format!(
                "{} wrote no points.ply (a benchmark graph writes its cloud there)",
                self.graph.display()
            ));
        }
        Ok(points)
    }
}

/// Where scene `name`'s score is kept.
pub(crate) fn score_path(out: &Path, name: &str) -> PathBuf {
    out.join(name).join("score.json")
}

/// Run every scene of this process that has no score yet (or whose score
/// `stale` says was made under other settings: the reconstruction is
/// resumed, so only the scoring runs again): `score` builds it
/// (reconstruction and scoring, the full metrics if any), `line` says it in
/// one line; then `score.json`, `eval/cloud.json` and the scene's report.
pub(crate) fn run_scenes<S: Serialize + DeserializeOwned>(
    r: &Runner,
    mine: &[&str],
    stale: impl Fn(&str, &S) -> Option<String>,
    mut score: impl FnMut(&str, &Path) -> Result<(S, Option<CloudMetrics>), String>,
    line: impl Fn(&S) -> String,
) -> Result<(), String> {
    for (i, &name) in mine.iter().enumerate() {
        let dir = r.out.join(name);
        let path = score_path(&r.out, name);
        if path.is_file() {
            let old = std::fs::read_to_string(&path)
                .ok()
                .and_then(|t| serde_json::from_str::<S>(&t).ok());
            match old.as_ref().and_then(|s| stale(name, s)) {
                None if old.is_some() => {
                    println!("{name}: scored already ({})", path.display());
                    continue;
                }
                Some(why) => println!("{name}: scoring again ({why})"),
                None => println!("{name}: {} is unreadable; scoring again", path.display()),
            }
        }
        println!("{name} ({} of {}): reconstructing", i + 1, mine.len());
        let (s, metrics) = score(name, &dir).map_err(|e| format!("{name}: {e}"))?;
        println!("{name}: {}", line(&s));
        if let Some(m) = &metrics {
            let cloud = dir.join("eval/cloud.json");
            std::fs::create_dir_all(dir.join("eval"))
                .and_then(|()| output::write_atomic(&cloud, |w| write_json(w, m)))
                .map_err(|e| format!("cannot write {}: {e}", cloud.display()))?;
        }
        // The score last: a scene with its score.json is done.
        output::write_atomic(&path, |w| {
            serde_json::to_writer_pretty(&mut *w, &s).map_err(std::io::Error::other)
        })
        .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        crate::write_report(&dir);
    }
    Ok(())
}

/// The scores of `names` found in `out` (any shard's), and the names not scored yet.
pub(crate) fn read_scores<S: DeserializeOwned>(
    out: &Path,
    names: &[String],
) -> Result<(Vec<S>, Vec<String>), String> {
    let mut scored = Vec::new();
    let mut pending = Vec::new();
    for n in names {
        let path = score_path(out, n);
        match std::fs::read_to_string(&path) {
            Ok(text) => scored.push(
                serde_json::from_str::<S>(&text).map_err(|e| format!("{}: {e}", path.display()))?,
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => pending.push(n.clone()),
            Err(e) => return Err(format!("{}: {e}", path.display())),
        }
    }
    Ok((scored, pending))
}

/// A benchmark table: written as Markdown, kept in the JSON for report.html.
#[derive(Clone, Debug, Default, Serialize)]
pub(crate) struct Table {
    pub header: Vec<String>,
    pub rows: Vec<Row>,
    /// Paragraphs under the table.
    pub notes: Vec<String>,
}

#[derive(Clone, Debug, Serialize)]
pub(crate) struct Row {
    pub cells: Vec<String>,
    /// A summary row (a mean, the paper's), shown in bold.
    pub strong: bool,
    /// The scene's report, relative to the table's folder.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link: Option<String>,
}

impl Table {
    pub fn new(header: &[&str]) -> Table {
        Table {
            header: header.iter().map(|s| s.to_string()).collect(),
            ..Table::default()
        }
    }

    /// A scene's row, linked to its report when there is one.
    pub fn scene(&mut self, out: &Path, name: &str, cells: Vec<String>) {
        let report = format!("{name}/{}", mvsflow_nodes::report::REPORT);
        self.rows.push(Row {
            cells,
            strong: false,
            link: out.join(&report).is_file().then_some(report),
        });
    }

    pub fn summary(&mut self, cells: Vec<String>) {
        self.rows.push(Row {
            cells,
            strong: true,
            link: None,
        });
    }

    /// A note naming the scenes not done yet (`what`: "Not scored yet"), if any.
    pub fn pending(&mut self, pending: &[String], what: &str, scope: &str) {
        if !pending.is_empty() {
            self.notes.push(format!(
                "{what} ({}): {}; {scope}.",
                pending.len(),
                pending.join(", ")
            ));
        }
    }

    pub fn markdown(&self) -> String {
        let mut md = format!("| {} |\n|", self.header.join(" | "));
        for i in 0..self.header.len() {
            md.push_str(if i == 0 { "---|" } else { "---:|" });
        }
        md.push('\n');
        for r in &self.rows {
            let cells: Vec<String> = r
                .cells
                .iter()
                .map(|c| {
                    if r.strong && !c.is_empty() {
                        format!("**{c}**")
                    } else {
                        c.clone()
                    }
                })
                .collect();
            let _ = writeln!(md, "| {} |", cells.join(" | "));
        }
        for n in &self.notes {
            let _ = write!(md, "\n{n}\n");
        }
        md
    }
}

/// Write `OUT/<stem>.md` and `OUT/<stem>.json` (`json` with the table
/// added), then `OUT/report.html`; print the table. When gathering, refuse
/// while a scene is unscored, naming it.
pub(crate) fn finish(
    r: &Runner,
    stem: &str,
    table: &Table,
    mut json: serde_json::Value,
    pending: &[String],
) -> ExitCode {
    if r.gather && !pending.is_empty() {
        eprintln!(
            "error: --gather: {} of the benchmark's scenes not scored in {}: {} (run their shards first)",
            pending.len(),
            r.out.display(),
            pending.join(", ")
        );
        return ExitCode::FAILURE;
    }
    let md = table.markdown();
    json["table"] = serde_json::to_value(table).unwrap_or_default();
    let written = (|| -> Result<(), String> {
        std::fs::create_dir_all(&r.out).map_err(|e| format!("{}: {e}", r.out.display()))?;
        let write = |name: String, bytes: &[u8]| {
            let path = r.out.join(name);
            output::write_atomic(&path, |w| w.write_all(bytes))
                .map_err(|e| format!("cannot write {}: {e}", path.display()))
        };
        write(format!("{stem}.md"), md.as_bytes())?;
        let text = serde_json::to_string_pretty(&json).map_err(|e| e.to_string())?;
        write(format!("{stem}.json"), text.as_bytes())
    })();
    if let Err(e) = written {
        // A shard's table is a courtesy (the gather writes the real one):
        // its scores are on disk, so the shard still succeeded.
        if r.shard.is_some() {
            eprintln!("warning: {e}; the scores are written, `--gather` writes the table");
            return ExitCode::SUCCESS;
        }
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    print!("{md}");
    println!(
        "wrote {} and {}",
        r.out.join(format!("{stem}.md")).display(),
        r.out.join(format!("{stem}.json")).display()
    );
    // The table and each scene's metrics; the scenes' own reports show
    // their views and clouds (here those would be the full clouds of every
    // scene, the submission's copies too).
    let opts = mvsflow_nodes::report::ReportOptions {
        max_views: 0,
        max_clouds: 0,
        ..Default::default()
    };
    if let Err(e) = mvsflow_nodes::report::write_report(&r.out, &opts) {
        eprintln!("warning: {e}");
    }
    ExitCode::SUCCESS
}

/// A missing-inputs error: the files, then what the options hold.
pub(crate) fn report_missing(what: &str, missing: &[PathBuf], hint: &str) -> ExitCode {
    eprintln!(
        "error: {} {what} input{} missing:",
        missing.len(),
        if missing.len() == 1 { " is" } else { "s are" }
    );
    for p in missing.iter().take(10) {
        eprintln!("  {}", p.display());
    }
    if missing.len() > 10 {
        eprintln!("  ... and {} more", missing.len() - 10);
    }
    eprintln!("{hint}");
    ExitCode::FAILURE
}

/// A number for a table ("n/a" when there was nothing to score).
pub(crate) fn fixed(x: Option<f64>, decimals: usize) -> String {
    match x {
        Some(v) if v.is_finite() => format!("{v:.decimals$}"),
        _ => "n/a".into(),
    }
}

/// serde_json writes a NaN as `null`; read it back as NaN.
pub(crate) fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_table_in_markdown_bolds_its_summaries_and_keeps_its_notes() {
        let mut t = Table::new(&["scene", "F"]);
        t.scene(
            Path::new("/nonexistent"),
            "A",
            vec!["A".into(), "1.0".into()],
        );
        t.summary(vec!["mean".into(), "1.0".into()]);
        t.notes.push("A note.".into());
        assert_eq!(
            t.markdown(),
            "| scene | F |\n|---|---:|\n| A | 1.0 |\n| **mean** | **1.0** |\n\nA note.\n"
        );
        assert!(t.rows[0].link.is_none(), "no report there");
        assert_eq!(fixed(Some(f64::NAN), 2), "n/a");
        assert_eq!(fixed(Some(0.12345), 3), "0.123");
        assert_eq!(fixed(None, 1), "n/a");
    }
}
