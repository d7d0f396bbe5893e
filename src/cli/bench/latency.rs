//! `hvs bench latency`: the control loop's wake-up latency against cyclictest, side by side on
//! one CPU, idle and with the other CPU loaded, with the A/A control and the pairing of late
//! wake-ups in time ([`super::cyclictest`]), then the end-to-end capture -> command latency of a
//! real `hvs run`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use hvs::config::Method;
use hvs::io::report;
use hvs::runtime::control::{
    ControlLoop, LatencySummary, LoopTiming, HISTOGRAM_RANGE_US, LATE_CYCLES_KEPT,
};
use hvs::runtime::{rt, Runtime};

use crate::cli::default_jobs;

/// Installs Debian packages providing `tools` when one is missing.
fn ensure_tools(tools: &[(&str, &str)]) -> Result<()> {
    let missing: Vec<&str> = tools
        .iter()
        .filter(|(bin, _)| {
            !std::process::Command::new("sh")
                .args(["-c", &format!("command -v {bin}")])
                .output()
                .is_ok_and(|o| o.status.success())
        })
        .map(|(_, pkg)| *pkg)
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    tracing::info!("installing {}", missing.join(" "));
    let status = std::process::Command::new("apt-get")
        .args(["install", "-y", "--no-install-recommends"])
        .args(&missing)
        .env("DEBIAN_FRONTEND", "noninteractive")
        .status()
        .context("running apt-get")?;
    if !status.success() {
        bail!(
            "apt-get install {} failed ({status}); install them by hand",
            missing.join(" ")
        );
    }
    Ok(())
}

/// Where and how a cyclictest runs: its one measuring thread on `cpu` at FIFO `prio` (if > 0),
/// its main thread (which prints) on `main_cpu`; `aligned_offset_us`: its wake-ups fall this long
/// after whole multiples of the period on CLOCK_MONOTONIC (`--secaligned`), from the next whole
/// second on.
#[derive(Debug, Clone, Copy)]
struct CtPlace {
    period_us: u64,
    cpu: usize,
    main_cpu: usize,
    prio: i32,
    aligned_offset_us: Option<u64>,
}

impl CtPlace {
    /// Its wake-ups laid out in time, when it started on the whole second `start_ns`
    /// (`--secaligned`); unknown otherwise.
    fn timeline(
        &self,
        start_ns: u64,
        out: &crate::cli::bench::cyclictest::Output,
    ) -> Option<Vec<crate::cli::bench::cyclictest::Wake>> {
        self.aligned_offset_us.map(|offset_us| {
            crate::cli::bench::cyclictest::timeline(
                start_ns + offset_us * 1_000,
                self.period_us * 1_000,
                &out.samples_us,
            )
        })
    }
}

/// cyclictest running beside our loop: memory locked, every sample (`-v`) and a histogram
/// written to a file of its own, read when it is stopped with SIGINT. It ends by itself after
/// `limit_s` and is killed if dropped unfinished, so it never outlives the bench.
struct Cyclictest {
    child: Option<std::process::Child>,
    out: PathBuf,
}

impl Cyclictest {
    fn start(place: &CtPlace, limit_s: u64) -> Result<Self> {
        static STARTED: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = STARTED.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let out = std::env::temp_dir().join(format!(
            "hvs-bench-cyclictest-{}-{n}.out",
            std::process::id()
        ));
        let file = std::fs::File::create(&out).with_context(|| format!("{}", out.display()))?;
        let mut cmd = std::process::Command::new("cyclictest");
        cmd.args(["-m", "-q", "-v", "-t", "1", "-h"])
            .arg(HISTOGRAM_RANGE_US.to_string())
            .args([
                "-i",
                &place.period_us.to_string(),
                "-a",
                &place.cpu.to_string(),
                "-D",
                &limit_s.to_string(),
            ])
            .arg(format!("--mainaffinity={}", place.main_cpu));
        if place.prio > 0 {
            cmd.args(["-p", &place.prio.to_string()]);
        }
        match place.aligned_offset_us {
            Some(0) => {
                cmd.arg("--secaligned");
            }
            Some(us) => {
                cmd.arg(format!("--secaligned={us}"));
            }
            None => {}
        }
        let child = cmd
            .stdout(file)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .context("starting cyclictest")?;
        Ok(Self {
            child: Some(child),
            out,
        })
    }

