//! Zero-copy outputs for sibling processes on the same host, over iceoryx2 shared memory.
//!
//! Every dense output of a run is a publish-subscribe service with an `[f32]` slice payload and a
//! `#[repr(C)]` user header ([`header`]), paired with an event service of the same name that
//! carries the wake-ups:
//!
//! | service | header type name | floats per point |
//! |---|---|---|
//! | `<prefix>/<node>/points` | `Dept3rPointsHeader` | 5: `x y z rgb confidence` |
//! | `<prefix>/<node>/motion` | `Dept3rMotionHeader` | 7: `x y z dx dy dz confidence` |
//! | `<prefix>/<node>/depth` | `Dept3rDepthHeader` | 1: `depth` |
//! | `<prefix>/<node>/tracks` | `Dept3rTracksHeader` | 3 + 4·T: `slot u v (x y z confidence)*T` |
//!
//! The prefix defaults to [`DEFAULT_PREFIX`]; tests pass a unique one. Geometry is in the query
//! camera's optical frame (`frame_id` in the header), at the model's scale, up to an unknown
//! factor (`scale_convention`), exactly as in the ROS messages.
//!
//! The publisher ([`OutputPublisher`]) has the pipeline write each output straight into the
//! loaned shared-memory sample ([`crate::pipeline::output::DenseSource`]); consumers
//! ([`OutputSubscriber`]) block in a WaitSet with a deadline, so a silent or dead publisher is
//! noticed. Every process, in any language, must apply the QoS of [`qos`]: the first process to
//! create a service fixes its QoS and later ones only check minimums.

pub mod error;
pub mod header;
pub mod publisher;
pub mod subscriber;

pub use error::IpcError;
pub use header::{
    DepthHeader, MotionHeader, OutputHeader, OutputMeta, PointsHeader, TracksHeader, LAYOUT_VERSION,
};
pub use publisher::{OutputPublisher, PublishReport};
pub use subscriber::{Event, OutputSample, OutputSubscriber};

use iceoryx2::prelude::*;
use iceoryx2::service::static_config::StaticConfig;

/// The first component of every service name unless configured otherwise.
pub const DEFAULT_PREFIX: &str = "dept3r";

/// Field pattern of the tracks service (`T` positions per track, T = (floats_per_point - 3) / 4).
pub const TRACK_FIELDS: &str = "slot,u,v,(x,y,z,confidence)*";

/// The outputs published, by the last component of their service name.
pub const OUTPUTS: [&str; 4] = ["points", "motion", "depth", "tracks"];

/// Event ids on the event service paired with each output.
pub mod event_id {
    /// A new sample was sent.
    pub const SAMPLE: usize = 0;
    /// A publisher (its notifier) appeared.
    pub const PUBLISHER_CREATED: usize = 1;
    /// A publisher left cleanly.
    pub const PUBLISHER_DROPPED: usize = 2;
    /// A publisher's process died; sent when its stale resources are removed.
    pub const PUBLISHER_DEAD: usize = 3;
    /// Largest id used.
    pub const MAX: usize = 3;
}

/// The QoS every side applies (Rust here, Python in `tests/python/ipc_consumer.py`). Kept small:
/// iceoryx2 preallocates samples for subscribers × (buffer + borrowed) + history.
pub mod qos {
    pub const MAX_PUBLISHERS: usize = 2;
    pub const MAX_SUBSCRIBERS: usize = 4;
    pub const MAX_NODES: usize = 16;
    /// A late subscriber gets the latest sample.
    pub const HISTORY_SIZE: usize = 1;
    pub const SUBSCRIBER_MAX_BUFFER_SIZE: usize = 2;
    pub const SUBSCRIBER_MAX_BORROWED_SAMPLES: usize = 2;
    /// A full subscriber buffer drops its oldest sample: a slow or dead consumer never blocks
    /// the publisher.
    pub const SAFE_OVERFLOW: bool = true;
    pub const MAX_NOTIFIERS: usize = 2;
    pub const MAX_LISTENERS: usize = 4;
}

/// `<prefix>/<node>/<output>`, with the node's leading and trailing slashes removed (a ROS node
/// name such as `/dept3r` works as is).
pub fn service_name(prefix: &str, node: &str, output: &str) -> String {
    let prefix = prefix.trim_matches('/');
    let node = node.trim_matches('/');
    if prefix.is_empty() {
        format!("{node}/{output}")
    } else {
        format!("{prefix}/{node}/{output}")
    }
}

