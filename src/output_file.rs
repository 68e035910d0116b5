//! Output files that never clobber what they should not and never appear half written.
//!
//! Every file the CLI writes goes through here: the target must be a regular file or a new
//! path (a FIFO, device, socket or directory, or a symlink to one, is refused before anything
//! is created), the content goes to `.NAME.partial-PID` beside it, and a rename puts it in
//! place once complete. A partial file whose writer died (`kill -9`, power loss) is left for
//! `dept3r bag recover` until the next writer of the same target removes it.
//!
//! A rosbag2 directory output follows the same rule as a whole: it is built as the directory
//! `.NAME.partial-PID` and renamed into place when complete ([`check_dir_target`]).

use anyhow::{bail, Context};
use std::path::{Path, PathBuf};

/// Refuses a target that exists and is not a regular file (following symlinks), so that
/// writing never blocks on a FIFO, fills a device or replaces a directory.
pub fn check_target(path: &Path) -> anyhow::Result<()> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        // New path, or a dangling symlink: the rename replaces the link itself.
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => {
            return Err(e).with_context(|| format!("cannot inspect output path {}", path.display()))
        }
    };
    let ft = meta.file_type();
    if ft.is_file() {
        return Ok(());
    }
    use std::os::unix::fs::FileTypeExt;
    let kind = if ft.is_dir() {
        "a directory"
    } else if ft.is_fifo() {
        "a FIFO"
    } else if ft.is_char_device() {
        "a character device"
    } else if ft.is_block_device() {
        "a block device"
    } else if ft.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    };
    bail!(
        "refusing to write output {}: it is {kind}; outputs go only to regular files or new paths",
        path.display()
    )
}

/// Refuses a directory target that exists and is not an empty directory: a rosbag2 output
/// directory is never merged into or replaced (as `ros2 bag record` refuses an existing one);
/// an empty one is replaced by the rename.
pub fn check_dir_target(path: &Path) -> anyhow::Result<()> {
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(e).with_context(|| format!("cannot inspect output path {}", path.display())),
        Ok(m) if !m.is_dir() => bail!(
            "refusing to write the bag directory {}: it exists and is not a directory (a path \
             ending in .mcap writes a single file)",
            path.display()
        ),
        Ok(_) => {
            let mut entries = std::fs::read_dir(path)
                .with_context(|| format!("cannot list output directory {}", path.display()))?;
            if entries.next().is_some() {
                bail!(
                    "refusing to write the bag directory {}: it exists and is not empty",
                    path.display()
                );
            }
            Ok(())
        }
    }
}

/// The temporary name of `dst` while process `pid` writes it: `.NAME.partial-PID` beside it.
pub fn partial_path(dst: &Path, pid: u32) -> anyhow::Result<PathBuf> {
    let name = dst
        .file_name()
        .with_context(|| format!("output path {} has no file name", dst.display()))?;
    Ok(dst.with_file_name(format!(".{}.partial-{pid}", name.to_string_lossy())))
}

/// The PID in `file_name` if it is a partial file of `dst_name` (`.NAME.partial-PID`).
fn partial_pid(file_name: &str, dst_name: &str) -> Option<u32> {
    let rest = file_name.strip_prefix('.')?.strip_prefix(dst_name)?;
    let digits = rest.strip_prefix(".partial-")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// Whether process `pid` exists (it may belong to another user: EPERM means alive).
pub fn pid_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    if pid <= 0 {
        return false;
    }
    // SAFETY: signal 0 only checks that the process exists and may be signalled; it sends
    // nothing and touches no memory.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// Removes the partial files (or partial bag directories) of `dst` left by dead writers that
/// belong to the current user; returns what was removed. A live writer's, or another user's,
/// is kept.
pub fn remove_stale_partials(dst: &Path) -> Vec<PathBuf> {
    use std::os::unix::fs::MetadataExt;
    let Some(name) = dst.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return Vec::new();
    };
    let dir = match dst.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    let mut removed = Vec::new();
    for e in entries.flatten() {
        let file_name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = partial_pid(&file_name, &name) else {
            continue;
        };
        let path = e.path();
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        let ft = meta.file_type();
        if !(ft.is_file() || ft.is_dir()) || meta.uid() != uid || pid_alive(pid) {
            continue;
        }
        let removal = if ft.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        match removal {
            Ok(()) => {
                tracing::warn!(
                    "removed stale partial output {} ({} bytes) of process {pid}, which is gone \
                     (`dept3r bag recover` salvages such files if run before the next write)",
                    path.display(),
                    meta.len()
                );
                removed.push(path);
            }
            Err(err) => tracing::warn!("cannot remove stale {}: {err}", path.display()),
        }
    }
    removed
}

