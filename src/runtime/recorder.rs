//! The recorder of `hvs run`: subscribes to the control loop's telemetry and the plant state,
//! keeps every decision beside the plant's pose when it arrived, checks the sequence numbers
//! (nothing lost), and at the end writes the run's files (`io::report::runtime`).

use std::path::Path;

use super::ports::{self, PlantStateMsg, TelemetryMsg, ACTUATION_UNKNOWN};
use super::{Runtime, RuntimeError, WAKEUP_TIMEOUT};
use crate::config::Method;
use crate::core::hybrid::{MethodId, Reason};
use crate::io::report::runtime::{
    run_telemetry_row, write_run, RunFiles, RunRecord, RunRow, RUN_TELEMETRY_HEADER,
};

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
        writeln!(file, "{RUN_TELEMETRY_HEADER}").map_err(io("write the journal"))?;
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
        let t_first = rec.rows.first().map_or(0, |r| r.t_ns);
        for r in &rec.rows[self.written..] {
            self.file
                .write_all(run_telemetry_row(r, t_first).as_bytes())
                .map_err(io)?;
        }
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
    pub rows: Vec<RunRow>,
    /// The plant's newest rest pose (mm).
    pub plant_q_mm: [f64; 2],
    /// Samples missing from the sequence.
    pub lost: u64,
    /// Where the newest control process's rows start (a restarted control numbers from 1).
    pub last_control_first_row: usize,
}

impl Recording {
    pub fn new(start_q_mm: [f64; 2]) -> Self {
        Self {
            rows: Vec::new(),
            plant_q_mm: start_q_mm,
            lost: 0,
            last_control_first_row: 0,
        }
    }

    /// Appends one decision (counting the ones missing before it).
    pub fn push(&mut self, m: TelemetryMsg) {
        let last = self.rows.last().map(|r| r.seq);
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
            prev.actuator_ns =
                (m.prev_actuator_ns != ACTUATION_UNKNOWN).then_some(m.prev_actuator_ns);
        }
        self.rows.push(run_row(&m, self.plant_q_mm));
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

/// Decodes one telemetry sample.
fn run_row(m: &TelemetryMsg, plant_q_mm: [f64; 2]) -> RunRow {
    RunRow {
        seq: m.seq,
        t_ns: m.t_ns,
        frame_seq: m.frame_seq,
        t_capture_ns: m.t_capture_ns,
        t_published_ns: m.t_published_ns,
        t_received_ns: m.t_received_ns,
        t_estimate_done_ns: m.t_estimate_done_ns,
        t_command_ns: m.t_command_ns,
        actuator_ns: None,
        overruns: m.overruns,
        q_target_mm: m.q_target_mm,
        dq_mm: m.dq_mm,
        sad: m.sad,
        features_found: m.features_found != 0,
        preferred: method_of(m.preferred),
        applied: method_of(m.applied),
        reason: reason_of(m.reason),
        total_misses: m.total_misses,
        wake_latency_ns: m.wake_latency_ns,
        cycle_time_ns: m.cycle_time_ns,
        plant_q_mm,
        q_measured_mm: m.q_measured_mm,
        servo_holding: m.servo_holding != 0,
    }
}

/// The recorder's ports: telemetry (queued) and plant state (latest-only), and the wake-up.
pub struct Recorder {
    _node: ports::IpcNode,
    telemetry_name: String,
    plant_name: String,
    telemetry_service: ports::PubSub<TelemetryMsg>,
    telemetry: ports::Subscriber<TelemetryMsg>,
    /// None when attached to a run whose plant service is not there.
    plant: Option<ports::Subscriber<PlantStateMsg>>,
    /// None when attached to a run without the wake-up service (then it polls).
    wakeup: Option<(ports::EventService, ports::Listener)>,
    event_name: String,
}

impl Recorder {
    /// Opens the services of `rt_cfg`'s instance (after cleaning up dead nodes' resources).
    pub fn open(rt_cfg: &Runtime) -> Result<Self, RuntimeError> {
        let (node, cleaned) = ports::node()?;
        if cleaned > 0 {
            tracing::warn!(
                "run: removed the resources of {cleaned} dead node(s) of an earlier run"
            );
        }
        let telemetry_name = rt_cfg.service("telemetry");
        let plant_name = rt_cfg.service("plant");
        let telemetry_service =
            ports::queued::<TelemetryMsg>(&node, &telemetry_name, rt_cfg.rt.telemetry_depth)?;
        let plant = ports::latest_only::<PlantStateMsg>(&node, &plant_name)?;
        let events = ports::wakeup(&node, &telemetry_name)?;
        Self::with(node, rt_cfg, telemetry_service, Some(plant), Some(events))
    }