pub(crate) fn iox_service_name(name: &str) -> error::Result<ServiceName> {
    ServiceName::new(name).map_err(|e| IpcError::InvalidName {
        what: "service",
        name: name.into(),
        detail: format!("{e:?}"),
    })
}

/// The publish-subscribe service of one output with the shared QoS applied: opened when it
/// exists, created otherwise. On a type or QoS mismatch the error names this side's and the
/// existing service's types and settings.
pub(crate) fn open_pubsub<H: OutputHeader>(
    node: &Node<ipc::Service>,
    name: &str,
) -> error::Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [f32], H>,
> {
    let sname = iox_service_name(name)?;
    node.service_builder(&sname)
        .publish_subscribe::<[f32]>()
        .user_header::<H>()
        .max_publishers(qos::MAX_PUBLISHERS)
        .max_subscribers(qos::MAX_SUBSCRIBERS)
        .max_nodes(qos::MAX_NODES)
        .history_size(qos::HISTORY_SIZE)
        .subscriber_max_buffer_size(qos::SUBSCRIBER_MAX_BUFFER_SIZE)
        .subscriber_max_borrowed_samples(qos::SUBSCRIBER_MAX_BORROWED_SAMPLES)
        .enable_safe_overflow(qos::SAFE_OVERFLOW)
        .open_or_create()
        .map_err(|e| IpcError::Service {
            what: "publish-subscribe",
            service: name.into(),
            detail: format!("{e:?}; {}", describe_mismatch::<H>(&sname)),
        })
}

/// The event service paired with an output, with the shared QoS.
pub(crate) fn open_event(
    node: &Node<ipc::Service>,
    name: &str,
) -> error::Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
    let sname = iox_service_name(name)?;
    node.service_builder(&sname)
        .event()
        .max_notifiers(qos::MAX_NOTIFIERS)
        .max_listeners(qos::MAX_LISTENERS)
        .max_nodes(qos::MAX_NODES)
        .event_id_max_value(event_id::MAX)
        .notifier_created_event(EventId::new(event_id::PUBLISHER_CREATED))
        .notifier_dropped_event(EventId::new(event_id::PUBLISHER_DROPPED))
        .notifier_dead_event(EventId::new(event_id::PUBLISHER_DEAD))
        .open_or_create()
        .map_err(|e| IpcError::Service {
            what: "event",
            service: name.into(),
            detail: format!("{e:?}"),
        })
}

/// What this side asks for versus what the existing service `name` was created with.
fn describe_mismatch<H: OutputHeader>(name: &ServiceName) -> String {
    let mine = format!(
        "this side: header {} ({} bytes, align {}), payload [f32] (4 bytes), max_publishers {}, \
         max_subscribers {}, history {}, buffer {}, borrowed {}, safe_overflow {}",
        H::header_type_name(),
        std::mem::size_of::<H>(),
        std::mem::align_of::<H>(),
        qos::MAX_PUBLISHERS,
        qos::MAX_SUBSCRIBERS,
        qos::HISTORY_SIZE,
        qos::SUBSCRIBER_MAX_BUFFER_SIZE,
        qos::SUBSCRIBER_MAX_BORROWED_SAMPLES,
        qos::SAFE_OVERFLOW
    );
    match existing_config(name) {
        Some(cfg) => {
            let ps = cfg.publish_subscribe();
            let t = ps.message_type_details();
            format!(
                "existing service: header {} ({} bytes, align {}), payload {} ({} bytes, {:?}), \
                 max_publishers {}, max_subscribers {}, history {}, buffer {}, borrowed {}, \
                 safe_overflow {}; {mine}",
                t.user_header.type_name(),
                t.user_header.size(),
                t.user_header.alignment(),
                t.payload.type_name(),
                t.payload.size(),
                t.payload.variant(),
                ps.max_publishers(),
                ps.max_subscribers(),
                ps.history_size(),
                ps.subscriber_max_buffer_size(),
                ps.subscriber_max_borrowed_samples(),
                ps.has_safe_overflow()
            )
        }
        None => format!("existing service: not readable; {mine}"),
    }
}

fn existing_config(name: &ServiceName) -> Option<StaticConfig> {
    ipc::Service::details(
        name,
        Config::global_config(),
        MessagingPattern::PublishSubscribe,
    )
    .ok()
    .flatten()
    .map(|d| d.static_details)
}

