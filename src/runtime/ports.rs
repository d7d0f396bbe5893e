//! iceoryx2 services of the real-time runtime (DESIGN.md "Real-time runtime"): fixed-size
//! `#[repr(C)]` payloads written in place into shared memory and read in place by subscribers;
//! no serialisation, no copy.
//!
//! Services are named `hvs/<instance>/<topic>` so that several runtimes (and parallel tests) can
//! share a machine. Frames and estimates are latest-only: a subscriber keeps one sample and a
//! consumer that falls behind sees the newest frame, never a queue of old ones.

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{blackboard, event, publish_subscribe};

pub use iceoryx2::prelude::ZeroCopySend;

use crate::core::hybrid::{Estimate, MethodId};

/// The service variant of every port: inter-process shared memory.
pub type Service = ipc::Service;
/// This process's iceoryx2 node.
pub type IpcNode = Node<Service>;
/// A publish-subscribe service of `T`, and its ports.
pub type PubSub<T> = publish_subscribe::PortFactory<Service, T, ()>;
pub type Publisher<T> = iceoryx2::port::publisher::Publisher<Service, T, ()>;
pub type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<Service, T, ()>;
pub type Sample<T> = iceoryx2::sample::Sample<Service, T, ()>;
/// An event service (wake-ups) and its ports.
pub type EventService = event::PortFactory<Service>;
pub type Notifier = iceoryx2::port::notifier::Notifier<Service>;
pub type Listener = iceoryx2::port::listener::Listener<Service>;

/// Largest frame the frame service carries: 224 x 224 RGB (camera.toml is checked against it at
/// start-up, see [`check_frame_size`]).
pub const FRAME_CAPACITY_BYTES: usize = 224 * 224 * 3;

/// One camera frame: sequence number, capture time and RGB8 pixels (row-major).
#[derive(Debug, ZeroCopySend)]
#[type_name("hvs::Frame")]
#[repr(C)]
pub struct Frame {
    pub seq: u64,
    /// Monotonic capture time (CLOCK_MONOTONIC, ns).
    pub t_capture_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    /// Tendon configuration when the frame was taken (plant state or servo readback): the IBVS
    /// Jacobian is evaluated there.
    pub q_mm: [f64; 2],
    pub pixels: [u8; FRAME_CAPACITY_BYTES],
}

impl Frame {
    /// The valid part of the pixel buffer.
    pub fn rgb(&self) -> &[u8] {
        let len = (self.width_px as usize * self.height_px as usize * 3).min(FRAME_CAPACITY_BYTES);
        &self.pixels[..len]
    }
}

/// An estimate on the wire ([`Estimate`] with its method as a byte, checked on receipt).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::EstimateMsg")]
#[repr(C)]
pub struct EstimateMsg {
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    pub t_done_ns: u64,
    pub dq_mm: [f64; 2],
    pub sad: f64,
    /// 1 = IBVS, 2 = DLBVS ([`MethodId`]).
    pub method: u8,
    pub features_found: u8,
    pub valid: u8,
    pub _reserved: [u8; 5],
}

impl From<&Estimate> for EstimateMsg {
    fn from(e: &Estimate) -> Self {
        Self {
            frame_seq: e.frame_seq,
            t_capture_ns: e.t_capture_ns,
            t_done_ns: e.t_done_ns,
            dq_mm: e.dq_mm,
            sad: e.sad,
            method: e.method as u8,
            features_found: u8::from(e.features_found),
            valid: u8::from(e.valid),
            _reserved: [0; 5],
        }
    }
}

/// A wire estimate that does not decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("estimate of frame {frame_seq}: method byte {method} is neither 1 (IBVS) nor 2 (DLBVS)")]
pub struct BadEstimate {
    pub frame_seq: u64,
    pub method: u8,
}

impl TryFrom<&EstimateMsg> for Estimate {
    type Error = BadEstimate;
    fn try_from(m: &EstimateMsg) -> Result<Self, BadEstimate> {
        let method = match m.method {
            1 => MethodId::Ibvs,
            2 => MethodId::Dlbvs,
            other => {
                return Err(BadEstimate {
                    frame_seq: m.frame_seq,
                    method: other,
                })
            }
        };
        Ok(Estimate {
            method,
            frame_seq: m.frame_seq,
            t_capture_ns: m.t_capture_ns,
            t_done_ns: m.t_done_ns,
            dq_mm: m.dq_mm,
            sad: m.sad,
            features_found: m.features_found != 0,
            valid: m.valid != 0,
        })
    }
}

