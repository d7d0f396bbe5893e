//! cyclictest as the latency bench's baseline sampler: where it runs (CPU, priority, phase), the
//! process (started beside our loop, stopped with SIGINT, its output parsed), the figures of one
//! sampler in a phase, the pairing of two samplers' late wake-ups, and the A/A control (two
//! cyclictests side by side).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use hvs::core::histogram::LatencySummary;
use hvs::runtime::control::HISTOGRAM_RANGE_US;

use super::cyclictest;

/// Installs Debian packages providing `tools` when one is missing.
pub(super) fn ensure_tools(tools: &[(&str, &str)]) -> Result<()> {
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
pub(super) struct CtPlace {
    pub(super) period_us: u64,
    pub(super) cpu: usize,
    pub(super) main_cpu: usize,
    pub(super) prio: i32,
    pub(super) aligned_offset_us: Option<u64>,
}

impl CtPlace {
    /// Its wake-ups laid out in time, when it started on the whole second `start_ns`
    /// (`--secaligned`); unknown otherwise.
    pub(super) fn timeline(
        &self,
        start_ns: u64,
        out: &cyclictest::Output,
    ) -> Option<Vec<cyclictest::Wake>> {
        self.aligned_offset_us.map(|offset_us| {
            cyclictest::timeline(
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
pub(super) struct Cyclictest {
    pub(super) child: Option<std::process::Child>,
    pub(super) out: PathBuf,
}

impl Cyclictest {
    pub(super) fn start(place: &CtPlace, limit_s: u64) -> Result<Self> {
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
    pub(super) fn check_running(&mut self) -> Result<()> {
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
    pub(super) fn finish(mut self) -> Result<cyclictest::Output> {
        let child = self.child.take().context("cyclictest already stopped")?;
        let pid = libc::pid_t::try_from(child.id()).context("cyclictest pid")?;
        // SAFETY: plain kill(2) on our own child, which has not been waited for yet.
        unsafe { libc::kill(pid, libc::SIGINT) };
        let done = child.wait_with_output().context("waiting for cyclictest")?;
        let text = std::fs::read_to_string(&self.out)
            .with_context(|| format!("cyclictest output {}", self.out.display()))?;
        cyclictest::parse(&text, HISTOGRAM_RANGE_US).map_err(|e| {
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

pub(super) const NS_PER_S: u64 = 1_000_000_000;
/// cyclictest is spawned in the first 0.3 s of a second, so its thread is up (and, with
/// `--secaligned`, starts) at the next whole second, after our loop's set-up (~0.5 s).
pub(super) const CYCLICTEST_SPAWN_BY_NS: u64 = 300_000_000;
/// Our loop starts this long after cyclictest's start, so cyclictest covers all of its window.
pub(super) const CYCLICTEST_LEAD_NS: u64 = 20_000_000;
/// When to check that cyclictest got through its start-up (priority, mlockall).
pub(super) const CYCLICTEST_CHECK_AFTER: std::time::Duration =
    std::time::Duration::from_millis(100);
/// How long the bench's helpers (cyclictest, stress-ng) may outlive their window by their own
/// time limit, should the bench die without stopping them.
pub(super) const HELPER_LIMIT_EXTRA_S: u64 = 30;

/// One sampler's wake-up figures in a latency phase: summary, cycles woken later than one
/// period, cycles.
pub(super) struct Sampled {
    pub(super) latency: LatencySummary,
    pub(super) late: u64,
    pub(super) cycles: u64,
}

impl Sampled {
    pub(super) fn of(h: &hvs::core::histogram::Histogram, late_ns: u64) -> Self {
        Self {
            latency: LatencySummary::of(h),
            late: h.count_at_or_above_ns(late_ns),
            cycles: h.count(),
        }
    }

    pub(super) fn json(&self) -> serde_json::Value {
        serde_json::json!({ "cycles": self.cycles, "latency_us": self.latency,
                            "late_cycles": self.late })
    }

    pub(super) fn print(&self, phase: &str, who: &str) {
        let l = &self.latency;
        println!(
            "{phase:>6}  {who:>16}: p50 {:.0} us, p99 {:.0} us, p99.9 {:.0} us, max {:.0} us, late {} / {}",
            l.p50, l.p99, l.p999, l.max, self.late, self.cycles
        );
    }
}

/// The whole second at which a cyclictest with `--secaligned` spawned right after this returns
/// starts: the next one, after waiting for a new second if too much of this one is gone.
pub(super) fn secaligned_start_ns() -> u64 {
    let now = hvs::runtime::rt::monotonic_ns();
    let mut second = now / NS_PER_S + 1;
    if now % NS_PER_S > CYCLICTEST_SPAWN_BY_NS {
        hvs::runtime::rt::sleep_until_ns(second * NS_PER_S);
        second += 1;
    }
    second * NS_PER_S
}

/// How two samplers' late wake-ups in one window pair up in time (see
/// [`cyclictest::shared_late`]): `a`'s late ones that overlap a late one of `b`'s, `a`'s
/// alone, and the same for `b`.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub(super) struct Pairing {
    pub(super) a_shared: u64,
    pub(super) a_alone: u64,
    pub(super) b_shared: u64,
    pub(super) b_alone: u64,
    /// Median time between the two wake-ups of a shared late one of `a`'s (us): a stall's end
    /// releases both, so it is small (a period or more would mean the schedules are misread).
    pub(super) median_wake_gap_us: Option<f64>,
}

impl Pairing {
    pub(super) fn of(
        a: &[cyclictest::Wake],
        b: &[cyclictest::Wake],
        late_ns: u64,
        window_ns: (u64, u64),
    ) -> Self {
        let ab = cyclictest::shared_late(a, b, late_ns, window_ns);
        let ba = cyclictest::shared_late(b, a, late_ns, window_ns);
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

    pub(super) fn print(&self, phase: &str, a: &str, b: &str) {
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
pub(super) struct AaRun {
    pub(super) first: cyclictest::Output,
    pub(super) second: cyclictest::Output,
    /// Their late wake-ups paired in time (a: second, b: first).
    pub(super) pairing: Pairing,
}

pub(super) fn cyclictest_aa(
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