/// Creates an iceoryx2 node. iceoryx2's own log is limited to errors unless `IOX2_LOG_LEVEL`
/// says otherwise (it warns on every start that no config file was found). Creating a node
/// also removes the resources of dead nodes (the iceoryx2 default).
pub fn create_node(name: &str) -> error::Result<Node<ipc::Service>> {
    set_log_level_from_env_or(LogLevel::Error);
    let node_name = NodeName::new(name.trim_matches('/')).map_err(|e| IpcError::InvalidName {
        what: "node",
        name: name.into(),
        detail: format!("{e:?}"),
    })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| IpcError::Port {
            what: "node",
            service: name.into(),
            detail: format!("{e:?}"),
        })
}

/// Result of a sweep for dead nodes.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Names of the dead nodes whose stale resources were removed.
    pub removed: Vec<String>,
    /// Dead nodes whose resources could not be removed (another user's, or busy).
    pub failed: Vec<String>,
}

/// Removes the shared memory and files of nodes whose process died (SIGKILL, crash). Listeners
/// on the dead publishers' event services receive [`event_id::PUBLISHER_DEAD`].
pub fn cleanup_stale_resources() -> error::Result<CleanupReport> {
    let mut dead = Vec::new();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Nodes(format!("{e:?}")))?;
    let mut report = CleanupReport::default();
    for view in dead {
        use iceoryx2::node::NodeView;
        let name = view
            .details()
            .as_ref()
            .map(|d| d.name().to_string())
            .unwrap_or_else(|| "(unnamed)".into());
        match view.try_remove_stale_resources() {
            Ok(()) => report.removed.push(name),
            Err(e) => {
                tracing::debug!("cannot remove stale resources of node {name}: {e:?}");
                report.failed.push(name);
            }
        }
    }
    Ok(report)
}

/// Names of the live and dead iceoryx2 nodes, as `(name, alive)`.
pub fn list_nodes() -> error::Result<Vec<(String, bool)>> {
    use iceoryx2::node::NodeView;
    let mut out = Vec::new();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        let entry = match &state {
            NodeState::Alive(v) => v.details().as_ref().map(|d| (d.name().to_string(), true)),
            NodeState::Dead(v) => v.details().as_ref().map(|d| (d.name().to_string(), false)),
            _ => None,
        };
        out.extend(entry);
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Nodes(format!("{e:?}")))?;
    Ok(out)
}

/// Whether a publish-subscribe service of that name exists.
pub fn service_exists(name: &str) -> error::Result<bool> {
    let sname = iox_service_name(name)?;
    ipc::Service::does_exist(
        &sname,
        Config::global_config(),
        MessagingPattern::PublishSubscribe,
    )
    .map_err(|e| IpcError::Service {
        what: "publish-subscribe",
        service: name.into(),
        detail: format!("cannot look it up: {e:?}"),
    })
}

/// FNV-1a (64 bit) over the little-endian bytes of the floats: equal to the same hash over the
/// `data` of the PointCloud2 / Image carrying the same values, so a consumer can prove it got
/// exactly what the pipeline produced.
pub fn payload_digest(v: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in v {
        for b in x.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// [`payload_digest`] of raw little-endian bytes.
pub fn bytes_digest(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Wall clock in ns since the Unix epoch (the clock of [`OutputMeta::publish_time_ns`]).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn service_names_come_from_the_node_name() {
        assert_eq!(
            service_name("dept3r", "/cam_node", "points"),
            "dept3r/cam_node/points"
        );
        assert_eq!(service_name("", "n", "depth"), "n/depth");
        assert_eq!(service_name("/t1/", "n/", "tracks"), "t1/n/tracks");
    }

    /// Callers match on the kind: a refused name, and a destination of the wrong size.
    #[test]
    fn errors_say_their_kind_and_the_offending_value() {
        match iox_service_name("") {
            Err(IpcError::InvalidName { what, name, .. }) => {
                assert_eq!((what, name.as_str()), ("service", ""));
            }
            other => panic!("an empty service name gave {other:?}"),
        }
        let tracks = crate::msgs::dept3r::TrackArray {
            tracks: vec![Default::default(); 2],
            ..Default::default()
        };
        let mut out = vec![std::mem::MaybeUninit::<f32>::uninit(); 5];
        match publisher::write_tracks(&tracks, 7, &mut out) {
            Err(
                e @ IpcError::TracksLayout {
                    have: 5, want: 14, ..
                },
            ) => {
                assert!(e.to_string().contains("needs 14"), "{e}");
            }
            other => panic!("a 5-float buffer for 2 tracks of 7 gave {other:?}"),
        }
    }
}
