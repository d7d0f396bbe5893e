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

mod attach;
mod messages;

pub use self::attach::{existing, existing_wakeup, latest_only_as, publishers, Opening};

pub use self::messages::{
    check_frame_size, BadEstimate, CommandMsg, EstimateMsg, Frame, FrameHeader, PlantStateMsg,
    ServoStateMsg, TelemetryMsg, ACTUATION_UNKNOWN, FRAME_CAPACITY_BYTES,
};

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
    /// The command board's entry is still marked as written by a `control` that died (iceoryx2
    /// #2008: a killed writer's entry handle is never released while the service lives); the
    /// actuator side releases the board when the command goes stale, which removes the service.
    #[error("iceoryx2 service `{service}`: its command entry is held by a dead writer; waiting for the actuator side to release the board")]
    OrphanedBoard { service: String },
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
    catch_stop_signals();
    let cleaned = cleanup_dead_nodes()?;
    let node = NodeBuilder::new()
        .create::<Service>()
        .map_err(port_err("(node)", "create the node"))?;
    Ok((node, cleaned))
}

/// A node for an observer of a run (`hvs monitor`): stop signals caught as [`node`]'s, but no
/// clean-up of other nodes' resources (an observer changes nothing).
pub fn observer_node() -> Result<IpcNode, IpcError> {
    set_log_level_from_env_or(LogLevel::Error);
    catch_stop_signals();
    NodeBuilder::new()
        .create::<Service>()
        .map_err(port_err("(node)", "create the node"))
}

/// Installs iceoryx2's handler of SIGINT/SIGTERM now, once per process. iceoryx2 installs it
/// lazily, at the first `Node::wait`: a process stopped in its start-up (a Ctrl-C right after
/// `hvs run`, the supervisor stopping a child that is still loading its model) died of the
/// signal instead of stopping cleanly and writing its files.
fn catch_stop_signals() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    // Nothing can have been recorded before the handler existed: the first read consumes nothing.
    INSTALLED.call_once(|| {
        take_stop_request();
    });
}

/// Removes the resources of nodes whose processes died; how many.
pub fn cleanup_dead_nodes() -> Result<usize, IpcError> {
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
    Ok(cleaned)
}

/// How many nodes on this machine are dead (their process is gone, their resources are not).
pub fn dead_nodes() -> Result<usize, IpcError> {
    set_log_level_from_env_or(LogLevel::Error);
    let mut dead = 0;
    let list = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(_) = state {
            dead += 1;
        }
        CallbackProgression::Continue
    });
    list.map_err(port_err("(nodes)", "list the nodes"))?;
    Ok(dead)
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

    /// Takes over the command blackboard `name` if it exists (the actuator side keeps it open
    /// after a `control` died: its dead writer was cleaned up with the dead node), returning the
    /// last command written there; creates it with `initial` otherwise. Fails while another
    /// live `control` writes it.
    pub fn open_or_create(
        node: &IpcNode,
        name: &str,
        initial: CommandMsg,
    ) -> Result<(Self, Option<CommandMsg>), IpcError> {
        let service_name = to_service_name(name)?;
        let Ok(board) = node
            .service_builder(&service_name)
            .blackboard_opener::<u64>()
            .open()
        else {
            return Ok((Self::create(node, name, initial)?, None));
        };
        let writer = board.writer_builder().create().map_err(port_err(
            name,
            "take over the writer (is another control running?)",
        ))?;
        let entry = writer
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(name, "open the command entry"))?;
        let reader = board
            .reader_builder()
            .create()
            .map_err(port_err(name, "create a reader"))?;
        let last = *reader
            .entry::<CommandMsg>(&COMMAND_KEY)
            .map_err(port_err(name, "read the command entry"))?
            .get();
        Ok((
            Self {
                entry,
                _writer: writer,
                _board: board,
            },
            Some(last),
        ))
    }

    /// Overwrites the command in place.
    pub fn write(&mut self, command: CommandMsg) {
        self.entry.update_with_copy(command);
    }
}

/// The actuator side's hold on the command board: opened once control created it (retried every
/// `retry_cycles`), released when its command has gone stale so that a new control can create
/// it afresh (iceoryx2 #2008, see [`IpcError::OrphanedBoard`]); the last command read is kept,
/// so a released board's command stays stale until a fresh one comes.
pub struct CommandInput {
    name: String,
    retry_cycles: u64,
    board: Option<CommandReader>,
    last: Option<CommandMsg>,
}

impl CommandInput {
    pub fn new(name: String, retry_cycles: u64) -> Self {
        Self {
            name,
            retry_cycles: retry_cycles.max(1),
            board: None,
            last: None,
        }
    }

    /// The newest command at cycle `cycle` (None before control ever wrote one).
    pub fn poll(&mut self, node: &IpcNode, cycle: u64) -> Option<CommandMsg> {
        if self.board.is_none() && cycle.is_multiple_of(self.retry_cycles) {
            self.board = CommandReader::open(node, &self.name).ok();
        }
        if let Some(b) = &self.board {
            self.last = Some(b.read());
        }
        self.last
    }

    /// Lets go of the board (its writer died or hangs); the resources of dead nodes are removed
    /// so that the service goes away once nobody else holds it.
    pub fn release(&mut self) {
        if self.board.take().is_some() {
            let _ = cleanup_dead_nodes();
        }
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

/// Whether SIGINT or SIGTERM arrived since the last call (iceoryx2's handler records it;
/// [`node`] installs it). An uncontended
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
        core::ptr::addr_of_mut!((*frame).epoch).write(header.epoch);
        core::ptr::addr_of_mut!((*frame).seq).write(header.seq);
        core::ptr::addr_of_mut!((*frame).t_capture_ns).write(header.t_capture_ns);
        core::ptr::addr_of_mut!((*frame).t_published_ns).write(header.t_published_ns);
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
    fn a_stop_request_is_seen_once() {
        // The first call installs iceoryx2's handler (and forgets any earlier request).
        let _ = take_stop_request();
        assert!(!take_stop_request());
        // SAFETY: raise(3) on this thread; the handler just installed records the signal.
        assert_eq!(unsafe { libc::raise(libc::SIGINT) }, 0);
        assert!(take_stop_request());
        assert!(!take_stop_request(), "the request is consumed");
    }
}
