//! The stitch benchmark (`--stitch`).

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;

use mvsflow_nodes::fusion::dcc_stitch::{
    Geometry, StitchInput, StitchParams, dcc_stitch_reference, dcc_stitch_with,
};
use mvsflow_nodes::fusion::parity::stitch_case;
use mvsflow_nodes::fusion::resample::resize_linear;
use mvsflow_nodes::io::colmap_workspace::{export_view, write_workspace};
use mvsflow_nodes::scene::{DepthMap, View};
use mvsflow_nodes::synthetic::{SceneParams, SyntheticScene};

use super::{Args, median, peak_rss_bytes};

/// The published Python fusion on this machine type (docs/reproduction.md "Reference timings"): seconds
/// for the 5-view public set, i.e. 0.029 s per 96x128 view.
const REFERENCE_PUBLIC_SECONDS: f64 = 0.145;
const REFERENCE_SECONDS_PER_VIEW: f64 = 0.029;
const REFERENCE_PIXELS_PER_VIEW: f64 = 96.0 * 128.0;

struct Case {
    name: &'static str,
    views: Vec<View>,
    depths: Vec<DepthMap>,
    pairs: Vec<Vec<usize>>,
    params: StitchParams,
}

/// User + system CPU time of this process so far (`/proc/self/stat`,
/// clock ticks of 10 ms): less sensitive than wall time to other work
/// on a shared machine.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name in parentheses; utime and stime
    // are fields 14 and 15 (1-based) of the whole line.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn parity_dir() -> PathBuf {
    std::env::var_os("MVSFLOW_PARITY_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/parity/public"))
}

/// A hash of (view, pixel) to [-1, 1): deterministic depth noise.
fn noise(view: usize, pixel: usize) -> f32 {
    let mut h = (view as u64) << 32 ^ pixel as u64;
    h = (h ^ (h >> 33)).wrapping_mul(0xff51_afd7_ed55_8ccd);
    h = (h ^ (h >> 33)).wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
}

fn load(case: &str) -> Result<Case, String> {
    match case {
        "public" => {
            let c = stitch_case(&parity_dir())?;
            Ok(Case {
                name: "public",
                views: c.views,
                depths: c.depths,
                pairs: c.pairs,
                params: c.params,
            })
        }
        "synthetic" => {
            let (views, width, height, sources) = (20, 800, 600, 10);
            let scene = SyntheticScene::new(SceneParams {
                width,
                height,
                views,
                neighbours: sources,
                seed: 1,
                ..SceneParams::default()
            });
            let mut vs = Vec::new();
            let mut depths = Vec::new();
            for i in 0..views {
                let mut v = scene
                    .render(i)
                    .ok_or_else(|| format!("synthetic view {i} did not render"))?;
                let gt = v.gt_depth.take().ok_or("the synthetic scene has depth")?;
                let mut d = (*gt).clone();
                for (p, x) in d.data.iter_mut().enumerate() {
                    *x *= 1.0 + 0.002 * noise(i, p);
                }
                depths.push(d);
                vs.push(v);
            }
            Ok(Case {
                name: "synthetic",
                views: vs,
                depths,
                pairs: scene.neighbours.clone(),
                params: StitchParams::default(),
            })
        }
        other => Err(format!(
            "unknown stitch case `{other}`: expected public or synthetic"
        )),
    }
}

fn inputs(c: &Case) -> Vec<StitchInput<'_>> {
    c.views
        .iter()
        .zip(&c.depths)
        .zip(&c.pairs)
        .map(|((view, depth), sources)| StitchInput {
            view,
            depth,
            sources: sources.clone(),
        })
        .collect()
}

