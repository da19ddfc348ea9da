//! Durable file writes: a crash never leaves a torn file that is later read.

use std::io::Write;
use std::path::Path;

/// Whether [`write_atomic`] could write `path`, checked before long work starts: it names a file (not
/// a directory) whose directory exists and takes new files (tried by creating and removing one, which
/// also holds where permission bits do not tell, e.g. for root or a read-only mount). One line on error.
pub fn check_writable(path: &Path) -> Result<(), String> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if path.file_name().is_none() || path.is_dir() {
        return Err(format!("{}: is a directory, not a file", path.display()));
    }
    match std::fs::metadata(dir) {
        Err(e) => {
            return Err(format!(
                "{}: directory {}: {e}",
                path.display(),
                dir.display()
            ))
        }
        Ok(m) if !m.is_dir() => {
            return Err(format!(
                "{}: {} is not a directory",
                path.display(),
                dir.display()
            ))
        }
        Ok(_) => {}
    }
    let probe = dir.join(format!(".heatcorr-write-check.{}.tmp", std::process::id()));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(format!(
            "{}: cannot write in {}: {e}",
            path.display(),
            dir.display()
        )),
    }
}

/// Write `bytes` to `path` atomically: a temporary file in the same directory (created first if
/// missing), fsynced, renamed over `path`, and the directory fsynced so the rename itself is
/// durable. A crash leaves the old file or the new one, never a torn one. The crate's one atomic
/// write.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "no file name"))?;
    let tmp = dir.join(format!(
        ".{}.{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0)
    ));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)?;
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Publish the finished directory `staging` as `target` by one rename (same file system), so a
/// reader sees either no `target` or all of it. Refused (`AlreadyExists`) when `target` exists: what is
/// published is never replaced. The parent directory is fsynced so the rename is durable.
pub fn publish_dir(staging: &Path, target: &Path) -> std::io::Result<()> {
    if target.symlink_metadata().is_ok() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::AlreadyExists,
            format!("{} already exists", target.display()),
        ));
    }
    let parent = target
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent)?;
    std::fs::rename(staging, target)?;
    if let Ok(d) = std::fs::File::open(parent) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// An exclusive advisory lock (`flock`) on a lock file, held until dropped; the kernel releases it when
/// the process dies, however it dies, so a stale lock never outlives its holder.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
}

impl DirLock {
    /// Take the lock on `path` (created if missing) without waiting: `Ok(None)` when another open file
    /// (another process, or another server in this one) holds it.
    pub fn try_acquire(path: &Path) -> std::io::Result<Option<DirLock>> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(path)?;
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            // SAFETY: flock on a descriptor this function owns; no memory is passed.
            let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
            if rc != 0 {
                let e = std::io::Error::last_os_error();
                return if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                    Ok(None)
                } else {
                    Err(e)
                };
            }
        }
        Ok(Some(DirLock { _file: file }))
    }
}

#[cfg(test)]
mod tests {
    #[cfg(target_os = "linux")]
    #[test]
    fn dir_lock_is_exclusive_until_dropped() {
        let dir = std::env::temp_dir().join(format!("heatcorr-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.lock");
        let first = super::DirLock::try_acquire(&p).unwrap();
        assert!(first.is_some());
        assert!(super::DirLock::try_acquire(&p).unwrap().is_none());
        drop(first);
        assert!(super::DirLock::try_acquire(&p).unwrap().is_some());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn publish_dir_never_replaces() {
        let dir = std::env::temp_dir().join(format!("heatcorr-publish-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (a, b, target) = (dir.join("a"), dir.join("b"), dir.join("pub").join("m"));
        for (d, text) in [(&a, "one"), (&b, "two")] {
            std::fs::create_dir_all(d).unwrap();
            std::fs::write(d.join("f"), text).unwrap();
        }
        super::publish_dir(&a, &target).unwrap();
        assert!(!a.exists());
        let e = super::publish_dir(&b, &target).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::AlreadyExists);
        assert_eq!(std::fs::read_to_string(target.join("f")).unwrap(), "one");
        assert!(
            b.join("f").is_file(),
            "the refused staging directory is left as it was"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn writes_and_replaces() {
        let dir = std::env::temp_dir().join(format!("heatcorr-fsutil-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.bin");
        super::write_atomic(&p, b"one").unwrap();
        super::write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let leftovers = std::fs::read_dir(&dir).unwrap().count();
        assert_eq!(leftovers, 1, "no temporary files left behind");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
