//! `mvsflow bench dtu`: every DTU evaluation scan through a reconstruction
//! graph (graphs/cer-mvs-dtu.toml), each cloud scored with the DTU protocol
//! (ObsMask, table plane, 0.2 mm decimation, distances >= 20 mm left out),
//! and a table per scan with the mean beside the paper's (Table 2). Scan by
//! scan resumable (a scan with its score is not run again), and shardable
//! over machines with `--shard I/N` (a run without `--shard`, or the last
//! shard to finish, writes the table of every scan scored so far).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use mvsflow_core::executor::{self, ExecOptions};
use mvsflow_core::{NodeError, Registry, Shard, output};
use mvsflow_nodes::eval::cloud::Decimation;
use mvsflow_nodes::eval::pointcloud::{
    CloudEvalParams, GroundPlane, ObsGrid, ObservationMask, Outliers, evaluate_clouds,
};
use mvsflow_nodes::formats::ply::read_ply;
use serde::{Deserialize, Serialize};

/// CER-MVS on DTU, the paper's Table 2: accuracy, completeness, overall (mm).
pub(crate) const PAPER_DTU: (f64, f64, f64) = (0.359, 0.305, 0.332);

/// What `mvsflow bench dtu` was asked.
pub(crate) struct DtuBench {
    /// The evaluation scans in the MVSNet layout: `scanN/{images,cams,pair.txt}`.
    pub data: PathBuf,
    /// DTU's `MVS Data` folder: `Points/stl/stlNNN_total.ply`, `ObsMask/ObsMaskN_10.mat`, `ObsMask/PlaneN.mat`.
    pub gt: PathBuf,
    pub weights: Option<PathBuf>,
    pub graph: PathBuf,
    pub sets: Vec<(String, String)>,
    pub out: PathBuf,
    pub scans: Vec<u32>,
    pub shard: Option<Shard>,
    pub threads: usize,
    pub progress: bool,
}

/// The score of one scan, as `OUT/scanN/score.json` keeps it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(crate) struct ScanScore {
    pub scan: u32,
    /// NaN (JSON null) when the cloud has no point to score.
    #[serde(deserialize_with = "nan_if_null")]
    pub accuracy: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub completeness: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub overall: f64,
    pub points: usize,
    /// Reconstruction and scoring, seconds.
    pub seconds: f64,
}

/// serde_json writes a NaN as `null`; read it back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A length in mm for the table ("n/a" when there was nothing to score).
fn mm(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.3}")
    } else {
        "n/a".into()
    }
}

/// The GT files of scan `n`.
fn gt_files(gt: &Path, n: u32) -> [PathBuf; 3] {
    [
        gt.join(format!("Points/stl/stl{n:03}_total.ply")),
        gt.join(format!("ObsMask/ObsMask{n}_10.mat")),
        gt.join(format!("ObsMask/Plane{n}.mat")),
    ]
}

/// The DTU protocol (docs/formats.md "Evaluation protocols").
fn protocol(mask: &Path, plane: &Path) -> Result<CloudEvalParams, NodeError> {
    Ok(CloudEvalParams {
        spacing: 0.2,
        decimation: Decimation::Radius,
        max_dist: 20.0,
        outliers: Outliers::Exclude,
        tau: 1.0,
        mask: ObservationMask {
            grid: Some(ObsGrid::from_mat(mask)?),
            ..ObservationMask::default()
        },
        plane: Some(GroundPlane::from_mat(plane)?),
        alignment: None,
        crop: None,
        refine: false,
    })
}