pub fn run_single(spec: &str, repeats: usize, threads: usize) -> Result<serde_json::Value, String> {
    let (which, case) = spec
        .split_once(':')
        .ok_or_else(|| format!("bad --single-stitch `{spec}`"))?;
    let c = load(case)?;
    let (w, h) = (c.depths[0].width, c.depths[0].height);
    let (sw, sh) = (
        (w as f64 * c.params.rescale).round() as usize,
        (h as f64 * c.params.rescale).round() as usize,
    );
    let mut json = serde_json::json!({
        "bench": "fusion.dcc_stitch",
        "case": c.name,
        "impl": which,
        "views": c.views.len(),
        "sources": c.pairs.iter().map(Vec::len).max(),
        "depth_size": format!("{h}x{w}"),
        "stitch_size": format!("{sh}x{sw}"),
        "threads": threads,
    });
    match which {
        "ours" | "plain" | "gpu" => {
            let ins = inputs(&c);
            // `gpu`: the reprojections in the f32 kernel on wgpu.
            let geometry = if which == "gpu" {
                Geometry::Kernel(
                    mvsflow_nodes::tensor::device::gpu_burn_device().map_err(|e| e.to_string())?,
                )
            } else {
                Geometry::Exact
            };
            let run = || -> Result<(f64, usize, f64, Option<f64>), String> {
                let (t, cpu) = (Instant::now(), cpu_seconds());
                let out = if which == "plain" {
                    dcc_stitch_reference(&ins, &c.params)
                } else {
                    dcc_stitch_with(&ins, &c.params, geometry.clone())
                }
                .map_err(|e| e.to_string())?;
                let cpu = cpu_seconds().zip(cpu).map(|(b, a)| b - a);
                Ok((
                    t.elapsed().as_secs_f64(),
                    out.cloud.len(),
                    out.exponent,
                    cpu,
                ))
            };
            let (_, points, exponent, _) = run()?; // warm-up
            let runs = (0..repeats.max(1))
                .map(|_| run())
                .collect::<Result<Vec<_>, _>>()?;
            let times: Vec<f64> = runs.iter().map(|r| r.0).collect();
            let cpu: Vec<f64> = runs.iter().filter_map(|r| r.3).collect();
            if !cpu.is_empty() {
                json["cpu_seconds"] = median(cpu).into();
            }
            let seconds = median(times.clone());
            json["seconds"] = seconds.into();
            json["seconds_per_view"] = (seconds / c.views.len() as f64).into();
            json["runs"] = times.into();
            json["points"] = points.into();
            json["exponent"] = exponent.into();
            json["peak_rss_bytes"] = peak_rss_bytes().into();
        }
        "colmap" => colmap(&c, (sw, sh), threads, repeats, &mut json)?,
        other => return Err(format!("unknown stitch implementation `{other}`")),
    }
    let pixels = (sw * sh) as f64;
    let reference = if c.name == "public" {
        json["reference_seconds_measured"] = true.into();
        REFERENCE_PUBLIC_SECONDS
    } else {
        // Not measured: the per-view time of the public set scaled by
        // the pixel count (the Python fusion is linear in pixels).
        json["reference_seconds_measured"] = false.into();
        REFERENCE_SECONDS_PER_VIEW * pixels / REFERENCE_PIXELS_PER_VIEW * c.views.len() as f64
    };
    json["reference_seconds"] = reference.into();
    if let Some(s) = json["seconds"].as_f64() {
        json["speedup_vs_reference"] = (reference / s).into();
    }
    Ok(json)
}

