//! `/rosout`: the node's log events, as `rcl_interfaces/msg/Log` records, besides stderr:
//! every record of this crate the level filter passes, and errors of the DDS stack
//! (ros2-client, RustDDS). Their info and warning chatter (RustDDS reports each unhandled
//! HEARTBEAT_FRAG of a fragmented image, tens a second) stays on stderr: on `/rosout` it would
//! cost a DDS message each and bury the node's own records. [`RosoutLayer`] is a `tracing` layer (installed by `dept3r_node` next to the stderr
//! formatter, under the same level filter); it publishes once [`attach`] gave it the node's
//! publisher and stays silent before and after.
//!
//! The QoS is rcl's `rcl_qos_profile_rosout_default`: reliable, transient local, keep last
//! 1000, lifespan 10 s, so `ros2 topic echo /rosout` started late still sees recent records.
//! ros2-client's own rosout writer is not used: it logs every record to `tracing` again.

use ros2_client::builtin_interfaces::Time;
use ros2_client::qos::{Durability, History, Reliability};
use ros2_client::{Log, Node, Publisher, QosProfile};
use std::cell::Cell;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::time::Duration;
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::Context;
use tracing_subscriber::Layer;

/// rcl's rosout QoS.
pub fn rosout_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability(Reliability::Reliable {
            when_full: ros2_client::qos::WhenFull::Wait(Duration::from_millis(10)),
        })
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1000 })
        .lifespan(Some(Duration::from_secs(10)))
}

struct Sink {
    publisher: Publisher<Log>,
    /// The logger name: rcl uses the node's name with its namespace, dots for slashes
    /// (`/cam0/recon` logs as `cam0.recon`).
    name: String,
}

static SINK: Mutex<Option<Sink>> = Mutex::new(None);

thread_local! {
    /// Set while a record is published, so that what the DDS stack logs meanwhile is not
    /// published again (it still reaches stderr).
    static PUBLISHING: Cell<bool> = const { Cell::new(false) };
}

/// The logger name of a node: `cam0.recon` for `/cam0/recon`.
pub fn logger_name(fqn: &str) -> String {
    fqn.trim_start_matches('/').replace('/', ".")
}

/// Starts publishing the process's log records on `/rosout` from `node`.
pub fn attach(node: &mut Node, context: &ros2_client::Context) -> anyhow::Result<()> {
    let qos = rosout_qos();
    let publisher = node
        .create_publisher::<Log>(&context.get_rosout_topic(), Some(qos))
        .map_err(|e| anyhow::anyhow!("cannot create the /rosout publisher: {e:?}"))?;
    let name = logger_name(&node.fully_qualified_name());
    *SINK.lock().unwrap_or_else(|p| p.into_inner()) = Some(Sink { publisher, name });
    Ok(())
}

/// Stops publishing (before the node goes away).
pub fn detach() {
    SINK.lock().unwrap_or_else(|p| p.into_inner()).take();
}

/// Whether a record of `target` at `level` goes to `/rosout` (see the module docs).
pub fn forwarded(target: &str, level: &Level) -> bool {
    target == "dept3r" || target.starts_with("dept3r::") || *level == Level::ERROR
}

/// rcl_interfaces/msg/Log severity of a `tracing` level.
pub fn severity(level: &Level) -> u8 {
    match *level {
        Level::ERROR => Log::ERROR,
        Level::WARN => Log::WARN,
        Level::INFO => Log::INFO,
        Level::DEBUG | Level::TRACE => Log::DEBUG,
    }
}

/// The `tracing` layer that forwards events to `/rosout`.
#[derive(Debug, Default, Clone, Copy)]
pub struct RosoutLayer;

#[derive(Default)]
struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.0, "{value:?}");
        } else if field.name().starts_with("log.") {
            // tracing-log's metadata of `log` records; the location is taken from it below.
        } else {
            let sep = if self.0.is_empty() { "" } else { " " };
            let _ = write!(self.0, "{sep}{}={value:?}", field.name());
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0.push_str(value);
        } else {
            self.record_debug(field, &value);
        }
    }
}

impl<S: Subscriber> Layer<S> for RosoutLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        if PUBLISHING.with(Cell::get) {
            return;
        }
        // Never wait for the lock: a record logged while another thread publishes is not
        // worth blocking that thread for, and waiting here could deadlock a re-entrant call.
        let Ok(guard) = SINK.try_lock() else { return };
        let Some(sink) = guard.as_ref() else { return };
        let meta = event.metadata();
        if !forwarded(meta.target(), meta.level()) {
            return;
        }
        let mut msg = Message::default();
        event.record(&mut msg);
        let record = Log {
            stamp: Time::from_nanos(super::node::now_ns()),
            level: severity(meta.level()),
            name: sink.name.clone(),
            msg: msg.0,
            file: meta.file().unwrap_or("").to_string(),
            // tracing records no function name; the module path is the nearest it has.
            function: meta.module_path().unwrap_or(meta.target()).to_string(),
            line: meta.line().unwrap_or(0),
        };
        PUBLISHING.with(|p| p.set(true));
        let _ = sink.publisher.publish(record);
        PUBLISHING.with(|p| p.set(false));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logger_names_and_levels_follow_rcl() {
        assert_eq!(logger_name("/dept3r"), "dept3r");
        assert_eq!(logger_name("/cam0/recon"), "cam0.recon");
        assert_eq!(severity(&Level::WARN), 30);
        assert_eq!(severity(&Level::INFO), 20);
        assert_eq!(severity(&Level::ERROR), 40);
        assert_eq!(severity(&Level::TRACE), 10);
    }

    #[test]
    fn the_nodes_records_and_the_stacks_errors_are_forwarded() {
        assert!(forwarded("dept3r::ros::node::control", &Level::INFO));
        assert!(forwarded("dept3r", &Level::DEBUG));
        assert!(!forwarded("rustdds::rtps::reader", &Level::INFO));
        assert!(!forwarded("rustdds::network::udp_sender", &Level::WARN));
        assert!(forwarded("ros2_client::service", &Level::ERROR));
        assert!(!forwarded("dept3rx", &Level::INFO));
    }
}
