//! `mvsflow bench tnt`: Tanks and Temples scenes through a reconstruction
//! graph (graphs/cer-mvs-tnt.toml), the leaderboard's submission layout
//! (`OUT/submission/<set>/<Scene>.ply` and `.log`), and every scene with its
//! ground truth on disk scored as the official evaluation script does
//! (alignment `<Scene>_trans.txt` refined by its three ICP passes, crop
//! `<Scene>.json`, voxel downsampling at τ/2, precision/recall/F at the
//! scene's τ); a table with the means beside the paper's Table 3.
//!
//! The GT of the intermediate and advanced sets is withheld by the
//! benchmark: those scenes are scored by uploading the submission folder;
//! the training set's GT is public and scored here.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use mvsflow_core::{NodeError, Registry, output};
use mvsflow_nodes::eval::cloud::Decimation;
use mvsflow_nodes::eval::pointcloud::{
    CloudEvalParams, ObservationMask, Outliers, evaluate_clouds,
};
use mvsflow_nodes::eval::tnt::register_trajectory;
use mvsflow_nodes::formats::mvsnet::parse_cam;
use mvsflow_nodes::formats::ply::read_ply;
use mvsflow_nodes::formats::tnt::{CropVolume, LogPose, read_alignment, read_log, write_log};
use serde::{Deserialize, Serialize};

use super::{Runner, Table, finish, fixed, read_scores, report_missing, run_scenes};

/// The intermediate set with CER-MVS's F-score per scene (Table 3, %).
pub(crate) const INTERMEDIATE: [(&str, f64); 8] = [
    ("Family", 81.16),
    ("Francis", 64.21),
    ("Horse", 50.43),
    ("Lighthouse", 70.73),
    ("M60", 63.85),
    ("Panther", 63.99),
    ("Playground", 65.90),
    ("Train", 58.25),
];

/// The advanced set with CER-MVS's F-score per scene (Table 3, %).
pub(crate) const ADVANCED: [(&str, f64); 6] = [
    ("Auditorium", 25.95),
    ("Ballroom", 45.75),
    ("Courtroom", 39.65),
    ("Museum", 51.75),
    ("Palace", 35.08),
    ("Temple", 42.97),
];

/// The paper's mean F-score (Table 3, %): intermediate, advanced.
pub(crate) const PAPER_MEAN: [(&str, f64); 2] = [("intermediate", 64.82), ("advanced", 40.19)];

/// The training set with the official evaluation's τ per scene (metres of
/// the GT; the evaluation script's `scenes_tau_dict`).
pub(crate) const TRAINING_TAU: [(&str, f64); 7] = [
    ("Barn", 0.01),
    ("Caterpillar", 0.005),
    ("Church", 0.025),
    ("Courthouse", 0.025),
    ("Ignatius", 0.003),
    ("Meetingroom", 0.01),
    ("Truck", 0.005),
];

/// What `mvsflow bench tnt` was asked.
pub(crate) struct TntBench {
    pub runner: Runner,
    /// The scenes in the MVSNet layout: `DIR/<set>/<Scene>` or `DIR/<Scene>`.
    pub data: PathBuf,
    /// The evaluation data: `DIR/<Scene>/<Scene>.ply`, `<Scene>.json`, `<Scene>_trans.txt`.
    pub gt: Option<PathBuf>,
    /// Scene names (sets already expanded).
    pub scenes: Vec<String>,
    /// τ per scene given on the command line (over the official ones).
    pub taus: Vec<(String, f64)>,
}

/// The scene names of `list`: set names (`intermediate`, `advanced`,
/// `training`) expand to their scenes, any other entry is a scene name.
pub(crate) fn expand_scenes(list: &[String]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut push = |s: &str| {
        if !out.iter().any(|o| o == s) {
            out.push(s.to_string());
        }
    };
    for entry in list {
        match entry.as_str() {
            "intermediate" => INTERMEDIATE.iter().for_each(|(s, _)| push(s)),
            "advanced" => ADVANCED.iter().for_each(|(s, _)| push(s)),
            "training" => TRAINING_TAU.iter().for_each(|(s, _)| push(s)),
            s => push(s),
        }
    }
    out
}

/// The set a scene belongs to ("other" for a scene of none).
pub(crate) fn set_of(scene: &str) -> &'static str {
    if INTERMEDIATE.iter().any(|(s, _)| *s == scene) {
        "intermediate"
    } else if ADVANCED.iter().any(|(s, _)| *s == scene) {
        "advanced"
    } else if TRAINING_TAU.iter().any(|(s, _)| *s == scene) {
        "training"
    } else {
        "other"
    }
}