/// The tendon configuration of the (simulated or real) robot.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::PlantStateMsg")]
#[repr(C)]
pub struct PlantStateMsg {
    pub t_ns: u64,
    /// Where the tendons are (what the camera sees), actuator noise included.
    pub q_mm: [f64; 2],
    /// Where the robot rests without the noise (servo output plus impact displacements): the
    /// pose task completion is judged on, as in the lockstep simulator.
    pub q_rest_mm: [f64; 2],
}

/// The command to the actuators, published every control cycle.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::CommandMsg")]
#[repr(C)]
pub struct CommandMsg {
    pub cycle: u64,
    pub t_ns: u64,
    pub q_mm: [f64; 2],
}

/// One control decision (one per frame, or per missed frame), for the recorder. `seq` counts
/// decisions so the recorder can prove nothing was lost.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("hvs::TelemetryMsg")]
#[repr(C)]
pub struct TelemetryMsg {
    pub seq: u64,
    pub t_ns: u64,
    /// Frame of the newest estimate at the decision (0 if none yet).
    pub frame_seq: u64,
    pub t_capture_ns: u64,
    pub t_estimate_done_ns: u64,
    /// The setpoint the decision leads to, and the step applied (0 when holding).
    pub q_target_mm: [f64; 2],
    pub dq_mm: [f64; 2],
    pub sad: f64,
    pub total_misses: u64,
    /// Control-loop wake-up latency and compute time of the deciding cycle.
    pub wake_latency_ns: u64,
    pub cycle_time_ns: u64,
    pub features_found: u8,
    /// 1 IBVS, 2 DLBVS.
    pub preferred: u8,
    /// 0 none, 1 IBVS, 2 DLBVS.
    pub applied: u8,
    /// 0 preferred, 1 fallback, 2 hold, 3 stop.
    pub reason: u8,
    pub _reserved: [u8; 4],
}

/// An iceoryx2 error, kept as the cause.
pub type PortCause = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Errors of the IPC layer; each names the service and the operation.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("iceoryx2 service `{service}`: cannot {op}")]
    Port {
        service: String,
        op: &'static str,
        #[source]
        source: PortCause,
    },
    #[error("camera.toml gives {width_px}x{height_px} RGB ({bytes} bytes), more than the frame service carries ({FRAME_CAPACITY_BYTES} bytes)")]
    FrameTooLarge {
        width_px: u32,
        height_px: u32,
        bytes: usize,
    },
}

/// Maps an iceoryx2 error of operation `op` on `service` into [`IpcError::Port`].
pub fn port_err<'a, E: std::error::Error + Send + Sync + 'static>(
    service: &'a str,
    op: &'static str,
) -> impl FnOnce(E) -> IpcError + 'a {
    move |e| IpcError::Port {
        service: service.to_string(),
        op,
        source: Box::new(e),
    }
}

/// Refuses a camera whose frames do not fit [`Frame`].
pub fn check_frame_size(width_px: u32, height_px: u32) -> Result<(), IpcError> {
    let bytes = width_px as usize * height_px as usize * 3;
    if bytes > FRAME_CAPACITY_BYTES {
        return Err(IpcError::FrameTooLarge {
            width_px,
            height_px,
            bytes,
        });
    }
    Ok(())
}

/// `hvs/<instance>/<topic>`.
pub fn service_name(instance: &str, topic: &str) -> String {
    format!("hvs/{instance}/{topic}")
}

/// Creates this process's node after removing the resources of nodes whose processes died
/// (a `kill -9` leaves them behind). Returns the node and how many dead nodes were cleaned.
pub fn node() -> Result<(IpcNode, usize), IpcError> {
    // iceoryx2 warns on every start that no config file exists; the defaults are what we use.
    // IOX2_LOG_LEVEL still overrides.
    set_log_level_from_env_or(LogLevel::Error);
    let mut cleaned = 0;
    let list = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    list.map_err(port_err("(nodes)", "list the nodes"))?;
    let node = NodeBuilder::new()
        .create::<Service>()
        .map_err(port_err("(node)", "create the node"))?;
    Ok((node, cleaned))
}

/// A node that leaves SIGINT/SIGTERM alone (for a helper thread of a process that has its own).
pub fn quiet_node() -> Result<IpcNode, IpcError> {
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Service>()
        .map_err(port_err("(node)", "create the node"))
}

fn to_service_name(name: &str) -> Result<ServiceName, IpcError> {
    name.try_into().map_err(port_err(name, "use the name"))
}

