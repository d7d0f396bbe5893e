//! Attaching to a running instance without creating anything (`hvs monitor`): services are
//! opened only if they exist, with whatever settings their creator chose, so an observer can
//! never create a service with other settings than the run's, nor keep one alive on its own.

use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;

use super::{port_err, to_service_name, wakeup_name, EventService, IpcError, IpcNode, PubSub};

/// How a port's service is reached: the run's processes open or create it; an observer opens
/// it only if it exists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opening {
    OrCreate,
    Existing,
}

/// The publish-subscribe service `name` if it exists (None if not).
pub fn existing<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &IpcNode,
    name: &str,
) -> Result<Option<PubSub<T>>, IpcError> {
    match node
        .service_builder(&to_service_name(name)?)
        .publish_subscribe::<T>()
        .open()
    {
        Ok(s) => Ok(Some(s)),
        Err(PublishSubscribeOpenError::DoesNotExist) => Ok(None),
        Err(e) => Err(port_err(name, "open the service")(e)),
    }
}

/// The latest-only service `name` opened as `opening` says (None: an observer found none).
pub fn latest_only_as<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &IpcNode,
    name: &str,
    opening: Opening,
) -> Result<Option<PubSub<T>>, IpcError> {
    match opening {
        Opening::OrCreate => super::latest_only::<T>(node, name).map(Some),
        Opening::Existing => existing::<T>(node, name),
    }
}

/// The wake-up event service of `name` if it exists.
pub fn existing_wakeup(node: &IpcNode, name: &str) -> Result<Option<EventService>, IpcError> {
    let event_name = wakeup_name(name);
    match node
        .service_builder(&to_service_name(&event_name)?)
        .event()
        .open()
    {
        Ok(s) => Ok(Some(s)),
        Err(EventOpenError::DoesNotExist) => Ok(None),
        Err(e) => Err(port_err(&event_name, "open the event service")(e)),
    }
}

/// Publishers connected to `service` now.
pub fn publishers<T: ZeroCopySend + core::fmt::Debug + 'static>(service: &PubSub<T>) -> usize {
    service.dynamic_config().number_of_publishers()
}
