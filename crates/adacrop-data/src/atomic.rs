//! Atomic file writes: write a sibling temporary file, fsync, then rename over the target.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Numbers the temporary files of this process, so that two threads writing the same file at
/// once never share a temporary.
static NEXT_TEMPORARY: AtomicU64 = AtomicU64::new(0);

/// The temporary sibling that an atomic write of `path` writes first and renames over it:
/// `.<file>.tmp-<pid>-<n>` in the same folder, `n` counting this process's temporaries.
///
/// # Errors
/// `InvalidInput` when `path` has no file name.
pub fn temporary_path(path: &Path) -> std::io::Result<PathBuf> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = path.file_name().ok_or_else(|| {
        std::io::Error::new(std::io::ErrorKind::InvalidInput, "path has no file name")
    })?;
    Ok(dir.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        NEXT_TEMPORARY.fetch_add(1, Ordering::Relaxed)
    )))
}

/// Write `bytes` to `path` atomically: a crash leaves either the old file or the new one, never
/// a torn file. The temporary file lives in the same folder (so the rename stays on one
/// filesystem) and is named `.<file>.tmp-<pid>-<n>`, `n` counting this process's writes (so
/// that concurrent writes of one file, from threads or processes, each rename their own).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary_path(path)?;
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_and_replaces_without_leaving_temporaries() -> std::io::Result<()> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("a.json");
        write_atomic(&path, b"one")?;
        write_atomic(&path, b"two")?;
        assert_eq!(std::fs::read(&path)?, b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path())?
            .filter_map(|e| e.ok())
            .collect();
        assert_eq!(names.len(), 1, "temporary files left behind");
        Ok(())
    }

    #[test]
    fn concurrent_writes_of_one_file_each_succeed() -> std::io::Result<()> {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("index.json");
        std::thread::scope(|scope| {
            let writers: Vec<_> = (0..4u8)
                .map(|i| {
                    let path = &path;
                    scope.spawn(move || {
                        (0..20).try_for_each(|_| write_atomic(path, &[b'0' + i; 64]))
                    })
                })
                .collect();
            writers
                .into_iter()
                .try_for_each(|w| w.join().expect("writer panicked"))
        })?;
        let bytes = std::fs::read(&path)?;
        assert!(bytes.len() == 64 && bytes.iter().all(|&b| b == bytes[0]));
        assert_eq!(std::fs::read_dir(dir.path())?.count(), 1);
        Ok(())
    }
}
