//! iceoryx2 services of the real-time runtime (DESIGN.md "Real-time runtime"): fixed-size
//! `#[repr(C)]` payloads written in place into shared memory and read in place by subscribers;
//! no serialisation, no copy.
//!
//! Every topic is named once with its payload ([`topic`]); a process reaches its instance's
//! services (`hvs/<instance>/<topic>`, so that several runtimes and parallel tests share a
//! machine) through an [`Instance`], whose ports carry their service's name for errors.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

pub use iceoryx2::prelude::ZeroCopySend;

mod board;
mod instance;
mod messages;
mod port;
pub mod topic;

pub use self::board::{CommandInput, CommandReader, CommandWriter, COMMAND_KEY};
pub use self::instance::{Instance, Opening};
pub use self::messages::{
    check_frame_size, BadEstimate, CommandMsg, EstimateMsg, Frame, FrameHeader, PlantStateMsg,
    ServoStateMsg, TelemetryMsg, ACTUATION_UNKNOWN, FRAME_CAPACITY_BYTES,
};
pub use self::port::{Listen, Notify, Pub, Sub};
pub use self::topic::{service_name, Topic};

/// The service variant of every port: inter-process shared memory.
pub type Service = ipc::Service;
/// This process's iceoryx2 node.
pub type IpcNode = Node<Service>;
/// A publish-subscribe service of `T`, and its ports.
pub type PubSub<T> = publish_subscribe::PortFactory<Service, T, ()>;
pub type Publisher<T> = iceoryx2::port::publisher::Publisher<Service, T, ()>;
pub type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<Service, T, ()>;
pub type Sample<T> = iceoryx2::sample::Sample<Service, T, ()>;
/// An event service (wake-ups).
pub type EventService = event::PortFactory<Service>;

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
    /// An observer asked for a service the run does not have.
    #[error("iceoryx2 service `{service}` does not exist")]
    Missing { service: String },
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

/// Creates this process's node after removing the resources of nodes whose processes died
/// (a `kill -9` leaves them behind). Returns the node and how many dead nodes were cleaned.
fn node() -> Result<(IpcNode, usize), IpcError> {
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
fn observer_node() -> Result<IpcNode, IpcError> {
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

/// Removes the resources of nodes whose processes died; how many. A dead node whose clean-up
/// iceoryx2 cannot finish is removed by [`remove_orphaned_node`] when only tags are left of it.
pub fn cleanup_dead_nodes() -> Result<usize, IpcError> {
    use iceoryx2::node::{NodeCleanupFailure as Failure, NodeView};
    let mut cleaned = 0;
    let mut stuck = Vec::new();
    let list = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let id = view.id().value();
            match view.try_remove_stale_resources() {
                Ok(()) => cleaned += 1,
                // Someone else's clean-up, done or under way.
                Err(
                    Failure::ResourcesAlreadyCleanedUp
                    | Failure::AnotherInstanceIsCleaningUpTheNode,
                ) => {}
                Err(failure) => stuck.push((id, failure)),
            }
        }
        CallbackProgression::Continue
    });
    list.map_err(port_err("(nodes)", "list the nodes"))?;
    let (node_dir, _, prefix) = resource_locations();
    for (id, failure) in stuck {
        match remove_orphaned_node(&node_dir, &prefix, id) {
            Ok(true) => {
                tracing::warn!(
                    "iceoryx2 could not remove dead node {id} ({failure}): only tags were left of it, removed (eclipse-iceoryx/iceoryx2#1967)"
                );
                cleaned += 1;
            }
            Ok(false) => tracing::warn!("iceoryx2 cannot remove dead node {id}: {failure}"),
            Err(e) => tracing::warn!("dead node {id}: its folder cannot be removed: {e}"),
        }
    }
    Ok(cleaned)
}

