use std::collections::BTreeMap;
use std::path::Path;

use base64::Engine as _;
use mvsflow_core::executor::manifest::{
    EdgeRecord, GraphRecord, MANIFEST_FORMAT, NodeRecord, NodeStat, RunManifest,
};

use super::*;
use crate::formats::ply::write_ply;
use crate::scene::PointCloud;

fn node(id: &str, ty: &str, params: &[(&str, &str)]) -> NodeRecord {
    NodeRecord {
        id: id.into(),
        type_name: ty.into(),
        params: params
            .iter()
            .map(|(k, v)| {
                let v = v
                    .parse::<f64>()
                    .map_or_else(|_| serde_json::json!(v), |x| serde_json::json!(x));
                (k.to_string(), v)
            })
            .collect::<BTreeMap<_, _>>(),
        device: "auto".into(),
    }
}

fn edge(from: &str, from_port: &str, to: &str, to_port: &str) -> EdgeRecord {
    EdgeRecord {
        from: from.into(),
        from_port: from_port.into(),
        to: to.into(),
        to_port: to_port.into(),
    }
}

/// A run directory like the demo's: photos, depth previews, a depth
/// summary, a predicted and a GT cloud scored by `eval.pointcloud`.
fn demo_like_dir(dir: &Path) {
    let graph = GraphRecord {
        name: "tiny".into(),
        description: "a <test> run".into(),
        nodes: vec![
            node("scene", "io.synthetic_scene", &[]),
            node("net/fnet", "net.feature_encoder", &[]),
            node("net/update", "net.gru_update", &[]),
            node("photo", "io.photo_png", &[("dir", "photo")]),
            node("preview", "io.depth_png", &[("dir", "depth_png")]),
            node("stitch", "fusion.dcc_stitch", &[]),
            node("cloud", "fusion.backproject", &[]),
            node("fused_ply", "io.ply_writer", &[("file", "fused.ply")]),
            node("ply", "io.ply_writer", &[("file", "points.ply")]),
            node("cloud_eval", "eval.pointcloud", &[("tau", "0.01")]),
        ],
        edges: vec![
            edge("scene", "views", "net/fnet", "views"),
            edge("net/fnet", "f", "net/update", "f"),
            edge("scene", "views", "photo", "views"),
            edge("net/update", "depth", "preview", "depth"),
            edge("net/update", "depth", "stitch", "depth"),
            edge("scene", "depth", "cloud", "depth"),
            edge("stitch", "points", "fused_ply", "points"),
            edge("cloud", "points", "ply", "points"),
            edge("stitch", "points", "cloud_eval", "points"),
            edge("cloud", "points", "cloud_eval", "gt"),
        ],
    };
    let m = RunManifest {
        format: MANIFEST_FORMAT,
        kind: "run".into(),
        graph,
        command: vec!["mvsflow".into(), "run".into(), "tiny.toml".into()],
        mvsflow_version: "0.1.0".into(),
        cpu: "Test CPU".into(),
        threads: 2,
        pid: std::process::id(),
        started: 1_766_050_443.0,
        finished: Some(1_766_050_453.5),
        status: "finished".into(),
        error: None,
        items: 3,
        items_skipped: 0,
        node_stats: vec![NodeStat {
            id: "net/update".into(),
            runs: 3,
            seconds: 7.5,
        }],
        files: vec![],
    };
    m.write(dir).unwrap();
    for sub in ["photo", "depth_png"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
        for v in 0..3 {
            let img = image::RgbImage::from_fn(64, 48, |x, y| {
                image::Rgb([(x * 4) as u8, (y * 5) as u8, 40 * v as u8])
            });
            img.save(dir.join(sub).join(format!("{v:08}.png"))).unwrap();
        }
    }
    // GT: a 40x40 grid on z = 1; prediction: the same, 6 mm above.
    let grid = |z: f32| PointCloud {
        positions: (0..1600)
            .map(|i| [(i % 40) as f32 * 0.01, (i / 40) as f32 * 0.01, z])
            .collect(),
        colors: vec![[200, 100, 50]; 1600],
    };
    for (file, z) in [("points.ply", 1.0), ("fused.ply", 1.006)] {
        let mut f = std::fs::File::create(dir.join(file)).unwrap();
        write_ply(&mut f, &grid(z)).unwrap();
    }
    std::fs::create_dir_all(dir.join("eval")).unwrap();
    std::fs::write(
        dir.join("eval/depth.json"),
        r#"{"protocol":"p","views":3,"summary":{"view":"all","abs_rel":0.02,"rmse":0.4,"thresholds":[0.01],"within":[0.59],"completeness":1.0,"evaluated_pixels":30},
            "per_view":[{"view":"00000000","abs_rel":0.03,"rmse":0.5,"thresholds":[0.01],"within":[0.5],"completeness":1.0,"evaluated_pixels":10},
                        {"view":"00000001","abs_rel":0.01,"rmse":0.3,"thresholds":[0.01],"within":[0.7],"completeness":1.0,"evaluated_pixels":10}]}"#,
    )
    .unwrap();
    std::fs::write(
        dir.join("loss.csv"),
        "step,loss,lr,grad_norm,seconds\n0,0.5,1e-4,0.2,1.0\n1,0.4,1e-4,0.2,2.0\n2,0.3,1e-4,0.1,3.0\n3,0.2",
    )
    .unwrap();
}