fn paper_f(scene: &str) -> Option<f64> {
    INTERMEDIATE
        .iter()
        .chain(&ADVANCED)
        .find(|(s, _)| *s == scene)
        .map(|(_, f)| *f)
}

/// The scene's folder: `DATA/<set>/<Scene>` (the MVSNet T&T release) or `DATA/<Scene>`.
fn scene_dir(data: &Path, scene: &str) -> PathBuf {
    let nested = data.join(set_of(scene)).join(scene);
    if nested.is_dir() {
        nested
    } else {
        data.join(scene)
    }
}

/// The GT files of a scene: cloud, crop, alignment.
fn gt_files(gt: &Path, scene: &str) -> [PathBuf; 3] {
    let d = gt.join(scene);
    [
        d.join(format!("{scene}.ply")),
        d.join(format!("{scene}.json")),
        d.join(format!("{scene}_trans.txt")),
    ]
}

/// The GT's camera trajectory, when the evaluation data has it: the
/// reconstruction is registered to it first, as the official script does.
fn colmap_log(gt: &Path, scene: &str) -> PathBuf {
    gt.join(scene).join(format!("{scene}_COLMAP_SfM.log"))
}

/// The similarity taking the reconstruction into the GT's frame: our
/// cameras registered to `<Scene>_COLMAP_SfM.log` mapped by `_trans.txt`
/// where that log is given, else `_trans.txt` itself (the reconstruction
/// then has to be in the log's frame already).
fn initial_alignment(
    gt: &Path,
    scene: &str,
    poses: &[LogPose],
    theirs: &[LogPose],
    trans: &Path,
) -> Result<(mvsflow_nodes::formats::tnt::Alignment, bool), String> {
    let trans = read_alignment(trans).map_err(|e| crate::error_chain(&e))?;
    if theirs.is_empty() {
        return Ok((trans, false));
    }
    let centre = |p: &LogPose| {
        [
            p.world_from_cam[0][3],
            p.world_from_cam[1][3],
            p.world_from_cam[2][3],
        ]
    };
    let ours: Vec<[f64; 3]> = poses.iter().map(centre).collect();
    let theirs: Vec<[f64; 3]> = theirs.iter().map(centre).collect();
    register_trajectory(&ours, &theirs, &trans, 0.2, 0)
        .map(|t| (t, true))
        .ok_or_else(|| {
            format!(
                "the cameras do not register to {} (fewer than 3 of them agree within 0.2 after a similarity)",
                colmap_log(gt, scene).display()
            )
        })
}

/// The GT's camera log (empty when there is none), checked against our cameras.
fn check_log(gt: &Path, scene: &str, poses: &[LogPose]) -> Result<Vec<LogPose>, String> {
    let log = colmap_log(gt, scene);
    if !log.is_file() {
        return Ok(Vec::new());
    }
    let theirs = read_log(&log).map_err(|e| crate::error_chain(&e))?;
    if theirs.len() != poses.len() {
        return Err(format!(
            "the reconstruction has {} cameras and {} lists {}: the registration pairs them by index, so cams/ must hold every image of the scene in the log's order",
            poses.len(),
            log.display(),
            theirs.len()
        ));
    }
    Ok(theirs)
}

/// The score of one scene, as `OUT/<Scene>/score.json` keeps it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub(crate) struct SceneScore {
    pub scene: String,
    pub set: String,
    /// The threshold it was scored at; None = no GT here (the leaderboard scores it).
    pub tau: Option<f64>,
    /// Shares in [0, 1]; None when not scored (or nothing to score: JSON null).
    pub precision: Option<f64>,
    pub recall: Option<f64>,
    pub f_score: Option<f64>,
    /// Whether the cameras were registered to the GT's `_COLMAP_SfM.log`
    /// (else `_trans.txt` was applied as it is).
    #[serde(default)]
    pub registered: bool,
    pub points: usize,
    /// Reconstruction, submission files and scoring, seconds.
    pub seconds: f64,
    /// The submission's cloud and trajectory, relative to OUT.
    pub ply: String,
    pub log: String,
}

fn percent(x: Option<f64>) -> String {
    fixed(x.map(|v| v * 100.0), 2)
}

