//! One process's view of an instance's services: its iceoryx2 node, the instance name, and how
//! services are reached. A run's processes open or create them; an observer (`hvs monitor`)
//! opens only services that exist, with whatever settings their creator chose, so it can never
//! create a service with other settings than the run's, nor keep one alive on its own.

use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;

use super::port::{Listen, Notify, Pub, Sub};
use super::topic::{Delivery, Topic};
use super::{port_err, EventService, IpcError, IpcNode, PubSub};

/// How this process reaches the instance's services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opening {
    OrCreate,
    Existing,
}

/// This process's node on the services `hvs/<instance>/…`.
pub struct Instance {
    node: IpcNode,
    instance: String,
    /// Slack per subscriber of a [`Delivery::Queued`] topic (rt.toml `telemetry_depth`).
    queue_depth: usize,
    opening: Opening,
}

impl Instance {
    /// A run's process on `instance`: its node is created after the resources of nodes whose
    /// processes died are removed (a `kill -9` leaves them). Returns how many were.
    pub fn join(instance: &str, queue_depth: usize) -> Result<(Self, usize), IpcError> {
        let (node, cleaned) = super::node()?;
        Ok((
            Self::with(node, instance, queue_depth, Opening::OrCreate),
            cleaned,
        ))
    }

    /// An observer of a run (`hvs monitor`): stop signals caught as a run's process's, but no
    /// clean-up of other nodes' resources and no service created.
    pub fn observe(instance: &str, queue_depth: usize) -> Result<Self, IpcError> {
        let node = super::observer_node()?;
        Ok(Self::with(node, instance, queue_depth, Opening::Existing))
    }

    /// A helper thread's node of a process that handles SIGINT/SIGTERM itself.
    pub fn quiet(instance: &str, queue_depth: usize) -> Result<Self, IpcError> {
        let node = super::quiet_node()?;
        Ok(Self::with(node, instance, queue_depth, Opening::OrCreate))
    }

    /// `join` or `observe`, as `opening` says.
    pub fn reach(instance: &str, queue_depth: usize, opening: Opening) -> Result<Self, IpcError> {
        match opening {
            Opening::OrCreate => Ok(Self::join(instance, queue_depth)?.0),
            Opening::Existing => Self::observe(instance, queue_depth),
        }
    }

    fn with(node: IpcNode, instance: &str, queue_depth: usize, opening: Opening) -> Self {
        Self {
            node,
            instance: instance.to_string(),
            queue_depth,
            opening,
        }
    }

    pub fn instance(&self) -> &str {
        &self.instance
    }

    pub fn node(&self) -> &IpcNode {
        &self.node
    }

    pub fn opening(&self) -> Opening {
        self.opening
    }

    /// Whether the node saw no SIGINT/SIGTERM (a non-blocking check for the non-real-time loops).
    pub fn keep_running(&self) -> bool {
        self.node.wait(core::time::Duration::ZERO).is_ok()
    }

    /// The service of `topic`: opened or created with the topic's delivery; for an observer,
    /// opened if it exists (None if not).
    fn service<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        topic: Topic<T>,
    ) -> Result<Option<(PubSub<T>, String)>, IpcError> {
        let name = topic.name(&self.instance);
        let service_name = super::to_service_name(&name)?;
        let builder = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<T>();
        let service = match self.opening {
            Opening::Existing => match builder.open() {
                Ok(s) => s,
                Err(PublishSubscribeOpenError::DoesNotExist) => return Ok(None),
                Err(e) => return Err(port_err(&name, "open the service")(e)),
            },
            Opening::OrCreate => {
                let (history, buffer) = match topic.delivery() {
                    Delivery::LatestOnly => (1, 1),
                    Delivery::Queued => (0, self.queue_depth),
                };
                // A full buffer drops its oldest sample (never blocks the publisher).
                builder
                    .history_size(history)
                    .subscriber_max_buffer_size(buffer)
                    .enable_safe_overflow(true)
                    .open_or_create()
                    .map_err(port_err(&name, "open or create the service"))?
            }
        };
        Ok(Some((service, name)))
    }

    fn required<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        topic: Topic<T>,
    ) -> Result<(PubSub<T>, String), IpcError> {
        self.service(topic)?.ok_or_else(|| IpcError::Missing {
            service: topic.name(&self.instance),
        })
    }

    pub fn publisher<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        topic: Topic<T>,
    ) -> Result<Pub<T>, IpcError> {
        let (service, name) = self.required(topic)?;
        Pub::create(service, name)
    }

    pub fn subscriber<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        topic: Topic<T>,
    ) -> Result<Sub<T>, IpcError> {
        let (service, name) = self.required(topic)?;
        Sub::create(service, name)
    }

    /// A subscriber on `topic`, or None when an observer finds no such service.
    pub fn attach<T: ZeroCopySend + core::fmt::Debug + 'static>(
        &self,
        topic: Topic<T>,
    ) -> Result<Option<Sub<T>>, IpcError> {
        match self.service(topic)? {
            Some((service, name)) => Sub::create(service, name).map(Some),
            None => Ok(None),
        }
    }

    /// The event service `<topic>/ready`: the producer of `topic` notifies after each publish,
    /// and consumers with nothing else to do block on its listener instead of polling (DESIGN.md:
    /// events wake the estimators and the recorder; the control loop keeps its own clock).
    fn wakeup<T>(&self, topic: Topic<T>) -> Result<Option<(EventService, String)>, IpcError> {
        let name = format!("{}/ready", topic.name(&self.instance));
        let service_name = super::to_service_name(&name)?;
        let builder = self.node.service_builder(&service_name).event();
        let service = match self.opening {
            Opening::Existing => match builder.open() {
                Ok(s) => s,
                Err(EventOpenError::DoesNotExist) => return Ok(None),
                Err(e) => return Err(port_err(&name, "open the event service")(e)),
            },
            Opening::OrCreate => builder
                .open_or_create()
                .map_err(port_err(&name, "open or create the event service"))?,
        };
        Ok(Some((service, name)))
    }

    fn required_wakeup<T>(&self, topic: Topic<T>) -> Result<(EventService, String), IpcError> {
        self.wakeup(topic)?.ok_or_else(|| IpcError::Missing {
            service: format!("{}/ready", topic.name(&self.instance)),
        })
    }

    /// The notifier that announces new samples of `topic`.
    pub fn notifier<T>(&self, topic: Topic<T>) -> Result<Notify, IpcError> {
        let (service, name) = self.required_wakeup(topic)?;
        Notify::create(service, name)
    }

    /// A listener for new samples of `topic`.
    pub fn listener<T>(&self, topic: Topic<T>) -> Result<Listen, IpcError> {
        let (service, name) = self.required_wakeup(topic)?;
        Listen::create(service, name)
    }

    /// A listener for new samples of `topic`, or None when an observer finds no such event.
    pub fn attach_listener<T>(&self, topic: Topic<T>) -> Result<Option<Listen>, IpcError> {
        match self.wakeup(topic)? {
            Some((service, name)) => Listen::create(service, name).map(Some),
            None => Ok(None),
        }
    }

    /// Names of the iceoryx2 services of this instance that exist on this machine (a clean
    /// shutdown leaves none).
    pub fn services(&self) -> Result<Vec<String>, IpcError> {
        super::services_of(&self.instance)
    }
}
