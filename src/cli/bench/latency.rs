//! `hvs bench latency`: the control loop's wake-up latency against cyclictest, side by side on
//! one CPU, idle and with the other CPU loaded, with the A/A control and the pairing of late
//! wake-ups in time ([`super::sampler`], [`super::cyclictest`]), then the end-to-end capture ->
//! command latency of a real `hvs run`.

use std::path::PathBuf;
use std::process::Child;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use hvs::config::{period_ns, Method, SchedConfig};
use hvs::io::report;
use hvs::runtime::control::{ControlLoop, LoopTiming, LATE_CYCLES_KEPT};
use hvs::runtime::runner::Until;
use hvs::runtime::{rt, RuntimeSetup};
use serde_json::{json, Value};

use super::cyclictest::{self, Wake};
use super::mcap_load::McapLoad;
use super::sampler::{
    cyclictest_aa, ensure_tools, secaligned_start_ns, AaRun, CtPlace, Cyclictest, Pairing, Sampled,
    CYCLICTEST_CHECK_AFTER, CYCLICTEST_LEAD_NS, HELPER_LIMIT_EXTRA_S, NS_PER_S,
};
use crate::cli::default_jobs;

/// How long the load generator runs before a loaded phase starts.
const LOAD_SETTLE: Duration = Duration::from_millis(500);

/// Control-loop wake-up latency at control_rate_hz against cyclictest (rt-tests, installed
/// with apt if missing) running at the same time on the same CPU, one FIFO priority above
/// ours, idle and with the other core loaded (stress-ng): p50/p99/p99.9/max, late cycles and
/// the ratio, each late wake-up paired in time with the other's, and an A/A control (a second
/// cyclictest in our place); then the end-to-end latency capture -> command per method from
/// a real `hvs run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, default_value = "rt-config/rt.toml")]
    pub config: PathBuf,
    /// Seconds per phase (idle, loaded); ours and cyclictest run side by side, so the VM's
    /// stalls hit both alike.
    #[arg(long, default_value_t = 60.0)]
    pub duration_s: f64,
    /// Seconds of `hvs run` (HVS, all processes) for the end-to-end latency; 0 skips it.
    #[arg(long, default_value_t = 15.0)]
    pub end_to_end_s: f64,
    /// Write the figures (and the environment) as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Skip the A/A control: after each phase, a second cyclictest in our loop's place
    /// (its priority and phase) beside the first, which shows how far two identical
    /// samplers of the same machine differ in late cycles.
    #[arg(long)]
    pub no_aa: bool,
    /// Attach `hvs monitor` (another process, one more telemetry subscriber) to the loop while
    /// it is measured: the figures with and without it show whether an observer costs the loop.
    #[arg(long)]
    pub with_monitor: bool,
    /// Write an MCAP recording while the loop is measured, as `hvs run --mcap` does (`hvs
    /// capture` rendering frames at camera rate, the supervisor's recorder writing them and
    /// every decision): the figures with and without it show whether recording costs the loop.
    #[arg(long)]
    pub with_mcap: bool,
}

/// What every phase of the bench shares: the runtime, the CPUs, the samplers' places.
struct Bench {
    runtime: RuntimeSetup,
    sched: SchedConfig,
    duration_s: f64,
    aa_control: bool,
    period_us: u64,
    /// Woken later than one period (whole microseconds).
    late_ns: u64,
    cpus: usize,
    loop_cpu: usize,
    other_cpu: usize,
    /// cyclictest's measuring thread on our loop's CPU, its main thread (which prints) off it,
    /// as our own helper threads.
    place: CtPlace,
    /// cyclictest one priority above our loop, so our loop (and its spin) can never delay it;
    /// it can delay ours. It starts first and stops last, so it sees every stall ours sees.
    ct_prio: i32,
    /// With rt.toml's control.phase_us, cyclictest wakes on whole periods and ours that phase
    /// later: a VM stall then delays both at nearly the same instant, and only a stall that
    /// begins or ends within the phase counts as late for one of them alone.
    aligned: bool,
    /// rt.toml, for the monitor.
    config: PathBuf,
    with_monitor: bool,
    with_mcap: bool,
}

