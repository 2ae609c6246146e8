//! `--world`: samples per second of the photoreal training world
//! (`io.world_stream`), per scene kind, at the training crop, and
//! optionally a contact sheet of the samples (reference, neighbours, depth)
//! to look at what the model learns from.

use std::time::Instant;

use image::{GenericImage, RgbImage};
use mvsflow_core::{NodeFactory, ParamValue, Params};
use mvsflow_nodes::formats::colormap::colorize_depth;
use mvsflow_nodes::io::world_stream::{Factory, sample_for};

use crate::{cpu_model, simd};

pub struct WorldBench<'a> {
    pub kinds: &'a [String],
    pub samples: usize,
    pub size: (u32, u32),
    pub crop: (u32, u32),
    pub neighbours: usize,
    pub supersample: u32,
    pub threads: usize,
    pub sheet: Option<&'a std::path::Path>,
}

fn params(set: &[(&str, ParamValue)]) -> Params {
    let desc = Factory.descriptor();
    let mut p = Params::new();
    for spec in &desc.params {
        if let Some(d) = &spec.default {
            p.insert(spec.name.clone(), d.clone());
        }
    }
    for (name, value) in set {
        p.insert(*name, value.clone());
    }
    p
}

pub fn run(b: &WorldBench) -> Result<(), String> {
    let mut rows: Vec<Vec<RgbImage>> = Vec::new();
    for kind in b.kinds {
        let p = params(&[
            ("kinds", ParamValue::StrList(vec![kind.clone()])),
            ("width", ParamValue::Int(b.size.0 as i64)),
            ("height", ParamValue::Int(b.size.1 as i64)),
            ("crop_width", ParamValue::Int(b.crop.0 as i64)),
            ("crop_height", ParamValue::Int(b.crop.1 as i64)),
            ("neighbours", ParamValue::Int(b.neighbours as i64)),
            ("supersample", ParamValue::Int(b.supersample as i64)),
        ]);
        let (mut seconds, mut skipped) = (0.0, 0);
        for k in 0..b.samples {
            let t = Instant::now();
            let (views, skips) =
                sample_for(&p, k).map_err(|e| format!("{kind} sample {k}: {e}"))?;
            seconds += t.elapsed().as_secs_f64();
            skipped += skips;
            if b.sheet.is_some() {
                let mut row = vec![(*views.reference.image).clone()];
                row.extend(views.neighbours.iter().map(|v| (*v.image).clone()));
                if let Some(d) = &views.reference.gt_depth {
                    row.push(colorize_depth(d));
                }
                rows.push(row);
            }
        }
        let line = serde_json::json!({
            "bench": "world",
            "kind": kind,
            "render": format!("{}x{}", b.size.0, b.size.1),
            "crop": format!("{}x{}", b.crop.0, b.crop.1),
            "views_per_sample": 1 + b.neighbours,
            "supersample": b.supersample,
            "samples": b.samples,
            "seconds_per_sample": seconds / b.samples as f64,
            "samples_per_second": b.samples as f64 / seconds,
            "redraws": skipped,
            "threads": b.threads,
            "cpu": cpu_model(),
            "simd": simd(),
        });
        println!("{line}");
    }
    if let Some(path) = b.sheet {
        write_sheet(&rows, path)?;
        eprintln!("contact sheet: {}", path.display());
    }
    Ok(())
}

/// One row per sample: its images side by side, 4 px apart.
fn write_sheet(rows: &[Vec<RgbImage>], path: &std::path::Path) -> Result<(), String> {
    let gap = 4;
    let width = rows
        .iter()
        .map(|r| r.iter().map(|i| i.width() + gap).sum::<u32>())
        .max()
        .unwrap_or(1);
    let height: u32 = rows
        .iter()
        .map(|r| r.iter().map(|i| i.height()).max().unwrap_or(0) + gap)
        .sum();
    let mut sheet = RgbImage::new(width.max(1), height.max(1));
    let mut y = 0;
    for row in rows {
        let mut x = 0;
        for img in row {
            sheet.copy_from(img, x, y).map_err(|e| e.to_string())?;
            x += img.width() + gap;
        }
        y += row.iter().map(|i| i.height()).max().unwrap_or(0) + gap;
    }
    sheet
        .save(path)
        .map_err(|e| format!("{}: {e}", path.display()))
}