fn clouds_json(html: &str) -> serde_json::Value {
    let start = html.find("id=\"mvsflow-clouds\">").unwrap() + "id=\"mvsflow-clouds\">".len();
    let end = start + html[start..].find("</script>").unwrap();
    serde_json::from_str(&html[start..end]).unwrap()
}

#[test]
fn a_run_directory_becomes_one_page_with_every_part() {
    let tmp = tempfile::tempdir().unwrap();
    demo_like_dir(tmp.path());
    let s = write_report(tmp.path(), &ReportOptions::default()).unwrap();
    assert_eq!((s.views, s.clouds, s.points_shown), (3, 2, 3200));
    let html = std::fs::read_to_string(tmp.path().join(REPORT)).unwrap();
    assert_eq!(html.len() as u64, s.bytes);
    for id in [
        "run", "graph", "timings", "metrics", "training", "views", "clouds", "files",
    ] {
        assert!(
            html.contains(&format!("<section id=\"{id}\">")),
            "no section {id}"
        );
    }
    // Escaped text, no external resources.
    assert!(html.contains("a &lt;test&gt; run"));
    assert!(!html.contains("src=\"http") && !html.contains("href=\"http"));
    // 2 columns x 3 views of embedded thumbnails, linking the full images.
    assert_eq!(html.matches("src=\"data:image/jpeg;base64,").count(), 6);
    assert!(html.contains("href=\"photo/00000002.png\""));
    // The subgraph `net` is one box of the drawing.
    assert!(html.contains("subgraph · 2 nodes"));
    // The last loss line was cut by a kill: 3 steps logged.
    assert!(html.contains("3 steps logged"));
    // plotters drew the figures.
    assert!(html.matches("<svg").count() >= 3);
}