impl Bench {
    fn new(args: &Args) -> Result<Self> {
        let mut runtime = RuntimeSetup::load(&args.config)?;
        runtime.rt.instance = format!("bench-latency-{}", std::process::id());
        let sched = runtime.rt.control;
        let period_us = (1e6 / runtime.rt.control_rate_hz).round() as u64;
        let cpus = default_jobs();
        let loop_cpu = sched.cpu.unwrap_or(cpus.saturating_sub(1));
        let other_cpu = if loop_cpu == 0 { 1 } else { 0 };
        let ct_prio = if sched.fifo_priority > 0 {
            (sched.fifo_priority + 1).min(99)
        } else {
            0
        };
        let aligned = sched.phase_us.is_some()
            && (NS_PER_S / 1_000).is_multiple_of(period_us)
            && period_ns(runtime.rt.control_rate_hz) == period_us * 1_000;
        if sched.phase_us.is_some() && !aligned {
            println!("note: a {period_us} us period does not divide a second; cyclictest runs at its own phase");
        }
        Ok(Self {
            runtime,
            sched,
            duration_s: args.duration_s,
            aa_control: !args.no_aa,
            period_us,
            late_ns: (period_us + 1) * 1_000,
            cpus,
            loop_cpu,
            other_cpu,
            place: CtPlace {
                period_us,
                cpu: loop_cpu,
                main_cpu: other_cpu,
                prio: 0,
                aligned_offset_us: None,
            },
            ct_prio,
            aligned,
            config: args.config.clone(),
            with_monitor: args.with_monitor,
            with_mcap: args.with_mcap,
        })
    }

    /// cyclictest's place beside our loop.
    fn ct_place(&self) -> CtPlace {
        CtPlace {
            prio: self.ct_prio,
            aligned_offset_us: self.aligned.then_some(0),
            ..self.place
        }
    }

    /// stress-ng on the other CPU for a loaded phase, with its own time limit in case the
    /// bench dies: both windows (ours, the A/A control) and their start-ups.
    fn start_load(&self) -> Result<Child> {
        let limit_s = (2.0 * self.duration_s).ceil() as u64 + HELPER_LIMIT_EXTRA_S;
        let child = std::process::Command::new("stress-ng")
            .args(["--cpu", "1", "--taskset", &self.other_cpu.to_string()])
            .args(["--timeout", &format!("{limit_s}s")])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .context("starting stress-ng")?;
        std::thread::sleep(LOAD_SETTLE);
        Ok(child)
    }

    fn announce(&self, phase: &str) {
        println!(
            "{phase}: control loop (FIFO {}) and cyclictest (FIFO {}) side by side on CPU {} at {} Hz for {} s{} ...",
            self.sched.fifo_priority,
            self.ct_prio,
            self.loop_cpu,
            self.runtime.rt.control_rate_hz,
            self.duration_s,
            match (self.aligned, self.sched.phase_us) {
                (true, Some(p)) => format!(", ours {p} us after cyclictest's wake-ups"),
                _ => String::new(),
            }
        );
    }

