//! What this user may do: SCHED_FIFO, memory locking, the PM QoS request.

use super::host::{CAP_IPC_LOCK, CAP_SYS_NICE};
use super::{Check, Host, Needs, ProcessFacts};

const UNIT: &str = "rt-config/deploy/hvs.service";

/// SCHED_FIFO at the configured priority: root, CAP_SYS_NICE, or RLIMIT_RTPRIO high enough.
pub fn sched_fifo(facts: &ProcessFacts, needs: &Needs) -> Check {
    let name = "sched-fifo";
    let want = needs.fifo_priority;
    if want <= 0 {
        return Check::pass(name, "no process asks for SCHED_FIFO");
    }
    if facts.is_root() {
        return Check::pass(name, format!("priority {want} allowed: running as root"));
    }
    if facts.has_cap(CAP_SYS_NICE) {
        return Check::pass(name, format!("priority {want} allowed: CAP_SYS_NICE"));
    }
    let limit = facts.rtprio_limit.unwrap_or(0);
    if limit >= want as u64 {
        return Check::pass(
            name,
            format!("priority {want} allowed: rtprio limit {limit}"),
        );
    }
    Check::fail(
        name,
        format!("priority {want} refused: rtprio limit {limit}, no CAP_SYS_NICE"),
        format!("run under {UNIT} (LimitRTPRIO=99, AmbientCapabilities=CAP_SYS_NICE) or add `@realtime - rtprio 99` to /etc/security/limits.d/ and the user to group realtime"),
    )
}

/// Locking the memory (mlockall): root, CAP_IPC_LOCK, or RLIMIT_MEMLOCK high enough.
pub fn memlock(facts: &ProcessFacts, needs: &Needs) -> Check {
    let name = "memlock";
    if !needs.lock_memory {
        return Check::pass(name, "no process locks its memory");
    }
    if facts.is_root() {
        return Check::pass(name, "mlockall allowed: running as root");
    }
    if facts.has_cap(CAP_IPC_LOCK) {
        return Check::pass(name, "mlockall allowed: CAP_IPC_LOCK");
    }
    let need_mib = needs.memlock_bytes >> 20;
    match facts.memlock_limit_bytes {
        Some(u64::MAX) => Check::pass(name, "memlock limit unlimited"),
        Some(l) if l >= needs.memlock_bytes => Check::pass(
            name,
            format!("memlock limit {} MiB >= {need_mib} MiB", l >> 20),
        ),
        limit => Check::fail(
            name,
            format!(
                "memlock limit {} (need {need_mib} MiB), no CAP_IPC_LOCK: mlockall fails and the loop may page-fault",
                limit.map_or("unreadable".to_string(), |l| format!("{} KiB", l >> 10))
            ),
            format!("run under {UNIT} (LimitMEMLOCK=infinity, AmbientCapabilities=CAP_IPC_LOCK) or add `@realtime - memlock unlimited` to /etc/security/limits.d/"),
        ),
    }
}

/// `/dev/cpu_dma_latency` writable, so that control can keep the CPUs out of deep idle states.
pub fn cpu_dma_latency(host: &Host, facts: &ProcessFacts, needs: &Needs) -> Check {
    let name = "cpu-dma-latency";
    if !needs.zero_dma_latency {
        return Check::pass(name, "not requested ([control] zero_dma_latency = false)");
    }
    let path = host.path("/dev/cpu_dma_latency");
    match std::fs::metadata(&path) {
        Err(_) => Check::warn(
            name,
            "/dev/cpu_dma_latency absent",
            "a kernel with PM QoS (CONFIG_CPU_IDLE); or keep deep idle states off with processor.max_cstate=1 on the kernel command line",
        ),
        Ok(meta) if facts.may_read_write(&meta) => {
            Check::pass(name, "/dev/cpu_dma_latency writable")
        }
        Ok(_) => Check::warn(
            name,
            "/dev/cpu_dma_latency not writable by this user: the idle states stay on",
            "install rt-config/deploy/99-hvs.rules (it gives the group realtime write access)",
        ),
    }
}
