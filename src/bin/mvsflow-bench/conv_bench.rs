//! `mvsflow-bench --convs`: every convolution shape of the CER-MVS network
//! at one input size, timed on each CPU path (the default, the direct AVX2
//! kernel, im2col + GEMM, burn's own convolution) and, when Python has
//! `torch`, PyTorch's conv2d on the same shapes in the same run, taking
//! turns with them (three calls a turn). One JSON line per shape, with
//! GFLOP/s and the ratio to PyTorch.

use std::io::Write;
use std::process::{Command, Stdio};
use std::time::Instant;

use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2dConfig;
use burn::tensor::{Device, Distribution, Tensor};
use mvsflow_nodes::net::conv::{ConvPath, conv2d_path};

/// One convolution of the network: `batch` images of `c_in` x `height` x
/// `width` in, `c_out` channels out, square `kernel`, `stride`, padding
/// kernel / 2; `uses` is how many times its work is done per forward (or
/// per GRU iteration for the update block's): several residual blocks
/// share a shape, and the context encoder runs the feature encoder's
/// layers on one more image.
#[derive(Clone, Debug, serde::Serialize)]
struct Shape {
    name: &'static str,
    uses: f64,
    batch: usize,
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    height: usize,
    width: usize,
}

impl Shape {
    fn out(&self) -> (usize, usize) {
        let o = |n: usize| (n + 2 * (self.kernel / 2) - self.kernel) / self.stride + 1;
        (o(self.height), o(self.width))
    }

    /// Multiply-adds times two, of one call.
    fn flop(&self) -> f64 {
        let (oh, ow) = self.out();
        2.0 * (self.batch * self.c_out * oh * ow * self.c_in * self.kernel * self.kernel) as f64
    }
}

/// The network's convolutions for `views` images of `height` x `width`
/// (encoders on every view; the update block at 1/4 resolution, once per
/// GRU iteration; the GRU's z and r gates as one stacked convolution).
#[rustfmt::skip]
fn network_shapes(views: usize, height: usize, width: usize) -> Vec<Shape> {
    let (h2, w2, h4, w4) = (height / 2, width / 2, height / 4, width / 4);
    // The feature encoder's layers run again in the context encoder, on
    // the reference image alone.
    let both = (views + 1) as f64 / views as f64;
    let s = |name, uses, batch, c_in, c_out, kernel, stride, height, width| Shape {
        name,
        uses,
        batch,
        c_in,
        c_out,
        kernel,
        stride,
        height,
        width,
    };
    // One row per shape: name, uses, batch, c_in, c_out, kernel, stride, size.
    vec![
        s("encoder.conv1 7x7/2 3->32", both, views, 3, 32, 7, 2, height, width),
        s("encoder.layer1 3x3 32->32", 4.0 * both, views, 32, 32, 3, 1, h2, w2),
        s("encoder.layer2 3x3/2 32->64", both, views, 32, 64, 3, 2, h2, w2),
        s("encoder.layer2 1x1/2 32->64", both, views, 32, 64, 1, 2, h2, w2),
        s("encoder.layer2 3x3 64->64", 3.0 * both, views, 64, 64, 3, 1, h4, w4),
        s("fnet.conv2 1x1 64->64", 1.0, views, 64, 64, 1, 1, h4, w4),
        s("cnet.conv2 1x1 64->128", 1.0, 1, 64, 128, 1, 1, h4, w4),
        s("update.corr 1x1 33->64", 1.0, 1, 33, 64, 1, 1, h4, w4),
        s("update.corr 3x3 64->64", 1.0, 1, 64, 64, 3, 1, h4, w4),
        s("gru.zr 3x3 241->128", 1.0, 1, 241, 128, 3, 1, h4, w4),
        s("gru.q 3x3 241->64", 1.0, 1, 241, 64, 3, 1, h4, w4),
        s("head 3x3 64->256", 1.0, 1, 64, 256, 3, 1, h4, w4),
        s("head 3x3 256->1", 1.0, 1, 256, 1, 3, 1, h4, w4),
    ]
}