impl TntBench {
    fn tau(&self, scene: &str) -> Option<f64> {
        self.taus
            .iter()
            .rev()
            .find(|(s, _)| s == scene)
            .map(|(_, t)| *t)
            .or_else(|| {
                TRAINING_TAU
                    .iter()
                    .find(|(s, _)| *s == scene)
                    .map(|(_, t)| *t)
            })
    }

    /// Whether the scene is scored here: its GT files, all three, are on disk.
    fn has_gt(&self, scene: &str) -> bool {
        self.gt
            .as_ref()
            .is_some_and(|gt| gt_files(gt, scene).iter().all(|p| p.is_file()))
    }
}

pub(crate) fn tnt(b: &TntBench, reg: &Registry) -> ExitCode {
    let mine = b.runner.mine(&b.scenes);
    // Every input of every scene this process runs, before any network runs.
    let mut missing = Vec::new();
    let mut problems = Vec::new();
    if let Some(gt) = &b.gt
        && !gt.is_dir()
    {
        problems.push(format!("--gt {}: no such folder", gt.display()));
    }
    for (scene, _) in &b.taus {
        if !b.scenes.contains(scene) {
            problems.push(format!(
                "--tau {scene}=...: {scene} is not one of the scenes run ({}); names are case-sensitive",
                b.scenes.join(", ")
            ));
        }
    }
    // Per scene: our cameras and the GT's camera log (empty without one),
    // read once, here, for the run below.
    let mut cameras: std::collections::HashMap<&str, (Vec<LogPose>, Vec<LogPose>)> =
        std::collections::HashMap::new();
    for &s in &mine {
        let dir = scene_dir(&b.data, s);
        for f in ["cams", "pair.txt"] {
            if !dir.join(f).exists() {
                missing.push(dir.join(f));
            }
        }
        // The cameras of the submission's trajectory, and their count
        // against the GT's log, now rather than after the reconstruction.
        if dir.join("cams").is_dir() {
            let theirs = |poses: &[LogPose]| match &b.gt {
                Some(gt) => check_log(gt, s, poses),
                None => Ok(Vec::new()),
            };
            match trajectory(&dir).and_then(|ours| Ok((theirs(&ours)?, ours))) {
                Err(e) => problems.push(format!("{s}: {e}")),
                Ok((theirs, ours)) => {
                    cameras.insert(s, (ours, theirs));
                }
            }
        }
        if let Some(gt) = &b.gt {
            let files = gt_files(gt, s);
            let present = files.iter().filter(|p| p.is_file()).count();
            // A scene with part of its GT is a broken download, not a
            // leaderboard scene.
            if present > 0 && present < 3 {
                missing.extend(files.into_iter().filter(|p| !p.is_file()));
            }
            if present == 3 && b.tau(s).is_none() {
                problems.push(format!(
                    "{s}: no official τ for this scene; give one with --tau {s}=VALUE (in the GT's units)"
                ));
            }
        }
    }
    if !missing.is_empty() {
        return report_missing(
            "Tanks and Temples",
            &missing,
            "--data holds the scenes in the MVSNet layout (DATA/intermediate/Family/{images,cams,pair.txt} or DATA/Family/...); --gt holds the evaluation data (GT/Barn/{Barn.ply, Barn.json, Barn_trans.txt})",
        );
    }
    if !problems.is_empty() {
        for p in &problems {
            eprintln!("error: {p}");
        }
        return ExitCode::FAILURE;
    }
    let ran = run_scenes(
        &b.runner,
        &mine,
        |scene, old: &SceneScore| {
            let wanted = if b.has_gt(scene) { b.tau(scene) } else { None };
            (old.tau != wanted).then(|| match (old.tau, wanted) {
                (None, Some(t)) => format!("its GT is here now: τ = {t}"),
                (Some(_), None) => "its GT is gone".to_string(),
                (a, b) => format!("τ {} -> {}", a.unwrap_or_default(), b.unwrap_or_default()),
            })
        },
        |scene, dir| {
            let (ours, theirs) = &cameras[scene];
            run_scene(b, reg, scene, dir, ours, theirs)
        },
        |s| match s.tau {
            Some(t) => format!(
                "precision {} %, recall {} %, F {} % at τ = {t} ({} points, {:.0} s)",
                percent(s.precision),
                percent(s.recall),
                percent(s.f_score),
                s.points,
                s.seconds
            ),
            None => format!(
                "{} points, no GT here: {} and {} for the leaderboard ({:.0} s)",
                s.points, s.ply, s.log, s.seconds
            ),
        },
    );
    if let Err(e) = ran {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    match table(&b.runner.out, &b.scenes) {
        Ok((t, json, pending)) => finish(&b.runner, "tnt", &t, json, &pending),
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The submission's trajectory: every camera of the scene's `cams/`, in
/// view-id order, as camera-to-world poses.
fn trajectory(scene: &Path) -> Result<Vec<LogPose>, String> {
    let cams = scene.join("cams");
    let mut ids = Vec::new();
    let entries = std::fs::read_dir(&cams).map_err(|e| format!("{}: {e}", cams.display()))?;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(id) = name
            .strip_suffix("_cam.txt")
            .and_then(|s| s.parse::<i64>().ok())
        {
            ids.push((id, e.path()));
        }
    }
    ids.sort();
    if ids.is_empty() {
        return Err(format!("{}: no <id>_cam.txt file", cams.display()));
    }
    ids.into_iter()
        .map(|(id, path)| {
            let text =
                std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            let cam = parse_cam(&path, &text).map_err(|e| crate::error_chain(&e))?;
            let inv = cam.cam_from_world.try_inverse().ok_or_else(|| {
                format!("{}: the extrinsic matrix is not invertible", path.display())
            })?;
            let mut pose = [[0.0; 4]; 4];
            for (r, row) in pose.iter_mut().enumerate() {
                for (c, v) in row.iter_mut().enumerate() {
                    *v = inv[(r, c)];
                }
            }
            Ok(LogPose {
                metadata: [id, id, 0],
                world_from_cam: pose,
            })
        })
        .collect()
}

/// The official protocol at τ: alignment refined by ICP, crop, voxels of τ/2.
fn protocol(
    tau: f64,
    crop: &Path,
    alignment: mvsflow_nodes::formats::tnt::Alignment,
) -> Result<CloudEvalParams, NodeError> {
    Ok(CloudEvalParams {
        spacing: tau / 2.0,
        decimation: Decimation::Voxel,
        // Only precision and recall (at τ) are the benchmark's; the mean
        // distances are reported uncapped.
        max_dist: f64::INFINITY,
        outliers: Outliers::Exclude,
        tau,
        mask: ObservationMask::default(),
        plane: None,
        alignment: Some(alignment),
        crop: Some(CropVolume::read(crop)?),
        refine: true,
    })
}

fn run_scene(
    b: &TntBench,
    reg: &Registry,
    scene: &str,
    dir: &Path,
    poses: &[LogPose],
    theirs: &[LogPose],
) -> Result<
    (
        SceneScore,
        Option<mvsflow_nodes::eval::pointcloud::CloudMetrics>,
    ),
    String,
> {
    let start = Instant::now();
    let src = scene_dir(&b.data, scene);
    let points = b.runner.reconstruct(reg, &src, dir)?;
    // The submission: the cloud as it is, and the cameras it was made from.
    let set = set_of(scene);
    let sub = b.runner.out.join("submission").join(set);
    let (ply, log) = (
        sub.join(format!("{scene}.ply")),
        sub.join(format!("{scene}.log")),
    );
    std::fs::create_dir_all(&sub).map_err(|e| format!("{}: {e}", sub.display()))?;
    // A hard link where the file system has them (a T&T cloud is hundreds
    // of MB; the graph replaces points.ply by rename, so the link keeps the
    // submitted bytes), else a copy.
    let _ = std::fs::remove_file(&ply);
    if std::fs::hard_link(&points, &ply).is_err() {
        output::write_atomic(&ply, |w| {
            std::io::copy(&mut std::fs::File::open(&points)?, w).map(|_| ())
        })
        .map_err(|e| format!("cannot write {}: {e}", ply.display()))?;
    }
    output::write_atomic(&log, |w| write_log(w, poses))
        .map_err(|e| format!("cannot write {}: {e}", log.display()))?;
    let pred = read_ply(&points).map_err(|e| crate::error_chain(&e))?;
    let rel = |p: &Path| {
        p.strip_prefix(&b.runner.out)
            .unwrap_or(p)
            .display()
            .to_string()
    };
    let mut s = SceneScore {
        scene: scene.to_string(),
        set: set.to_string(),
        tau: None,
        precision: None,
        recall: None,
        f_score: None,
        registered: false,
        points: pred.len(),
        seconds: 0.0,
        ply: rel(&ply),
        log: rel(&log),
    };
    let mut metrics = None;
    if let (true, Some(gt_dir), Some(tau)) = (b.has_gt(scene), &b.gt, b.tau(scene)) {
        let [cloud, crop, align] = gt_files(gt_dir, scene);
        let gt = read_ply(&cloud).map_err(|e| crate::error_chain(&e))?;
        let (alignment, registered) = initial_alignment(gt_dir, scene, poses, theirs, &align)?;
        let params = protocol(tau, &crop, alignment).map_err(|e| crate::error_chain(&e))?;
        let m = evaluate_clouds(&pred, &gt, &params).map_err(|e| crate::error_chain(&e))?;
        let finite = |x: f64| x.is_finite().then_some(x);
        s.tau = Some(tau);
        s.precision = finite(m.precision);
        s.recall = finite(m.recall);
        s.f_score = finite(m.fscore);
        s.registered = registered;
        metrics = Some(m);
    }
    s.seconds = start.elapsed().as_secs_f64();
    Ok((s, metrics))
}

/// The table of every scene of `names` done in `out` (any shard's): a row
/// per scene, per set the mean F of the scenes scored here beside the
/// paper's; the JSON; the scenes not done yet.
pub(crate) fn table(
    out: &Path,
    names: &[String],
) -> Result<(Table, serde_json::Value, Vec<String>), String> {
    let (done, pending) = read_scores::<SceneScore>(out, names)?;
    let mut t = Table::new(&[
        "scene",
        "set",
        "τ",
        "precision (%)",
        "recall (%)",
        "F (%)",
        "paper F (%)",
        "points",
    ]);
    for s in &done {
        let scored = s.tau.is_some();
        let unscored = if PAPER_MEAN.iter().any(|(set, _)| *set == s.set) {
            "leaderboard"
        } else {
            "no GT"
        };
        let cell = |x: Option<f64>| {
            if scored {
                percent(x)
            } else {
                unscored.to_string()
            }
        };
        t.scene(
            out,
            &s.scene,
            vec![
                s.scene.clone(),
                s.set.clone(),
                s.tau.map_or_else(|| "-".into(), |x| x.to_string()),
                cell(s.precision),
                cell(s.recall),
                cell(s.f_score),
                fixed(paper_f(&s.scene), 2).replace("n/a", "-"),
                s.points.to_string(),
            ],
        );
    }
    let mut means = serde_json::Map::new();
    let mut sets: Vec<&str> = done.iter().map(|s| s.set.as_str()).collect();
    sets.sort();
    sets.dedup();
    for set in sets {
        let scored: Vec<&SceneScore> = done
            .iter()
            .filter(|s| s.set == set && s.tau.is_some())
            .collect();
        let of_set = done.iter().filter(|s| s.set == set).count();
        let paper = PAPER_MEAN.iter().find(|(s, _)| *s == set).map(|(_, f)| *f);
        if scored.is_empty() && paper.is_none() {
            continue;
        }
        let mean = |f: fn(&SceneScore) -> Option<f64>| {
            (!scored.is_empty()).then(|| {
                scored.iter().map(|s| f(s).unwrap_or(f64::NAN)).sum::<f64>() / scored.len() as f64
            })
        };
        let (p, r, f) = (
            mean(|s| s.precision),
            mean(|s| s.recall),
            mean(|s| s.f_score),
        );
        let label = if scored.is_empty() {
            format!(
                "{set}: {of_set} scene{} for the leaderboard",
                if of_set == 1 { "" } else { "s" }
            )
        } else {
            format!("mean of {} ({set})", scored.len())
        };
        let dash = |x: Option<f64>| {
            if scored.is_empty() {
                "-".to_string()
            } else {
                percent(x)
            }
        };
        t.summary(vec![
            label,
            String::new(),
            String::new(),
            dash(p),
            dash(r),
            dash(f),
            paper.map_or_else(String::new, |x| format!("{x:.2}")),
            String::new(),
        ]);
        means.insert(
            set.to_string(),
            serde_json::json!({ "scored": scored.len(), "precision": p, "recall": r, "f_score": f, "paper_f_score": paper }),
        );
    }
    if done
        .iter()
        .any(|s| s.tau.is_none() && PAPER_MEAN.iter().any(|(set, _)| *set == s.set))
    {
        t.notes.push(
            "Scenes marked \"leaderboard\" have no ground truth here (the benchmark withholds it for the intermediate and advanced sets): upload `submission/intermediate/` and `submission/advanced/` (a `.ply` and a `.log` per scene) to tanksandtemples.org to score them. The paper's means are over all the scenes of a set, scored by the leaderboard.".into(),
        );
    }
    t.pending(
        &pending,
        "Not run yet",
        "the means are over the scenes above",
    );
    let json = serde_json::json!({
        "benchmark": "tnt",
        "protocol": "the official evaluation: alignment <Scene>_trans.txt refined by three ICP passes, crop <Scene>.json, voxel downsampling at tau/2, precision/recall/F at the scene's tau",
        "scenes": done,
        "pending": pending,
        "mean": means,
    });
    Ok((t, json, pending))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn put(dir: &Path, s: &SceneScore) {
        let p = dir.join(&s.scene);
        std::fs::create_dir_all(&p).unwrap();
        std::fs::write(p.join("score.json"), serde_json::to_string(s).unwrap()).unwrap();
    }

    fn score(scene: &str, f: Option<f64>) -> SceneScore {
        SceneScore {
            scene: scene.into(),
            set: set_of(scene).into(),
            tau: f.map(|_| 0.01),
            precision: f,
            recall: f,
            f_score: f,
            registered: false,
            points: 5,
            seconds: 1.0,
            ply: format!("submission/{}/{scene}.ply", set_of(scene)),
            log: format!("submission/{}/{scene}.log", set_of(scene)),
        }
    }

    #[test]
    fn sets_expand_and_scenes_keep_their_set() {
        let s = expand_scenes(&["training".into(), "Family".into(), "Barn".into()]);
        assert_eq!(s.len(), 8, "{s:?}");
        assert_eq!(s[0], "Barn");
        assert_eq!(s[7], "Family");
        assert_eq!(expand_scenes(&["intermediate".into()]).len(), 8);
        assert_eq!(expand_scenes(&["advanced".into()]).len(), 6);
        assert_eq!(set_of("Temple"), "advanced");
        assert_eq!(set_of("Mine"), "other");
        assert_eq!(paper_f("Family"), Some(81.16));
        // The published means are the means of the published scenes.
        for (set, scenes) in [
            ("intermediate", &INTERMEDIATE[..]),
            ("advanced", &ADVANCED[..]),
        ] {
            let mean = scenes.iter().map(|(_, f)| f).sum::<f64>() / scenes.len() as f64;
            let paper = PAPER_MEAN.iter().find(|(s, _)| *s == set).unwrap().1;
            assert!((mean - paper).abs() < 0.01, "{set}: {mean} vs {paper}");
        }
    }

    #[test]
    fn the_table_scores_what_has_gt_and_sends_the_rest_to_the_leaderboard() {
        let dir = tempfile::tempdir().unwrap();
        put(dir.path(), &score("Barn", Some(0.5)));
        put(dir.path(), &score("Truck", Some(0.25)));
        put(dir.path(), &score("Family", None));
        put(dir.path(), &score("Ignatius", Some(f64::NAN)));
        let names = expand_scenes(&[
            "Barn".into(),
            "Truck".into(),
            "Family".into(),
            "Horse".into(),
        ]);
        let (t, json, pending) = table(dir.path(), &names).unwrap();
        let md = t.markdown();
        assert!(
            md.contains("| Barn | training | 0.01 | 50.00 | 50.00 | 50.00 | - | 5 |"),
            "{md}"
        );
        assert!(md.contains("| Family | intermediate | - | leaderboard | leaderboard | leaderboard | 81.16 | 5 |"), "{md}");
        assert!(
            md.contains("| **mean of 2 (training)** |  |  | **37.50** | **37.50** | **37.50** |"),
            "{md}"
        );
        assert!(
            md.contains("**intermediate: 1 scene for the leaderboard**"),
            "{md}"
        );
        assert!(md.contains("| **64.82** |"), "{md}");
        assert!(md.contains("Not run yet (1): Horse"), "{md}");
        assert!(md.contains("upload `submission/intermediate/`"), "{md}");
        assert_eq!(pending, vec!["Horse".to_string()]);
        assert_eq!(json["mean"]["training"]["scored"], 2);
        // A scene scored with nothing to score (an empty cloud: NaN, JSON null) reads n/a.
        let names = vec!["Ignatius".to_string()];
        let md = table(dir.path(), &names).unwrap().0.markdown();
        assert!(
            md.contains("| Ignatius | training | 0.01 | n/a | n/a | n/a |"),
            "{md}"
        );
    }
}