/// Names of the iceoryx2 services of `instance` that exist on this machine (a clean shutdown
/// leaves none).
pub fn services_of(instance: &str) -> Result<Vec<String>, IpcError> {
    use iceoryx2::service::Service as _;
    let prefix = service_name(instance, "");
    let mut out = Vec::new();
    ipc::Service::list(Config::global_config(), |details| {
        let name = details.static_details.name().to_string();
        if name.starts_with(&prefix) {
            out.push(name);
        }
        CallbackProgression::Continue
    })
    .map_err(port_err("(services)", "list the services"))?;
    Ok(out)
}

/// Opens (or creates) a latest-only publish-subscribe service of `T`.
pub fn latest_only<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &IpcNode,
    name: &str,
) -> Result<PubSub<T>, IpcError> {
    pubsub(node, name, 1, 1)
}

/// A publish-subscribe service of `T` keeping `history` samples for late subscribers and
/// `buffer` per subscriber; a full buffer drops its oldest sample (never blocks the publisher).
pub fn pubsub<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &IpcNode,
    name: &str,
    history: usize,
    buffer: usize,
) -> Result<PubSub<T>, IpcError> {
    let service_name = to_service_name(name)?;
    node.service_builder(&service_name)
        .publish_subscribe::<T>()
        .history_size(history)
        .subscriber_max_buffer_size(buffer)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(port_err(name, "open or create the service"))
}

/// A publisher on `service`.
pub fn publisher<T: ZeroCopySend + core::fmt::Debug + 'static>(
    service: &PubSub<T>,
    name: &str,
) -> Result<Publisher<T>, IpcError> {
    service
        .publisher_builder()
        .create()
        .map_err(port_err(name, "create a publisher"))
}

/// A subscriber on `service`.
pub fn subscriber<T: ZeroCopySend + core::fmt::Debug + 'static>(
    service: &PubSub<T>,
    name: &str,
) -> Result<Subscriber<T>, IpcError> {
    service
        .subscriber_builder()
        .create()
        .map_err(port_err(name, "create a subscriber"))
}

/// Sends a copy of `value` (small payloads).
pub fn send<T: ZeroCopySend + core::fmt::Debug + Copy + 'static>(
    publisher: &Publisher<T>,
    value: T,
    name: &str,
) -> Result<(), IpcError> {
    publisher
        .send_copy(value)
        .map(|_| ())
        .map_err(port_err(name, "send"))
}

/// The next sample, if any.
pub fn receive<T: ZeroCopySend + core::fmt::Debug + 'static>(
    subscriber: &Subscriber<T>,
    name: &str,
) -> Result<Option<Sample<T>>, IpcError> {
    subscriber.receive().map_err(port_err(name, "receive"))
}

/// Publishes one sample written in place into the loaned shared memory.
///
/// # Safety
/// `init` must initialise every field of the `T` it is given.
pub unsafe fn publish_in_place<T: ZeroCopySend + core::fmt::Debug + 'static>(
    publisher: &Publisher<T>,
    name: &str,
    init: impl FnOnce(*mut T),
) -> Result<(), IpcError> {
    let mut sample = publisher.loan_uninit().map_err(port_err(name, "loan"))?;
    init(sample.payload_mut().as_mut_ptr());
    // SAFETY: the caller initialised every field.
    unsafe { sample.assume_init() }
        .send()
        .map(|_| ())
        .map_err(port_err(name, "send"))
}

/// The event service `<name>/ready`: the producer of `name` notifies after each publish, and
/// consumers that have nothing else to do block on its listener instead of polling (DESIGN.md:
/// events wake the estimators and the recorder; the control loop keeps its own clock).
pub fn wakeup(node: &IpcNode, name: &str) -> Result<EventService, IpcError> {
    let event_name = wakeup_name(name);
    let service_name = to_service_name(&event_name)?;
    node.service_builder(&service_name)
        .event()
        .open_or_create()
        .map_err(port_err(&event_name, "open or create the event service"))
}

/// A notifier on the wake-up service of `name`.
pub fn notifier(events: &EventService, name: &str) -> Result<Notifier, IpcError> {
    events
        .notifier_builder()
        .create()
        .map_err(port_err(name, "create a notifier"))
}

/// A listener on the wake-up service of `name`.
pub fn listener(events: &EventService, name: &str) -> Result<Listener, IpcError> {
    events
        .listener_builder()
        .create()
        .map_err(port_err(name, "create a listener"))
}