    /// Our loop and cyclictest side by side for one window, then (by default) the A/A pair.
    fn measure(&self, phase: &str) -> Result<Measured> {
        let start_ns = if self.aligned {
            secaligned_start_ns()
        } else {
            // Its own phase: it is up well within half a second.
            rt::monotonic_ns() + NS_PER_S / 2
        };
        // A time limit well past our window, in case we die without stopping it.
        let limit_s = self.duration_s.ceil() as u64 + HELPER_LIMIT_EXTRA_S;
        let mut ct = Cyclictest::start(&self.ct_place(), limit_s)?;
        std::thread::sleep(CYCLICTEST_CHECK_AFTER);
        ct.check_running()?;
        let monitor = self
            .with_monitor
            .then(|| self.start_monitor())
            .transpose()?;
        let mcap_path = std::env::temp_dir().join(format!("{}.mcap", self.runtime.rt.instance));
        let mcap = (self.with_mcap)
            .then(|| McapLoad::start(&self.runtime, &self.config, &mcap_path))
            .transpose()?;
        let run = measure_control_latency(
            &self.runtime,
            self.duration_s,
            Some(start_ns + CYCLICTEST_LEAD_NS),
        );
        let ct = ct.finish();
        if let Some(m) = monitor {
            end_monitor(m)?;
        }
        let mcap = mcap.map(McapLoad::finish).transpose()?;
        // Our loop's error first: it is the cause if both failed.
        let (run, ct) = (run?, ct?);
        let aa = match (self.aa_control && self.aligned, self.sched.phase_us) {
            (true, Some(phase_us)) => Some(self.aa(phase, phase_us)?),
            _ => None,
        };
        Ok(Measured {
            start_ns,
            run,
            ct,
            aa,
            mcap,
        })
    }

    /// `hvs monitor` of the bench's instance: it attaches once the loop's telemetry service
    /// exists and ends when the loop does.
    fn start_monitor(&self) -> Result<Child> {
        let exe = std::env::current_exe().context("finding the hvs executable")?;
        std::process::Command::new(exe)
            .args(["monitor", "--plain", "--wait-s", "20"])
            .args(["--instance", &self.runtime.rt.instance])
            .arg("--config")
            .arg(&self.config)
            .stdout(std::process::Stdio::null())
            .spawn()
            .context("starting hvs monitor")
    }

    /// The A/A control: cyclictest in our loop's place beside cyclictest.
    fn aa(&self, phase: &str, phase_us: u32) -> Result<AaRun> {
        println!(
            "{phase}: A/A control, cyclictest in our loop's place (FIFO {}, {phase_us} us after the first) beside cyclictest (FIFO {}) for {} s ...",
            self.sched.fifo_priority, self.ct_prio, self.duration_s
        );
        let ours = CtPlace {
            prio: self.sched.fifo_priority,
            aligned_offset_us: Some(u64::from(phase_us)),
            ..self.place
        };
        cyclictest_aa(&self.ct_place(), &ours, self.duration_s, self.late_ns)
    }

    /// One phase: measured with the load it names, reported and printed.
    fn phase(&self, phase: &str) -> Result<Value> {
        let load = (phase == "loaded").then(|| self.start_load()).transpose()?;
        self.announce(phase);
        let measured = self.measure(phase);
        if let Some(mut l) = load {
            let _ = l.kill();
            let _ = l.wait();
        }
        Ok(self.report_phase(phase, &measured?))
    }

    /// The phase's JSON, with its figures printed.
    fn report_phase(&self, phase: &str, m: &Measured) -> Value {
        let ours = &m.run.wake;
        let timing = &m.run.timing;
        if m.ct.histogram.count() < ours.count() {
            println!(
                "note: cyclictest ran {} cycles, fewer than our {}: it did not cover all of our window",
                m.ct.histogram.count(),
                ours.count()
            );
        }
        let (o, c) = (
            Sampled::of(ours, self.late_ns),
            Sampled::of(&m.ct.histogram, self.late_ns),
        );
        // Our late cycles against cyclictest's wake-ups laid out in time (its schedule is known
        // only when it is second-aligned).
        let pairing = self.ct_place().timeline(m.start_ns, &m.ct).map(|ct_wakes| {
            let ours_late: Vec<Wake> = timing.late_cycles_at.iter().map(Into::into).collect();
            Pairing::of(&ours_late, &ct_wakes, self.late_ns, m.run.window_ns)
        });
        if timing.late_cycles_at.len() == LATE_CYCLES_KEPT {
            println!(
                "note: only our first {LATE_CYCLES_KEPT} late cycles are kept for the pairing"
            );
        }
        let (mut ours_json, mut ct_json) = (o.json(), c.json());
        ours_json["late_cycles_at"] = json!(timing.late_cycles_at);
        ours_json["cycle_time_us"] = json!(timing.cycle_time_us);
        ours_json["rt_status"] = json!(timing.rt_status);
        ours_json["histogram_us"] = json!(ours.nonzero_bins());
        ct_json["histogram_us"] = json!(m.ct.histogram.nonzero_bins());
        let aa = m.aa.as_ref().map(|r| {
            (
                Sampled::of(&r.first.histogram, self.late_ns),
                Sampled::of(&r.second.histogram, self.late_ns),
                r.pairing,
            )
        });
        print_phase(
            phase,
            &o,
            &c,
            &timing.rt_status,
            pairing.as_ref(),
            aa.as_ref(),
        );
        json!({
            "phase": phase,
            "ours": ours_json,
            "cyclictest": ct_json,
            "ratio_p99": o.latency.p99 / c.latency.p99,
            "mcap_recording": m.mcap,
            // a: ours, b: cyclictest.
            "late_pairing": pairing,
            "aa_control": aa.as_ref().map(|(f, s, p)| json!({
                "cyclictest": f.json(),
                "cyclictest_in_our_place": s.json(),
                "ratio_p99": s.latency.p99 / f.latency.p99,
                // a: cyclictest in our place, b: cyclictest.
                "late_pairing": p,
            })),
        })
    }

