//! `mvsflow-parity <vectors-dir>`: runs the CER-MVS network on every
//! test-mode vector file of a directory laid out like `shared/parity/public`
//! (`weights.safetensors` or `weights.pth`, `test_scale*.safetensors`) and
//! prints one JSON line per recorded tensor: name, max_abs_err, max_rel_err
//! (relative to the reference's largest magnitude, as the parity README
//! defines it), tol, ok, and the device. The network runs on the CPU (burn
//! flex) and on the GPU (burn wgpu) when an adapter exists; `--device
//! cpu|gpu|all` chooses (default all; `gpu` without an adapter is an error,
//! `all` notes the skip on stderr). When the directory has
//! `fusion.safetensors` (with `meta.json`), the fusion nodes are checked on
//! it too, on the same devices (the stitch's reprojections on the GPU run
//! in its f32 kernel): multires, the kept fraction and decision of every
//! bisection step, the final exponent, the keep mask, the fused depth,
//! points and colours, one line each. Exits 1 when any line is outside
//! tolerance.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use burn::tensor::Device;
use mvsflow_nodes::fusion::dcc_stitch::Geometry;
use mvsflow_nodes::fusion::parity::check_fusion;
use mvsflow_nodes::net::encoder::normalize_images;
use mvsflow_nodes::net::forward::{ForwardOutput, NetConfig, forward};
use mvsflow_nodes::net::weights::load_cer_mvs;
use mvsflow_nodes::tensor::parity::{Recorded, Vectors, compare, host_f32};

struct Report {
    failed: bool,
    /// `cpu` or `gpu`, written on every line.
    device: &'static str,
}

impl Report {
    fn line(&mut self, file: &str, name: &str, got: &[f32], expected: Option<&Recorded>, tol: f64) {
        self.line_with_note(file, name, got, expected, tol, None)
    }

    /// `note` says how the tensor was compared when not element for element.
    fn line_with_note(
        &mut self,
        file: &str,
        name: &str,
        got: &[f32],
        expected: Option<&Recorded>,
        tol: f64,
        note: Option<&str>,
    ) {
        let Some(expected) = expected else { return };
        let (abs, rel, _) = if got.len() == expected.data.len() {
            compare(got, &expected.data)
        } else {
            (f32::INFINITY, f32::INFINITY, 0)
        };
        let ok = (rel as f64) <= tol;
        self.failed |= !ok;
        let mut json = serde_json::json!({
            "file": file, "name": name, "max_abs_err": abs, "max_rel_err": rel, "tol": tol, "ok": ok,
        });
        if let Some(note) = note {
            json["compared"] = note.into();
        }
        json["device"] = self.device.into();
        println!("{json}");
    }
}

fn run_file(
    path: &Path,
    weights: &Path,
    device: &Device,
    report: &mut Report,
) -> Result<(), String> {
    let file = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let vec = Vectors::read(path)?;
    let need = |name: &str| {
        vec.tensors
            .get(name)
            .ok_or_else(|| format!("{}: no tensor `{name}`", path.display()))
    };
    let model = load_cer_mvs(weights, device, 1).map_err(|e| e.to_string())?;
    let images = normalize_images(need("input.images_u8")?.try_tensor::<5>(device)?);
    let poses = need("internal.poses_scaled")?.try_tensor::<4>(device)?;
    let ks = need("internal.intrinsics_quarter")?.try_tensor::<4>(device)?;
    let out: ForwardOutput =
        forward(&model, &NetConfig::default(), images, poses, ks).map_err(|e| e.to_string())?;
    let get = |n: &str| vec.tensors.get(n);
    report.line(
        &file,
        "fnet.out",
        &host_f32(out.features.clone())?,
        get("fnet.out"),
        1e-5,
    );
    report.line(
        &file,
        "cnet.out",
        &host_f32(out.context.clone())?,
        get("cnet.out"),
        1e-5,
    );
    for (stage, volume) in out.volumes.iter().enumerate() {
        // Mean aggregation builds the mean over neighbours into the volume
        // (exact, see `Neighbours`): compare it with the reference's mean.
        let name = format!("stage{stage}.corr_pyramid0");
        let reduced = volume.dims()[1] == 1;
        let expected = get(&name).map(|r| {
            if reduced && r.shape.first().is_some_and(|&n| n > 1) {
                r.mean_over_axis(0)
            } else {
                r.clone()
            }
        });
        report.line_with_note(
            &file,
            &name,
            &host_f32(volume.clone().permute([0, 1, 3, 4, 2]))?,
            expected.as_ref(),
            1e-4,
            reduced.then_some("mean over neighbours"),
        );
    }
    for (stage, origin) in out.origins.iter().enumerate() {
        let name = format!("stage{stage}.disps_origin");
        report.line(&file, &name, &host_f32(origin.clone())?, get(&name), 1e-5);
    }
    if let Some(state) = &out.first_state {
        report.line(
            &file,
            "iter0.net",
            &host_f32(state.clone())?,
            get("iter0.net"),
            1e-5,
        );
    }
    let mut deltas = Vec::new();
    for d in &out.deltas {
        deltas.extend(host_f32(d.clone())?);
    }
    report.line(&file, "iter.delta", &deltas, get("iter.delta"), 1e-5);
    let mut disps = Vec::new();
    for d in &out.predictions {
        disps.extend(host_f32(d.clone())?);
    }
    report.line(&file, "iter.disp", &disps, get("iter.disp"), 1e-5);
    let scale = need("input.scale")?
        .data_f64
        .as_ref()
        .and_then(|v| v.first().copied())
        .unwrap_or(1.0);
    let last = out
        .predictions
        .last()
        .ok_or("the network produced no prediction")?;
    let output: Vec<f32> = host_f32(last.clone())?
        .iter()
        .map(|&d| (d as f64 * scale) as f32)
        .collect();
    report.line(&file, "output.disp", &output, get("output.disp"), 1e-5);
    Ok(())
}