/// Wakes the listeners of `notifier`'s service.
pub fn notify(notifier: &Notifier, name: &str) -> Result<(), IpcError> {
    notifier
        .notify()
        .map(|_| ())
        .map_err(port_err(name, "notify"))
}

/// The name of the event service that announces new samples on the service `name`.
pub fn wakeup_name(name: &str) -> String {
    format!("{name}/ready")
}

/// Key of the command entry on the command blackboard.
pub const COMMAND_KEY: u64 = 0;

/// The command blackboard: one [`CommandMsg`] entry in shared memory that the control loop
/// overwrites in place every cycle (no sample loan, so no allocation) and the actuator side reads.
pub type CommandBoard = blackboard::PortFactory<Service, u64>;

/// The control process's side of the command blackboard: it owns the board and overwrites the
/// command in place (no allocation).
pub struct CommandWriter {
    entry: iceoryx2::port::writer::EntryHandleMut<Service, u64, CommandMsg>,
    _writer: iceoryx2::port::writer::Writer<Service, u64>,
    _board: CommandBoard,
}

impl CommandWriter {
    /// Creates the command blackboard `name` with `initial` as its value.
    pub fn create(node: &IpcNode, name: &str, initial: CommandMsg) -> Result<Self, IpcError> {
        let service_name = to_service_name(name)?;
        let board = node
            .service_builder(&service_name)
            .blackboard_creator::<u64>()
            .add::<CommandMsg>(COMMAND_KEY, initial)
            .create()
            .map_err(port_err(name, "create the blackboard"))?;
        let writer = board
            .writer_builder()
            .create()
            .map_err(port_err(name, "create the writer"))?;
        let entry = writer
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(name, "open the command entry"))?;
        Ok(Self {
            entry,
            _writer: writer,
            _board: board,
        })
    }

    /// Overwrites the command in place.
    pub fn write(&mut self, command: CommandMsg) {
        self.entry.update_with_copy(command);
    }
}

/// The actuator side of the command blackboard.
pub struct CommandReader {
    entry: iceoryx2::port::reader::EntryHandle<Service, u64, CommandMsg>,
    _reader: iceoryx2::port::reader::Reader<Service, u64>,
    _board: CommandBoard,
}

impl CommandReader {
    /// Opens the command blackboard `name` (fails until the control process has created it).
    pub fn open(node: &IpcNode, name: &str) -> Result<Self, IpcError> {
        let service_name = to_service_name(name)?;
        let board = node
            .service_builder(&service_name)
            .blackboard_opener::<u64>()
            .open()
            .map_err(port_err(name, "open the blackboard"))?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(port_err(name, "create the reader"))?;
        let entry = reader
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(name, "open the command entry"))?;
        Ok(Self {
            entry,
            _reader: reader,
            _board: board,
        })
    }

    /// The newest command.
    pub fn read(&self) -> CommandMsg {
        *self.entry.get()
    }
}

/// Whether SIGINT or SIGTERM arrived since the last call (iceoryx2's handler records it; the
/// first call, or a [`Node`] with its default signal handling, installs it). An uncontended
/// process-local lock and an atomic swap, no system call, unlike `Node::wait(ZERO)` (a
/// `nanosleep`): for the control cycle. It consumes the request: the caller must act on `true`.
pub fn take_stop_request() -> bool {
    iceoryx2_bb_posix::signal::SignalHandler::termination_requested()
}

/// Blocks until `listener` (of the event service `service`, named in errors) is notified or
/// `timeout` passes. A signal interrupting the wait (SIGINT/SIGTERM) is not an error: the
/// caller's next `Node::wait` reports the stop request.
pub fn wait_for_event(
    listener: &Listener,
    service: &str,
    timeout: core::time::Duration,
) -> Result<(), IpcError> {
    match listener.timed_wait(|_| {}, timeout) {
        Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
        Err(e) => Err(port_err(service, "wait for an event")(e)),
    }
}

/// Whether the node saw no SIGINT/SIGTERM (a non-blocking check for the non-real-time loops).
pub fn keep_running(node: &IpcNode) -> bool {
    node.wait(core::time::Duration::ZERO).is_ok()
}

/// Opens (or creates) a queued publish-subscribe service of `T` (telemetry: nothing may be
/// dropped while the recorder keeps up; `depth` samples of slack).
pub fn queued<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &IpcNode,
    name: &str,
    depth: usize,
) -> Result<PubSub<T>, IpcError> {
    pubsub(node, name, 0, depth)
}

