//! Facts about this process for benchmarks and reports.

/// Peak resident memory of this process in bytes (`VmHWM` of
/// `/proc/self/status`); `None` where that is not available (not Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status_bytes(&status, "VmHWM")
}

/// The kB field `name` (e.g. `VmRSS`, `RssAnon`) of a `/proc/PID/status`
/// text, in bytes.
pub fn status_bytes(status: &str, name: &str) -> Option<u64> {
    let line = status
        .lines()
        .find(|l| l.strip_prefix(name).is_some_and(|r| r.starts_with(':')))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Keep freed memory in the process for the next allocation instead of
/// handing it back to the kernel, on glibc: the network allocates and frees
/// tensors of tens of megabytes per operation, and glibc serves those with
/// fresh `mmap`s (and trims its heap after large frees), so every one of
/// them was page-faulted and zeroed anew by the kernel. Three settings:
/// blocks up to 1 GiB come from the heap, the heap is not trimmed, and all
/// threads share the main heap (a worker thread's own arena is at most
/// 64 MiB, so its larger blocks were `mmap`ed again).
///
/// Measured on the benchmark's 384x512 view (AMD EPYC, 2 threads): system
/// time 10.6 s beside 32 s user before, 0.25 s after, same peak memory. On
/// a 4-view 640x480 scene with both rescales: 18.1 s system (5.5 million
/// page faults) with the first two settings, 3.9 s (0.5 million) with the
/// third. A training process's peak grows (train-world 570 -> 900 MB: freed
/// blocks of one size are not all reusable for the next), for 1.4x faster
/// steps.
///
/// Call once at the start of `main`, before other threads start. Does
/// nothing where the allocator is not glibc's, or when the user set any of
/// `MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_` or `MALLOC_ARENA_MAX`
/// (their choice wins).
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let user_set = [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "MALLOC_ARENA_MAX",
        ]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
        if !user_set {
            // SAFETY: mallopt only changes allocator parameters; it is
            // called before this process starts other threads.
            unsafe {
                libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
                libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
                libc::mallopt(libc::M_ARENA_MAX, 1);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn peak_rss_is_known_on_linux() {
        if cfg!(target_os = "linux") {
            let bytes = super::peak_rss_bytes().expect("VmHWM in /proc/self/status");
            assert!(bytes > 1 << 20, "{bytes}");
        }
    }
}