/// Export the case's depth maps at stitching resolution (as our stitch
/// sees them) to a COLMAP workspace and time `colmap stereo_fusion`.
fn colmap(
    c: &Case,
    (sw, sh): (usize, usize),
    threads: usize,
    repeats: usize,
    json: &mut serde_json::Value,
) -> Result<(), String> {
    let ws = std::env::temp_dir().join(format!("mvsflow-bench-colmap-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&ws);
    let resized: Vec<DepthMap> = c
        .depths
        .iter()
        .map(|d| DepthMap {
            width: sw as u32,
            height: sh as u32,
            data: resize_linear(&d.data, d.width as usize, d.height as usize, sw, sh),
        })
        .collect();
    let exported = resized
        .iter()
        .zip(&c.views)
        .map(|(d, v)| export_view(d, v))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())?;
    let sink =
        |rel: &Path, write: &mut dyn FnMut(&mut dyn std::io::Write) -> std::io::Result<()>| {
            let path = ws.join(rel);
            mvsflow_core::output::write_atomic(&path, |w| write(w))
                .map_err(|e| mvsflow_core::NodeError::io(&path, e))
        };
    write_workspace(&exported, 16, &sink).map_err(|e| e.to_string())?;
    let fused = ws.join("fused.ply");
    let once = || -> Result<(f64, Option<u64>, Option<f64>), String> {
        let t = Instant::now();
        let out = Command::new("/usr/bin/time")
            .args([
                "-f",
                "MAXRSS_KIB %M CPU %U %S",
                "colmap",
                "stereo_fusion",
                "--workspace_path",
            ])
            .arg(&ws)
            .args([
                "--workspace_format",
                "COLMAP",
                "--input_type",
                "geometric",
                "--output_type",
                "PLY",
                "--StereoFusion.num_threads",
                &threads.to_string(),
                "--output_path",
            ])
            .arg(&fused)
            .output()
            .map_err(|e| format!("cannot run /usr/bin/time colmap: {e}"))?;
        let seconds = t.elapsed().as_secs_f64();
        let err = String::from_utf8_lossy(&out.stderr);
        if !out.status.success() {
            return Err(format!(
                "colmap stereo_fusion failed (is colmap installed?): {}",
                err.lines().last().unwrap_or("")
            ));
        }
        let line = err.lines().find_map(|l| l.strip_prefix("MAXRSS_KIB "));
        let fields: Vec<&str> = line.unwrap_or("").split_whitespace().collect();
        let kib = fields.first().and_then(|k| k.parse::<u64>().ok());
        let num = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok());
        Ok((seconds, kib, num(2).zip(num(3)).map(|(u, s)| u + s)))
    };
    // One warm-up (page cache), then the median of `repeats` runs.
    let result = once().and_then(|_| {
        (0..repeats.max(1))
            .map(|_| once())
            .collect::<Result<Vec<_>, _>>()
    });
    let runs = match result {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&ws);
            return Err(e);
        }
    };
    let times: Vec<f64> = runs.iter().map(|r| r.0).collect();
    let seconds = median(times.clone());
    let kib = runs.iter().filter_map(|r| r.1).max();
    let cpu: Vec<f64> = runs.iter().filter_map(|r| r.2).collect();
    if !cpu.is_empty() {
        json["cpu_seconds"] = median(cpu).into();
    }
    json["runs"] = times.into();
    let points = mvsflow_nodes::formats::ply::read_ply(&fused)
        .map(|p| p.len())
        .map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(&ws);
    json["seconds"] = seconds.into();
    json["seconds_per_view"] = (seconds / c.views.len() as f64).into();
    json["seconds_include"] = "process start, reading the workspace, writing the PLY".into();
    json["points"] = points.into();
    json["peak_rss_bytes"] = kib.map(|k| k * 1024).into();
    Ok(())
}

pub fn run_all(args: &Args) -> ExitCode {
    let Ok(exe) = std::env::current_exe() else {
        eprintln!("error: cannot find this executable to run the configurations");
        return ExitCode::FAILURE;
    };
    let have_colmap = Command::new("colmap")
        .arg("help")
        .output()
        .is_ok_and(|o| o.status.success());
    let mut failed = false;
    for case in &args.stitch_cases {
        for which in &args.stitch_impls {
            let spec = format!("{which}:{case}");
            if which == "colmap" && !have_colmap {
                eprintln!("skipped {spec}: `colmap` is not on PATH");
                continue;
            }
            eprintln!("running stitch {spec} ...");
            let (repeats, threads) = (args.repeats.to_string(), args.threads.to_string());
            let child = [
                "--single-stitch",
                &spec,
                "--repeats",
                &repeats,
                "--threads",
                &threads,
            ];
            if let Err(reason) = super::run_child(&exe, &child, args.threads) {
                eprintln!("failed {spec}: {reason}");
                failed = true;
            }
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
