//! `hvs run --mcap`: the supervisor's MCAP recorder, a thread of its own kept off the control
//! loop's CPU. It takes the camera's frames from the frame service as one more subscriber
//! (woken by the frames' event) and writes them with the pose each was taken at; the
//! supervisor hands it every decision once its row is final, the status line each second and
//! each fault it injected or met ([`Note`]). The control process knows nothing of it: its cycle
//! is the same with and without a recording.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::mpsc::{self, Receiver, SyncSender, TryRecvError};
use std::time::Duration;

use super::ports::{self, topic};
use super::recorder::Recording as Rows;
use super::{rt, RuntimeError, RuntimeSetup};
use crate::core::telemetry::DecisionRow;
use crate::io::mcap::channels::{self, LogLevel};
use crate::io::mcap::{DecisionStamps, FrameSelection, JsonChannel, McapError, Recording};
use crate::io::telemetry;

/// What the supervisor hands the recorder.
#[derive(Debug, Clone)]
pub enum Note {
    /// A decision whose row is final (its command -> actuator time known, or never to be).
    Decision(Box<DecisionRow>, DecisionStamps),
    /// The status line at `t_ns`.
    Status { t_ns: u64, line: String },
    /// A fault at `t_ns`: a fault plan's action, an estimator restarted or killed as hung.
    Fault { t_ns: u64, what: String },
}

/// Notes waiting for the recorder at most (the supervisor waits when they are this many behind:
/// a decision is never dropped).
const NOTE_QUEUE: usize = 4096;
/// The recorder looks at its notes at least this often while no frame comes.
const FRAME_WAIT: Duration = Duration::from_millis(50);
/// The camera pose channel: each recorded frame's number, capture time and tendon pose.
pub const POSE_TOPIC: &str = "/camera/pose";

/// What the recording holds at the end.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TapReport {
    /// Frames the recorder saw (kept or not by the selection).
    pub frames_seen: u64,
    /// Frames it never saw: gaps in a capture run's numbers, which start at 1 (a frame replaced
    /// by the next before the recorder woke; a fault plan's jump in the numbers counts too).
    pub frames_missed: u64,
    pub decisions: u64,
}

/// The recorder thread and the way to it.
pub struct McapTap {
    notes: SyncSender<Note>,
    thread: std::thread::JoinHandle<Result<TapReport, RuntimeError>>,
}

impl McapTap {
    /// Creates `path` (decisions with `rt_cfg`'s telemetry columns) and starts the recorder.
    pub fn start(
        rt_cfg: &RuntimeSetup,
        path: &Path,
        frames: FrameSelection,
        about: BTreeMap<String, String>,
    ) -> Result<Self, RuntimeError> {
        let mut rec = Recording::create(path, telemetry::RUNTIME, Vec::new(), frames, about)?;
        let channels = Channels::add(&mut rec)?;
        let (notes, inbox) = mpsc::sync_channel(NOTE_QUEUE);
        let instance = rt_cfg.rt.instance.clone();
        let depth = rt_cfg.rt.telemetry_depth;
        let control_cpu = rt_cfg.rt.control.cpu;
        let thread = std::thread::Builder::new()
            .name("mcap".into())
            .spawn(move || {
                if let Some(cpu) = control_cpu {
                    if let Err(e) = rt::avoid_cpu(cpu) {
                        tracing::warn!("mcap: stays on every CPU: {e}");
                    }
                }
                let ports = ports::Instance::quiet(&instance, depth)?;
                record(&ports, rec, channels, &inbox)
            })
            .map_err(|source| RuntimeError::Io {
                path: path.to_path_buf(),
                op: "start the MCAP recorder thread",
                source,
            })?;
        Ok(Self { notes, thread })
    }

    /// Hands `note` to the recorder (waiting while it is [`NOTE_QUEUE`] notes behind); false
    /// when the recorder has stopped (its error comes with [`McapTap::finish`]).
    pub fn note(&self, note: Note) -> bool {
        self.notes.send(note).is_ok()
    }

    /// Lets the recorder write what it was handed, finish the file and stop.
    pub fn finish(self) -> Result<TapReport, RuntimeError> {
        drop(self.notes);
        self.thread.join().unwrap_or_else(|_| {
            Err(RuntimeError::Io {
                path: "mcap".into(),
                op: "finish the recording (its thread panicked)",
                source: std::io::Error::other("panic"),
            })
        })
    }
}

/// Hands a recording's rows to the recorder once they are final: every row but the newest
/// while the run goes on (the next sample completes its predecessor's command -> actuator
/// time), the rest at the end.
#[derive(Debug, Clone, Copy, Default)]
pub struct RowFeed {
    handed: usize,
}

