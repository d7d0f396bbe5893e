//! `hvs doctor`: is this PC ready for the real-time runtime? Each check reads the host's
//! `/proc`, `/sys`, `/dev` and `/etc` under a root (`/`, or a fake tree in tests) and gives a
//! verdict with what it found and, unless it passed, the fix (`docs/deploy.md` walks through
//! them).

use std::path::PathBuf;

use serde::Serialize;

mod devices;
mod host;
mod kernel;
mod privileges;

pub use self::host::{parse_cpu_list, Host, ProcessFacts};

/// The verdict of one check. FAIL: the runtime cannot meet its deadline or cannot start as
/// configured; WARN: it runs, with more latency or a manual step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Verdict {
    Pass,
    Warn,
    Fail,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Verdict::Pass => "PASS",
            Verdict::Warn => "WARN",
            Verdict::Fail => "FAIL",
        })
    }
}

/// One check's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    pub name: &'static str,
    pub verdict: Verdict,
    /// What the check found on this host.
    pub found: String,
    /// How to fix it (absent when it passed).
    pub fix: Option<String>,
}

impl Check {
    fn pass(name: &'static str, found: impl Into<String>) -> Self {
        Self {
            name,
            verdict: Verdict::Pass,
            found: found.into(),
            fix: None,
        }
    }

    fn warn(name: &'static str, found: impl Into<String>, fix: impl Into<String>) -> Self {
        Self {
            name,
            verdict: Verdict::Warn,
            found: found.into(),
            fix: Some(fix.into()),
        }
    }

    fn fail(name: &'static str, found: impl Into<String>, fix: impl Into<String>) -> Self {
        Self {
            name,
            verdict: Verdict::Fail,
            found: found.into(),
            fix: Some(fix.into()),
        }
    }
}

/// What the configuration asks of the host (from rt.toml and `rt-config/doctor.toml`).
#[derive(Debug, Clone, PartialEq)]
pub struct Needs {
    /// The control loop's CPU (`[control] cpu`).
    pub control_cpu: Option<usize>,
    /// The highest SCHED_FIFO priority of any process (0: none asked).
    pub fifo_priority: i32,
    /// Whether any process locks its memory.
    pub lock_memory: bool,
    /// Locked memory a process needs (bytes) when it locks it.
    pub memlock_bytes: u64,
    /// Whether control asks for `/dev/cpu_dma_latency` = 0.
    pub zero_dma_latency: bool,
    /// Shared memory the services of one instance need (bytes).
    pub shm_bytes: u64,
    /// The servo bus adapter (rt.toml's `[dynamixel] port` when the actuator is the bus).
    pub serial_port: Option<PathBuf>,
    /// The USB serial adapter's latency timer that keeps a bus cycle short (ms).
    pub latency_timer_ms: u32,
}

/// What the iceoryx2 runtime reports about this host (counted by `hvs::runtime`, so that this
/// module needs no IPC).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IpcCensus {
    /// Nodes whose process died and whose resources are still there.
    pub dead_nodes: usize,
}

/// Every check, in the order a lab fixes them: kernel, privileges, CPUs, devices.
/// `census` is None where the IPC state was not read (a fake root).
pub fn checks(host: &Host, needs: &Needs, census: Option<IpcCensus>) -> Vec<Check> {
    let facts = host.process_facts();
    vec![
        kernel::preempt_rt(host),
        privileges::sched_fifo(&facts, needs),
        privileges::memlock(&facts, needs),
        kernel::isolated_cpus(host, needs),
        kernel::cpu_governor(host, needs),
        kernel::smt_siblings(host, needs),
        privileges::cpu_dma_latency(host, &facts, needs),
        kernel::irqbalance(host),
        devices::dev_shm(host, needs),
        devices::stale_ipc(census),
        devices::camera(host, &facts),
        devices::serial(host, &facts, needs),
        devices::cyclictest(host),
    ]
}

/// Whether nothing failed (`hvs doctor`'s exit status).
pub fn ready(checks: &[Check]) -> bool {
    checks.iter().all(|c| c.verdict != Verdict::Fail)
}
