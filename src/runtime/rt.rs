//! Real-time setup and timing of the runtime's processes (DESIGN.md "Real-time runtime"):
//! `mlockall`, SCHED_FIFO priority and CPU affinity from `rt-config/rt.toml`, absolute-time
//! periodic wake-ups (`clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`), and a preallocated
//! latency histogram. Without the privileges the process runs best-effort and says so once.

use crate::config::SchedConfig;

/// What the setup achieved; `best_effort` lists what could not be had.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtStatus {
    pub memory_locked: bool,
    pub zero_dma_latency: bool,
    pub fifo_priority: Option<i32>,
    pub cpu: Option<usize>,
    pub best_effort: Vec<String>,
}

impl RtStatus {
    /// One line for the log.
    pub fn describe(&self) -> String {
        let mut s = format!(
            "memory locked: {}, zero DMA latency: {}, SCHED_FIFO: {}, CPU: {}",
            self.memory_locked,
            self.zero_dma_latency,
            self.fifo_priority
                .map_or_else(|| "no".to_string(), |p| format!("priority {p}")),
            self.cpu
                .map_or_else(|| "any".to_string(), |c| c.to_string())
        );
        if !self.best_effort.is_empty() {
            s.push_str(&format!(
                "; timing is BEST-EFFORT ({})",
                self.best_effort.join("; ")
            ));
        }
        s
    }
}

fn os_error(what: &str) -> String {
    format!("{what}: {}", std::io::Error::last_os_error())
}

/// Applies `cfg` to the calling thread and process; never fails, reports what it could not do.
pub fn setup(cfg: &SchedConfig) -> RtStatus {
    let mut status = RtStatus::default();
    if cfg.zero_dma_latency {
        match hold_zero_dma_latency() {
            Ok(()) => status.zero_dma_latency = true,
            Err(e) => status
                .best_effort
                .push(format!("/dev/cpu_dma_latency: {e}")),
        }
    }
    if cfg.lock_memory {
        // SAFETY: plain syscall with constant flags.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
            status.memory_locked = true;
        } else {
            status.best_effort.push(os_error("mlockall"));
        }
    }
    if let Some(cpu) = cfg.cpu {
        // SAFETY: cpu_set_t is plain data; CPU_SET indexes within it (checked below).
        unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            if cpu < 8 * core::mem::size_of::<libc::cpu_set_t>() {
                libc::CPU_SET(cpu, &mut set);
                if libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                    status.cpu = Some(cpu);
                } else {
                    status
                        .best_effort
                        .push(os_error(&format!("pin to CPU {cpu}")));
                }
            } else {
                status
                    .best_effort
                    .push(format!("CPU {cpu} is beyond the CPU set"));
            }
        }
    }
    if cfg.fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: cfg.fifo_priority,
        };
        // SAFETY: valid pointer to an initialised sched_param.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            status.fifo_priority = Some(cfg.fifo_priority);
        } else {
            status.best_effort.push(os_error(&format!(
                "SCHED_FIFO priority {}",
                cfg.fifo_priority
            )));
        }
    }
    status
}

/// Why a helper thread could not keep off a CPU.
#[derive(Debug, thiserror::Error)]
pub enum AffinityError {
    #[error("CPU {cpu} is beyond the CPU set")]
    BeyondSet { cpu: usize },
    #[error("CPU {cpu} is the only CPU this thread may use")]
    OnlyCpu { cpu: usize },
    #[error("{call} failed")]
    Syscall {
        call: &'static str,
        #[source]
        source: std::io::Error,
    },
}