    /// Fails if cyclictest has already exited (e.g. it could not get SCHED_FIFO or mlockall).
    fn check_running(&mut self) -> Result<()> {
        let child = self.child.as_mut().context("cyclictest already stopped")?;
        if let Some(status) = child.try_wait().context("cyclictest status")? {
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = std::io::Read::read_to_string(&mut e, &mut err);
            }
            self.child = None;
            bail!("cyclictest exited at start ({status}): {}", err.trim());
        }
        Ok(())
    }

    /// Stops it (SIGINT, as a user's Ctrl-C) and parses what it printed.
    fn finish(mut self) -> Result<crate::cli::bench::cyclictest::Output> {
        let child = self.child.take().context("cyclictest already stopped")?;
        let pid = libc::pid_t::try_from(child.id()).context("cyclictest pid")?;
        // SAFETY: plain kill(2) on our own child, which has not been waited for yet.
        unsafe { libc::kill(pid, libc::SIGINT) };
        let done = child.wait_with_output().context("waiting for cyclictest")?;
        let text = std::fs::read_to_string(&self.out)
            .with_context(|| format!("cyclictest output {}", self.out.display()))?;
        crate::cli::bench::cyclictest::parse(&text, HISTOGRAM_RANGE_US).map_err(|e| {
            anyhow::anyhow!(
                "cyclictest output {}: {e} ({}; stderr: {})",
                self.out.display(),
                done.status,
                String::from_utf8_lossy(&done.stderr).trim()
            )
        })
    }
}

impl Drop for Cyclictest {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_file(&self.out);
    }
}

const NS_PER_S: u64 = 1_000_000_000;
/// cyclictest is spawned in the first 0.3 s of a second, so its thread is up (and, with
/// `--secaligned`, starts) at the next whole second, after our loop's set-up (~0.5 s).
const CYCLICTEST_SPAWN_BY_NS: u64 = 300_000_000;
/// Our loop starts this long after cyclictest's start, so cyclictest covers all of its window.
const CYCLICTEST_LEAD_NS: u64 = 20_000_000;
/// When to check that cyclictest got through its start-up (priority, mlockall).
const CYCLICTEST_CHECK_AFTER: std::time::Duration = std::time::Duration::from_millis(100);
/// How long the bench's helpers (cyclictest, stress-ng) may outlive their window by their own
/// time limit, should the bench die without stopping them.
const HELPER_LIMIT_EXTRA_S: u64 = 30;

/// One sampler's wake-up figures in a latency phase: summary, cycles woken later than one
/// period, cycles.
struct Sampled {
    latency: LatencySummary,
    late: u64,
    cycles: u64,
}

impl Sampled {
    fn of(h: &hvs::runtime::rt::Histogram, late_ns: u64) -> Self {
        Self {
            latency: LatencySummary::of(h),
            late: h.count_at_or_above_ns(late_ns),
            cycles: h.count(),
        }
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({ "cycles": self.cycles, "latency_us": self.latency,
                            "late_cycles": self.late })
    }

    fn print(&self, phase: &str, who: &str) {
        let l = &self.latency;
        println!(
            "{phase:>6}  {who:>16}: p50 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.0} us, late {} / {}",
            l.p50, l.p99, l.p999, l.max, self.late, self.cycles
        );
    }
}

/// The whole second at which a cyclictest with `--secaligned` spawned right after this returns
/// starts: the next one, after waiting for a new second if too much of this one is gone.
fn secaligned_start_ns() -> u64 {
    let now = hvs::runtime::rt::monotonic_ns();
    let mut second = now / NS_PER_S + 1;
    if now % NS_PER_S > CYCLICTEST_SPAWN_BY_NS {
        hvs::runtime::rt::sleep_until_ns(second * NS_PER_S);
        second += 1;
    }
    second * NS_PER_S
}

/// How two samplers' late wake-ups in one window pair up in time (see
/// [`crate::cli::bench::cyclictest::shared_late`]): `a`'s late ones that overlap a late one of `b`'s, `a`'s
/// alone, and the same for `b`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct Pairing {
    a_shared: u64,
    a_alone: u64,
    b_shared: u64,
    b_alone: u64,
    /// Median time between the two wake-ups of a shared late one of `a`'s (us): a stall's end
    /// releases both, so it is small (a period or more would mean the schedules are misread).
    median_wake_gap_us: Option<f64>,
}

impl Pairing {
    fn of(
        a: &[crate::cli::bench::cyclictest::Wake],
        b: &[crate::cli::bench::cyclictest::Wake],
        late_ns: u64,
        window_ns: (u64, u64),
    ) -> Self {
        let ab = crate::cli::bench::cyclictest::shared_late(a, b, late_ns, window_ns);
        let ba = crate::cli::bench::cyclictest::shared_late(b, a, late_ns, window_ns);
        let mut gaps = ab.wake_gaps_ns.clone();
        gaps.sort_unstable();
        Self {
            a_shared: ab.shared(),
            a_alone: ab.alone,
            b_shared: ba.shared(),
            b_alone: ba.alone,
            median_wake_gap_us: (!gaps.is_empty()).then(|| gaps[gaps.len() / 2] as f64 * 1e-3),
        }
    }

