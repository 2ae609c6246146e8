//! `mvsflow-bench`: seconds per reference view and peak memory of the
//! CER-MVS network (test mode, two stages of 8 iterations, the published
//! configuration) on a synthetic scene, one JSON line per configuration,
//! with the convolutions' achieved GFLOP/s as a fraction of this machine's
//! FMA peak, measured by a microkernel in the same process (`peak.rs`).
//!
//! Every configuration runs in a fresh child process so its peak resident
//! memory (`VmHWM`) is its own. Every line names the CPU it ran on
//! (numbers from different machines are not comparable). Also times the
//! correlation volume alone, fused kernel against the composed reference,
//! at the same sizes.
//!
//! ```text
//! cargo run --release --bin mvsflow-bench -- [--sizes 96x128,384x512]
//!     [--neighbours 4] [--devices cpu,gpu] [--repeats 3] [--threads 2]
//! ```
//!
//! With `--convs`, every convolution shape of the network at the first size
//! instead, on each CPU path, beside PyTorch's conv2d on the same shapes in
//! the same run (when python3 has `torch`):
//!
//! ```text
//! cargo run --bin mvsflow-bench -- --convs --sizes 384x512 [--threads 2]
//!     [--only 3x3/2,1x1]
//! ```
//!
//! With `--stitch`, the point-cloud stitch (`fusion.dcc_stitch`) instead:
//! on the public fusion vectors (`$MVSFLOW_PARITY_DIR`, default
//! `../shared/parity/public`) and on a synthetic scene (20 views at
//! 600x800, exact depth with 0.2 % noise, 10 sources), ours (two geometry
//! passes), the plain ten-pass transcription, ours with the reprojections
//! on wgpu (`gpu`, f32 kernel), and COLMAP's
//! `stereo_fusion` (when `colmap` is on PATH) on the same depth maps
//! exported as a dense workspace (`io.colmap_workspace`), each in its own
//! process for its peak memory:
//!
//! ```text
//! cargo run --bin mvsflow-bench -- --stitch [--stitch-cases public,synthetic]
//!     [--threads 2] [--repeats 3]
//! ```
//!
//! With `--scene`, a whole scene instead (`graphs/bench-scene.toml`: 16
//! views at 640x480, 10 neighbours, rescale 1 and 2, fusion and stitch) in
//! a child `mvsflow`: wall, user and system seconds, CPU-seconds per view,
//! peak resident memory, page faults:
//!
//! ```text
//! cargo build --release --bin mvsflow && \
//!   cargo run --release --bin mvsflow-bench -- --scene [--scene-views 16]
//! ```

use std::process::{Command, ExitCode};
use std::time::Instant;

/// How the benchmarks count a convolution's arithmetic (GFLOP/s and the
/// fraction of peak): the direct sum's, so kernels compare on one scale;
/// a Winograd kernel does fewer and can exceed the FMA peak on this scale.
const FLOP_COUNT: &str = "direct convolution: 2 c_in c_out kh kw per output pixel (Winograd F(4x4,3x3), which runs the 3x3s with >= 32 channels, does 1/4 of them; F(2x2,3x3) under MVSFLOW_WINOGRAD=2 4/9)";

use burn::tensor::{Device, Tensor};
use clap::Parser;
use mvsflow_core::process::peak_rss_bytes;
use mvsflow_nodes::net::correlation::{
    Hypotheses, correlation_volume, correlation_volume_composed, pair_projections,
};
use mvsflow_nodes::net::encoder::Norm;
use mvsflow_nodes::net::forward::{NetConfig, forward};
use mvsflow_nodes::net::inputs::prepare;
use mvsflow_nodes::net::model::CerMvs;
use mvsflow_nodes::net::profile;
use mvsflow_nodes::scene::ViewSet;
use mvsflow_nodes::synthetic::{SceneParams, SyntheticScene};

mod conv_bench;
mod peak;
mod scene_bench;
mod soak_bench;
mod stitch_bench;
mod world_bench;

