//! The recorder of `hvs run`: subscribes to the control loop's telemetry and the plant state,
//! keeps every decision beside the plant's pose when it arrived, checks the sequence numbers
//! (nothing lost), and at the end writes the run's files (`io::report::runtime`).

use std::path::Path;

use super::ports::{self, topic, PlantStateMsg, TelemetryMsg, ACTUATION_UNKNOWN};
use super::{RuntimeError, RuntimeSetup, WAKEUP_TIMEOUT};
use crate::config::Method;
use crate::core::hybrid::{MethodId, Reason};
use crate::core::telemetry::DecisionRow;
use crate::io::report::runtime::{write_run, RunFiles, RunRecord};
use crate::io::telemetry::{self as columns, FaultNames};

/// The journal is flushed this often: a SIGKILLed `hvs run` loses at most the decisions of
/// the last interval (and those still on their way from control).
pub const JOURNAL_FLUSH_NS: u64 = 1_000_000_000;
/// The journal's name in the output folder (removed once telemetry.csv is written).
pub const JOURNAL_NAME: &str = "telemetry.partial.csv";

/// `telemetry.partial.csv`: the rows recorded so far, appended and flushed every
/// [`JOURNAL_FLUSH_NS`] while the run goes on (same columns as telemetry.csv), so that a run
/// killed without warning keeps what it recorded.
pub struct Journal {
    file: std::io::BufWriter<std::fs::File>,
    path: std::path::PathBuf,
    written: usize,
    last_flush_ns: u64,
}

impl Journal {
    pub fn create(out: &Path) -> Result<Self, RuntimeError> {
        use std::io::Write;
        let path = out.join(JOURNAL_NAME);
        let io = |op| {
            let path = path.clone();
            move |source| RuntimeError::Io { path, op, source }
        };
        let mut file = std::io::BufWriter::new(
            std::fs::File::create(&path).map_err(io("create the journal"))?,
        );
        writeln!(file, "{}", columns::header(columns::RUNTIME)).map_err(io("write the journal"))?;
        Ok(Self {
            file,
            path,
            written: 0,
            last_flush_ns: 0,
        })
    }

    /// Appends the rows not written yet and flushes them to the kernel, at most every
    /// [`JOURNAL_FLUSH_NS`] (always when `now_ns` is None: the end of the run).
    pub fn append(&mut self, rec: &Recording, now_ns: Option<u64>) -> Result<(), RuntimeError> {
        use std::io::Write;
        if now_ns.is_some_and(|t| t.saturating_sub(self.last_flush_ns) < JOURNAL_FLUSH_NS) {
            return Ok(());
        }
        let io = |source| RuntimeError::Io {
            path: self.path.clone(),
            op: "write the journal",
            source,
        };
        let mut text = String::new();
        for r in &rec.rows[self.written..] {
            columns::line(columns::RUNTIME, r, FaultNames::default(), &mut text);
        }
        self.file.write_all(text.as_bytes()).map_err(io)?;
        self.written = rec.rows.len();
        self.file.flush().map_err(io)?;
        self.last_flush_ns = now_ns.unwrap_or(u64::MAX);
        Ok(())
    }