pub(crate) fn dtu(b: &DtuBench, reg: &Registry) -> ExitCode {
    // Every input of every scan this process runs, before any network runs.
    let mine: Vec<u32> = b
        .scans
        .iter()
        .enumerate()
        .filter(|(k, _)| b.shard.is_none_or(|s| s.owns(*k)))
        .map(|(_, &n)| n)
        .collect();
    let mut missing = Vec::new();
    for &n in &mine {
        let scene = b.data.join(format!("scan{n}"));
        if !scene.is_dir() {
            missing.push(scene);
        }
        missing.extend(gt_files(&b.gt, n).into_iter().filter(|p| !p.is_file()));
    }
    if !missing.is_empty() {
        eprintln!(
            "error: {} DTU input{} missing:",
            missing.len(),
            if missing.len() == 1 { " is" } else { "s are" }
        );
        for p in missing.iter().take(10) {
            eprintln!("  {}", p.display());
        }
        eprintln!(
            "--data holds the evaluation scans (scanN/images, cams, pair.txt); --gt is DTU's `MVS Data` folder (Points/stl, ObsMask)"
        );
        return ExitCode::FAILURE;
    }
    for (i, &n) in mine.iter().enumerate() {
        let dir = b.out.join(format!("scan{n}"));
        let score_path = dir.join("score.json");
        if score_path.is_file() {
            println!("scan{n}: scored already ({})", score_path.display());
            continue;
        }
        println!("scan{n} ({} of {}): reconstructing", i + 1, mine.len());
        match run_scan(b, reg, n, &dir) {
            Ok(s) => {
                println!(
                    "scan{n}: accuracy {} mm, completeness {} mm, overall {} mm ({} points, {:.0} s)",
                    mm(s.accuracy),
                    mm(s.completeness),
                    mm(s.overall),
                    s.points,
                    s.seconds
                );
                let written = output::write_atomic(&score_path, |w| {
                    serde_json::to_writer_pretty(&mut *w, &s).map_err(std::io::Error::other)
                });
                if let Err(e) = written {
                    eprintln!("error: cannot write {}: {e}", score_path.display());
                    return ExitCode::FAILURE;
                }
            }
            Err(e) => {
                eprintln!("error: scan{n}: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    match write_table(&b.out, &b.scans) {
        Ok(text) => {
            print!("{text}");
            println!(
                "wrote {} and {}",
                b.out.join("dtu.md").display(),
                b.out.join("dtu.json").display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Reconstruct scan `n` into `dir` and score its cloud.
fn run_scan(b: &DtuBench, reg: &Registry, n: u32, dir: &Path) -> Result<ScanScore, String> {
    let start = Instant::now();
    let mut sets = b.sets.clone();
    sets.push((
        "scene".into(),
        b.data.join(format!("scan{n}")).display().to_string(),
    ));
    if let Some(w) = &b.weights {
        sets.push(("weights".into(), w.display().to_string()));
    }
    let Some(graph) = crate::load(&b.graph, &sets, reg) else {
        return Err(format!("{}: the graph does not load", b.graph.display()));
    };
    let opts = ExecOptions {
        out_dir: dir.to_path_buf(),
        threads: b.threads,
        max_in_flight: 4,
        memory_budget: None,
        feature_store: None,
        // Views finished by an interrupted run are not computed again.
        resume: true,
        progress: b.progress,
    };
    executor::run(&graph, &opts).map_err(|f| crate::error_chain(&f.error))?;
    let points = dir.join("points.ply");
    let pred = read_ply(&points).map_err(|e| crate::error_chain(&e))?;
    let [stl, mask, plane] = gt_files(&b.gt, n);
    let gt = read_ply(&stl).map_err(|e| crate::error_chain(&e))?;
    let params = protocol(&mask, &plane).map_err(|e| crate::error_chain(&e))?;
    let m = evaluate_clouds(&pred, &gt, &params).map_err(|e| crate::error_chain(&e))?;
    Ok(ScanScore {
        scan: n,
        accuracy: m.accuracy,
        completeness: m.completeness,
        overall: m.overall,
        points: pred.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// `dtu.md` and `dtu.json` from every `scanN/score.json` of `scans` in
/// `out` (any shard's): a row per scan, the mean of those scored, the
/// paper's row; the Markdown text.
pub(crate) fn write_table(out: &Path, scans: &[u32]) -> Result<String, String> {
    let mut scored = Vec::new();
    let mut pending = Vec::new();
    for &n in scans {
        let path = out.join(format!("scan{n}/score.json"));
        match std::fs::read_to_string(&path) {
            Ok(text) => scored.push(
                serde_json::from_str::<ScanScore>(&text)
                    .map_err(|e| format!("{}: {e}", path.display()))?,
            ),
            Err(_) => pending.push(n),
        }
    }
    let mean = |f: fn(&ScanScore) -> f64| {
        (!scored.is_empty()).then(|| scored.iter().map(f).sum::<f64>() / scored.len() as f64)
    };
    let means = (
        mean(|s| s.accuracy),
        mean(|s| s.completeness),
        mean(|s| s.overall),
    );
    let mut md = String::from(
        "| scan | accuracy (mm) | completeness (mm) | overall (mm) | points |\n|---|---:|---:|---:|---:|\n",
    );
    for s in &scored {
        let _ = writeln!(
            md,
            "| scan{} | {} | {} | {} | {} |",
            s.scan,
            mm(s.accuracy),
            mm(s.completeness),
            mm(s.overall),
            s.points
        );
    }
    if let (Some(a), Some(c), Some(o)) = means {
        let _ = writeln!(
            md,
            "| **mean of {}** | **{}** | **{}** | **{}** | |",
            scored.len(),
            mm(a),
            mm(c),
            mm(o)
        );
    }
    let (pa, pc, po) = PAPER_DTU;
    let _ = writeln!(
        md,
        "| CER-MVS paper (Table 2) | {pa:.3} | {pc:.3} | {po:.3} | |"
    );
    if !pending.is_empty() {
        let names: Vec<String> = pending.iter().map(|n| format!("scan{n}")).collect();
        let _ = writeln!(
            md,
            "\nNot scored yet ({}): {}; the mean is over the scans above.",
            pending.len(),
            names.join(", ")
        );
    }
    let json = serde_json::json!({
        "benchmark": "dtu",
        "protocol": "ObsMask and Plane of each scan, 0.2 mm radius decimation, distances >= 20 mm left out of the means",
        "scans": scored,
        "pending": pending,
        "mean": { "accuracy": means.0, "completeness": means.1, "overall": means.2 },
        "paper": { "accuracy": pa, "completeness": pc, "overall": po },
    });
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let write = |name: &str, bytes: &[u8]| {
        let path = out.join(name);
        output::write_atomic(&path, |w| w.write_all(bytes))
            .map_err(|e| format!("cannot write {}: {e}", path.display()))
    };
    write("dtu.md", md.as_bytes())?;
    let text = serde_json::to_string_pretty(&json).map_err(|e| e.to_string())?;
    write("dtu.json", text.as_bytes())?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_means_the_scored_scans_and_names_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        for (n, a, c) in [(1, 0.3, 0.5), (4, 0.5, 0.3)] {
            let s = ScanScore {
                scan: n,
                accuracy: a,
                completeness: c,
                overall: (a + c) / 2.0,
                points: 10,
                seconds: 1.0,
            };
            let p = dir.path().join(format!("scan{n}"));
            std::fs::create_dir_all(&p).unwrap();
            std::fs::write(p.join("score.json"), serde_json::to_string(&s).unwrap()).unwrap();
        }
        write_table(dir.path(), &[1, 4, 9]).unwrap();
        // An empty cloud's NaN scores are written as null and read back as n/a.
        let empty = ScanScore {
            scan: 9,
            accuracy: f64::NAN,
            completeness: f64::NAN,
            overall: f64::NAN,
            points: 0,
            seconds: 1.0,
        };
        let p = dir.path().join("scan9");
        std::fs::create_dir_all(&p).unwrap();
        std::fs::write(p.join("score.json"), serde_json::to_string(&empty).unwrap()).unwrap();
        let with_empty = write_table(dir.path(), &[1, 4, 9]).unwrap();
        assert!(
            with_empty.contains("| scan9 | n/a | n/a | n/a | 0 |"),
            "{with_empty}"
        );
        assert!(
            with_empty.contains("**mean of 3** | **n/a**"),
            "{with_empty}"
        );
        std::fs::remove_dir_all(&p).unwrap();
        let md = write_table(dir.path(), &[1, 4, 9]).unwrap();
        assert!(
            md.contains("| **mean of 2** | **0.400** | **0.400** | **0.400** |"),
            "{md}"
        );
        assert!(md.contains("| CER-MVS paper (Table 2) | 0.359 | 0.305 | 0.332 |"));
        assert!(md.contains("Not scored yet (1): scan9"));
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("dtu.json")).unwrap())
                .unwrap();
        assert_eq!(json["pending"], serde_json::json!([9]));
        assert_eq!(json["scans"].as_array().unwrap().len(), 2);
    }
}
