//! Atomic file output: write to a temporary sibling, then rename, so a crash or a full disk never
//! leaves a half-written file under the final name.
//!
//! Every temporary file is registered while it exists, so that a CLI's signal handler
//! ([`remove_temps_on_signals`], SIGINT / SIGTERM / SIGHUP) removes them before the process
//! exits; the temporary files of processes that died without cleaning up (SIGKILL, power loss)
//! are removed the next time the same output is written ([`begin`]). A destination that exists
//! and is not a regular file (a FIFO, a device node, a symbolic link, a socket) is refused: the
//! rename would replace the node itself (docs/DESIGN.md §2.2).

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Temporary files of this process that are being written.
static TEMPS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn temps() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    // a poisoned lock only means a panic elsewhere; the list itself is always consistent
    TEMPS.lock().unwrap_or_else(|p| p.into_inner())
}

/// The temporary sibling used while `path` is being written: `.NAME.PID.tmp`.
pub fn temp_path(path: &Path) -> PathBuf {
    path.with_file_name(format!(".{}.{}.tmp", file_name(path), std::process::id()))
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// What `path` is when it exists and is not a regular file ("a FIFO", "a symbolic link", ...),
/// looking at the path itself (a symbolic link counts as one even when it points at a regular
/// file, since the rename would replace the link); None when absent or a regular file.
pub fn not_regular(path: &Path) -> Option<&'static str> {
    use std::os::unix::fs::FileTypeExt;
    let ft = std::fs::symlink_metadata(path).ok()?.file_type();
    Some(if ft.is_file() {
        return None;
    } else if ft.is_symlink() {
        "a symbolic link"
    } else if ft.is_dir() {
        "a folder"
    } else if ft.is_fifo() {
        "a FIFO"
    } else if ft.is_block_device() || ft.is_char_device() {
        "a device node"
    } else if ft.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    })
}

/// Fails unless `path` is absent or a regular file (see [`not_regular`]).
pub fn check_destination(path: &Path) -> Result<()> {
    match not_regular(path) {
        None => Ok(()),
        Some(what) => Err(Error::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                format!("exists and is {what}; outputs replace only regular files"),
            ),
        }),
    }
}

/// Starts writing `path`: checks the destination, removes temporary siblings of `path` left by
/// dead processes, and registers (and returns) this process's temporary path. Pair with
/// [`finish`] or [`abandon`].
pub fn begin(path: &Path) -> Result<PathBuf> {
    check_destination(path)?;
    remove_stale_temps(path);
    let tmp = temp_path(path);
    temps().push(tmp.clone());
    Ok(tmp)
}

/// Renames the temporary file `tmp` onto `path` and forgets it.
pub fn finish(tmp: &Path, path: &Path) -> std::io::Result<()> {
    let r = std::fs::rename(tmp, path);
    forget(tmp);
    r
}

/// Removes the temporary file `tmp` and forgets it.
pub fn abandon(tmp: &Path) {
    let _ = std::fs::remove_file(tmp);
    forget(tmp);
}

fn forget(tmp: &Path) {
    temps().retain(|t| t != tmp);
}

/// Removes `.NAME.PID.tmp` siblings of `path` whose process no longer runs (Linux: no
/// `/proc/PID`). Best effort: an unreadable folder or a busy file is left alone.
pub fn remove_stale_temps(path: &Path) {
    if !Path::new("/proc/self").exists() {
        return; // no way to tell a live process from a dead one
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let prefix = format!(".{}.", file_name(path));
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix(&prefix)
            .and_then(|r| r.strip_suffix(".tmp"))
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Removes every registered temporary file of this process (a signal handler's work).
pub fn remove_registered_temps() -> usize {
    let list = std::mem::take(&mut *temps());
    for t in &list {
        let _ = std::fs::remove_file(t);
    }
    list.len()
}

/// Writes `bytes` to `path` atomically (temp file + fsync + rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Calls `fill` with a writer on a temporary sibling of `path`, then renames it into place.
/// On any error the temporary file is removed and `path` is left untouched.
pub fn write_atomic_with<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
{
    if let Some(parent) = path.parent() {
        if !parent.as_os_str().is_empty() && !parent.is_dir() {
            return Err(Error::Io {
                path: path.to_path_buf(),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    format!("output folder {} does not exist", parent.display()),
                ),
            });
        }
    }
    let tmp = begin(path)?;
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        finish(&tmp, path)
    })();
    if let Err(e) = result {
        abandon(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}

/// Installs handlers for SIGINT, SIGTERM and SIGHUP that remove this process's temporary files
/// and exit with 128 + the signal number, as a shell reports a killed command. For the CLIs
/// (a library embedded in another program, such as the Python binding, leaves signals to it).
#[cfg(feature = "cli")]
pub fn remove_temps_on_signals() -> std::io::Result<()> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP])?;
    std::thread::Builder::new()
        .name("cbem-signals".into())
        .spawn(move || {
            if let Some(sig) = signals.forever().next() {
                remove_registered_temps();
                std::process::exit(128 + sig);
            }
        })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn destinations_other_than_regular_files_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("a.tif");
        std::fs::write(&file, b"x").unwrap();
        assert!(check_destination(&file).is_ok());
        assert!(check_destination(&d.path().join("absent.tif")).is_ok());
        let link = d.path().join("link.tif");
        std::os::unix::fs::symlink(&file, &link).unwrap();
        let e = check_destination(&link).unwrap_err().to_string();
        assert!(e.contains("symbolic link"), "{e}");
        // read-only check of a real device node (never written: a regression must not replace it)
        let e = check_destination(Path::new("/dev/null"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("device node"), "{e}");
        let e = check_destination(d.path()).unwrap_err().to_string();
        assert!(e.contains("folder"), "{e}");
        // the link and its target are untouched
        assert_eq!(std::fs::read(&file).unwrap(), b"x");
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
    }

    #[test]
    fn stale_temps_of_dead_processes_go_and_live_ones_stay() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("disp.tif");
        // pid 4194304 is above Linux's pid_max limit, so never a running process
        let dead = d.path().join(".disp.tif.4194304.tmp");
        let live = d
            .path()
            .join(format!(".disp.tif.{}.tmp", std::process::id()));
        let other = d.path().join(".other.tif.4194304.tmp");
        for p in [&dead, &live, &other] {
            std::fs::write(p, b"x").unwrap();
        }
        remove_stale_temps(&out);
        assert!(!dead.exists() && live.exists() && other.exists());
    }

    #[test]
    fn temps_are_registered_while_they_exist() {
        // (removal by the signal handler is tested end to end on cbem-run, in its own process)
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("r.json");
        let tmp = begin(&out).unwrap();
        assert!(temps().contains(&tmp));
        abandon(&tmp);
        assert!(!temps().contains(&tmp));
        write_atomic(&out, b"done").unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"done");
        assert!(!temps().iter().any(|t| t.starts_with(d.path())));
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }
}