    /// The machine and the set-up, recorded with the figures.
    fn environment(&self) -> Value {
        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
        let version = std::fs::read_to_string("/proc/version").unwrap_or_default();
        json!({
            "kernel": kernel.trim(),
            "version": version.trim(),
            "preempt_rt": version.contains("PREEMPT_RT"),
            "cpus": self.cpus,
            "loop_cpu": self.loop_cpu,
            "fifo_priority": self.sched.fifo_priority,
            "period_us": self.period_us,
            "duration_s": self.duration_s,
            "side_by_side": true,
            "phase_us_after_cyclictest": if self.aligned { self.sched.phase_us } else { None },
            "cyclictest_priority": self.ct_prio,
            "with_monitor": self.with_monitor,
            "with_mcap": self.with_mcap,
        })
    }
}

/// What one phase measured.
struct Measured {
    start_ns: u64,
    run: LatencyRun,
    ct: cyclictest::Output,
    aa: Option<AaRun>,
    /// What the MCAP recording beside the loop holds (`--with-mcap`).
    mcap: Option<Value>,
}

fn print_phase(
    phase: &str,
    o: &Sampled,
    c: &Sampled,
    rt_status: &str,
    pairing: Option<&Pairing>,
    aa: Option<&(Sampled, Sampled, Pairing)>,
) {
    o.print(phase, "ours");
    c.print(phase, "cyclictest");
    println!(
        "{phase:>6}  ratio ours / cyclictest: p99 {:.2}x, p99.9 {:.2}x, late cycles {} vs {}  ({rt_status})",
        o.latency.p99 / c.latency.p99,
        o.latency.p999 / c.latency.p999,
        o.late,
        c.late,
    );
    if let Some(p) = pairing {
        p.print(phase, "ours", "cyclictest");
    }
    if let Some((f, s, p)) = aa {
        s.print(phase, "A/A in our place");
        f.print(phase, "A/A cyclictest");
        println!(
            "{phase:>6}  A/A ratio (two cyclictests in the same places): p99 {:.2}x, late cycles {} vs {}",
            s.latency.p99 / f.latency.p99,
            s.late,
            f.late,
        );
        p.print(phase, "A/A in our place", "A/A cyclictest");
    }
}

