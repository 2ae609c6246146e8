//! `mvsflow bench dtu`: every DTU evaluation scan through a reconstruction
//! graph (graphs/cer-mvs-dtu.toml), each cloud scored with the DTU protocol
//! (ObsMask, table plane, 0.2 mm decimation, distances >= 20 mm left out),
//! and a table per scan with the mean beside the paper's (Table 2).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use mvsflow_core::{NodeError, Registry};
use mvsflow_nodes::eval::cloud::Decimation;
use mvsflow_nodes::eval::pointcloud::{
    CloudEvalParams, GroundPlane, ObsGrid, ObservationMask, Outliers, evaluate_clouds,
};
use mvsflow_nodes::formats::ply::read_ply;
use serde::{Deserialize, Serialize};

use super::{Runner, Table, finish, nan_if_null, read_scores, report_missing, run_scenes};

/// CER-MVS on DTU, the paper's Table 2: accuracy, completeness, overall (mm).
pub(crate) const PAPER_DTU: (f64, f64, f64) = (0.359, 0.305, 0.332);

/// What `mvsflow bench dtu` was asked.
pub(crate) struct DtuBench {
    pub runner: Runner,
    /// The evaluation scans in the MVSNet layout: `scanN/{images,cams,pair.txt}`.
    pub data: PathBuf,
    /// DTU's `MVS Data` folder: `Points/stl/stlNNN_total.ply`, `ObsMask/ObsMaskN_10.mat`, `ObsMask/PlaneN.mat`.
    pub gt: PathBuf,
    pub scans: Vec<u32>,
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

/// A length in mm for the table ("n/a" when there was nothing to score).
fn mm(x: f64) -> String {
    super::fixed(Some(x), 3)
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

fn name(n: u32) -> String {
    format!("scan{n}")
}

pub(crate) fn dtu(b: &DtuBench, reg: &Registry) -> ExitCode {
    let names: Vec<String> = b.scans.iter().map(|&n| name(n)).collect();
    let mine = b.runner.mine(&names);
    // Every input of every scan this process runs, before any network runs.
    let mut missing = Vec::new();
    for n in &mine {
        let scene = b.data.join(n);
        if !scene.is_dir() {
            missing.push(scene);
        }
        let n: u32 = n["scan".len()..].parse().unwrap_or_default();
        missing.extend(gt_files(&b.gt, n).into_iter().filter(|p| !p.is_file()));
    }
    if !missing.is_empty() {
        return report_missing(
            "DTU",
            &missing,
            "--data holds the evaluation scans (scanN/images, cams, pair.txt); --gt is DTU's `MVS Data` folder (Points/stl, ObsMask)",
        );
    }
    let ran = run_scenes(
        &b.runner,
        &mine,
        |_, _: &ScanScore| None,
        |scene, dir| {
            let n: u32 = scene["scan".len()..].parse().unwrap_or_default();
            let start = Instant::now();
            let points = b.runner.reconstruct(reg, &b.data.join(scene), dir)?;
            let pred = read_ply(&points).map_err(|e| crate::error_chain(&e))?;
            let [stl, mask, plane] = gt_files(&b.gt, n);
            let gt = read_ply(&stl).map_err(|e| crate::error_chain(&e))?;
            let params = protocol(&mask, &plane).map_err(|e| crate::error_chain(&e))?;
            let m = evaluate_clouds(&pred, &gt, &params).map_err(|e| crate::error_chain(&e))?;
            let s = ScanScore {
                scan: n,
                accuracy: m.accuracy,
                completeness: m.completeness,
                overall: m.overall,
                points: pred.len(),
                seconds: start.elapsed().as_secs_f64(),
            };
            Ok((s, Some(m)))
        },
        |s| {
            format!(
                "accuracy {} mm, completeness {} mm, overall {} mm ({} points, {:.0} s)",
                mm(s.accuracy),
                mm(s.completeness),
                mm(s.overall),
                s.points,
                s.seconds
            )
        },
    );
    if let Err(e) = ran {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    match table(&b.runner.out, &names) {
        Ok((t, json, pending)) => finish(&b.runner, "dtu", &t, json, &pending),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The table of every scan of `names` scored in `out` (any shard's): a
/// row per scan, the mean of those scored, the paper's row; the JSON; the
/// scans not scored yet.
pub(crate) fn table(
    out: &Path,
    names: &[String],
) -> Result<(Table, serde_json::Value, Vec<String>), String> {
    let (scored, pending) = read_scores::<ScanScore>(out, names)?;
    let mean = |f: fn(&ScanScore) -> f64| {
        (!scored.is_empty()).then(|| scored.iter().map(f).sum::<f64>() / scored.len() as f64)
    };
    let means = (
        mean(|s| s.accuracy),
        mean(|s| s.completeness),
        mean(|s| s.overall),
    );
    let mut t = Table::new(&[
        "scan",
        "accuracy (mm)",
        "completeness (mm)",
        "overall (mm)",
        "points",
    ]);
    for s in &scored {
        t.scene(
            out,
            &name(s.scan),
            vec![
                name(s.scan),
                mm(s.accuracy),
                mm(s.completeness),
                mm(s.overall),
                s.points.to_string(),
            ],
        );
    }
    if let (Some(a), Some(c), Some(o)) = means {
        t.summary(vec![
            format!("mean of {}", scored.len()),
            mm(a),
            mm(c),
            mm(o),
            String::new(),
        ]);
    }
    let (pa, pc, po) = PAPER_DTU;
    t.rows.push(super::Row {
        cells: vec![
            "CER-MVS paper (Table 2)".into(),
            mm(pa),
            mm(pc),
            mm(po),
            String::new(),
        ],
        strong: false,
        link: None,
    });
    t.pending(
        &pending,
        "Not scored yet",
        "the mean is over the scans above",
    );
    let json = serde_json::json!({
        "benchmark": "dtu",
        "protocol": "ObsMask and Plane of each scan, 0.2 mm radius decimation, distances >= 20 mm left out of the means",
        "scans": scored,
        "pending": pending,
        "mean": { "accuracy": means.0, "completeness": means.1, "overall": means.2 },
        "paper": { "accuracy": pa, "completeness": pc, "overall": po },
    });
    Ok((t, json, pending))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn put(dir: &Path, s: &ScanScore) {
        let p = dir.join(name(s.scan));
        std::fs::create_dir_all(&p).unwrap();
        std::fs::write(p.join("score.json"), serde_json::to_string(s).unwrap()).unwrap();
    }

    #[test]
    fn the_table_means_the_scored_scans_and_names_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        for (n, a, c) in [(1, 0.3, 0.5), (4, 0.5, 0.3)] {
            put(
                dir.path(),
                &ScanScore {
                    scan: n,
                    accuracy: a,
                    completeness: c,
                    overall: (a + c) / 2.0,
                    points: 10,
                    seconds: 1.0,
                },
            );
        }
        let names: Vec<String> = [1, 4, 9].iter().map(|&n| name(n)).collect();
        // An empty cloud's NaN scores are written as null and read back as n/a.
        put(
            dir.path(),
            &ScanScore {
                scan: 9,
                accuracy: f64::NAN,
                completeness: f64::NAN,
                overall: f64::NAN,
                points: 0,
                seconds: 1.0,
            },
        );
        let with_empty = table(dir.path(), &names).unwrap().0.markdown();
        assert!(
            with_empty.contains("| scan9 | n/a | n/a | n/a | 0 |"),
            "{with_empty}"
        );
        assert!(
            with_empty.contains("**mean of 3** | **n/a**"),
            "{with_empty}"
        );
        std::fs::remove_dir_all(dir.path().join("scan9")).unwrap();
        let (t, json, pending) = table(dir.path(), &names).unwrap();
        let md = t.markdown();
        assert!(
            md.contains("| **mean of 2** | **0.400** | **0.400** | **0.400** |"),
            "{md}"
        );
        assert!(md.contains("| CER-MVS paper (Table 2) | 0.359 | 0.305 | 0.332 |"));
        assert!(md.contains("Not scored yet (1): scan9"));
        assert_eq!(pending, vec!["scan9".to_string()]);
        assert_eq!(json["pending"], serde_json::json!(["scan9"]));
        assert_eq!(json["scans"].as_array().unwrap().len(), 2);
    }
}
