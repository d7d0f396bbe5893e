//! The topics of an instance: each names its service and its payload once, here. A process opens
//! a topic of its instance (`hvs/<instance>/<topic>`) through [`super::Instance`], which picks the
//! payload type and the delivery from the topic, so neither is chosen again at a call site.

use std::marker::PhantomData;

use super::messages::{CommandMsg, EstimateMsg, Frame, PlantStateMsg, ServoStateMsg, TelemetryMsg};
use crate::core::hybrid::MethodId;

/// How a publish-subscribe topic delivers its samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// One sample kept for late subscribers and one per subscriber: a consumer that falls behind
    /// sees the newest sample, never a queue of old ones (frames, estimates, states).
    LatestOnly,
    /// Every sample, with the instance's queue depth of slack per subscriber and none kept for
    /// late ones (telemetry: nothing may be dropped while the recorder keeps up).
    Queued,
}

/// A publish-subscribe topic with payload `T`.
#[derive(Debug)]
pub struct Topic<T> {
    topic: &'static str,
    delivery: Delivery,
    payload: PhantomData<fn() -> T>,
}

impl<T> Clone for Topic<T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for Topic<T> {}

impl<T> Topic<T> {
    /// The topic `topic` of every instance, delivered as `delivery`.
    pub const fn service(topic: &'static str, delivery: Delivery) -> Self {
        Self {
            topic,
            delivery,
            payload: PhantomData,
        }
    }

    /// The topic's name within an instance (`plant`).
    pub const fn topic(&self) -> &'static str {
        self.topic
    }

    pub const fn delivery(&self) -> Delivery {
        self.delivery
    }

    /// The service of `instance`: `hvs/<instance>/<topic>`.
    pub fn name(&self, instance: &str) -> String {
        service_name(instance, self.topic)
    }
}

/// A blackboard topic: one entry of `T` overwritten in place by its one writer.
#[derive(Debug)]
pub struct Board<T> {
    topic: &'static str,
    payload: PhantomData<fn() -> T>,
}

impl<T> Clone for Board<T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for Board<T> {}

impl<T> Board<T> {
    pub const fn service(topic: &'static str) -> Self {
        Self {
            topic,
            payload: PhantomData,
        }
    }

    pub fn name(&self, instance: &str) -> String {
        service_name(instance, self.topic)
    }
}

/// `hvs/<instance>/<topic>`: several runtimes (and parallel tests) share a machine.
pub fn service_name(instance: &str, topic: &str) -> String {
    format!("hvs/{instance}/{topic}")
}

/// The simulated plant's pose (`hvs plant`, `hvs plant --serial`): capture renders at it, control
/// measures the servos by it, the recorder keeps the final pose.
pub const PLANT: Topic<PlantStateMsg> = Topic::service("plant", Delivery::LatestOnly);
/// The servo bridge's measurements and health (`hvs actuate`).
pub const SERVO_STATE: Topic<ServoStateMsg> = Topic::service("servo-state", Delivery::LatestOnly);
/// Camera frames (`hvs capture`), announced on their wake-up event.
pub const FRAMES: Topic<Frame> = Topic::service("frames", Delivery::LatestOnly);
/// Each estimator's estimates (`hvs infer --method ibvs|dlbvs`).
pub const ESTIMATE_IBVS: Topic<EstimateMsg> = Topic::service("estimate-ibvs", Delivery::LatestOnly);
pub const ESTIMATE_DLBVS: Topic<EstimateMsg> =
    Topic::service("estimate-dlbvs", Delivery::LatestOnly);
/// One row per decision of the control loop, announced on its wake-up event (the recorder).
pub const TELEMETRY: Topic<TelemetryMsg> = Topic::service("telemetry", Delivery::Queued);
/// The control loop's setpoint, read by the plant or the servo bridge.
pub const COMMAND: Board<CommandMsg> = Board::service("command");

/// The estimate topic of `method`.
pub const fn estimate(method: MethodId) -> Topic<EstimateMsg> {
    match method {
        MethodId::Ibvs => ESTIMATE_IBVS,
        MethodId::Dlbvs => ESTIMATE_DLBVS,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_topic_has_its_own_service() {
        let names = [
            PLANT.topic(),
            SERVO_STATE.topic(),
            FRAMES.topic(),
            ESTIMATE_IBVS.topic(),
            ESTIMATE_DLBVS.topic(),
            TELEMETRY.topic(),
            COMMAND.topic,
        ];
        let unique: std::collections::BTreeSet<_> = names.iter().collect();
        assert_eq!(unique.len(), names.len());
        assert_eq!(PLANT.name("lab"), "hvs/lab/plant");
        assert_eq!(estimate(MethodId::Dlbvs).topic(), "estimate-dlbvs");
    }
}