/// The header of a frame (everything but the pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHeader {
    pub seq: u64,
    pub t_capture_ns: u64,
    pub width_px: u32,
    pub height_px: u32,
    pub q_mm: [f64; 2],
}

/// Publishes one frame, writing it in place into the loaned shared-memory sample: `fill`
/// receives the header (to complete, e.g. with the camera's timestamp) and the pixel buffer
/// (zeroed); nothing of the frame passes through the stack. When `fill` returns `Ok(false)` or
/// an error, nothing is published. Returns the header as sent, if sent.
pub fn publish_frame<E: From<IpcError>>(
    publisher: &Publisher<Frame>,
    mut header: FrameHeader,
    fill: impl FnOnce(&mut FrameHeader, &mut [u8]) -> Result<bool, E>,
) -> Result<Option<FrameHeader>, E> {
    let mut sample = publisher
        .loan_uninit()
        .map_err(port_err("frames", "loan a frame"))?;
    let frame = sample.payload_mut().as_mut_ptr();
    // SAFETY: `frame` points to a sample of the right size and alignment owned by us until
    // `send` or drop; the pixel array is zeroed before it is exposed as a slice (u8 has no
    // invalid bit patterns), and every header field is written before `assume_init`. A sample
    // dropped unsent goes back to the pool uninitialised, which is allowed.
    unsafe {
        let pixels = core::ptr::addr_of_mut!((*frame).pixels).cast::<u8>();
        core::ptr::write_bytes(pixels, 0, FRAME_CAPACITY_BYTES);
        let buf = core::slice::from_raw_parts_mut(pixels, FRAME_CAPACITY_BYTES);
        if !fill(&mut header, buf)? {
            return Ok(None);
        }
        core::ptr::addr_of_mut!((*frame).seq).write(header.seq);
        core::ptr::addr_of_mut!((*frame).t_capture_ns).write(header.t_capture_ns);
        core::ptr::addr_of_mut!((*frame).width_px).write(header.width_px);
        core::ptr::addr_of_mut!((*frame).height_px).write(header.height_px);
        core::ptr::addr_of_mut!((*frame).q_mm).write(header.q_mm);
        sample
            .assume_init()
            .send()
            .map_err(port_err("frames", "send a frame"))?;
    }
    Ok(Some(header))
}

/// Whether `addr` lies in a shared (`s`) mapping of this process, and that mapping's path
/// (Linux `/proc/self/maps`). The zero-copy test uses it on a received payload.
pub fn shared_mapping_of(addr: usize) -> Option<String> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines().find_map(|line| {
        let mut parts = line.split_whitespace();
        let range = parts.next()?;
        let perms = parts.next()?;
        let (lo, hi) = range.split_once('-')?;
        let (lo, hi) = (
            usize::from_str_radix(lo, 16).ok()?,
            usize::from_str_radix(hi, 16).ok()?,
        );
        if !(lo..hi).contains(&addr) || perms.as_bytes().get(3) != Some(&b's') {
            return None;
        }
        Some(parts.nth(3).unwrap_or("").to_string())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimates_round_trip_and_bad_method_bytes_are_refused() {
        let e = Estimate {
            method: MethodId::Dlbvs,
            frame_seq: 7,
            t_capture_ns: 100,
            t_done_ns: 250,
            dq_mm: [0.25, -0.5],
            sad: 0.07,
            features_found: true,
            valid: false,
        };
        let msg = EstimateMsg::from(&e);
        assert_eq!(Estimate::try_from(&msg), Ok(e));
        let bad = EstimateMsg { method: 9, ..msg };
        assert_eq!(
            Estimate::try_from(&bad),
            Err(BadEstimate {
                frame_seq: 7,
                method: 9
            })
        );
    }

    #[test]
    fn a_stop_request_is_seen_once() {
        // The first call installs iceoryx2's handler (and forgets any earlier request).
        let _ = take_stop_request();
        assert!(!take_stop_request());
        // SAFETY: raise(3) on this thread; the handler just installed records the signal.
        assert_eq!(unsafe { libc::raise(libc::SIGINT) }, 0);
        assert!(take_stop_request());
        assert!(!take_stop_request(), "the request is consumed");
    }

    #[test]
    fn frame_size_is_checked_against_the_capacity() {
        assert!(check_frame_size(224, 224).is_ok());
        let err = check_frame_size(640, 480).unwrap_err().to_string();
        assert!(err.contains("640x480"), "{err}");
    }
}