impl RowFeed {
    /// Hands the rows of `rec` that are final (`all`: the run is over) and were not handed yet,
    /// each with its stamps and the target; false when the recorder has stopped.
    pub fn hand(&mut self, tap: &McapTap, rec: &Rows, target_q_mm: [f64; 2], all: bool) -> bool {
        let end = match all {
            true => rec.rows.len(),
            false => rec.rows.len().saturating_sub(1),
        };
        let mut open = true;
        for k in self.handed..end {
            let (t_decision_ns, t_capture_ns) = rec.stamps[k];
            let stamps = DecisionStamps {
                t_decision_ns,
                t_capture_ns,
                target_q_mm,
            };
            open &= tap.note(Note::Decision(Box::new(rec.rows[k].clone()), stamps));
        }
        self.handed = self.handed.max(end);
        open
    }
}

/// The channels beyond the camera's and the decisions'.
struct Channels {
    pose: JsonChannel,
    latency: JsonChannel,
    status: JsonChannel,
    fault: JsonChannel,
}

impl Channels {
    fn add(rec: &mut Recording) -> Result<Self, McapError> {
        Ok(Self {
            pose: rec.add_json_channel(POSE_TOPIC, "hvs.CameraPose", &pose_schema())?,
            latency: rec.add_json_channel(
                channels::LATENCY_TOPIC,
                "hvs.Latency",
                &channels::latency_schema(),
            )?,
            status: rec.add_json_channel(
                channels::STATUS_TOPIC,
                "foxglove.Log",
                &channels::log_schema(),
            )?,
            fault: rec.add_json_channel(
                channels::FAULT_TOPIC,
                "foxglove.Log",
                &channels::log_schema(),
            )?,
        })
    }
}

fn pose_schema() -> serde_json::Value {
    serde_json::json!({
        "title": "hvs.CameraPose",
        "type": "object",
        "properties": {
            "epoch": { "type": "integer" },
            "seq": { "type": "integer" },
            "t_capture_ns": { "type": "integer" },
            "q1_mm": { "type": "number" },
            "q2_mm": { "type": "number" }
        }
    })
}

/// The recorder's loop: each frame as it comes, then the notes waiting, until the supervisor
/// lets go of the queue.
fn record(
    ports: &ports::Instance,
    mut rec: Recording,
    ch: Channels,
    inbox: &Receiver<Note>,
) -> Result<TapReport, RuntimeError> {
    let frames = ports.subscriber(topic::FRAMES)?;
    let wakeup = ports.listener(topic::FRAMES)?;
    let mut report = TapReport::default();
    let mut last: Option<(u64, u64)> = None;
    let mut text = String::new();
    loop {
        wakeup.wait(FRAME_WAIT)?;
        if let Some(sample) = frames.newest()? {
            let f = sample.payload();
            // A frame already recorded (or a capture run's number going back: a duplicate).
            let new = last.is_none_or(|(epoch, seq)| epoch != f.epoch || f.seq > seq);
            if new {
                // A capture run numbers its frames from 1.
                let before = last
                    .filter(|(epoch, _)| *epoch == f.epoch)
                    .map_or(0, |l| l.1);
                report.frames_missed += f.seq.saturating_sub(before + 1);
                last = Some((f.epoch, f.seq));
                report.frames_seen += 1;
                rec.frame_numbered(f.seq, f.t_capture_ns, f.width_px, f.height_px, f.rgb())?;
                let pose = serde_json::json!({
                    "epoch": f.epoch, "seq": f.seq, "t_capture_ns": f.t_capture_ns,
                    "q1_mm": f.q_mm[0], "q2_mm": f.q_mm[1]
                });
                rec.json(ch.pose, f.t_capture_ns, &pose.to_string())?;
            }
        }
        loop {
            match inbox.try_recv() {
                Ok(note) => write_note(&mut rec, &ch, note, &mut text, &mut report)?,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    let end = BTreeMap::from([
                        ("frames_seen".to_string(), report.frames_seen.to_string()),
                        (
                            "frames_missed".to_string(),
                            report.frames_missed.to_string(),
                        ),
                        ("decisions".to_string(), report.decisions.to_string()),
                    ]);
                    rec.metadata("hvs-end", end)?;
                    rec.finish()?;
                    return Ok(report);
                }
            }
        }
    }
}

fn write_note(
    rec: &mut Recording,
    ch: &Channels,
    note: Note,
    text: &mut String,
    report: &mut TapReport,
) -> Result<(), McapError> {
    match note {
        Note::Decision(row, stamps) => {
            rec.decision(&row, &stamps)?;
            channels::latency_json(&row, text);
            report.decisions += 1;
            rec.json(ch.latency, stamps.t_decision_ns, text)
        }
        Note::Status { t_ns, line } => {
            let log = channels::log_json(t_ns, LogLevel::Info, "status", &line);
            rec.json(ch.status, t_ns, &log)
        }
        Note::Fault { t_ns, what } => {
            let log = channels::log_json(t_ns, LogLevel::Warning, "supervisor", &what);
            rec.json(ch.fault, t_ns, &log)
        }
    }
}
