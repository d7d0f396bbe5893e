//! `hvs control --record DIR` (`hvs run --record DIR`): the control task's inputs and outputs
//! ([`crate::core::control_record`]) written by a thread off the control loop's CPU and
//! priority. The loop only enqueues each event into a preallocated lock-free ring (no
//! allocation, no system call); the thread encodes and writes. A ring that fills up loses
//! events, counted and said in `record.json` (such a record does not replay).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use super::rt;
use super::RuntimeError;
use crate::core::control::CycleOutput;
pub use crate::core::control_record::RecordInfo;
use crate::core::control_record::{
    encode_input, encode_output, Input, INPUTS_FILE, OUTPUTS_FILE, SETUP_FILE,
};

/// Events the ring holds between two drains (about 3 per millisecond at 1 kHz: a cycle, a
/// measurement, now and then an estimate and a decision).
pub const RECORD_RING: usize = 4096;
/// How often the writer drains the ring.
const RECORD_POLL: Duration = Duration::from_millis(10);

/// One event of the loop, as enqueued.
#[derive(Debug, Clone, Copy)]
pub enum Event {
    In(Input),
    Out { cycle: u64, out: CycleOutput },
}

type Ring = heapless::spsc::Queue<Event, RECORD_RING>;

/// The loop's end of the record.
pub struct Recorder {
    producer: heapless::spsc::Producer<'static, Event, RECORD_RING>,
    dropped: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<(), RuntimeError>>>,
}

impl Recorder {
    /// Enqueues one event (never blocks, never allocates).
    pub fn note(&mut self, e: Event) {
        if self.producer.enqueue(e).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Hands one event to `record`, if recording.
pub fn note(record: &mut Option<Recorder>, e: Event) {
    if let Some(r) = record.as_mut() {
        r.note(e);
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(h) = self.thread.take() {
            match h.join() {
                Ok(Err(e)) => tracing::error!("record: {}", crate::runtime::error_chain(&e)),
                Err(_) => tracing::error!("record: the writer thread panicked"),
                Ok(Ok(())) => {}
            }
        }
    }
}

/// The first `parent/control-N` that does not exist yet, created (a restarted control records
/// beside its predecessor).
fn new_record_dir(parent: &Path) -> Result<PathBuf, RuntimeError> {
    let io = |op| {
        let path = parent.to_path_buf();
        move |source| RuntimeError::Io { path, op, source }
    };
    std::fs::create_dir_all(parent).map_err(io("create the record folder"))?;
    for n in 1.. {
        let dir = parent.join(format!("control-{n}"));
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(dir),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(io("create the record folder")(e)),
        }
    }
    unreachable!("an unbounded range")
}

fn write_err(path: PathBuf) -> impl FnOnce(std::io::Error) -> RuntimeError {
    move |source| RuntimeError::Io {
        path,
        op: "write the record",
        source,
    }
}

/// The writer thread's files.
struct Files {
    dir: PathBuf,
    inputs: std::io::BufWriter<std::fs::File>,
    outputs: std::io::BufWriter<std::fs::File>,
    info: RecordInfo,
}

impl Files {
    fn create(dir: &Path, info: RecordInfo) -> Result<Self, RuntimeError> {
        let open = |name: &str| {
            let path = dir.join(name);
            std::fs::File::create(&path)
                .map(std::io::BufWriter::new)
                .map_err(|source| RuntimeError::Io {
                    path,
                    op: "create the record",
                    source,
                })
        };
        let files = Self {
            dir: dir.to_path_buf(),
            inputs: open(INPUTS_FILE)?,
            outputs: open(OUTPUTS_FILE)?,
            info,
        };
        files.write_info()?;
        Ok(files)
    }

    fn write_info(&self) -> Result<(), RuntimeError> {
        let path = self.dir.join(SETUP_FILE);
        Ok(crate::io::report::write_json(&path, &self.info)?)
    }

    fn write(&mut self, events: &[Event], text: &mut (String, String)) -> Result<(), RuntimeError> {
        text.0.clear();
        text.1.clear();
        for e in events {
            match e {
                Event::In(i) => {
                    self.info.inputs += 1;
                    encode_input(i, &mut text.0);
                }
                Event::Out { cycle, out } => {
                    self.info.cycles += 1;
                    encode_output(*cycle, out, &mut text.1);
                }
            }
        }
        let io = write_err;
        self.inputs
            .write_all(text.0.as_bytes())
            .map_err(io(self.dir.join(INPUTS_FILE)))?;
        self.outputs
            .write_all(text.1.as_bytes())
            .map_err(io(self.dir.join(OUTPUTS_FILE)))
    }

    fn finish(mut self, dropped: u64) -> Result<(), RuntimeError> {
        let io = write_err;
        self.inputs
            .flush()
            .map_err(io(self.dir.join(INPUTS_FILE)))?;
        self.outputs
            .flush()
            .map_err(io(self.dir.join(OUTPUTS_FILE)))?;
        self.info.dropped_events = dropped;
        self.info.complete = true;
        self.write_info()
    }
}

/// Starts recording into a new `parent/control-N` (off `control_cpu`).
pub fn start(
    parent: &Path,
    info: RecordInfo,
    control_cpu: Option<usize>,
) -> Result<Recorder, RuntimeError> {
    let dir = new_record_dir(parent)?;
    let mut files = Files::create(&dir, info)?;
    let ring: &'static mut Ring = Box::leak(Box::new(Ring::new()));
    let (producer, mut consumer) = ring.split();
    let (stop, dropped) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicU64::new(0)),
    );
    let (flag, lost) = (stop.clone(), dropped.clone());
    let thread = std::thread::Builder::new()
        .name("record".into())
        .spawn(move || -> Result<(), RuntimeError> {
            if !rt::best_effort_thread() {
                tracing::warn!("record thread: cannot leave the real-time scheduler");
            }
            if let Some(cpu) = control_cpu {
                if let Err(e) = rt::avoid_cpu(cpu) {
                    tracing::warn!("record thread: {}", crate::runtime::error_chain(&e));
                }
            }
            let mut batch = Vec::with_capacity(RECORD_RING);
            let mut text = (String::new(), String::new());
            loop {
                let stopping = flag.load(Ordering::Acquire);
                batch.clear();
                while let Some(e) = consumer.dequeue() {
                    batch.push(e);
                }
                files.write(&batch, &mut text)?;
                if stopping {
                    return files.finish(lost.load(Ordering::Relaxed));
                }
                std::thread::sleep(RECORD_POLL);
            }
        })
        .map_err(|source| RuntimeError::Thread {
            name: "record",
            source,
        })?;
    tracing::info!("control: recording into {}", dir.display());
    Ok(Recorder {
        producer,
        dropped,
        stop,
        thread: Some(thread),
    })
}