    /// The run's files are written: the journal is no longer needed.
    pub fn remove(self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The recorder's copy of the control loop's telemetry, each sample beside the plant's newest
/// state when it arrived.
#[derive(Debug, Clone)]
pub struct Recording {
    pub rows: Vec<DecisionRow>,
    /// Each row's decision time and its frame's capture time (the decision's time when it
    /// decided no frame), CLOCK_MONOTONIC ns: an MCAP recording's stamps.
    pub stamps: Vec<(u64, u64)>,
    /// The first decision's time (CLOCK_MONOTONIC ns): the rows' `t_s` count from it.
    pub first_decision_ns: Option<u64>,
    /// The plant's newest rest pose (mm).
    pub plant_q_mm: [f64; 2],
    /// Samples missing from the sequence (a sample that does not decode counts as missing).
    pub lost: u64,
    /// Where the newest control process's rows start (a restarted control numbers from 1).
    pub last_control_first_row: usize,
}

impl Recording {
    pub fn new(start_q_mm: [f64; 2]) -> Self {
        Self {
            rows: Vec::new(),
            stamps: Vec::new(),
            first_decision_ns: None,
            plant_q_mm: start_q_mm,
            lost: 0,
            last_control_first_row: 0,
        }
    }

    /// Appends one decision (counting the ones missing before it).
    pub fn push(&mut self, m: TelemetryMsg) {
        let last = self.rows.last().map(|r| r.seq);
        let Some(row) = decision_row(
            &m,
            *self.first_decision_ns.get_or_insert(m.t_ns),
            self.plant_q_mm,
        ) else {
            tracing::error!(
                "run: telemetry sample {} has unknown method or reason codes: not recorded",
                m.seq
            );
            return;
        };
        if last.is_some_and(|s| m.seq <= s) {
            // A new control process (a restart): its numbers start again.
            self.last_control_first_row = self.rows.len();
        }
        let expected = match last {
            Some(s) if m.seq > s => s + 1,
            _ => 1,
        };
        self.lost += m.seq.saturating_sub(expected);
        // The sample reports its predecessor's command -> actuator time.
        if let Some(prev) = self.rows.last_mut().filter(|r| r.seq + 1 == m.seq) {
            if m.prev_actuator_ns != ACTUATION_UNKNOWN && prev.applied.is_some() {
                prev.command_to_actuator_us = m.prev_actuator_ns as f64 * 1e-3;
            }
        }
        self.rows.push(row);
        let t_capture_ns = match m.t_capture_ns {
            t if t > 0 && t <= m.t_ns => t,
            _ => m.t_ns,
        };
        self.stamps.push((m.t_ns, t_capture_ns));
    }
}

/// A method code on the wire (1 IBVS, 2 DLBVS, else none).
fn method_of(code: u8) -> Option<MethodId> {
    match code {
        1 => Some(MethodId::Ibvs),
        2 => Some(MethodId::Dlbvs),
        _ => None,
    }
}

/// A decision's reason code on the wire (0..=3; None for anything else).
fn reason_of(code: u8) -> Option<Reason> {
    [
        Reason::Preferred,
        Reason::Fallback,
        Reason::Hold,
        Reason::Stop,
    ]
    .get(usize::from(code))
    .copied()
}

/// `b - a` in microseconds, signed: a clock step between processes shows as a negative stage
/// rather than vanishing.
fn us_between(a_ns: u64, b_ns: u64) -> f64 {
    (i128::from(b_ns) - i128::from(a_ns)) as f64 * 1e-3
}

/// Decodes one telemetry sample into its row, the run's first decision at `t_first_ns`, the
/// plant at `plant_q_mm` (None: a code that is no method or reason). An applied decision's
/// latency is split into its stages (capture, hop, estimate, wait, decide): differences of the
/// same timestamps, so they add up to capture -> command exactly.
fn decision_row(m: &TelemetryMsg, t_first_ns: u64, plant_q_mm: [f64; 2]) -> Option<DecisionRow> {
    let applied = match m.applied {
        0 => None,
        code => Some(method_of(code)?),
    };
    let mut row = DecisionRow {
        seq: m.seq,
        t_s: m.t_ns.saturating_sub(t_first_ns) as f64 * 1e-9,
        frame_seq: m.frame_seq,
        q_mm: m.q_before_mm,
        dq_mm: m.dq_mm,
        q_plant_mm: plant_q_mm,
        q_rest_mm: plant_q_mm,
        sad: m.sad,
        features_found: m.features_found != 0,
        preferred: method_of(m.preferred)?,
        applied,
        reason: reason_of(m.reason)?,
        total_misses: m.total_misses,
        overruns: m.overruns,
        wake_latency_us: m.wake_latency_ns as f64 * 1e-3,
        cycle_time_us: m.cycle_time_ns as f64 * 1e-3,
        q_measured_mm: m.q_measured_mm,
        servo_holding: m.servo_holding != 0,
        noise_sigma_mm: m.noise_sigma_mm,
        band_factor: m.band_factor,
        ..DecisionRow::default()
    };
    if applied.is_some() {
        row.capture_to_decision_ms = m.t_ns.saturating_sub(m.t_capture_ns) as f64 * 1e-6;
        let t = [
            m.t_capture_ns,
            m.t_published_ns,
            m.t_received_ns,
            m.t_estimate_done_ns,
            m.t_ns,
            m.t_command_ns,
        ];
        row.stages_us = [0, 1, 2, 3, 4].map(|k| us_between(t[k], t[k + 1]));
        row.capture_to_command_us = us_between(t[0], t[5]);
    }
    Some(row)
}

/// The recorder's ports: telemetry (queued) and plant state (latest-only), and the wake-up.
pub struct Recorder {
    instance: ports::Instance,
    telemetry: ports::Sub<TelemetryMsg>,
    /// None when attached to a run whose plant service is not there.
    plant: Option<ports::Sub<PlantStateMsg>>,
    /// None when attached to a run without the wake-up service (then it polls).
    wakeup: Option<ports::Listen>,
}

impl Recorder {
    /// Opens the services of `rt_cfg`'s instance (after cleaning up dead nodes' resources).
    pub fn open(rt_cfg: &RuntimeSetup) -> Result<Self, RuntimeError> {
        let (instance, cleaned) = rt_cfg.join()?;
        if cleaned > 0 {
            tracing::warn!(
                "run: removed the resources of {cleaned} dead node(s) of an earlier run"
            );
        }
        Ok(Self {
            telemetry: instance.subscriber(topic::TELEMETRY)?,
            plant: Some(instance.subscriber(topic::PLANT)?),
            wakeup: Some(instance.listener(topic::TELEMETRY)?),
            instance,
        })
    }

    /// Attaches to a running instance as one more subscriber, creating nothing and cleaning
    /// nothing up (`hvs monitor`); None while its telemetry service does not exist.
    pub fn attach(rt_cfg: &RuntimeSetup) -> Result<Option<Self>, RuntimeError> {
        let instance = rt_cfg.reach(ports::Opening::Existing)?;
        let Some(telemetry) = instance.attach(topic::TELEMETRY)? else {
            return Ok(None);
        };
        Ok(Some(Self {
            telemetry,
            plant: instance.attach(topic::PLANT)?,
            wakeup: instance.attach_listener(topic::TELEMETRY)?,
            instance,
        }))
    }

    /// Publishers of telemetry connected now (a control process's telemetry thread).
    pub fn telemetry_publishers(&self) -> usize {
        self.telemetry.publishers()
    }

    /// Whether no SIGINT/SIGTERM reached the recorder.
    pub fn keep_running(&self) -> bool {
        self.instance.keep_running()
    }

    /// Blocks until the control loop's telemetry thread announces samples, or a short timeout
    /// (which bounds how late a crashed child or SIGINT is noticed).
    pub fn wait(&self) -> Result<(), RuntimeError> {
        match &self.wakeup {
            Some(listener) => Ok(listener.wait(WAKEUP_TIMEOUT)?),
            None => {
                std::thread::sleep(WAKEUP_TIMEOUT);
                Ok(())
            }
        }
    }

    /// Takes everything that arrived into `rec`.
    pub fn drain(&self, rec: &mut Recording) -> Result<(), RuntimeError> {
        if let Some(plant) = &self.plant {
            if let Some(s) = plant.newest()? {
                rec.plant_q_mm = s.q_rest_mm;
            }
        }
        while let Some(s) = self.telemetry.receive()? {
            rec.push(*s.payload());
        }
        Ok(())
    }
}

/// Writes the run's files (telemetry.csv, summary.json, plot.png) into `out`.
/// How a run ended (what `summary.json` says besides the telemetry).
#[derive(Debug, Clone, Default)]
pub struct RunEnd {
    pub estimator_restarts: u64,
    /// Estimators killed because they published nothing for too long.
    pub estimator_hangs: u64,
    /// The fault plan's process faults carried out.
    pub process_faults: std::collections::BTreeMap<String, u64>,
    /// When each started and ended (CLOCK_MONOTONIC ns) and what it was.
    pub process_fault_events: Vec<(u64, u64, String)>,
    pub duration_s: f64,
    /// Why it ended early (a child exited, a crash loop), if it did.
    pub failure: Option<String>,
}

pub fn finish(
    rt_cfg: &RuntimeSetup,
    method: Method,
    rec: &Recording,
    end: RunEnd,
    control_timing_path: &Path,
    out: &Path,
) -> Result<RunRecord, RuntimeError> {
    let files = RunFiles {
        method,
        start_q_mm: rt_cfg.rt.plant.start_q_mm,
        target_q_mm: rt_cfg.rt.target_q_mm,
        metrics: &rt_cfg.config.controller.metrics,
        rows: &rec.rows,
        first_decision_ns: rec.first_decision_ns,
        final_plant_q_mm: rec.plant_q_mm,
        telemetry_lost: rec.lost,
        estimator_restarts: end.estimator_restarts,
        estimator_hangs: end.estimator_hangs,
        last_control_first_row: rec.last_control_first_row,
        process_faults: end.process_faults,
        // On the telemetry's clock: seconds after the first decision.
        process_fault_events: end
            .process_fault_events
            .iter()
            .map(|(a, b, name)| {
                let first = rec.first_decision_ns.unwrap_or(*a) as f64;
                (
                    (*a as f64 - first) * 1e-9,
                    (*b as f64 - first) * 1e-9,
                    name.clone(),
                )
            })
            .collect(),
        duration_s: end.duration_s,
        failure: end.failure,
        control_timing_path,
        camera_frames: super::fault_log::camera_frames(
            &out.join(super::supervisor::fault_log_name("capture")),
        ),
        camera: std::fs::read_to_string(out.join(super::capture::CAMERA_RECORD))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok()),
    };
    Ok(write_run(&files, out)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t0: u64, applied: u8) -> TelemetryMsg {
        TelemetryMsg {
            seq: 1,
            t_ns: t0 + 20_000_000,
            frame_seq: 1,
            t_capture_ns: t0,
            t_published_ns: t0 + 3_000_000,
            t_received_ns: t0 + 3_050_000,
            t_estimate_done_ns: t0 + 9_000_000,
            t_command_ns: t0 + 20_004_000,
            prev_actuator_ns: ACTUATION_UNKNOWN,
            overruns: 0,
            q_before_mm: [0.5, -0.5],
            dq_mm: [0.1, 0.0],
            sad: 0.1,
            total_misses: 0,
            wake_latency_ns: 2_000,
            cycle_time_ns: 4_000,
            q_measured_mm: [f64::NAN; 2],
            noise_sigma_mm: [[0.1, 0.09], [0.11, 0.12]],
            band_factor: [[0.5, 1.0], [1.0, 1.0]],
            features_found: 1,
            preferred: 1,
            applied,
            reason: 0,
            servo_holding: 0,
            _reserved: [0; 3],
        }
    }

    #[test]
    fn the_stages_of_a_decision_add_up_to_its_capture_to_command_time() {
        let s = decision_row(&sample(5_000_000_000, 1), 5_000_000_000, [0.0; 2]).unwrap();
        assert_eq!(s.stages_us, [3000.0, 50.0, 5950.0, 11000.0, 4.0]);
        assert_eq!(s.stages_us.iter().sum::<f64>(), s.capture_to_command_us);
        assert_eq!(s.noise_sigma_mm, [[0.1, 0.09], [0.11, 0.12]]);
        assert_eq!(s.band_factor, [[0.5, 1.0], [1.0, 1.0]]);
        assert_eq!((s.t_s, s.capture_to_decision_ms), (0.02, 20.0));
        assert_eq!((s.wake_latency_us, s.cycle_time_us), (2.0, 4.0));
        let hold = decision_row(&sample(0, 0), 0, [0.0; 2]).unwrap();
        assert!(
            hold.stages_us.iter().all(|v| v.is_nan()),
            "a hold has no stages"
        );
        let mut bad = sample(0, 1);
        bad.reason = 9;
        assert!(
            decision_row(&bad, 0, [0.0; 2]).is_none(),
            "an unknown reason code"
        );
    }

    #[test]
    fn the_next_sample_reports_command_to_actuator_and_gaps_count_as_lost() {
        let mut rec = Recording::new([0.0; 2]);
        rec.push(sample(0, 1));
        let mut next = sample(33_000_000, 1);
        next.seq = 2;
        next.prev_actuator_ns = 700_000;
        rec.push(next);
        assert_eq!(rec.rows[0].command_to_actuator_us, 700.0);
        assert!(rec.rows[1].command_to_actuator_us.is_nan());
        assert!((rec.rows[1].t_s - 0.033).abs() < 1e-12);
        let mut later = sample(66_000_000, 1);
        later.seq = 5;
        rec.push(later);
        assert_eq!(rec.lost, 2);
        let mut restarted = sample(99_000_000, 1);
        restarted.seq = 1;
        rec.push(restarted);
        assert_eq!((rec.lost, rec.last_control_first_row), (2, 3));
    }
}
