//! The control process's telemetry publisher: a non-real-time thread that drains the control
//! loop's lock-free ring into the queued `telemetry` service and raises `telemetry/ready`.
//! iceoryx2 0.10 allocates a small block per loaned sample, so samples are loaned here, never in
//! the loop.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use super::ports::{self, topic, IpcError, TelemetryMsg};
use super::rt;
use super::RuntimeError;
use crate::config::TELEMETRY_RING;

/// How often the thread drains the control loop's ring. Decisions come at camera rate, so the
/// ring (TELEMETRY_RING deep) holds tens of seconds; rare wake-ups keep the other CPU quiet (on
/// a VM every busy vCPU competes with the control loop's for the host).
const TELEMETRY_POLL: Duration = Duration::from_millis(20);

/// The consumer end of the ring between the control loop and this thread.
pub type RingConsumer = heapless::spsc::Consumer<'static, TelemetryMsg, TELEMETRY_RING>;

/// The running thread; dropping it drains the ring one last time and joins.
pub struct TelemetryThread {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Drop for TelemetryThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The thread's ports.
struct Ports {
    _instance: ports::Instance,
    publisher: ports::Pub<TelemetryMsg>,
    notifier: ports::Notify,
}

fn open(instance: &str, depth: usize) -> Result<Ports, IpcError> {
    let instance = ports::Instance::quiet(instance, depth)?;
    Ok(Ports {
        publisher: instance.publisher(topic::TELEMETRY)?,
        notifier: instance.notifier(topic::TELEMETRY)?,
        _instance: instance,
    })
}

/// Sends what the ring holds; logs (does not stop on) a failed send.
fn drain(ring: &mut RingConsumer, p: &Ports) {
    let mut sent = 0usize;
    while let Some(m) = ring.dequeue() {
        match p.publisher.send(m) {
            Ok(()) => sent += 1,
            Err(e) => tracing::error!("telemetry: {}", crate::runtime::error_chain(&e)),
        }
    }
    if sent > 0 {
        if let Err(e) = p.notifier.notify() {
            tracing::error!("telemetry: {}", crate::runtime::error_chain(&e));
        }
    }
}

/// Starts the thread, off `control_cpu` (its wake-ups and system calls would land in the loop's
/// cycles), and waits until its ports are open.
pub fn spawn(
    instance: String,
    depth: usize,
    mut ring: RingConsumer,
    control_cpu: Option<usize>,
) -> Result<TelemetryThread, RuntimeError> {
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), IpcError>>();
    let flag = stop.clone();
    let handle = std::thread::Builder::new()
        .name("telemetry".into())
        .spawn(move || {
            // Off the control loop's priority and CPU: it only forwards telemetry.
            if !rt::best_effort_thread() {
                tracing::warn!("telemetry thread: cannot leave the real-time scheduler");
            }
            if let Some(cpu) = control_cpu {
                if let Err(e) = rt::avoid_cpu(cpu) {
                    tracing::warn!(
                        "telemetry thread: {}; it may share the control CPU",
                        crate::runtime::error_chain(&e)
                    );
                }
            }
            let p = match open(&instance, depth) {
                Ok(p) => {
                    let _ = ready_tx.send(Ok(()));
                    p
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            loop {
                let stopping = flag.load(Ordering::Acquire);
                drain(&mut ring, &p);
                if stopping {
                    return;
                }
                std::thread::sleep(TELEMETRY_POLL);
            }
        })
        .map_err(|source| RuntimeError::Thread {
            name: "telemetry",
            source,
        })?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(TelemetryThread {
            stop,
            handle: Some(handle),
        }),
        Ok(Err(e)) => Err(e.into()),
        Err(_) => Err(RuntimeError::ThreadDied { name: "telemetry" }),
    }
}