#[derive(Parser, Debug)]
#[command(about = "Benchmark the CER-MVS network: seconds per view and peak memory (JSON lines)")]
struct Args {
    /// Input sizes HxW (the feature maps are a quarter of each side).
    #[arg(long, value_delimiter = ',', default_value = "96x128,384x512")]
    sizes: Vec<String>,
    /// Neighbour views per reference view.
    #[arg(long, default_value_t = 4)]
    neighbours: usize,
    /// Devices: `cpu` (burn flex) and/or `gpu` (burn wgpu; skipped with a
    /// message when no adapter exists).
    #[arg(long, value_delimiter = ',', default_value = "cpu,gpu")]
    devices: Vec<String>,
    /// Timed runs per configuration (after one warm-up); the median is reported.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// CPU threads (RAYON_NUM_THREADS of the child process).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Benchmark the point-cloud stitch instead of the network.
    #[arg(long)]
    stitch: bool,
    /// Stitch cases: `public` (the fusion parity vectors) and/or
    /// `synthetic` (20 views at 600x800).
    #[arg(long, value_delimiter = ',', default_value = "public,synthetic")]
    stitch_cases: Vec<String>,
    /// Stitch implementations: `ours`, `plain` (ten-pass reference
    /// transcription; slow on the synthetic case), `gpu` (ours with the
    /// reprojections on wgpu; needs an adapter), `colmap` (COLMAP
    /// stereo_fusion, skipped without colmap).
    #[arg(long, value_delimiter = ',', default_value = "ours,colmap")]
    stitch_impls: Vec<String>,
    /// Convolution paths to run the network with, each in its own process
    /// (`MVSFLOW_CONV`): `auto` (the default: direct kernel, else GEMM),
    /// `gemm` (im2col + GEMM, the path before the direct kernel), `burn`.
    #[arg(long, value_delimiter = ',', default_value = "auto")]
    conv_paths: Vec<String>,
    /// Time every convolution shape of the network at the first of
    /// `--sizes` on each CPU path, and PyTorch's conv2d on the same shapes
    /// when python3 has torch, instead of the whole network.
    #[arg(long)]
    convs: bool,
    /// With `--convs`: only the shapes whose name contains one of these
    /// (e.g. `3x3/2,1x1`), and only the `auto` path beside PyTorch (quick
    /// comparisons of one kernel while working on it).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Time the photoreal training world (`io.world_stream`) instead:
    /// seconds per sample per scene kind at the training crop.
    #[arg(long)]
    world: bool,
    /// Scene kinds for `--world`.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "table,facade,room,terrain"
    )]
    world_kinds: Vec<String>,
    /// Samples per kind for `--world`.
    #[arg(long, default_value_t = 6)]
    world_samples: usize,
    /// Rendered size HxW for `--world`, before the random scale and crop.
    #[arg(long, default_value = "480x640")]
    world_render: String,
    /// Crop HxW for `--world` (the training graph's).
    #[arg(long, default_value = "192x256")]
    world_crop: String,
    /// Neighbours per sample for `--world`.
    #[arg(long, default_value_t = 2)]
    world_neighbours: usize,
    /// Rays per pixel along each axis for `--world`.
    #[arg(long, default_value_t = 2)]
    world_supersample: u32,
    /// Write a contact sheet of the `--world` samples (PNG): reference,
    /// neighbours and coloured depth, one row per sample.
    #[arg(long)]
    world_sheet: Option<std::path::PathBuf>,
    /// Resident memory over a long sharded run of the demo graph instead
    /// (`soak_bench.rs`): RSS per quarter of the run and its growth.
    #[arg(long)]
    soak: bool,
    /// Views of the `--soak` scene (the synthetic scene has at most 256).
    #[arg(long, default_value_t = 256)]
    soak_views: usize,
    /// Image size HxW for `--soak`.
    #[arg(long, default_value = "96x128")]
    soak_size: String,
    /// Neighbours per view for `--soak`.
    #[arg(long, default_value_t = 2)]
    soak_neighbours: usize,
    /// GRU iterations per stage for `--soak`.
    #[arg(long, default_value_t = 4)]
    soak_iterations: usize,
    /// `--memory-budget` of the `--soak` run (e.g. `1G`); none by default.
    #[arg(long)]
    soak_budget: Option<String>,
    /// `--feature-store` of the `--soak` run (e.g. `4M`); none by default.
    #[arg(long)]
    soak_store: Option<String>,
    /// Time a whole scene (`scene_bench.rs`): graphs/bench-scene.toml in a
    /// child `mvsflow`, wall/user/system seconds, CPU-seconds per view,
    /// peak RSS and page faults.
    #[arg(long)]
    scene: bool,
    /// Views of the `--scene` scene.
    #[arg(long, default_value_t = 16)]
    scene_views: usize,
    /// Image size HxW for `--scene` (rescale 2 runs the network at twice it).
    #[arg(long, default_value = "480x640")]
    scene_size: String,
    /// Neighbours per view for `--scene`.
    #[arg(long, default_value_t = 10)]
    scene_neighbours: usize,
    /// GRU iterations per stage for `--scene`.
    #[arg(long, default_value_t = 8)]
    scene_iterations: usize,
    /// `--memory-budget` of the `--scene` run (e.g. `2G`); none by default.
    #[arg(long)]
    scene_budget: Option<String>,
    /// Internal: run one configuration in this process.
    #[arg(long, hide = true)]
    single: Option<String>,
    /// Internal: run one stitch configuration (`impl:case`) in this process.
    #[arg(long, hide = true)]
    single_stitch: Option<String>,
}