    /// Attaches to a running instance as one more subscriber, creating nothing and cleaning
    /// nothing up (`hvs monitor`); None while its telemetry service does not exist.
    pub fn attach(rt_cfg: &Runtime) -> Result<Option<Self>, RuntimeError> {
        let node = ports::observer_node()?;
        let telemetry_name = rt_cfg.service("telemetry");
        let Some(telemetry_service) = ports::existing::<TelemetryMsg>(&node, &telemetry_name)?
        else {
            return Ok(None);
        };
        let plant = ports::existing::<PlantStateMsg>(&node, &rt_cfg.service("plant"))?;
        let events = ports::existing_wakeup(&node, &telemetry_name)?;
        Self::with(node, rt_cfg, telemetry_service, plant, events).map(Some)
    }

    fn with(
        node: ports::IpcNode,
        rt_cfg: &Runtime,
        telemetry_service: ports::PubSub<TelemetryMsg>,
        plant: Option<ports::PubSub<PlantStateMsg>>,
        events: Option<ports::EventService>,
    ) -> Result<Self, RuntimeError> {
        let telemetry_name = rt_cfg.service("telemetry");
        let plant_name = rt_cfg.service("plant");
        let event_name = ports::wakeup_name(&telemetry_name);
        let telemetry = ports::subscriber(&telemetry_service, &telemetry_name)?;
        let plant = match plant {
            Some(p) => Some(ports::subscriber(&p, &plant_name)?),
            None => None,
        };
        let wakeup = match events {
            Some(e) => {
                let listener = ports::listener(&e, &event_name)?;
                Some((e, listener))
            }
            None => None,
        };
        Ok(Self {
            _node: node,
            telemetry_name,
            plant_name,
            telemetry_service,
            telemetry,
            plant,
            wakeup,
            event_name,
        })
    }

    /// Publishers of telemetry connected now (a control process's telemetry thread).
    pub fn telemetry_publishers(&self) -> usize {
        ports::publishers(&self.telemetry_service)
    }

    /// Whether no SIGINT/SIGTERM reached the recorder.
    pub fn keep_running(&self) -> bool {
        ports::keep_running(&self._node)
    }

    /// Blocks until the control loop's telemetry thread announces samples, or a short timeout
    /// (which bounds how late a crashed child or SIGINT is noticed).
    pub fn wait(&self) -> Result<(), RuntimeError> {
        match &self.wakeup {
            Some((_, listener)) => Ok(ports::wait_for_event(
                listener,
                &self.event_name,
                WAKEUP_TIMEOUT,
            )?),
            None => {
                std::thread::sleep(WAKEUP_TIMEOUT);
                Ok(())
            }
        }
    }

    /// Takes everything that arrived into `rec`.
    pub fn drain(&self, rec: &mut Recording) -> Result<(), RuntimeError> {
        if let Some(plant) = &self.plant {
            while let Some(s) = ports::receive(plant, &self.plant_name)? {
                rec.plant_q_mm = s.q_rest_mm;
            }
        }
        while let Some(s) = ports::receive(&self.telemetry, &self.telemetry_name)? {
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
    rt_cfg: &Runtime,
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
                let first = rec.rows.first().map_or(*a, |r| r.t_ns) as f64;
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
    };
    Ok(write_run(&files, out)?)
}
