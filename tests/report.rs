//! The run report in a real browser: the demo run's `report.html` opened in
//! headless Chromium (Debian's `chromium`, installed by `.ci/run`) with no
//! network, checked for script errors, and a screenshot of the whole page
//! checked for drawn thumbnails and a drawn point cloud. Without Chromium a
//! developer machine skips it; CI never does.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::{mvsflow_bin, project_root, stderr, stdout};

/// The browser: `$MVSFLOW_CHROMIUM`, else the first of the usual names on
/// `PATH`.
fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("MVSFLOW_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
    ]
    .iter()
    .flat_map(|name| std::env::split_paths(&path).map(move |d| d.join(name)))
    .find(|p| p.is_file())
}

/// Page width and height of the headless window: tall enough that the
/// screenshot holds the whole report of the small demo.
const WINDOW: (u32, u32) = (1280, 5200);

fn browser(chrome: &Path, page: &Path, extra: &[&str]) -> std::process::Output {
    let url = format!("file://{}", page.display());
    Command::new(chrome)
        .args([
            "--headless=new",
            // CI runs as root, where Chromium's sandbox cannot start.
            "--no-sandbox",
            // WebGL without a GPU: SwiftShader.
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist",
            "--disable-gpu-sandbox",
            "--no-first-run",
            "--disable-extensions",
            "--enable-logging=stderr",
            "--v=0",
            "--virtual-time-budget=5000",
        ])
        .arg(format!("--window-size={},{}", WINDOW.0, WINDOW.1))
        .args(extra)
        .arg(url)
        .output()
        .expect("chromium starts")
}

/// Lines Chromium prints for the page's console (`console.*` calls and
/// uncaught exceptions): the report must print none.
fn console_lines(stderr: &str) -> Vec<&str> {
    stderr
        .lines()
        .filter(|l| l.contains(":CONSOLE") || l.contains("CONSOLE(") || l.contains("Uncaught"))
        .collect()
}

/// The JSON the page's self-test wrote into `#mvsflow-selftest`.
fn selftest(dom: &str) -> serde_json::Value {
    let start = dom
        .find("id=\"mvsflow-selftest\"")
        .and_then(|i| dom[i..].find('>').map(|j| i + j + 1))
        .expect("the page has its self-test element");
    let end = start + dom[start..].find("</pre>").unwrap();
    let text = dom[start..end]
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&amp;", "&");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("self-test JSON `{text}`: {e}"))
}

fn rect(v: &serde_json::Value) -> [u32; 4] {
    let n = |i: usize| v[i].as_f64().unwrap().max(0.0) as u32;
    [n(0), n(1), n(2), n(3)]
}

/// Pixels inside `r` of the screenshot farther than `tol` from `bg`.
fn differing(img: &image::RgbImage, r: [u32; 4], bg: [u8; 3], tol: i32) -> usize {
    let mut n = 0;
    for y in r[1]..(r[1] + r[3]).min(img.height()) {
        for x in r[0]..(r[0] + r[2]).min(img.width()) {
            let p = img.get_pixel(x, y).0;
            if (0..3).any(|c| (p[c] as i32 - bg[c] as i32).abs() > tol) {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn the_demo_report_draws_in_headless_chromium() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = Command::new(mvsflow_bin())
        .current_dir(project_root())
        .args(["run", "graphs/demo.toml", "--no-progress", "--out"])
        .arg(&out)
        .args([
            "--set",
            "views=4",
            "--set",
            "width=160",
            "--set",
            "height=120",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("report: "), "{}", stdout(&o));
    let page = out.join("report.html");
    assert!(page.is_file());

    let Some(chrome) = chromium() else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI installs chromium (.ci/run); it is not on PATH"
        );
        eprintln!(
            "skipped: no chromium on PATH (apt-get install chromium) — the report was not opened in a browser"
        );
        return;
    };

    // The page after load: its own account of what it drew.
    let dom = browser(&chrome, &page, &["--dump-dom"]);
    let log = String::from_utf8_lossy(&dom.stderr).into_owned();
    assert!(dom.status.success(), "chromium --dump-dom failed: {log}");
    assert_eq!(console_lines(&log), Vec::<&str>::new(), "console output");
    let t = selftest(&String::from_utf8_lossy(&dom.stdout));
    assert_eq!(t["errors"], serde_json::json!([]), "script errors: {t}");
    // 4 views x (photo, depth, GT depth, error map).
    let thumbs = &t["thumbnails"];
    assert_eq!(thumbs["total"], 16, "{t}");
    assert_eq!(thumbs["loaded"], 16, "{t}");
    assert_eq!(thumbs["drawn"], 16, "{t}");
    let viewers = t["viewers"].as_array().unwrap();
    assert_eq!(viewers.len(), 1, "{t}");
    assert_eq!(
        viewers[0]["webgl"], true,
        "no WebGL in headless Chromium: {t}"
    );
    assert_eq!(viewers[0]["drawn"], true, "{t}");
    assert!(viewers[0]["nonBackground"].as_u64().unwrap() > 2000, "{t}");
    let height = t["height"].as_u64().unwrap() as u32;
    assert!(
        height <= WINDOW.1,
        "the page ({height} px) is taller than the screenshot window"
    );

    // The screenshot: what a person sees.
    let shot = dir.path().join("report.png");
    let o = browser(
        &chrome,
        &page,
        &[&format!("--screenshot={}", shot.display())],
    );
    let log = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(
        o.status.success() && shot.is_file(),
        "chromium --screenshot failed: {log}"
    );
    assert_eq!(console_lines(&log), Vec::<&str>::new(), "console output");
    let img = image::open(&shot).unwrap().to_rgb8();
    let canvas = rect(&t["rects"]["canvases"][0]);
    let drawn = differing(&img, canvas, [30, 30, 30], 24);
    assert!(
        drawn > 2000,
        "the point-cloud canvas {canvas:?} shows {drawn} non-background pixels"
    );
    for (i, r) in t["rects"]["thumbnails"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        let r = rect(r);
        let area = (r[2] * r[3]) as usize;
        let drawn = differing(&img, r, [255, 255, 255], 12);
        assert!(
            area > 0 && drawn * 4 > area,
            "thumbnail {i} at {r:?}: {drawn} of {area} pixels differ from the page"
        );
    }
    // For a person reading the test log: where to look.
    let keep = std::env::temp_dir().join("mvsflow-report-test.png");
    let _ = std::fs::copy(&shot, &keep);
    eprintln!("screenshot of the report: {}", keep.display());
}

#[test]
fn no_report_skips_it_and_report_rebuilds_it_from_the_run_directory() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = Command::new(mvsflow_bin())
        .current_dir(project_root())
        .args([
            "run",
            "graphs/demo.toml",
            "--no-progress",
            "--no-report",
            "--out",
        ])
        .arg(&out)
        .args([
            "--set",
            "views=3",
            "--set",
            "width=160",
            "--set",
            "height=120",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!out.join("report.html").exists());
    // The run's record: finished, every node timed.
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(record["status"], "finished");
    assert_eq!(record["items"], 3);
    assert!(
        record["node_stats"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s["id"] == "net/gru0" && s["runs"] == 3)
    );

    let o = Command::new(mvsflow_bin())
        .arg("report")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("3 views, 2 clouds"), "{}", stdout(&o));
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<section id=\"clouds\">") && html.contains("status</th><td>finished"));

    let o = Command::new(mvsflow_bin())
        .args(["report"])
        .arg(dir.path().join("missing"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not a directory"), "{}", stderr(&o));
}