/// The CPU's model name (Linux `/proc/cpuinfo`), for every result line:
/// numbers from different machines are not comparable.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// The SIMD extensions the kernels dispatch on, as this CPU has them.
pub fn simd() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return "avx512f";
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return "avx2+fma";
        }
    }
    "baseline"
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once('x')
        .ok_or_else(|| format!("size `{s}`: expected HxW, e.g. 96x128"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<usize>()
            .ok()
            .filter(|&n| n >= 32 && n % 8 == 0)
            .ok_or_else(|| format!("size `{s}`: sides must be multiples of 8, at least 32"))
    };
    Ok((parse(h)?, parse(w)?))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn device_for(name: &str) -> Result<Device, String> {
    match name {
        "cpu" => Ok(Device::flex()),
        "gpu" => mvsflow_nodes::tensor::device::gpu_burn_device().map_err(|e| e.to_string()),
        other => Err(format!("unknown device `{other}`: expected cpu or gpu")),
    }
}

/// Forces queued device work to finish (wgpu is asynchronous).
fn sync<const D: usize>(t: &Tensor<D>) -> Result<(), String> {
    t.clone()
        .try_into_data()
        .map(|_| ())
        .map_err(|e| format!("{e:?}"))
}

fn run_single(spec: &str, repeats: usize) -> Result<serde_json::Value, String> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [size, neighbours, device_name] = parts[..] else {
        return Err(format!("bad --single `{spec}`"));
    };
    let (height, width) = parse_size(size)?;
    let neighbours: usize = neighbours.parse().map_err(|_| "bad neighbour count")?;
    let device = device_for(device_name)?;

    let scene = SyntheticScene::new(SceneParams {
        width: width as u32,
        height: height as u32,
        views: neighbours + 1,
        neighbours,
        ..SceneParams::default()
    });
    let render = |i: usize| {
        scene
            .render(i)
            .map(std::sync::Arc::new)
            .ok_or_else(|| format!("synthetic view {i} did not render"))
    };
    let views = ViewSet {
        reference: render(0)?,
        neighbours: scene.neighbours[0]
            .iter()
            .map(|&j| render(j))
            .collect::<Result<_, _>>()?,
        scale: 1.0,
    };
    let input = prepare(&views, 1.0, &device).map_err(|e| e.to_string())?;
    let (poses, ks) = input.cameras.camera_tensors(&device);
    let images = input.images.clone().unsqueeze_dim::<5>(0);
    let model = CerMvs::new(&device, 1);
    let config = NetConfig::default();

    let run = || -> Result<f64, String> {
        let t = Instant::now();
        let out = forward(&model, &config, images.clone(), poses.clone(), ks.clone())
            .map_err(|e| e.to_string())?;
        let last = out.predictions.last().ok_or("no prediction")?;
        sync(last)?;
        Ok(t.elapsed().as_secs_f64())
    };
    run()?; // warm-up: kernel compilation on wgpu, allocator pools
    // The op-class split of the timed runs (meaningful on the CPU, where
    // every op has finished when it returns).
    profile::take();
    profile::enable(true);
    let times = (0..repeats.max(1))
        .map(|_| run())
        .collect::<Result<Vec<_>, _>>();
    profile::enable(false);
    let times = times?;
    let split = profile::take();

    // The correlation volume alone (both stages' level 0 over all
    // neighbours), fused and composed.
    let fmaps = model.fnet.forward(
        images.clone().reshape([neighbours + 1, 3, height, width]),
        Norm::Instance,
    );
    let [v, c, h, w] = fmaps.dims();
    let features = fmaps.reshape([1, v, c, h, w]);
    let projections = pair_projections(poses.clone(), ks.clone()).map_err(|e| e.to_string())?;
    let stage_hypotheses = [
        Hypotheses::first_stage(&device, 1, h, w, 64, config.stages[0].increment),
        Hypotheses::around(
            Tensor::full([1, 1, h, w], 0.0012, &device),
            config.stages[1].hypothesis_count,
            config.stages[1].increment,
        ),
    ];
    let time_volumes = |fused: bool| -> Result<f64, String> {
        let t = Instant::now();
        for hyp in &stage_hypotheses {
            for (j, p) in projections.iter().enumerate() {
                let fref = features.clone().narrow(1, 0, 1).reshape([1, c, h, w]);
                let fnbr = features.clone().narrow(1, j + 1, 1).reshape([1, c, h, w]);
                let vol = if fused {
                    correlation_volume(fref, fnbr, p, hyp)
                } else {
                    correlation_volume_composed(fref, fnbr, p, hyp, None)
                }
                .map_err(|e| e.to_string())?;
                sync(&vol)?;
            }
        }
        Ok(t.elapsed().as_secs_f64())
    };
    sync(&features)?;
    let corr_auto = median(
        (0..repeats.max(1))
            .map(|_| time_volumes(true))
            .collect::<Result<_, _>>()?,
    );
    let corr_composed = median(
        (0..repeats.max(1))
            .map(|_| time_volumes(false))
            .collect::<Result<_, _>>()?,
    );
    // The dominant layer, a GRU gate (3x3, 384 -> 128 at feature
    // resolution): our im2col + GEMM path against burn's convolution.
    let gate = burn::nn::conv::Conv2dConfig::new([384, 128], [3, 3])
        .with_padding(burn::nn::PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(&device);
    let hx = Tensor::<4>::random(
        [1, 384, h, w],
        burn::tensor::Distribution::Uniform(-1.0, 1.0),
        &device,
    );
    let time_conv = |fast: bool| -> Result<f64, String> {
        let t = Instant::now();
        let y = if fast {
            mvsflow_nodes::net::conv::conv2d(&gate, hx.clone())
        } else {
            gate.forward(hx.clone())
        };
        sync(&y)?;
        Ok(t.elapsed().as_secs_f64())
    };
    time_conv(true)?;
    time_conv(false)?;
    let conv_fast = median(
        (0..repeats.max(1))
            .map(|_| time_conv(true))
            .collect::<Result<_, _>>()?,
    );
    let conv_burn = median(
        (0..repeats.max(1))
            .map(|_| time_conv(false))
            .collect::<Result<_, _>>()?,
    );

    let seconds = median(times.clone());
    let threads = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|t| t.parse::<usize>().ok());
    let (peak, vector) = peak::fma_peak_gflops(threads.unwrap_or(1));
    // Both stages of 8 iterations; the convolutions are nearly all of the
    // arithmetic (correlation and the rest are memory-bound).
    let conv_gflop = conv_bench::network_conv_flop(neighbours + 1, height, width, 16) / 1e9;
    let (encoder_gflop, update_gflop) =
        conv_bench::network_conv_flop_split(neighbours + 1, height, width, 16);
    let runs = times.len() as f64;
    let total: f64 = times.iter().sum::<f64>() / runs;
    let class = |seconds: f64, gflop: Option<f64>| {
        let seconds = seconds / runs;
        let mut j = serde_json::json!({"seconds": seconds, "share": seconds / total});
        if let Some(g) = gflop {
            j["conv_gflop"] = (g / 1e9).into();
            j["gflops"] = (g / 1e9 / seconds).into();
            j["fraction_of_peak"] = (g / 1e9 / seconds / peak).into();
        }
        j
    };
    let accounted = split.encoders + split.correlation + split.update_convs + split.update_other;
    let breakdown = serde_json::json!({
        "encoders": class(split.encoders, Some(encoder_gflop)),
        "correlation": class(split.correlation, None),
        "update_convs": class(split.update_convs, Some(update_gflop)),
        "update_other": class(split.update_other, None),
        "rest": class((total * runs - accounted).max(0.0), None),
    });
    let json = serde_json::json!({
        "bench": "cer-mvs forward, 2 stages x 8 iterations",
        "height": height,
        "width": width,
        "neighbours": neighbours,
        "device": device_name,
        "threads": threads,
        "seconds_per_view": seconds,
        "conv_gflop_per_view": conv_gflop,
        "achieved_conv_gflops": conv_gflop / seconds,
        "fma_peak_gflops": peak,
        "fma_peak_vector": vector,
        "fraction_of_peak": conv_gflop / seconds / peak,
        "flop_count": FLOP_COUNT,
        "runs": times,
        "breakdown": breakdown,
        "correlation_seconds": corr_auto,
        "correlation_composed_seconds": corr_composed,
        "gru_gate_conv_seconds": conv_fast,
        "gru_gate_conv_burn_seconds": conv_burn,
        "fused_kernel": mvsflow_nodes::net::sampled_dot::fused_available(&device, burn::tensor::DType::F32),
        "peak_rss_bytes": peak_rss_bytes(),
        "cpu": cpu_model(),
        "simd": simd(),
        "conv_path": std::env::var("MVSFLOW_CONV").unwrap_or_else(|_| "auto".into()),
    });
    Ok(json)
}