/// Takes `cpu` out of the calling thread's CPU set (for helper threads of a real-time process,
/// kept off the real-time loop's CPU). Refuses to leave the thread no CPU.
pub fn avoid_cpu(cpu: usize) -> Result<(), AffinityError> {
    let syscall = |call| AffinityError::Syscall {
        call,
        source: std::io::Error::last_os_error(),
    };
    // SAFETY: cpu_set_t is plain data; CPU_CLR/CPU_COUNT index within it (checked first).
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        let size = core::mem::size_of::<libc::cpu_set_t>();
        if cpu >= 8 * size {
            return Err(AffinityError::BeyondSet { cpu });
        }
        if libc::sched_getaffinity(0, size, &mut set) != 0 {
            return Err(syscall("sched_getaffinity"));
        }
        libc::CPU_CLR(cpu, &mut set);
        if libc::CPU_COUNT(&set) == 0 {
            return Err(AffinityError::OnlyCpu { cpu });
        }
        if libc::sched_setaffinity(0, size, &set) != 0 {
            return Err(syscall("sched_setaffinity"));
        }
    }
    Ok(())
}

/// The PM QoS request stays in force while the file is open: keep it for the process's life.
fn hold_zero_dma_latency() -> std::io::Result<()> {
    use std::io::Write;
    static HELD: std::sync::OnceLock<std::fs::File> = std::sync::OnceLock::new();
    if HELD.get().is_some() {
        return Ok(());
    }
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")?;
    f.write_all(&0i32.to_ne_bytes())?;
    let _ = HELD.set(f);
    Ok(())
}

/// The calling thread's scheduling policy and priority (for tests and logs).
/// Puts the calling thread back on the default scheduler (a helper thread of the real-time
/// process must not inherit its SCHED_FIFO priority). Returns whether it worked.
pub fn best_effort_thread() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler(2) on the calling thread with a valid parameter.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) == 0 }
}

pub fn current_policy() -> (i32, i32) {
    // SAFETY: plain syscalls on the calling thread.
    unsafe {
        let policy = libc::sched_getscheduler(0);
        let mut param = libc::sched_param { sched_priority: 0 };
        libc::sched_getparam(0, &mut param);
        (policy, param.sched_priority)
    }
}

/// CLOCK_MONOTONIC in nanoseconds.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Waits until `t_ns` (CLOCK_MONOTONIC): sleeps until `spin_ns` before it, then spins on the
/// clock. Returns the monotonic time read at the end (>= `t_ns`).
pub fn wait_until_ns(t_ns: u64, spin_ns: u64) -> u64 {
    if spin_ns > 0 {
        sleep_until_ns(t_ns.saturating_sub(spin_ns));
        loop {
            let now = monotonic_ns();
            if now >= t_ns {
                return now;
            }
            core::hint::spin_loop();
        }
    }
    sleep_until_ns(t_ns);
    monotonic_ns()
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `t_ns` (returns at once if it has passed).
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// A fixed-rate schedule of absolute wake-up times.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Periodic {
    pub period_ns: u64,
    next_ns: u64,
    /// Periods skipped by the last [`Periodic::advance`].
    missed: u64,
}

