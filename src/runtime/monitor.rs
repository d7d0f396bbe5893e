//! `hvs monitor`: a read-only view of a running instance from another terminal. It attaches as
//! one more subscriber of the run's telemetry, plant, frame and estimate services (creating
//! none, cleaning up nothing: [`super::ports::Opening::Existing`]), prints `hvs run`'s status
//! line each second or redraws a small terminal view, and ends when the run does: once the run's
//! supervisor has let go of the instance lock and no control process publishes telemetry.

use std::io::Write;
use std::time::Duration;

use super::hang_watch::HangWatch;
use super::instance_lock;
use super::monitor_view::{self, Second, ViewState};
use super::ports::Opening;
use super::recorder::{Recorder, Recording};
use super::rt;
use super::status::StatusClock;
use super::{RuntimeError, RuntimeSetup};
use crate::config::Method;

/// How often the monitor looks for the run's services while it waits for them.
const ATTACH_POLL: Duration = Duration::from_millis(50);

/// How the monitor shows the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Display {
    /// One status line per second (a pipe, a log, `--plain`).
    Lines,
    /// The terminal view, redrawn each second.
    Terminal,
}

/// What the monitor saw.
#[derive(Debug, Clone, PartialEq)]
pub struct Seen {
    pub decisions: usize,
    /// Telemetry samples missing from the sequence while attached.
    pub lost: u64,
    /// Whether the run ended (false: the monitor was stopped by SIGINT/SIGTERM first).
    pub run_ended: bool,
}

/// Whether the run is still there: its supervisor holds the instance lock, or a control process
/// (run on its own, as the benches do) publishes telemetry.
fn run_is_live(instance: &str, recorder: &Recorder) -> bool {
    // The publisher count is a shared-memory read; /proc/locks only when it is 0.
    recorder.telemetry_publishers() > 0 || instance_lock::holder(instance).is_some()
}

/// Waits up to `wait_s` for the instance's telemetry service and attaches to it.
fn attach(rt_cfg: &RuntimeSetup, wait_s: f64) -> Result<Option<Recorder>, RuntimeError> {
    let t0 = rt::monotonic_ns();
    loop {
        if let Some(r) = Recorder::attach(rt_cfg)? {
            return Ok(Some(r));
        }
        if super::ports::take_stop_request() {
            return Ok(None);
        }
        if (rt::monotonic_ns() - t0) as f64 * 1e-9 > wait_s {
            return Err(RuntimeError::NothingToMonitor {
                instance: rt_cfg.rt.instance.clone(),
                waited_s: wait_s,
            });
        }
        std::thread::sleep(ATTACH_POLL);
    }
}

/// One second of the run: its status line, or the terminal view redrawn.
fn show(
    out: &mut dyn Write,
    display: Display,
    instance: &str,
    line: &str,
    view: &ViewState,
) -> std::io::Result<()> {
    match display {
        Display::Lines => writeln!(out, "{line}"),
        Display::Terminal => write!(
            out,
            "\x1b[H\x1b[2J{}",
            monitor_view::render(instance, line, view)
        ),
    }?;
    out.flush()
}

/// Follows the run of `rt_cfg`'s instance until it ends (or SIGINT/SIGTERM), writing to `out`.
pub fn monitor(
    rt_cfg: &RuntimeSetup,
    wait_s: f64,
    display: Display,
    out: &mut dyn Write,
) -> Result<Seen, RuntimeError> {
    let instance = rt_cfg.rt.instance.as_str();
    let io = |source| RuntimeError::Io {
        path: "(standard output)".into(),
        op: "write the monitor's view",
        source,
    };
    let Some(recorder) = attach(rt_cfg, wait_s)? else {
        return Ok(Seen {
            decisions: 0,
            lost: 0,
            run_ended: false,
        });
    };
    let mut watch = HangWatch::new(rt_cfg, Method::Hvs, Opening::Existing)?;
    writeln!(out, "monitor: attached to instance {instance}").map_err(io)?;
    let t0 = rt::monotonic_ns();
    let mut rec = Recording::new(rt_cfg.rt.plant.start_q_mm);
    let mut status = StatusClock::new(t0, rt_cfg);
    let mut view = ViewState::default();
    let (mut seen_live, mut counted) = (false, 0usize);
    let target = rt_cfg.rt.target_q_mm;
    let run_ended = loop {
        if !recorder.keep_running() {
            break false;
        }
        recorder.wait()?;
        recorder.drain(&mut rec)?;
        watch.check(rt::monotonic_ns(), |_| None)?;
        for r in &rec.rows[counted..] {
            view.count_latency_us(r.wake_latency_us);
        }
        counted = rec.rows.len();
        let now = rt::monotonic_ns();
        if status.due(now) {
            let line = status.line(now, &rec, &watch.take_counts());
            let newest = rec.rows.last();
            view.push_second(Second {
                method: newest.and_then(|r| r.applied),
                sad: newest.map_or(f64::NAN, |r| r.sad),
                error_mm: super::status::error_mm(rec.plant_q_mm, target),
            });
            show(out, display, instance, &line, &view).map_err(io)?;
        }
        let live = run_is_live(instance, &recorder);
        seen_live |= live;
        if seen_live && !live {
            break true;
        }
        if !seen_live && (now - t0) as f64 * 1e-9 > wait_s {
            // Services left by a run that is gone: nothing will come.
            return Err(RuntimeError::NothingToMonitor {
                instance: instance.to_string(),
                waited_s: wait_s,
            });
        }
    };
    recorder.drain(&mut rec)?;
    // The decisions before the monitor subscribed are not lost: it was not there.
    let before = rec.rows.first().map_or(0, |r| r.seq.saturating_sub(1));
    let seen = Seen {
        decisions: rec.rows.len(),
        lost: rec.lost - before,
        run_ended,
    };
    writeln!(
        out,
        "monitor: {} ({} decisions seen, {} lost)",
        if run_ended {
            "the run ended"
        } else {
            "detached"
        },
        seen.decisions,
        seen.lost
    )
    .map_err(io)?;
    Ok(seen)
}