/// The JSON line of a configuration run in this process, or its error.
fn report(result: Result<serde_json::Value, String>) -> ExitCode {
    match result {
        Ok(json) => {
            println!("{json}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Run one configuration in a child process of this executable (so that its
/// peak memory is its own) and pass its JSON line on; `Err` holds why it
/// failed (the last line of its stderr).
fn run_child(exe: &std::path::Path, args: &[&str], threads: usize) -> Result<(), String> {
    run_child_with(exe, args, threads, &[])
}

/// [`run_child`] with extra environment variables.
fn run_child_with(
    exe: &std::path::Path,
    args: &[&str],
    threads: usize,
    env: &[(&str, &str)],
) -> Result<(), String> {
    let out = Command::new(exe)
        .args(args)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .envs(env.iter().copied())
        .output()
        .map_err(|e| e.to_string())?;
    if out.status.success() {
        print!("{}", String::from_utf8_lossy(&out.stdout));
        Ok(())
    } else {
        let err = String::from_utf8_lossy(&out.stderr);
        Err(err.lines().last().unwrap_or("no output").to_string())
    }
}

/// `result`'s exit code, its error on stderr.
fn exit(result: Result<(), String>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// This process's compute pool with `threads` workers.
fn compute_threads(threads: usize) -> Result<(), String> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .map_err(|e| format!("thread pool: {e}"))
}

fn world(args: &Args) -> Result<(), String> {
    let (rh, rw) = parse_size(&args.world_render)?;
    let (ch, cw) = parse_size(&args.world_crop)?;
    compute_threads(args.threads)?;
    world_bench::run(&world_bench::WorldBench {
        kinds: &args.world_kinds,
        samples: args.world_samples.max(1),
        size: (rw as u32, rh as u32),
        crop: (cw as u32, ch as u32),
        neighbours: args.world_neighbours,
        supersample: args.world_supersample,
        threads: args.threads,
        sheet: args.world_sheet.as_deref(),
    })
}

fn main() -> ExitCode {
    mvsflow_core::process::keep_freed_memory();
    let args = Args::parse();
    if let Some(spec) = &args.single_stitch {
        return report(stitch_bench::run_single(spec, args.repeats, args.threads));
    }
    if args.stitch {
        return stitch_bench::run_all(&args);
    }
    if let Some(spec) = &args.single {
        return report(run_single(spec, args.repeats));
    }
    if args.scene {
        return report(scene_bench::run(&soak_bench::ChildRun {
            views: args.scene_views,
            size: &args.scene_size,
            neighbours: args.scene_neighbours,
            iterations: args.scene_iterations,
            threads: args.threads,
            budget: args.scene_budget.as_deref(),
            store: None,
        }));
    }
    if args.soak {
        return report(soak_bench::run(&soak_bench::ChildRun {
            views: args.soak_views,
            size: &args.soak_size,
            neighbours: args.soak_neighbours,
            iterations: args.soak_iterations,
            threads: args.threads,
            budget: args.soak_budget.as_deref(),
            store: args.soak_store.as_deref(),
        }));
    }
    if args.world {
        return exit(world(&args));
    }
    if args.convs {
        return exit(parse_size(&args.sizes[0]).and_then(|size| {
            compute_threads(args.threads)?;
            conv_bench::run(
                size,
                args.neighbours + 1,
                args.repeats,
                args.threads,
                &args.only,
            )
        }));
    }
    for s in &args.sizes {
        if let Err(e) = parse_size(s) {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    }
    let Ok(exe) = std::env::current_exe() else {
        eprintln!("error: cannot find this executable to run the configurations");
        return ExitCode::FAILURE;
    };
    let mut failed = false;
    for device in &args.devices {
        for size in &args.sizes {
            // The convolution paths take turns per size (CPU only), so the
            // comparison is of one run on one machine.
            let paths: &[String] = if device == "cpu" {
                &args.conv_paths
            } else {
                &args.conv_paths[..1]
            };
            for conv in paths {
                let spec = format!("{size}:{}:{device}", args.neighbours);
                eprintln!("running {spec} (convolutions: {conv}) ...");
                let repeats = args.repeats.to_string();
                match run_child_with(
                    &exe,
                    &["--single", &spec, "--repeats", &repeats],
                    args.threads,
                    &[("MVSFLOW_CONV", conv)],
                ) {
                    Ok(()) => {}
                    Err(reason) if device == "gpu" && reason.contains("GPU") => {
                        eprintln!("skipped {spec}: {reason}");
                    }
                    Err(reason) => {
                        eprintln!("failed {spec}: {reason}");
                        failed = true;
                    }
                }
            }
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
