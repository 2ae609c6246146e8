//! `--scene`: a whole scene as a user runs it. `graphs/bench-scene.toml`
//! (the own-photos graph's work: the network at rescale 1 and 2 with 10
//! neighbours, multi-resolution fusion, the stitch) on a generated scene of
//! 16 views at 640x480, in a child `mvsflow`, measured by the kernel
//! (`wait4`'s resource usage): wall, user and system seconds, CPU-seconds
//! per view, peak resident memory and page faults, with the per-image
//! store's summary line of the run.
//!
//! ```text
//! cargo run --release --bin mvsflow-bench -- --scene [--scene-views 16]
//!     [--scene-size 480x640] [--scene-neighbours 10] [--threads 2]
//!     [--scene-budget 2G]
//! ```

use std::io::Read;
use std::process::Stdio;
use std::time::Instant;

use crate::soak_bench::ChildRun;

/// What the kernel counted for a child.
struct Usage {
    user: f64,
    system: f64,
    max_rss: u64,
    minor_faults: u64,
    major_faults: u64,
}

/// Wait for `child` and return whether it succeeded and its resource usage.
#[cfg(target_os = "linux")]
fn wait_with_usage(child: std::process::Child) -> Result<(bool, Option<Usage>), String> {
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value to be overwritten.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `pid` is our child, not yet reaped (std's Child reaps only in
    // wait, which is not called); the pointers are to live locals.
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    if r != pid {
        return Err(format!("wait4: {}", std::io::Error::last_os_error()));
    }
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    let ok = libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0;
    Ok((
        ok,
        Some(Usage {
            user: secs(usage.ru_utime),
            system: secs(usage.ru_stime),
            max_rss: usage.ru_maxrss as u64 * 1024,
            minor_faults: usage.ru_minflt as u64,
            major_faults: usage.ru_majflt as u64,
        }),
    ))
}

#[cfg(not(target_os = "linux"))]
fn wait_with_usage(mut child: std::process::Child) -> Result<(bool, Option<Usage>), String> {
    let status = child.wait().map_err(|e| e.to_string())?;
    Ok((status.success(), None))
}

pub fn run(s: &ChildRun) -> Result<serde_json::Value, String> {
    let on_cpu = [("net_device", "cpu"), ("stitch_device", "cpu")];
    let (mut cmd, out) = s.command("graphs/bench-scene.toml", "scene", &[], &on_cpu)?;
    // The store's summary is printed on stdout.
    cmd.stdout(Stdio::piped());
    let began = Instant::now();
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("cannot start mvsflow: {e}"))?;
    let read = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = r.read_to_string(&mut text);
            text
        })
    };
    let stdout = read(Box::new(child.stdout.take().ok_or("no stdout")?));
    let stderr = read(Box::new(child.stderr.take().ok_or("no stderr")?));
    let (ok, usage) = wait_with_usage(child)?;
    let wall = began.elapsed().as_secs_f64();
    let joined = |h: std::thread::JoinHandle<String>| h.join().unwrap_or_default();
    let log = joined(stdout) + &joined(stderr);
    let _ = std::fs::remove_dir_all(&out);
    if !ok {
        return Err(format!("the scene run failed:\n{log}"));
    }
    let views = s.views as f64;
    let fields = serde_json::json!({
        "graph": "graphs/bench-scene.toml",
        "wall_seconds": wall,
        "wall_seconds_per_view": wall / views,
        // The per-image store's summary: what it computed and reused.
        "store": log.lines().find(|l| l.contains("per-image store")),
    });
    let mut json = s.describe("scene", fields);
    if let Some(u) = usage {
        json["user_seconds"] = u.user.into();
        json["system_seconds"] = u.system.into();
        json["cpu_seconds_per_view"] = ((u.user + u.system) / views).into();
        json["system_fraction_of_user"] = (u.system / u.user.max(1e-9)).into();
        json["peak_rss_bytes"] = u.max_rss.into();
        json["minor_page_faults"] = u.minor_faults.into();
        json["major_page_faults"] = u.major_faults.into();
    }
    Ok(json)
}