/// Writes `dst` through its partial file: checks the target, removes stale partials, lets
/// `write` fill the partial file, then renames it into place. On error the partial file is
/// removed and `dst` is untouched.
pub fn write_atomically(
    dst: &Path,
    write: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    check_target(dst)?;
    remove_stale_partials(dst);
    let tmp = partial_path(dst, std::process::id())?;
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, dst).with_context(|| {
        let _ = std::fs::remove_file(&tmp);
        format!("cannot rename {} to {}", tmp.display(), dst.display())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mkfifo(p: &Path) {
        let st = std::process::Command::new("mkfifo")
            .arg(p)
            .status()
            .unwrap();
        assert!(st.success());
    }

    #[test]
    fn non_regular_targets_are_refused_before_anything_is_written() {
        let d = tempfile::tempdir().unwrap();
        let fifo = d.path().join("f");
        mkfifo(&fifo);
        let sub = d.path().join("sub");
        std::fs::create_dir(&sub).unwrap();
        let link = d.path().join("link");
        std::os::unix::fs::symlink(&fifo, &link).unwrap();
        for (p, kind) in [(&fifo, "a FIFO"), (&sub, "a directory"), (&link, "a FIFO")] {
            let mut called = false;
            let e = write_atomically(p, |_| {
                called = true;
                Ok(())
            })
            .unwrap_err();
            let msg = e.to_string();
            assert!(
                msg.contains(kind) && msg.contains(&p.display().to_string()),
                "{msg}"
            );
            assert!(!called);
        }
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 3);
        // Regular files and new paths are fine.
        let f = d.path().join("out.bin");
        write_atomically(&f, |t| Ok(std::fs::write(t, b"one")?)).unwrap();
        write_atomically(&f, |t| Ok(std::fs::write(t, b"two")?)).unwrap();
        assert_eq!(std::fs::read(&f).unwrap(), b"two");
        // A failed write leaves neither the target changed nor a partial file.
        assert!(write_atomically(&f, |t| {
            std::fs::write(t, b"three")?;
            bail!("boom")
        })
        .is_err());
        assert_eq!(std::fs::read(&f).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 4);
    }

    #[test]
    fn bag_directories_go_only_to_new_or_empty_directories() {
        let d = tempfile::tempdir().unwrap();
        check_dir_target(&d.path().join("new")).unwrap();
        let empty = d.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        check_dir_target(&empty).unwrap();
        std::fs::write(empty.join("f"), b"x").unwrap();
        let e = check_dir_target(&empty).unwrap_err().to_string();
        assert!(e.contains("not empty") && e.contains("empty"), "{e}");
        let e = check_dir_target(&empty.join("f")).unwrap_err().to_string();
        assert!(e.contains("exists and is not a directory"), "{e}");
    }

    #[test]
    fn only_dead_writers_partials_are_removed() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("o.mcap");
        // A child that has exited and been reaped: its PID is (almost surely) free.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let dead_file = partial_path(&dst, dead).unwrap();
        let live_file = partial_path(&dst, std::process::id()).unwrap();
        let other = d.path().join(format!(".x.mcap.partial-{dead}"));
        for f in [&dead_file, &live_file, &other] {
            std::fs::write(f, b"x").unwrap();
        }
        if pid_alive(dead) {
            return; // The PID was reused at once; nothing to conclude.
        }
        assert_eq!(remove_stale_partials(&dst), vec![dead_file.clone()]);
        assert!(!dead_file.exists() && live_file.exists() && other.exists());
        // A dead writer's partial bag directory goes too, with what it holds.
        let bag = d.path().join("run");
        let dead_dir = partial_path(&bag, dead).unwrap();
        std::fs::create_dir(&dead_dir).unwrap();
        std::fs::write(dead_dir.join("x"), b"x").unwrap();
        assert_eq!(remove_stale_partials(&bag), vec![dead_dir.clone()]);
        assert!(!dead_dir.exists());
        assert_eq!(partial_pid(".o.mcap.partial-12", "o.mcap"), Some(12));
        assert_eq!(partial_pid(".o.mcap.partial-", "o.mcap"), None);
        assert_eq!(partial_pid(".o.mcap.partial-1x", "o.mcap"), None);
    }
}
