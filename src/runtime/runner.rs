//! The runners, one per scheduling kind: [`periodic`] (plant, servo bridge, rendered or replayed
//! camera, control), [`self_paced`] (a camera that blocks until its next frame), [`on_samples`]
//! (the estimators, woken by each frame) and [`on_line`] (the emulated servos, woken by bytes on
//! the serial line or by their own next due time). A runner owns the loop, the stop signal
//! (SIGINT/SIGTERM, read without a system call) and the count of activations; its `step` is the
//! process's glue, which takes the inputs from the ports into the task and the task's outputs
//! out. Set-up happens before a runner is called and tear-down after it returns.

use std::time::Duration;

use super::ports::{self, Listen, Sample, Sub, ZeroCopySend};
use super::rt;

/// What a step tells its runner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    /// The source has nothing more (the end of a replay): the loop ends.
    Stop,
}

/// One activation of a periodic task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Activations before this one.
    pub cycle: u64,
    /// When it woke (CLOCK_MONOTONIC) and how late, counted from the slot it was due at (after
    /// an overrun the skipped periods count, as the work they delayed does).
    pub woke_ns: u64,
    pub late_ns: u64,
    /// When the next activation is due: a step's work must end before it.
    pub next_ns: u64,
}

/// A periodic schedule on CLOCK_MONOTONIC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    pub period_ns: u64,
    /// Sleep until this long before each wake-up, then spin on the clock (0: sleep only).
    pub spin_ns: u64,
    /// Wake at whole periods of CLOCK_MONOTONIC plus this phase (None: a period after start).
    pub phase_ns: Option<u64>,
}

impl Schedule {
    /// Every `period_ns`, sleeping only.
    pub fn every(period_ns: u64) -> Self {
        Self {
            period_ns,
            spin_ns: 0,
            phase_ns: None,
        }
    }
}

/// How long a runner runs, besides until SIGINT/SIGTERM.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Until {
    Stopped,
    /// This many activations.
    Count(u64),
    /// Until this time (CLOCK_MONOTONIC ns).
    Time(u64),
}

impl From<Option<u64>> for Until {
    /// `--cycles N` and the like: N activations, or until stopped.
    fn from(max: Option<u64>) -> Self {
        max.map_or(Self::Stopped, Self::Count)
    }
}

/// Why a runner's loop goes on: no stop request, and its [`Until`] not reached.
struct Running {
    until: Until,
    stop_requested: bool,
}

impl Running {
    fn new(until: Until) -> Self {
        Self {
            until,
            stop_requested: false,
        }
    }

    fn goes_on(&mut self, done: u64, now_ns: u64) -> bool {
        self.stop_requested = self.stop_requested || ports::take_stop_request();
        !self.stop_requested
            && match self.until {
                Until::Stopped => true,
                Until::Count(n) => done < n,
                Until::Time(t_ns) => now_ns < t_ns,
            }
    }
}

/// Runs `step` on an absolute wake-up every period until a step says [`Flow::Stop`], `until`
/// or SIGINT/SIGTERM. Missed periods are skipped. The loop itself allocates nothing and makes
/// no system call but the sleep and one clock read per cycle. Returns the activations run.
pub fn periodic<E>(
    schedule: Schedule,
    until: impl Into<Until>,
    mut step: impl FnMut(Tick) -> Result<Flow, E>,
) -> Result<u64, E> {
    let mut now = rt::monotonic_ns();
    let mut clock = match schedule.phase_ns {
        Some(phase_ns) => rt::Periodic::aligned(now, schedule.period_ns, phase_ns),
        None => rt::Periodic::new(now, schedule.period_ns),
    };
    let mut running = Running::new(until.into());
    let mut cycle = 0u64;
    while running.goes_on(cycle, now) {
        let woke_ns = rt::wait_until_ns(clock.next_ns(), schedule.spin_ns);
        let late_ns = woke_ns.saturating_sub(clock.due_ns());
        let tick = Tick {
            cycle,
            woke_ns,
            late_ns,
            next_ns: clock.next_ns() + schedule.period_ns,
        };
        let flow = step(tick)?;
        cycle += 1;
        if flow == Flow::Stop {
            break;
        }
        // One clock read per cycle serves the schedule and the time limit.
        now = rt::monotonic_ns();
        clock.advance(now);
    }
    Ok(cycle)
}

/// Runs `step` back to back (each blocks in its source until the next frame) until a step
/// says [`Flow::Stop`], `until` or SIGINT/SIGTERM. Returns the activations run.
pub fn self_paced<E>(
    until: impl Into<Until>,
    mut step: impl FnMut(u64) -> Result<Flow, E>,
) -> Result<u64, E> {
    let mut running = Running::new(until.into());
    let mut n = 0u64;
    while running.goes_on(n, rt::monotonic_ns()) {
        let flow = step(n)?;
        n += 1;
        if flow == Flow::Stop {
            break;
        }
    }
    Ok(n)
}

/// Runs `step` on every sample of `sub`, sleeping on `wakeup` (the topic's event) while there is
/// none; `step` returns whether the sample counts as an activation (a refused one does not).
/// Ends at `until` (counted activations) or SIGINT/SIGTERM (noticed within `wakeup_timeout`).
/// Returns the activations counted.
pub fn on_samples<T, E>(
    sub: &Sub<T>,
    wakeup: &Listen,
    wakeup_timeout: Duration,
    until: impl Into<Until>,
    mut step: impl FnMut(Sample<T>) -> Result<bool, E>,
) -> Result<u64, E>
where
    T: ZeroCopySend + core::fmt::Debug + 'static,
    E: From<ports::IpcError>,
{
    let mut running = Running::new(until.into());
    let mut counted = 0u64;
    while running.goes_on(counted, rt::monotonic_ns()) {
        match sub.receive()? {
            Some(sample) => counted += u64::from(step(sample)?),
            // The timeout keeps SIGINT/SIGTERM prompt.
            None => wakeup.wait(wakeup_timeout)?,
        }
    }
    Ok(counted)
}

/// What an [`on_line`] step asks for next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LineWait {
    /// Activations counted by this step (a plant cycle counts; a packet alone does not).
    pub counted: u64,
    /// When the step has work due again if no byte comes (CLOCK_MONOTONIC).
    pub next_due_ns: u64,
}

/// Runs `step(bytes)` with whatever `read` got (nothing when it timed out), reading again until
/// the step's next due time or `idle` at the most. Ends at `until` (counted activations) or
/// SIGINT/SIGTERM. Returns the activations counted.
pub fn on_line<E>(
    idle: Duration,
    until: impl Into<Until>,
    mut read: impl FnMut(&mut [u8], Duration) -> Result<usize, E>,
    mut step: impl FnMut(&[u8]) -> Result<LineWait, E>,
) -> Result<u64, E> {
    let mut running = Running::new(until.into());
    let mut counted = 0u64;
    let mut chunk = [0u8; 512];
    let mut got = 0usize;
    while running.goes_on(counted, rt::monotonic_ns()) {
        let wait = step(&chunk[..got])?;
        counted += wait.counted;
        let timeout = Duration::from_nanos(wait.next_due_ns.saturating_sub(rt::monotonic_ns()));
        got = read(&mut chunk, timeout.min(idle))?;
    }
    Ok(counted)
}
