//! One `hvs run` per instance name: an exclusive `flock(2)` on `<tmp>/hvs-<instance>.lock`, held
//! for the life of the supervisor and released by the kernel however it ends. A second run with
//! the same name would join the first one's services (iceoryx2 names them after the instance).

use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::PathBuf;

use super::RuntimeError;

/// The held lock (released when dropped or when the process dies).
pub struct InstanceLock {
    _file: std::fs::File,
    pub path: PathBuf,
}

/// The lock file of `instance`.
pub fn lock_path(instance: &str) -> PathBuf {
    std::env::temp_dir().join(format!("hvs-{instance}.lock"))
}

/// Takes the lock of `instance`, or says which process holds it.
pub fn acquire(instance: &str) -> Result<InstanceLock, RuntimeError> {
    let path = lock_path(instance);
    let io = |op: &'static str| {
        let path = path.clone();
        move |source| RuntimeError::Io { path, op, source }
    };
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io("open the instance lock"))?;
    // SAFETY: flock(2) on a descriptor we own.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let err = std::io::Error::last_os_error();
        if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
            return Err(io("lock the instance")(err));
        }
        let mut holder = String::new();
        let _ = file.read_to_string(&mut holder);
        return Err(RuntimeError::InstanceBusy {
            instance: instance.to_string(),
            lock: path,
            holder_pid: holder.trim().to_string(),
        });
    }
    file.set_len(0).map_err(io("write the instance lock"))?;
    file.rewind().map_err(io("write the instance lock"))?;
    writeln!(file, "{}", std::process::id()).map_err(io("write the instance lock"))?;
    Ok(InstanceLock { _file: file, path })
}

/// The process holding the lock of `instance`, if one does: read from `/proc/locks`, so an
/// observer (`hvs monitor`) never takes the lock itself (a run starting in that instant would
/// be refused).
pub fn holder(instance: &str) -> Option<u32> {
    use std::os::unix::fs::MetadataExt;
    let meta = std::fs::metadata(lock_path(instance)).ok()?;
    let dev = format!(
        "{:02x}:{:02x}:{}",
        libc::major(meta.dev()),
        libc::minor(meta.dev()),
        meta.ino()
    );
    let locks = std::fs::read_to_string("/proc/locks").ok()?;
    holder_in(&locks, &dev)
}

/// The pid of the `FLOCK` on the file `dev` (`major:minor:inode`, as `/proc/locks` writes it).
fn holder_in(locks: &str, dev: &str) -> Option<u32> {
    locks.lines().find_map(|line| {
        let f: Vec<&str> = line.split_whitespace().collect();
        // "1: FLOCK  ADVISORY  WRITE 2715 fe:00:10014749 0 EOF" (blocked waiters start "->").
        (f.len() >= 6 && f[1] == "FLOCK" && f[5] == dev)
            .then(|| f[4].parse().ok())
            .flatten()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_of_the_same_instance_is_refused_until_the_first_is_dropped() {
        let name = format!("unit-lock-{}", std::process::id());
        let first = acquire(&name).unwrap();
        // flock locks belong to the open file description: a second open in this process is
        // refused just as another process would be.
        let err = acquire(&name).err().expect("busy");
        let text = err.to_string();
        assert!(
            text.contains(&name) && text.contains(&std::process::id().to_string()),
            "{text}"
        );
        assert_eq!(holder(&name), Some(std::process::id()));
        drop(first);
        assert_eq!(holder(&name), None);
        let again = acquire(&name).unwrap();
        let _ = std::fs::remove_file(&again.path);
    }

    #[test]
    fn the_holder_is_read_from_proc_locks_lines() {
        let locks = "1: POSIX  ADVISORY  WRITE 77 fe:00:10 0 EOF\n\
                     2: FLOCK  ADVISORY  WRITE 2715 fe:00:10014749 0 EOF\n";
        assert_eq!(holder_in(locks, "fe:00:10014749"), Some(2715));
        assert_eq!(
            holder_in(locks, "fe:00:10"),
            None,
            "a POSIX lock is not ours"
        );
        assert_eq!(holder_in(locks, "fe:00:1"), None);
    }
}