/// Capture -> command latency per method of a real `hvs run` (HVS) of `duration_s`.
fn end_to_end(runtime: &RuntimeSetup, duration_s: f64) -> Result<Value> {
    println!("end-to-end: hvs run (HVS) for {duration_s} s ...");
    let dir = std::env::temp_dir().join(format!("hvs-bench-e2e-{}", std::process::id()));
    let record = hvs::runtime::supervisor::run(runtime, Method::Hvs, duration_s, &dir)?;
    for (method, p50, p99) in &record.capture_to_command_ms {
        println!("end-to-end capture -> command, {method}: p50 {p50:.1} ms, p99 {p99:.1} ms");
    }
    print!(
        "{}",
        report::stages::stage_table_text(&record.latency_stages_us)
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(json!({
        "duration_s": duration_s,
        "decisions": record.decisions,
        "task_completed": record.metrics.task_completed,
        "capture_to_command_ms": record.capture_to_command_ms
            .iter()
            .map(|(m, p50, p99)| json!({ "method": m, "p50": p50, "p99": p99 }))
            .collect::<Vec<_>>(),
        "latency_stages_us": record.latency_stages_us,
    }))
}

pub fn run(args: Args) -> Result<()> {
    let (duration_s, end_to_end_s) = (args.duration_s, args.end_to_end_s);
    if !(duration_s.is_finite() && duration_s >= 1.0) {
        bail!("--duration-s {duration_s}: at least 1 second");
    }
    if !(end_to_end_s.is_finite() && end_to_end_s >= 0.0) {
        bail!("--end-to-end-s {end_to_end_s}: 0 or more seconds");
    }
    ensure_tools(&[("cyclictest", "rt-tests"), ("stress-ng", "stress-ng")])?;
    let bench = Bench::new(&args)?;
    let phases = ["idle", "loaded"]
        .into_iter()
        .map(|phase| bench.phase(phase))
        .collect::<Result<Vec<_>>>()?;
    let end_to_end = if end_to_end_s > 0.0 {
        end_to_end(&bench.runtime, end_to_end_s)?
    } else {
        Value::Null
    };
    let report = json!({
        "environment": bench.environment(),
        "phases": phases,
        "end_to_end": end_to_end,
    });
    if let Some(path) = args.out {
        report::write_json(&path, &report)?;
    }
    Ok(())
}

/// Waits (a few seconds at most) for the monitor to end with the loop; it must have run
/// throughout and ended cleanly.
fn end_monitor(mut m: Child) -> Result<()> {
    let t0 = std::time::Instant::now();
    loop {
        if let Some(status) = m.try_wait()? {
            if !status.success() {
                bail!("hvs monitor attached to the loop failed ({status})");
            }
            println!("hvs monitor was attached throughout and ended with the loop");
            return Ok(());
        }
        if t0.elapsed() > Duration::from_secs(5) {
            let _ = m.kill();
            let _ = m.wait();
            bail!("hvs monitor did not end with the loop");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// What [`measure_control_latency`] measured.
struct LatencyRun {
    /// Wake-up latency of every cycle (the figure cyclictest measures).
    wake: hvs::core::histogram::Histogram,
    /// CLOCK_MONOTONIC from the loop's start to its end (ns).
    window_ns: (u64, u64),
    /// The loop's own figures (late cycles, cycle time, RT status), as `hvs control` reports.
    timing: LoopTiming,
}

/// Runs the real control loop (real services, no estimators) at `control_rate_hz` for
/// `duration_s` on a thread scheduled per rt.toml's `[control]` section, and returns its wake-up
/// latency. With `start_at_ns` the loop starts at that CLOCK_MONOTONIC time (after its set-up),
/// so its window can be lined up with another measurement's.
fn measure_control_latency(
    rt_cfg: &RuntimeSetup,
    duration_s: f64,
    start_at_ns: Option<u64>,
) -> Result<LatencyRun> {
    let rt_cfg = rt_cfg.clone();
    std::thread::spawn(move || -> Result<LatencyRun> {
        let mut lp = ControlLoop::new(&rt_cfg, Method::Hvs)?;
        let status = rt::setup(&rt_cfg.rt.control);
        if let Some(t) = start_at_ns {
            rt::sleep_until_ns(t);
        }
        let t_start = rt::monotonic_ns();
        let t_end = t_start + (duration_s * 1e9) as u64;
        lp.run(Until::Time(t_end))?;
        Ok(LatencyRun {
            window_ns: (t_start, t_end),
            timing: lp.timing(&status),
            wake: lp.task.wake,
        })
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the latency thread panicked"))?
}