#[test]
fn clouds_are_quantised_over_their_box_and_coloured_by_distance() {
    let tmp = tempfile::tempdir().unwrap();
    demo_like_dir(tmp.path());
    write_report(tmp.path(), &ReportOptions::default()).unwrap();
    let html = std::fs::read_to_string(tmp.path().join(REPORT)).unwrap();
    let v = clouds_json(&html);
    let clouds = v["clouds"].as_array().unwrap();
    let fused = clouds.iter().find(|c| c["name"] == "fused.ply").unwrap();
    let b64 = base64::engine::general_purpose::STANDARD;
    let pos = b64.decode(fused["positions"].as_str().unwrap()).unwrap();
    assert_eq!(pos.len(), 1600 * 6);
    let bbox = &fused["bbox"];
    let lo: Vec<f64> = (0..3).map(|a| bbox[0][a].as_f64().unwrap()).collect();
    let hi: Vec<f64> = (0..3).map(|a| bbox[1][a].as_f64().unwrap()).collect();
    assert!((hi[0] - 0.39).abs() < 1e-6 && (lo[2] - 1.006).abs() < 1e-6);
    // Point 41 is (0.01, 0.01, 1.006).
    let q = |i: usize, a: usize| u16::from_le_bytes([pos[i * 6 + a * 2], pos[i * 6 + a * 2 + 1]]);
    let x = lo[0] + q(41, 0) as f64 / 65535.0 * (hi[0] - lo[0]);
    assert!((x - 0.01).abs() < 1e-5, "{x}");
    // Every predicted point is 6 mm from the GT grid: 0.006 / (2 tau) * 254.
    let err = b64.decode(fused["error"].as_str().unwrap()).unwrap();
    assert_eq!(err.len(), 1600);
    assert!(err.iter().all(|&e| e == 76), "{:?}", &err[..8]);
    assert_eq!(fused["error_max"].as_f64(), Some(0.02));
    // The GT cloud is coloured by its distance to the prediction.
    let gt = clouds.iter().find(|c| c["name"] == "points.ply").unwrap();
    assert!(gt["error_label"].as_str().unwrap().contains("completeness"));
}

#[test]
fn large_clouds_are_subsampled_within_the_budget_and_reproducibly() {
    let cloud = PointCloud {
        positions: (0..100_000).map(|i| [i as f32, 0.0, 0.0]).collect(),
        colors: vec![[0; 3]; 100_000],
    };
    let a = clouds::subset(&cloud, 10_000);
    assert!((9_000..11_000).contains(&a.len()), "{}", a.len());
    assert_eq!(a, clouds::subset(&cloud, 10_000));
    assert_eq!(clouds::subset(&cloud, 200_000).len(), 100_000);
}

#[test]
fn an_interrupted_run_and_a_bare_directory_still_get_a_page() {
    let tmp = tempfile::tempdir().unwrap();
    demo_like_dir(tmp.path());
    let mut m = RunManifest::read(tmp.path()).unwrap();
    m.status = "running".into();
    m.finished = None;
    m.pid = u32::MAX; // no such process
    m.write(tmp.path()).unwrap();
    write_report(tmp.path(), &ReportOptions::default()).unwrap();
    let html = std::fs::read_to_string(tmp.path().join(REPORT)).unwrap();
    assert!(html.contains("interrupted"));

    std::fs::remove_file(tmp.path().join("run.json")).unwrap();
    let s = write_report(tmp.path(), &ReportOptions::default()).unwrap();
    // Without the record: folders of several images are the views; every
    // PLY is shown, none coloured by error.
    assert_eq!((s.views, s.clouds), (3, 2));
    let html = std::fs::read_to_string(tmp.path().join(REPORT)).unwrap();
    assert!(html.contains("has no run.json"));
    assert!(clouds_json(&html)["clouds"][0]["error"].is_null());
    assert!(matches!(
        write_report(&tmp.path().join("nope"), &ReportOptions::default()),
        Err(ReportError::NotADir(_))
    ));
}

#[test]
fn dates_and_durations_read_as_people_write_them() {
    assert_eq!(format_unix(0.0), "1970-01-01 00:00:00 UTC");
    assert_eq!(format_unix(1_766_050_443.0), "2025-12-18 09:34:03 UTC");
    assert_eq!(format_unix(951_782_400.0), "2000-02-29 00:00:00 UTC");
    assert_eq!(format_seconds(0.4213), "0.42 s");
    assert_eq!(format_seconds(192.0), "3 min 12 s");
    assert_eq!(format_seconds(7500.0), "2 h 05 min");
    assert_eq!(esc("a<b & \"c\""), "a&lt;b &amp; &quot;c&quot;");
}