    fn print(&self, phase: &str, a: &str, b: &str) {
        println!(
            "{phase:>6}  late wake-ups in the same window, paired in time: {a} {} ({} overlap a late one of {b}'s, {} alone), {b} {} ({} / {}); median wake-up gap of a pair {}",
            self.a_shared + self.a_alone,
            self.a_shared,
            self.a_alone,
            self.b_shared + self.b_alone,
            self.b_shared,
            self.b_alone,
            self.median_wake_gap_us
                .map_or("-".to_string(), |g| format!("{g:.0} us")),
        );
    }
}

/// One side-by-side window of two cyclictests on one CPU: `first` as beside our loop, `second`
/// in our loop's place (its priority, its phase after `first`'s wake-ups, inside `first`'s
/// window). Both are identical samplers, so how far their late cycles differ is the noise of
/// comparing two samplers of this machine, whatever the loop.
struct AaRun {
    first: crate::cli::bench::cyclictest::Output,
    second: crate::cli::bench::cyclictest::Output,
    /// Their late wake-ups paired in time (a: second, b: first).
    pairing: Pairing,
}

fn cyclictest_aa(
    first: &CtPlace,
    second: &CtPlace,
    duration_s: f64,
    late_ns: u64,
) -> Result<AaRun> {
    let start_ns = secaligned_start_ns();
    let limit_s = duration_s.ceil() as u64 + HELPER_LIMIT_EXTRA_S;
    let mut a = Cyclictest::start(first, limit_s)?;
    let mut b = Cyclictest::start(second, limit_s)?;
    std::thread::sleep(CYCLICTEST_CHECK_AFTER);
    a.check_running()?;
    b.check_running()?;
    let end_ns = start_ns + CYCLICTEST_LEAD_NS + (duration_s * 1e9) as u64;
    hvs::runtime::rt::sleep_until_ns(end_ns);
    let second_out = b.finish()?;
    let first_out = a.finish()?;
    let timeline = |place: &CtPlace, out| place.timeline(start_ns, out).unwrap_or_default();
    let pairing = Pairing::of(
        &timeline(second, &second_out),
        &timeline(first, &first_out),
        late_ns,
        (start_ns, end_ns),
    );
    Ok(AaRun {
        first: first_out,
        second: second_out,
        pairing,
    })
}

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
}

pub fn run(args: Args) -> Result<()> {
    cmd_bench_latency(
        &args.config,
        args.duration_s,
        args.end_to_end_s,
        args.out,
        !args.no_aa,
    )
}

