//! Output files: atomic writes (temp file + rename) and the log of what a
//! run wrote, printed at the end.

use std::collections::BTreeMap;
use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Write `path` atomically. Parent directories are created. The temporary
/// file is removed when `write` fails, so no partial file remains under any
/// name.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    fs::create_dir_all(dir)?;
    let file_name = path.file_name().ok_or_else(|| {
        io::Error::new(io::ErrorKind::InvalidInput, "output path has no file name")
    })?;
    let tmp = dir.join(format!(
        ".{}{TMP_MARK}{}{}",
        file_name.to_string_lossy(),
        std::process::id(),
        host_suffix()
    ));
    let result = (|| {
        let file = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// The suffix of [`write_atomic`]'s temporary files: `.NAME.tmp-PID`.
const TMP_MARK: &str = ".tmp-";

/// This machine's name (`/proc/sys/kernel/hostname`), "" where unknown.
fn host() -> &'static str {
    static HOST: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    HOST.get_or_init(|| {
        std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().replace(['/', '@'], "_"))
            .unwrap_or_default()
    })
}

/// `@host` after the process id of a temporary file: processes of two
/// machines writing into one shared folder (shards on a cluster) never
/// share a temporary name, and neither removes the other's as stale.
fn host_suffix() -> String {
    match host() {
        "" => String::new(),
        h => format!("@{h}"),
    }
}

/// Remove the temporary files that [`write_atomic`] of processes no longer
/// running left anywhere under `dir` (a run killed mid-write), so a resumed
/// run leaves exactly what an uninterrupted one does. A file whose process
/// still runs, or where that cannot be told (no `/proc`), is kept. Returns
/// how many were removed.
pub fn remove_stale_temps(dir: &Path) -> io::Result<usize> {
    let can_tell = Path::new("/proc/self").exists();
    let own = std::process::id();
    let mut removed = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in fs::read_dir(&d)? {
            let entry = entry?;
            let path = entry.path();
            if entry.file_type()?.is_dir() {
                stack.push(path);
                continue;
            }
            let name = entry.file_name();
            let name = name.to_string_lossy();
            // `PID` or `PID@host`; another machine's files are its own business.
            let pid = name
                .strip_prefix('.')
                .and_then(|n| n.rsplit_once(TMP_MARK))
                .and_then(|(_, rest)| {
                    let (pid, h) = rest.split_once('@').unwrap_or((rest, ""));
                    (h.is_empty() || h == host())
                        .then_some(pid)?
                        .parse::<u32>()
                        .ok()
                });
            let Some(pid) = pid else { continue };
            let dead = can_tell && pid != own && !Path::new("/proc").join(pid.to_string()).exists();
            if dead {
                fs::remove_file(&path)?;
                removed += 1;
            }
        }
    }
    Ok(removed)
}

/// Files written during a run, for the closing summary.
#[derive(Default)]
pub struct OutputLog {
    files: Mutex<Vec<PathBuf>>,
}

impl OutputLog {
    pub fn record(&self, path: &Path) {
        // A poisoned lock only means another writer panicked mid-push; the
        // list itself is still usable.
        let mut files = self.files.lock().unwrap_or_else(|p| p.into_inner());
        files.push(path.to_path_buf());
    }

    pub fn files(&self) -> Vec<PathBuf> {
        let mut v = self.files.lock().unwrap_or_else(|p| p.into_inner()).clone();
        v.sort();
        v.dedup();
        v
    }
}

/// A human summary of written files grouped by directory, relative to `root`:
/// `depth/  5 files (.pfm), 2.3 MB`.
pub fn summarize(root: &Path, files: &[PathBuf]) -> String {
    let mut groups: BTreeMap<PathBuf, (usize, u64, Vec<String>)> = BTreeMap::new();
    for f in files {
        let rel = f.strip_prefix(root).unwrap_or(f);
        let dir = rel.parent().map(Path::to_path_buf).unwrap_or_default();
        let size = fs::metadata(f).map(|m| m.len()).unwrap_or(0);
        let e = groups.entry(dir).or_default();
        e.0 += 1;
        e.1 += size;
        e.2.push(
            rel.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        );
    }
    let mut out = String::new();
    for (dir, (count, bytes, names)) in groups {
        let label = if dir.as_os_str().is_empty() {
            String::new()
        } else {
            format!("{}/", dir.display())
        };
        if count == 1 {
            out.push_str(&format!(
                "  {label}{}  ({})\n",
                names[0],
                human_bytes(bytes)
            ));
        } else {
            let mut exts: Vec<String> = names
                .iter()
                .filter_map(|n| {
                    Path::new(n)
                        .extension()
                        .map(|e| format!(".{}", e.to_string_lossy()))
                })
                .collect();
            exts.sort();
            exts.dedup();
            out.push_str(&format!(
                "  {label}  {count} files ({}), {}\n",
                exts.join(" "),
                human_bytes(bytes)
            ));
        }
    }
    out
}

pub fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KB", "MB", "GB", "TB"];
    let mut x = b as f64;
    let mut u = 0;
    while x >= 1000.0 && u < UNITS.len() - 1 {
        x /= 1000.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{x:.1} {}", UNITS[u])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporaries_of_dead_writers_are_removed_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("depth");
        fs::create_dir_all(&sub).unwrap();
        let dead = sub.join(format!(".00000001.pfm{TMP_MARK}{}", u32::MAX - 1));
        let mine = sub.join(format!(".00000002.pfm{TMP_MARK}{}", std::process::id()));
        let other = dir.path().join("notes.tmp-12");
        // A dead process of this machine by name, and one of another
        // machine sharing the folder (its pid means nothing here).
        let dead_here = sub.join(format!(
            ".00000003.pfm{TMP_MARK}{}{}",
            u32::MAX - 1,
            host_suffix()
        ));
        let elsewhere = sub.join(format!(
            ".00000004.pfm{TMP_MARK}{}@another-node",
            u32::MAX - 1
        ));
        for f in [&dead, &mine, &other, &dead_here, &elsewhere] {
            fs::write(f, b"x").unwrap();
        }
        let removed = remove_stale_temps(dir.path()).unwrap();
        if Path::new("/proc/self").exists() {
            assert_eq!(removed, 2);
            assert!(!dead.exists() && !dead_here.exists());
        } else {
            assert_eq!(removed, 0, "without /proc nothing is known dead");
        }
        assert!(mine.exists() && other.exists() && elsewhere.exists());
    }

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("a.bin");
        fs::write(&target, b"old").unwrap();
        let err = write_atomic(&target, |w: &mut dyn Write| {
            w.write_all(b"partial")?;
            Err(io::Error::other("disk full"))
        });
        assert!(err.is_err());
        assert_eq!(
            fs::read(&target).unwrap(),
            b"old",
            "old content must survive"
        );
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "temporary file left behind: {names:?}");
    }

    #[test]
    fn write_creates_parents() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("x/y/z.txt");
        write_atomic(&target, |w| w.write_all(b"hi")).unwrap();
        assert_eq!(fs::read(&target).unwrap(), b"hi");
    }

    #[test]
    fn bytes_are_human() {
        assert_eq!(human_bytes(999), "999 B");
        assert_eq!(human_bytes(2_300_000), "2.3 MB");
    }
}
