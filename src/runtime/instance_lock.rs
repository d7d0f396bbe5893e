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
        drop(first);
        let again = acquire(&name).unwrap();
        let _ = std::fs::remove_file(&again.path);
    }
}