/// The folder of dead node `id` when iceoryx2's clean-up stopped short of it: its details gone,
/// one or more port or service tags left (empty ones: the process was killed while writing
/// them), which the clean-up fails on at every attempt, so the folder stays for good. Seen
/// after processes killed with SIGKILL while they were starting (estimators in a fault plan's
/// crash loop). Removes the tags, the folder and the node's monitor files, and returns true;
/// leaves a folder that still has its details alone (false).
pub fn remove_orphaned_node(
    node_dir: &std::path::Path,
    prefix: &str,
    id: u128,
) -> std::io::Result<bool> {
    let folder = node_dir.join(id.to_string());
    let Ok(entries) = std::fs::read_dir(&folder) else {
        return Ok(false);
    };
    let files: Vec<std::path::PathBuf> = entries
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    let only_tags = files.iter().all(|f| {
        f.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
            n.starts_with(prefix) && (n.ends_with(".port_tag") || n.ends_with(".service_tag"))
        })
    });
    if !only_tags {
        return Ok(false);
    }
    for f in &files {
        std::fs::remove_file(f)?;
    }
    std::fs::remove_dir(&folder)?;
    for suffix in [
        "node_monitor",
        "node_monitor_context",
        "node_monitor_owner_lock",
    ] {
        match std::fs::remove_file(node_dir.join(format!("{prefix}{id}.{suffix}"))) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
            _ => {}
        }
    }
    Ok(true)
}

/// Where iceoryx2 keeps what it creates on this machine: the folder of its node folders, the
/// folder of its shared-memory segments, and the prefix of every name it creates there.
pub fn resource_locations() -> (std::path::PathBuf, std::path::PathBuf, String) {
    let global = &Config::global_config().global;
    let shm = iceoryx2_bb_posix::config::SHARED_MEMORY_DIRECTORY;
    (
        global.node_dir().to_string().into(),
        shm.to_string().into(),
        global.prefix.to_string(),
    )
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
fn quiet_node() -> Result<IpcNode, IpcError> {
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

/// Whether SIGINT or SIGTERM arrived since the last call (iceoryx2's handler records it;
/// [`Instance::join`] installs it). An uncontended process-local lock and an atomic swap, no
/// system call, unlike `Node::wait(ZERO)` (a `nanosleep`): for the control cycle. It consumes
/// the request: the caller must act on `true`.
pub fn take_stop_request() -> bool {
    iceoryx2_bb_posix::signal::SignalHandler::termination_requested()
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

    #[test]
    fn a_dead_nodes_folder_holding_only_port_tags_is_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let nodes = dir.path();
        let make = |id: u128, files: &[&str]| {
            let folder = nodes.join(id.to_string());
            std::fs::create_dir(&folder).unwrap();
            for f in files {
                std::fs::write(folder.join(f), b"").unwrap();
            }
            for suffix in [
                "node_monitor",
                "node_monitor_context",
                "node_monitor_owner_lock",
            ] {
                std::fs::write(nodes.join(format!("iox2_{id}.{suffix}")), b"").unwrap();
            }
        };
        make(7, &["iox2_79228572588420844449746183851.port_tag"]);
        make(8, &["iox2_1.port_tag", "iox2_node.details"]);
        make(
            6,
            &["iox2_5165ddb52547297e8cd80c0df0895ae9e84fa0ed.service_tag"],
        );
        assert!(
            remove_orphaned_node(nodes, "iox2_", 6).unwrap(),
            "a service tag alone"
        );
        assert!(remove_orphaned_node(nodes, "iox2_", 7).unwrap());
        let left: Vec<String> = std::fs::read_dir(nodes)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains('7'))
            .collect();
        assert!(left.is_empty(), "{left:?}");
        assert!(
            !remove_orphaned_node(nodes, "iox2_", 8).unwrap(),
            "details left: iceoryx2's"
        );
        assert!(nodes.join("8/iox2_node.details").exists());
        assert!(
            !remove_orphaned_node(nodes, "iox2_", 9).unwrap(),
            "no such folder"
        );
    }
}
