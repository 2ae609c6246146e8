//! `mvsflow-parity <vectors-dir>`: runs the CER-MVS network on every
//! test-mode vector file of a directory laid out like `shared/parity/public`
//! (`weights.safetensors` or `weights.pth`, `test_scale*.safetensors`) and
//! prints one JSON line per recorded tensor: name, max_abs_err, max_rel_err
//! (relative to the reference's largest magnitude, as the parity README
//! defines it), tol and ok. When the directory has `fusion.safetensors`
//! (with `meta.json`), the fusion nodes are checked on it too: multires, the
//! kept fraction and decision of every bisection step, the final exponent,
//! the keep mask, the fused depth, points and colours, one line each. Exits
//! 1 when any line is outside tolerance.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use burn::tensor::{Device, Tensor, TensorData};
use mvsflow_nodes::fusion::parity::check_fusion;
use mvsflow_nodes::net::encoder::normalize_images;
use mvsflow_nodes::net::forward::{ForwardOutput, NetConfig, forward};
use mvsflow_nodes::net::parity::{Recorded, Vectors, compare};
use mvsflow_nodes::net::weights::load_cer_mvs;

fn tensor<const D: usize>(r: &Recorded, device: &Device) -> Result<Tensor<D>, String> {
    let shape: [usize; D] = r
        .shape
        .clone()
        .try_into()
        .map_err(|s| format!("expected rank {D}, found shape {s:?}"))?;
    Ok(Tensor::from_data(
        TensorData::new(r.data.clone(), shape),
        device,
    ))
}

fn values<const D: usize>(t: &Tensor<D>) -> Result<Vec<f32>, String> {
    t.clone()
        .try_into_data()
        .map_err(|e| format!("{e:?}"))?
        .try_into_vec::<f32>()
        .map_err(|e| format!("{e:?}"))
}

struct Report {
    failed: bool,
}

impl Report {
    fn line(&mut self, file: &str, name: &str, got: &[f32], expected: Option<&Recorded>, tol: f64) {
        let Some(expected) = expected else { return };
        let (abs, rel, _) = if got.len() == expected.data.len() {
            compare(got, &expected.data)
        } else {
            (f32::INFINITY, f32::INFINITY, 0)
        };
        let ok = (rel as f64) <= tol;
        self.failed |= !ok;
        let json = serde_json::json!({
            "file": file, "name": name, "max_abs_err": abs, "max_rel_err": rel, "tol": tol, "ok": ok,
        });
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
    let images = normalize_images(tensor::<5>(need("input.images_u8")?, device)?);
    let poses = tensor::<4>(need("internal.poses_scaled")?, device)?;
    let ks = tensor::<4>(need("internal.intrinsics_quarter")?, device)?;
    let out: ForwardOutput =
        forward(&model, &NetConfig::default(), images, poses, ks).map_err(|e| e.to_string())?;
    let get = |n: &str| vec.tensors.get(n);
    report.line(
        &file,
        "fnet.out",
        &values(&out.features)?,
        get("fnet.out"),
        1e-5,
    );
    report.line(
        &file,
        "cnet.out",
        &values(&out.context)?,
        get("cnet.out"),
        1e-5,
    );
    for (stage, volume) in out.volumes.iter().enumerate() {
        let name = format!("stage{stage}.corr_pyramid0");
        report.line(
            &file,
            &name,
            &values(&volume.clone().permute([0, 1, 3, 4, 2]))?,
            get(&name),
            1e-4,
        );
    }
    for (stage, origin) in out.origins.iter().enumerate() {
        let name = format!("stage{stage}.disps_origin");
        report.line(&file, &name, &values(origin)?, get(&name), 1e-5);
    }
    if let Some(state) = &out.first_state {
        report.line(&file, "iter0.net", &values(state)?, get("iter0.net"), 1e-5);
    }
    let mut deltas = Vec::new();
    for d in &out.deltas {
        deltas.extend(values(d)?);
    }
    report.line(&file, "iter.delta", &deltas, get("iter.delta"), 1e-5);
    let mut disps = Vec::new();
    for d in &out.predictions {
        disps.extend(values(d)?);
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
    let output: Vec<f32> = values(last)?
        .iter()
        .map(|&d| (d as f64 * scale) as f32)
        .collect();
    report.line(&file, "output.disp", &output, get("output.disp"), 1e-5);
    Ok(())
}

fn main() -> ExitCode {
    let dir = std::env::args_os()
        .nth(1)
        .map(PathBuf::from)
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
    let mut report = Report { failed: false };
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
        let device = Device::flex();
        for f in &files {
            if let Err(e) = run_file(f, &weights, &device, &mut report) {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    if fusion {
        match check_fusion(&dir) {
            Ok(lines) => {
                for l in lines {
                    report.failed |= !l.ok;
                    let json = serde_json::json!({
                        "file": "fusion", "name": l.name, "max_abs_err": l.max_abs_err,
                        "max_rel_err": l.max_rel_err, "tol": l.tol, "ok": l.ok,
                    });
                    println!("{json}");
                    if !l.ok {
                        eprintln!("{}: {}", l.name, l.detail);
                    }
                }
            }
            Err(e) => {
                eprintln!("error: fusion: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    if report.failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
