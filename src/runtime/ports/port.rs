//! Ports that carry their service's name, so that an error names the topic without the caller
//! passing it again: publishers, subscribers, and the notifier and listener of a wake-up event.
//! Nothing here allocates unless an operation fails (the control cycle receives through them).

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::prelude::*;

use super::messages::{Frame, FrameHeader, FRAME_CAPACITY_BYTES};
use super::{port_err, EventService, IpcError, PubSub, Publisher, Sample, Subscriber};

/// A publisher on a topic's service.
pub struct Pub<T: ZeroCopySend + core::fmt::Debug + 'static> {
    port: Publisher<T>,
    _service: PubSub<T>,
    name: String,
}

impl<T: ZeroCopySend + core::fmt::Debug + 'static> Pub<T> {
    pub(super) fn create(service: PubSub<T>, name: String) -> Result<Self, IpcError> {
        let port = service
            .publisher_builder()
            .create()
            .map_err(port_err(&name, "create a publisher"))?;
        Ok(Self {
            port,
            _service: service,
            name,
        })
    }

    /// The service's name (`hvs/<instance>/<topic>`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Publishes one sample written in place into the loaned shared memory.
    ///
    /// # Safety
    /// `init` must initialise every field of the `T` it is given.
    pub unsafe fn send_in_place(&self, init: impl FnOnce(*mut T)) -> Result<(), IpcError> {
        let mut sample = self
            .port
            .loan_uninit()
            .map_err(port_err(&self.name, "loan"))?;
        init(sample.payload_mut().as_mut_ptr());
        // SAFETY: the caller initialised every field.
        unsafe { sample.assume_init() }
            .send()
            .map(|_| ())
            .map_err(port_err(&self.name, "send"))
    }
}

impl<T: ZeroCopySend + core::fmt::Debug + Copy + 'static> Pub<T> {
    /// Sends a copy of `value` (small payloads).
    pub fn send(&self, value: T) -> Result<(), IpcError> {
        self.port
            .send_copy(value)
            .map(|_| ())
            .map_err(port_err(&self.name, "send"))
    }
}

impl Pub<Frame> {
    /// Publishes one frame, writing it in place into the loaned shared-memory sample: `fill`
    /// receives the header (to complete, e.g. with the camera's timestamp) and the pixel buffer
    /// (zeroed); nothing of the frame passes through the stack. When `fill` returns `Ok(false)`
    /// or an error, nothing is published. Returns the header as sent, if sent.
    pub fn publish_frame<E: From<IpcError>>(
        &self,
        mut header: FrameHeader,
        fill: impl FnOnce(&mut FrameHeader, &mut [u8]) -> Result<bool, E>,
    ) -> Result<Option<FrameHeader>, E> {
        let mut sample = self
            .port
            .loan_uninit()
            .map_err(port_err(&self.name, "loan a frame"))?;
        let frame = sample.payload_mut().as_mut_ptr();
        // SAFETY: `frame` points to a sample of the right size and alignment owned by us until
        // `send` or drop; the pixel array is zeroed before it is exposed as a slice (u8 has no
        // invalid bit patterns), and every header field is written before `assume_init`. A
        // sample dropped unsent goes back to the pool uninitialised, which is allowed.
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
                .map_err(port_err(&self.name, "send a frame"))?;
        }
        Ok(Some(header))
    }
}

/// A subscriber on a topic's service.
pub struct Sub<T: ZeroCopySend + core::fmt::Debug + 'static> {
    port: Subscriber<T>,
    service: PubSub<T>,
    name: String,
}

impl<T: ZeroCopySend + core::fmt::Debug + 'static> Sub<T> {
    pub(super) fn create(service: PubSub<T>, name: String) -> Result<Self, IpcError> {
        let port = service
            .subscriber_builder()
            .create()
            .map_err(port_err(&name, "create a subscriber"))?;
        Ok(Self {
            port,
            service,
            name,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The next sample, if any (read in place: the sample borrows the shared memory).
    pub fn receive(&self) -> Result<Option<Sample<T>>, IpcError> {
        self.port.receive().map_err(port_err(&self.name, "receive"))
    }

    /// The newest sample, after taking every one that arrived.
    pub fn newest(&self) -> Result<Option<Sample<T>>, IpcError> {
        let mut newest = None;
        while let Some(s) = self.receive()? {
            newest = Some(s);
        }
        Ok(newest)
    }

    /// Publishers connected to the service now.
    pub fn publishers(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }
}

/// The notifier of a topic's wake-up event.
pub struct Notify {
    port: iceoryx2::port::notifier::Notifier<super::Service>,
    _service: EventService,
    name: String,
}

impl Notify {
    pub(super) fn create(service: EventService, name: String) -> Result<Self, IpcError> {
        let port = service
            .notifier_builder()
            .create()
            .map_err(port_err(&name, "create a notifier"))?;
        Ok(Self {
            port,
            _service: service,
            name,
        })
    }

    /// Wakes the listeners.
    pub fn notify(&self) -> Result<(), IpcError> {
        self.port
            .notify()
            .map(|_| ())
            .map_err(port_err(&self.name, "notify"))
    }
}

/// A listener on a topic's wake-up event.
pub struct Listen {
    port: iceoryx2::port::listener::Listener<super::Service>,
    _service: EventService,
    name: String,
}

impl Listen {
    pub(super) fn create(service: EventService, name: String) -> Result<Self, IpcError> {
        let port = service
            .listener_builder()
            .create()
            .map_err(port_err(&name, "create a listener"))?;
        Ok(Self {
            port,
            _service: service,
            name,
        })
    }

    /// Blocks until the event is notified or `timeout` passes. A signal interrupting the wait
    /// (SIGINT/SIGTERM) is not an error: the caller's next stop check reports the request.
    pub fn wait(&self, timeout: core::time::Duration) -> Result<(), IpcError> {
        match self.port.timed_wait(|_| {}, timeout) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(port_err(&self.name, "wait for an event")(e)),
        }
    }
}