impl Periodic {
    /// First wake-up one period after `start_ns`.
    pub fn new(start_ns: u64, period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: start_ns + period_ns,
            missed: 0,
        }
    }

    /// First wake-up at the earliest time at least one period after `start_ns` that lies
    /// `phase_ns` after a whole multiple of the period.
    pub fn aligned(start_ns: u64, period_ns: u64, phase_ns: u64) -> Self {
        let earliest = start_ns + period_ns;
        let phase = phase_ns % period_ns;
        let base = earliest - earliest % period_ns + phase;
        let next_ns = if base >= earliest {
            base
        } else {
            base + period_ns
        };
        Self {
            period_ns,
            next_ns,
            missed: 0,
        }
    }

    /// The next wake-up time.
    pub fn next_ns(&self) -> u64 {
        self.next_ns
    }

    /// When the next wake-up was due: [`Periodic::next_ns`] less the periods the last advance
    /// skipped, so that a cycle after an overrun counts its lateness from the slot it missed
    /// (a stall inside a cycle is not hidden by the skip).
    pub fn due_ns(&self) -> u64 {
        self.next_ns - self.missed * self.period_ns
    }

    /// Moves to the following period; if `now_ns` is already past it (an overrun), skips the
    /// missed periods and returns how many were skipped.
    pub fn advance(&mut self, now_ns: u64) -> u64 {
        self.next_ns += self.period_ns;
        self.missed = if now_ns < self.next_ns {
            0
        } else {
            (now_ns - self.next_ns) / self.period_ns + 1
        };
        self.next_ns += self.missed * self.period_ns;
        self.missed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn periodic_skips_missed_periods() {
        let mut p = Periodic::new(0, 1_000);
        assert_eq!(p.next_ns(), 1_000);
        assert_eq!(p.advance(1_100), 0);
        assert_eq!(p.next_ns(), 2_000);
        // Woken at 5.5 periods: 2, 3, 4, 5 were missed... next is 6.
        assert_eq!(p.advance(5_500), 3);
        assert_eq!(p.next_ns(), 6_000);
        // The slot missed first: a cycle woken at 6_000 is 3_000 late.
        assert_eq!(p.due_ns(), 3_000);
        assert_eq!(p.advance(6_100), 0);
        assert_eq!(p.due_ns(), p.next_ns());
    }

    #[test]
    fn aligned_periodic_keeps_its_phase_at_least_a_period_ahead() {
        // Start 3_400 ns, period 1_000, phase 50: earliest 4_400, so 5_050.
        let mut p = Periodic::aligned(3_400, 1_000, 50);
        assert_eq!(p.next_ns(), 5_050);
        assert_eq!(p.advance(5_060), 0);
        assert_eq!(p.next_ns(), 6_050);
        // Exactly on phase: the earliest time itself.
        assert_eq!(Periodic::aligned(3_050, 1_000, 50).next_ns(), 4_050);
        // Just past it: the next one.
        assert_eq!(Periodic::aligned(3_051, 1_000, 50).next_ns(), 5_050);
        // A phase of a period or more wraps.
        assert_eq!(Periodic::aligned(3_400, 1_000, 1_050).next_ns(), 5_050);
        for start in [0u64, 1, 999, 123_456_789] {
            let q = Periodic::aligned(start, 1_000_000, 20_000);
            assert_eq!(q.next_ns() % 1_000_000, 20_000);
            assert!(q.next_ns() >= start + 1_000_000 && q.next_ns() < start + 2_000_000);
        }
    }

    #[test]
    fn sleep_until_is_absolute() {
        let t0 = monotonic_ns();
        sleep_until_ns(t0 + 2_000_000);
        assert!(monotonic_ns() >= t0 + 2_000_000);
        // A past deadline returns at once.
        sleep_until_ns(t0);
    }

    #[test]
    fn best_effort_setup_reports_instead_of_failing() {
        let status = setup(&SchedConfig {
            spin_us: 0,
            phase_us: None,
            fifo_priority: 0,
            cpu: None,
            lock_memory: false,
            zero_dma_latency: false,
        });
        assert!(status.best_effort.is_empty());
        assert!(status.describe().contains("SCHED_FIFO: no"));
    }

    fn allowed_cpus() -> Vec<usize> {
        // SAFETY: plain data out-parameter of the right size.
        unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            assert_eq!(
                libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set),
                0
            );
            (0..8 * core::mem::size_of::<libc::cpu_set_t>())
                .filter(|&c| libc::CPU_ISSET(c, &set))
                .collect()
        }
    }

    #[test]
    fn avoid_cpu_takes_one_cpu_out_and_never_the_last() {
        // In a thread of its own: affinity is per thread.
        std::thread::spawn(|| {
            let before = allowed_cpus();
            let first = before[0];
            if before.len() > 1 {
                avoid_cpu(first).unwrap();
                let after = allowed_cpus();
                assert!(!after.contains(&first));
                assert_eq!(after.len(), before.len() - 1);
            }
            // Down to one CPU: taking it out as well is refused and changes nothing.
            let left = allowed_cpus();
            for &c in &left[1..] {
                avoid_cpu(c).unwrap();
            }
            let only = allowed_cpus();
            assert_eq!(only.len(), 1);
            assert!(avoid_cpu(only[0])
                .unwrap_err()
                .to_string()
                .contains("only CPU"));
            assert_eq!(allowed_cpus(), only);
            assert!(avoid_cpu(usize::MAX)
                .unwrap_err()
                .to_string()
                .contains("beyond"));
        })
        .join()
        .unwrap();
    }
}
