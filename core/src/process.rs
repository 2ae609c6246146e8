//! Facts about this process for benchmarks and reports.

/// Peak resident memory of this process in bytes (`VmHWM` of
/// `/proc/self/status`); `None` where that is not available (not Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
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
