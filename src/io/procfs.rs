//! What Linux's `/proc` says about a process (resident memory, open file descriptors,
//! threads, its children) and how many entries a folder holds: the measures of `hvs soak`.

use std::path::Path;

/// One process's use of the machine at one moment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct Usage {
    /// Resident set size (`VmRSS`, KiB).
    pub rss_kib: u64,
    /// Open file descriptors (entries of `/proc/PID/fd`).
    pub fds: u64,
    pub threads: u64,
}

/// `pid`'s usage; None when the process is gone (or was never there).
pub fn usage(pid: i32) -> Option<Usage> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(name))?;
        line[name.len()..].split_whitespace().next()?.parse().ok()
    };
    Some(Usage {
        rss_kib: field("VmRSS:")?,
        threads: field("Threads:")?,
        fds: std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64,
    })
}

/// The live children of `parent`: each one's pid and command line.
pub fn children(parent: i32) -> Vec<(i32, Vec<String>)> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    let mut found: Vec<(i32, Vec<String>)> = dir
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<i32>().ok())
        .filter(|pid| parent_of(*pid) == Some(parent))
        .filter_map(|pid| Some((pid, command_line(pid)?)))
        .collect();
    found.sort();
    found
}

/// The parent of `pid` (field 4 of `/proc/PID/stat`, after the command's closing parenthesis).
fn parent_of(pid: i32) -> Option<i32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after_name = &stat[stat.rfind(')')? + 1..];
    after_name.split_whitespace().nth(1)?.parse().ok()
}

/// `pid`'s arguments (None when it is gone; empty for a kernel thread or a zombie).
fn command_line(pid: i32) -> Option<Vec<String>> {
    let bytes = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    Some(
        bytes
            .split(|b| *b == 0)
            .filter(|a| !a.is_empty())
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect(),
    )
}

/// Entries of `dir` whose names start with `prefix` (0 when the folder does not exist).
pub fn count_entries(dir: &Path, prefix: &str) -> u64 {
    std::fs::read_dir(dir).map_or(0, |d| {
        d.filter_map(Result::ok)
            .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
            .count() as u64
    })
}

/// Folders inside `dir` (0 when it does not exist).
pub fn count_folders(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |d| {
        d.filter_map(Result::ok)
            .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
            .count() as u64
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_is_measured_and_its_child_found() {
        let me = std::process::id() as i32;
        let u = usage(me).expect("this process is alive");
        assert!(u.rss_kib > 0 && u.fds >= 3 && u.threads >= 1, "{u:?}");
        let mut child = std::process::Command::new("sleep")
            .arg("5")
            .spawn()
            .unwrap();
        let mine = children(me);
        let pid = child.id() as i32;
        let found = mine.iter().find(|(p, _)| *p == pid);
        assert_eq!(
            found.map(|(_, argv)| argv.clone()),
            Some(vec!["sleep".into(), "5".into()])
        );
        child.kill().unwrap();
        child.wait().unwrap();
        assert_eq!(usage(pid), None, "a reaped child is gone");
        let dir = std::env::temp_dir().join(format!("hvs-procfs-{me}"));
        std::fs::create_dir_all(&dir).unwrap();
        for name in ["iox2_a", "iox2_b", "other"] {
            std::fs::write(dir.join(name), b"").unwrap();
        }
        assert_eq!(count_entries(&dir, "iox2_"), 2);
        assert_eq!(count_entries(&dir.join("missing"), "iox2_"), 0);
        std::fs::create_dir(dir.join("node")).unwrap();
        assert_eq!(count_folders(&dir), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