/// FLOP of the network's convolutions for one reference view at `height`
/// x `width` with `views` images and `iterations` GRU iterations in all
/// (both stages): the encoders once, the update block once per iteration.
pub fn network_conv_flop(views: usize, height: usize, width: usize, iterations: usize) -> f64 {
    let (encoders, update) = network_conv_flop_split(views, height, width, iterations);
    encoders + update
}

/// [`network_conv_flop`] as (encoders, update block).
pub fn network_conv_flop_split(
    views: usize,
    height: usize,
    width: usize,
    iterations: usize,
) -> (f64, f64) {
    let (mut encoders, mut update) = (0.0, 0.0);
    for s in network_shapes(views, height, width) {
        let per_iteration = ["update.", "gru.", "head"]
            .iter()
            .any(|p| s.name.starts_with(p));
        if per_iteration {
            update += s.flop() * s.uses * iterations as f64;
        } else {
            encoders += s.flop() * s.uses;
        }
    }
    (encoders, update)
}

fn minimum(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Calls per turn of each side in the comparison.
const TURN: usize = 3;

/// PyTorch's conv2d in a child python3 (`torch_conv.py`), timing a turn of
/// calls on a shape per request.
struct Torch {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
    version: serde_json::Value,
}

impl Torch {
    /// The server started with `threads` threads, or why it cannot run.
    fn start(threads: usize) -> Result<Torch, String> {
        let script =
            std::env::temp_dir().join(format!("mvsflow-torch-conv-{}.py", std::process::id()));
        std::fs::write(&script, include_str!("torch_conv.py")).map_err(|e| e.to_string())?;
        let child = Command::new("python3")
            .arg(&script)
            .arg(threads.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn();
        let mut child = child.map_err(|e| format!("cannot run python3: {e}"))?;
        let stdin = child.stdin.take().ok_or("no stdin")?;
        let stdout = std::io::BufReader::new(child.stdout.take().ok_or("no stdout")?);
        let mut torch = Torch {
            child,
            stdin,
            stdout,
            version: serde_json::Value::Null,
        };
        let hello = torch.line();
        // python3 has read the script by now (or failed to import torch).
        let _ = std::fs::remove_file(&script);
        torch.version = hello?["torch"].clone();
        Ok(torch)
    }

    /// The next JSON line of the server, or its last error line.
    fn line(&mut self) -> Result<serde_json::Value, String> {
        use std::io::{BufRead, Read};
        let mut line = String::new();
        self.stdout
            .read_line(&mut line)
            .map_err(|e| e.to_string())?;
        if line.is_empty() {
            let _ = self.child.wait();
            let mut err = String::new();
            if let Some(mut e) = self.child.stderr.take() {
                let _ = e.read_to_string(&mut err);
            }
            return Err(err.lines().last().unwrap_or("torch failed").to_string());
        }
        serde_json::from_str(&line).map_err(|e| e.to_string())
    }

    /// The seconds of `calls` conv2d calls on `shape`, back to back (the
    /// first request of a shape builds it first, untimed).
    fn seconds(&mut self, shape: &Shape, calls: usize) -> Result<Vec<f64>, String> {
        let mut request = serde_json::to_value(shape).map_err(|e| e.to_string())?;
        request["calls"] = calls.into();
        writeln!(self.stdin, "{request}").map_err(|e| e.to_string())?;
        self.stdin.flush().map_err(|e| e.to_string())?;
        let reply = self.line()?;
        let seconds = reply["seconds"].as_array().ok_or("torch: no seconds")?;
        Ok(seconds.iter().filter_map(|s| s.as_f64()).collect())
    }
}

impl Drop for Torch {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Time every shape on every path; print one JSON line each.
pub fn run(
    size: (usize, usize),
    views: usize,
    repeats: usize,
    threads: usize,
    only: &[String],
) -> Result<(), String> {
    let device = Device::flex();
    let (peak, width) = super::peak::fma_peak_gflops(threads);
    println!(
        "{}",
        serde_json::json!({"bench": "fma_peak", "gflops": peak, "vector": width, "threads": threads, "cpu": super::cpu_model()})
    );
    let mut shapes = network_shapes(views, size.0, size.1);
    if !only.is_empty() {
        shapes.retain(|s| only.iter().any(|o| s.name.contains(o.as_str())));
        if shapes.is_empty() {
            return Err(format!(
                "--only {}: no convolution shape has such a name",
                only.join(",")
            ));
        }
    }
    let mut torch = match Torch::start(threads) {
        Ok(t) => Some(t),
        Err(why) => {
            eprintln!("note: no PyTorch comparison: {why}");
            None
        }
    };
    let paths = [
        ("auto", ConvPath::Auto),
        ("direct", ConvPath::Direct),
        ("gemm", ConvPath::Gemm),
        ("burn", ConvPath::Burn),
    ];
    for shape in &shapes {
        let p = shape.kernel / 2;
        let conv = Conv2dConfig::new([shape.c_in, shape.c_out], [shape.kernel, shape.kernel])
            .with_stride([shape.stride, shape.stride])
            .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
            .init(&device);
        let x = Tensor::<4>::random(
            [shape.batch, shape.c_in, shape.height, shape.width],
            Distribution::Uniform(-1.0, 1.0),
            &device,
        );
        let mut json = serde_json::json!({
            "bench": "conv2d",
            "shape": shape,
            "input": format!("{}x{}", size.0, size.1),
            "threads": threads,
            "gflop": shape.flop() / 1e9,
            "auto_kernel": mvsflow_nodes::net::conv::auto_kernel(&conv, &x),
            "flop_count": super::FLOP_COUNT,
            "cpu": super::cpu_model(),
        });
        // The minimum is reported (the median beside it).
        let paths: Vec<_> = paths
            .iter()
            .filter(|(_, p)| *p != ConvPath::Direct || mvsflow_nodes::net::conv::direct_available())
            .filter(|(_, p)| only.is_empty() || *p == ConvPath::Auto)
            .collect();
        let once = |path: ConvPath| {
            let t = Instant::now();
            let y = conv2d_path(&conv, x.clone(), path);
            let _ = y.into_data();
            t.elapsed().as_secs_f64()
        };
        for (_, path) in &paths {
            once(*path);
        }
        let mut theirs = Vec::new();
        let mut times = vec![Vec::new(); paths.len()];
        // Turns of TURN calls each: PyTorch's, then each path's. Within a
        // turn the calls after the first find the shape's data in the
        // caches, as back-to-back repeats do; the turns put both sides in
        // the same spells of the machine.
        for turn in 0..repeats.max(1).div_ceil(TURN) {
            if let Some(t) = &mut torch {
                // The first turn's first call builds and warms up.
                match t.seconds(shape, TURN + usize::from(turn == 0)) {
                    Ok(s) if turn == 0 => theirs.extend_from_slice(&s[1..]),
                    Ok(s) => theirs.extend(s),
                    Err(why) => {
                        eprintln!("note: PyTorch stopped: {why}");
                        torch = None;
                        theirs.clear();
                    }
                }
            }
            for (t, (_, path)) in times.iter_mut().zip(&paths) {
                for _ in 0..TURN {
                    t.push(once(*path));
                }
            }
        }
        let mut auto_seconds = None;
        for ((name, _), t) in paths.iter().zip(times) {
            let best = minimum(&t);
            json[format!("{name}_seconds")] = best.into();
            json[format!("{name}_median_seconds")] = median(t).into();
            json[format!("{name}_gflops")] = (shape.flop() / best / 1e9).into();
            json[format!("{name}_fraction_of_peak")] = (shape.flop() / best / 1e9 / peak).into();
            if *name == "auto" {
                auto_seconds = Some(best);
            }
        }
        if let (Some(t), Some(ours)) = (&torch, auto_seconds)
            && !theirs.is_empty()
        {
            let best = minimum(&theirs);
            json["torch_seconds"] = best.into();
            json["torch_median_seconds"] = median(theirs).into();
            json["torch_gflops"] = (shape.flop() / best / 1e9).into();
            json["torch_version"] = t.version.clone();
            json["speedup_vs_torch"] = (best / ours).into();
        }
        println!("{json}");
    }
    Ok(())
}