/// `[--device cpu|gpu|all] [<vectors-dir>]` in any order.
fn parse_args() -> Result<(String, Option<PathBuf>), String> {
    let mut device = "all".to_string();
    let mut dir = None;
    let mut args = std::env::args_os().skip(1);
    while let Some(a) = args.next() {
        if a == "--device" {
            device = args
                .next()
                .map(|d| d.to_string_lossy().into_owned())
                .ok_or("--device needs a value: cpu, gpu or all")?;
        } else if a == "-h" || a == "--help" {
            return Err("usage: mvsflow-parity [--device cpu|gpu|all] [<vectors-dir>]".into());
        } else {
            dir = Some(PathBuf::from(a));
        }
    }
    if !["cpu", "gpu", "all"].contains(&device.as_str()) {
        return Err(format!("--device `{device}`: expected cpu, gpu or all"));
    }
    Ok((device, dir))
}

/// The devices to run on, by name.
fn devices(choice: &str) -> Result<Vec<(&'static str, Device)>, String> {
    let mut out = Vec::new();
    if choice != "gpu" {
        out.push(("cpu", Device::flex()));
    }
    if choice != "cpu" {
        match mvsflow_nodes::tensor::device::gpu_burn_device() {
            Ok(d) => out.push(("gpu", d)),
            Err(e) if choice == "all" => eprintln!("note: no GPU run: {e}"),
            Err(e) => return Err(e.to_string()),
        }
    }
    Ok(out)
}

fn main() -> ExitCode {
    mvsflow_core::process::keep_freed_memory();
    let (device_choice, dir) = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let dir = dir
        .or_else(|| std::env::var_os("MVSFLOW_PARITY_DIR").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("../shared/parity/public"));
    let mut files: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(entries) => entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.file_name().is_some_and(|n| {
                    n.to_string_lossy().starts_with("test_")
                        && n.to_string_lossy().ends_with(".safetensors")
                })
            })
            .collect(),
        Err(e) => {
            eprintln!("error: {}: {e}", dir.display());
            return ExitCode::FAILURE;
        }
    };
    files.sort();
    let fusion = dir.join("fusion.safetensors").is_file();
    if files.is_empty() && !fusion {
        eprintln!(
            "error: {}: no test_*.safetensors or fusion.safetensors vector files \
             (usage: mvsflow-parity <vectors-dir>)",
            dir.display()
        );
        return ExitCode::FAILURE;
    }
    let devices = match devices(&device_choice) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut failed = false;
    if !files.is_empty() {
        let weights = ["weights.safetensors", "weights.pth"]
            .iter()
            .map(|w| dir.join(w))
            .find(|p| p.is_file());
        let Some(weights) = weights else {
            eprintln!(
                "error: {}: no weights.safetensors or weights.pth (usage: mvsflow-parity <vectors-dir>)",
                dir.display()
            );
            return ExitCode::FAILURE;
        };
        for (name, device) in &devices {
            let mut report = Report {
                failed: false,
                device: name,
            };
            for f in &files {
                if let Err(e) = run_file(f, &weights, device, &mut report) {
                    eprintln!("error ({name}): {e}");
                    return ExitCode::FAILURE;
                }
            }
            failed |= report.failed;
        }
    }
    for (name, device) in devices.iter().filter(|_| fusion) {
        let geometry = if *name == "gpu" {
            Geometry::Kernel(device.clone())
        } else {
            Geometry::Exact
        };
        match check_fusion(&dir, geometry) {
            Ok(lines) => {
                for l in lines {
                    failed |= !l.ok;
                    let json = serde_json::json!({
                        "file": "fusion", "name": l.name, "max_abs_err": l.max_abs_err,
                        "max_rel_err": l.max_rel_err, "tol": l.tol, "ok": l.ok, "device": name,
                    });
                    println!("{json}");
                    if !l.ok {
                        eprintln!("{}: {}", l.name, l.detail);
                    }
                }
            }
            Err(e) => {
                eprintln!("error: fusion ({name}): {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