fn cmd_bench_latency(
    config: &Path,
    duration_s: f64,
    end_to_end_s: f64,
    out: Option<PathBuf>,
    aa_control: bool,
) -> Result<()> {
    if !(duration_s.is_finite() && duration_s >= 1.0) {
        bail!("--duration-s {duration_s}: at least 1 second");
    }
    if !(end_to_end_s.is_finite() && end_to_end_s >= 0.0) {
        bail!("--end-to-end-s {end_to_end_s}: 0 or more seconds");
    }
    ensure_tools(&[("cyclictest", "rt-tests"), ("stress-ng", "stress-ng")])?;
    let mut runtime = hvs::runtime::Runtime::load(config)?;
    runtime.rt.instance = format!("bench-latency-{}", std::process::id());
    let sched = runtime.rt.control;
    let period_us = (1e6 / runtime.rt.control_rate_hz).round() as u64;
    let late_ns = (period_us + 1) * 1_000; // woken later than one period (whole microseconds)
    let cpus = default_jobs();
    let loop_cpu = sched.cpu.unwrap_or(cpus.saturating_sub(1));
    let other_cpu = if loop_cpu == 0 { 1 } else { 0 };
    // cyclictest's measuring thread on our loop's CPU, its main thread (which prints) off it,
    // as our own helper threads.
    let place = CtPlace {
        period_us,
        cpu: loop_cpu,
        main_cpu: other_cpu,
        prio: 0,
        aligned_offset_us: None,
    };
    // cyclictest one priority above our loop, so our loop (and its spin) can never delay it;
    // it can delay ours. It starts first and stops last, so it sees every stall ours sees.
    let ct_prio = if sched.fifo_priority > 0 {
        (sched.fifo_priority + 1).min(99)
    } else {
        0
    };
    // With rt.toml's control.phase_us, cyclictest wakes on whole periods and ours that phase
    // later: a VM stall then delays both at nearly the same instant, and only a stall that
    // begins or ends within the phase counts as late for one of them alone.
    let aligned = sched.phase_us.is_some()
        && (NS_PER_S / 1_000).is_multiple_of(period_us)
        && hvs::config::period_ns(runtime.rt.control_rate_hz) == period_us * 1_000;
    if sched.phase_us.is_some() && !aligned {
        println!("note: a {period_us} us period does not divide a second; cyclictest runs at its own phase");
    }
    let mut results = Vec::new();
    for phase in ["idle", "loaded"] {
        let mut load = None;
        if phase == "loaded" {
            load = Some(
                std::process::Command::new("stress-ng")
                    .args([
                        "--cpu",
                        "1",
                        "--taskset",
                        &other_cpu.to_string(),
                        "--timeout",
                    ])
                    // Its own limit, in case the bench dies: both windows (ours, the A/A
                    // control) and their start-ups; the bench stops it after the phase.
                    .arg(format!(
                        "{}s",
                        (2.0 * duration_s).ceil() as u64 + HELPER_LIMIT_EXTRA_S
                    ))
                    .stdout(std::process::Stdio::null())
                    .stderr(std::process::Stdio::null())
                    .spawn()
                    .context("starting stress-ng")?,
            );
            std::thread::sleep(std::time::Duration::from_millis(500));
        }
        println!(
            "{phase}: control loop (FIFO {}) and cyclictest (FIFO {ct_prio}) side by side on CPU {loop_cpu} at {} Hz for {duration_s} s{} ...",
            sched.fifo_priority,
            runtime.rt.control_rate_hz,
            match (aligned, sched.phase_us) {
                (true, Some(p)) => format!(", ours {p} us after cyclictest's wake-ups"),
                _ => String::new(),
            }
        );
        let ct_place = CtPlace {
            prio: ct_prio,
            aligned_offset_us: aligned.then_some(0),
            ..place
        };
        let measured = (|| -> Result<_> {
            let start_ns = if aligned {
                secaligned_start_ns()
            } else {
                // Its own phase: it is up well within half a second.
                hvs::runtime::rt::monotonic_ns() + NS_PER_S / 2
            };
            // A time limit well past our window, in case we die without stopping it.
            let limit_s = duration_s.ceil() as u64 + HELPER_LIMIT_EXTRA_S;
            let mut ct = Cyclictest::start(&ct_place, limit_s)?;
            std::thread::sleep(CYCLICTEST_CHECK_AFTER);
            ct.check_running()?;
            let run =
                measure_control_latency(&runtime, duration_s, Some(start_ns + CYCLICTEST_LEAD_NS));
            let ct = ct.finish();
            // Our loop's error first: it is the cause if both failed.
            let (run, ct) = (run?, ct?);
            let aa = match (aa_control && aligned, sched.phase_us) {
                (true, Some(phase_us)) => {
                    println!("{phase}: A/A control, cyclictest in our loop's place (FIFO {}, {phase_us} us after the first) beside cyclictest (FIFO {ct_prio}) for {duration_s} s ...", sched.fifo_priority);
                    Some(cyclictest_aa(
                        &CtPlace {
                            prio: ct_prio,
                            aligned_offset_us: Some(0),
                            ..place
                        },
                        &CtPlace {
                            prio: sched.fifo_priority,
                            aligned_offset_us: Some(u64::from(phase_us)),
                            ..place
                        },
                        duration_s,
                        late_ns,
                    )?)
                }
                _ => None,
            };
            Ok((start_ns, run, ct, aa))
        })();
        if let Some(mut l) = load {
            let _ = l.kill();
            let _ = l.wait();
        }
        let (start_ns, run, ct, aa) = measured?;
        let (ours, window_ns, rt_status, late_at, cycle_time) = (
            run.wake,
            run.window_ns,
            run.timing.rt_status,
            run.timing.late_cycles_at,
            run.timing.cycle_time_us,
        );
        if ct.histogram.count() < ours.count() {
            println!(
                "note: cyclictest ran {} cycles, fewer than our {}: it did not cover all of our window",
                ct.histogram.count(),
                ours.count()
            );
        }
        let (o, c) = (
            Sampled::of(&ours, late_ns),
            Sampled::of(&ct.histogram, late_ns),
        );
        // Our late cycles against cyclictest's wake-ups laid out in time (its schedule is known
        // only when it is second-aligned).
        let pairing = ct_place.timeline(start_ns, &ct).map(|ct_wakes| {
            let ours_late: Vec<crate::cli::bench::cyclictest::Wake> =
                late_at.iter().map(Into::into).collect();
            Pairing::of(&ours_late, &ct_wakes, late_ns, window_ns)
        });
        if late_at.len() == LATE_CYCLES_KEPT {
            println!(
                "note: only our first {} late cycles are kept for the pairing",
                LATE_CYCLES_KEPT
            );
        }
        let (mut ours_json, mut ct_json) = (o.json(), c.json());
        ours_json["late_cycles_at"] = serde_json::json!(late_at);
        ours_json["cycle_time_us"] = serde_json::json!(cycle_time);
        ours_json["rt_status"] = serde_json::json!(rt_status);
        ours_json["histogram_us"] = serde_json::json!(ours.nonzero_bins());
        ct_json["histogram_us"] = serde_json::json!(ct.histogram.nonzero_bins());
        let aa_sampled = aa.as_ref().map(|r| {
            (
                Sampled::of(&r.first.histogram, late_ns),
                Sampled::of(&r.second.histogram, late_ns),
                r.pairing,
            )
        });
        results.push(serde_json::json!({
            "phase": phase,
            "ours": ours_json,
            "cyclictest": ct_json,
            "ratio_p99": o.latency.p99 / c.latency.p99,
            // a: ours, b: cyclictest.
            "late_pairing": pairing,
            "aa_control": aa_sampled.as_ref().map(|(f, s, p)| serde_json::json!({
                "cyclictest": f.json(),
                "cyclictest_in_our_place": s.json(),
                "ratio_p99": s.latency.p99 / f.latency.p99,
                // a: cyclictest in our place, b: cyclictest.
                "late_pairing": p,
            })),
        }));
        o.print(phase, "ours");
        c.print(phase, "cyclictest");
        println!(
            "{phase:>6}  ratio ours / cyclictest: p99 {:.2}x, p99.9 {:.2}x, late cycles {} vs {}  ({rt_status})",
            o.latency.p99 / c.latency.p99,
            o.latency.p999 / c.latency.p999,
            o.late,
            c.late,
        );
        if let Some(p) = &pairing {
            p.print(phase, "ours", "cyclictest");
        }
        if let Some((f, s, p)) = &aa_sampled {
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
    let mut end_to_end = serde_json::Value::Null;
    if end_to_end_s > 0.0 {
        println!("end-to-end: hvs run (HVS) for {end_to_end_s} s ...");
        let dir = std::env::temp_dir().join(format!("hvs-bench-e2e-{}", std::process::id()));
        let record = hvs::runtime::supervisor::run(&runtime, Method::Hvs, end_to_end_s, &dir)?;
        for (method, p50, p99) in &record.capture_to_command_ms {
            println!("end-to-end capture -> command, {method}: p50 {p50:.1} ms, p99 {p99:.1} ms");
        }
        end_to_end = serde_json::json!({
            "duration_s": end_to_end_s,
            "decisions": record.decisions,
            "task_completed": record.task_completed,
            "capture_to_command_ms": record.capture_to_command_ms
                .iter()
                .map(|(m, p50, p99)| serde_json::json!({ "method": m, "p50": p50, "p99": p99 }))
                .collect::<Vec<_>>(),
        });
        let _ = std::fs::remove_dir_all(&dir);
    }
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let version = std::fs::read_to_string("/proc/version").unwrap_or_default();
    let report = serde_json::json!({
        "environment": {
            "kernel": kernel.trim(),
            "version": version.trim(),
            "preempt_rt": version.contains("PREEMPT_RT"),
            "cpus": cpus,
            "loop_cpu": loop_cpu,
            "fifo_priority": sched.fifo_priority,
            "period_us": period_us,
            "duration_s": duration_s,
            "side_by_side": true,
            "phase_us_after_cyclictest": if aligned { sched.phase_us } else { None },
            "cyclictest_priority": ct_prio,
        },
        "phases": results,
        "end_to_end": end_to_end,
    });
    if let Some(path) = out {
        report::write_json(&path, &report)?;
    }
    Ok(())
}

/// What [`measure_control_latency`] measured.
struct LatencyRun {
    /// Wake-up latency of every cycle (the figure cyclictest measures).
    wake: rt::Histogram,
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
    rt_cfg: &Runtime,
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
        let spin_ns = u64::from(rt_cfg.rt.control.spin_us) * 1_000;
        lp.run_periodic(spin_ns, |_, now| now < t_end)?;
        Ok(LatencyRun {
            window_ns: (t_start, t_end),
            timing: lp.timing(&status),
            wake: lp.wake,
        })
    })
    .join()
    .map_err(|_| anyhow::anyhow!("the latency thread panicked"))?
}
