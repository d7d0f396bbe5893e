//! The host as the checks see it: files under a root, this process's identity and limits.

use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

/// The host's file system under `root` (`/` for the real host).
#[derive(Debug, Clone)]
pub struct Host {
    root: PathBuf,
}

/// This process's user, groups, capabilities and resource limits (`/proc/self/status`,
/// `/proc/self/limits`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ProcessFacts {
    /// Effective user id.
    pub uid: u32,
    /// Effective and supplementary group ids.
    pub gids: Vec<u32>,
    /// Effective capability set (`CapEff`).
    pub cap_eff: u64,
    /// Soft RLIMIT_RTPRIO (None: not readable).
    pub rtprio_limit: Option<u64>,
    /// Soft RLIMIT_MEMLOCK in bytes (`u64::MAX`: unlimited).
    pub memlock_limit_bytes: Option<u64>,
}

/// CAP_SYS_NICE: SCHED_FIFO at any priority.
pub const CAP_SYS_NICE: u32 = 23;
/// CAP_IPC_LOCK: mlockall beyond RLIMIT_MEMLOCK.
pub const CAP_IPC_LOCK: u32 = 14;

impl ProcessFacts {
    pub fn is_root(&self) -> bool {
        self.uid == 0
    }

    pub fn has_cap(&self, cap: u32) -> bool {
        self.cap_eff >> cap & 1 == 1
    }

    /// Whether this process may open `meta`'s file for reading and writing (the mode bits; root
    /// may always).
    pub fn may_read_write(&self, meta: &std::fs::Metadata) -> bool {
        let mode = meta.mode();
        let bits = if self.is_root() {
            return true;
        } else if meta.uid() == self.uid {
            mode >> 6
        } else if self.gids.contains(&meta.gid()) {
            mode >> 3
        } else {
            mode
        };
        bits & 0o6 == 0o6
    }
}

impl Host {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The host's `abs` (an absolute path such as `/proc/self/status`) under the root.
    pub fn path(&self, abs: &str) -> PathBuf {
        self.root.join(abs.trim_start_matches('/'))
    }

    /// The contents of `abs`, trimmed; None if it cannot be read.
    pub fn read(&self, abs: &str) -> Option<String> {
        std::fs::read_to_string(self.path(abs))
            .ok()
            .map(|s| s.trim().to_string())
    }

    /// The file names in the folder `abs` (empty if it cannot be read).
    pub fn list(&self, abs: &str) -> Vec<String> {
        let Ok(dir) = std::fs::read_dir(self.path(abs)) else {
            return Vec::new();
        };
        let mut names: Vec<String> = dir
            .filter_map(|e| e.ok()?.file_name().into_string().ok())
            .collect();
        names.sort();
        names
    }

    /// A host path (`/dev/ttyUSB0`, given in rt.toml) under the root.
    pub fn device(&self, path: &Path) -> PathBuf {
        self.path(&path.to_string_lossy())
    }

    pub fn process_facts(&self) -> ProcessFacts {
        let status = self.read("/proc/self/status").unwrap_or_default();
        let field = |name: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(name)?.strip_prefix(':'))
                .unwrap_or("")
                .split_whitespace()
                .map(str::to_string)
                .collect::<Vec<_>>()
        };
        // Uid: real, effective, saved, file system.
        let uid = field("Uid")
            .get(1)
            .and_then(|s| s.parse().ok())
            .unwrap_or(u32::MAX);
        let mut gids: Vec<u32> = field("Groups")
            .iter()
            .filter_map(|s| s.parse().ok())
            .collect();
        if let Some(g) = field("Gid").get(1).and_then(|s| s.parse().ok()) {
            gids.push(g);
        }
        let cap_eff = field("CapEff")
            .first()
            .and_then(|s| u64::from_str_radix(s, 16).ok())
            .unwrap_or(0);
        let limits = self.read("/proc/self/limits").unwrap_or_default();
        ProcessFacts {
            uid,
            gids,
            cap_eff,
            rtprio_limit: soft_limit(&limits, "Max realtime priority"),
            memlock_limit_bytes: soft_limit(&limits, "Max locked memory"),
        }
    }

    /// The name of group `gid` (`/etc/group`), or its number.
    pub fn group_name(&self, gid: u32) -> String {
        self.read("/etc/group")
            .unwrap_or_default()
            .lines()
            .find_map(|l| {
                let f: Vec<&str> = l.split(':').collect();
                (f.len() > 2 && f[2].parse() == Ok(gid)).then(|| f[0].to_string())
            })
            .unwrap_or_else(|| gid.to_string())
    }
}

/// The soft value of limit `name` in `/proc/self/limits` (`unlimited` = `u64::MAX`).
fn soft_limit(limits: &str, name: &str) -> Option<u64> {
    let rest = limits.lines().find_map(|l| l.strip_prefix(name))?;
    match rest.split_whitespace().next()? {
        "unlimited" => Some(u64::MAX),
        v => v.parse().ok(),
    }
}

/// A kernel CPU list (`1-3,5`) as CPU numbers; None if malformed.
pub fn parse_cpu_list(list: &str) -> Option<Vec<usize>> {
    let mut cpus = Vec::new();
    for part in list.trim().split(',').filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().ok()?, b.parse().ok()?);
                if a > b {
                    return None;
                }
                cpus.extend(a..=b);
            }
            None => cpus.push(part.parse().ok()?),
        }
    }
    Some(cpus)
}
