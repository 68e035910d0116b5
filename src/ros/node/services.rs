//! The node's services, answered on the reader thread between input polls: `~/reset`
//! (std_srvs/srv/Trigger) always, and with `lifecycle:=true` lifecycle_msgs' `~/change_state`,
//! `~/get_state`, `~/get_available_states`, `~/get_available_transitions`,
//! `~/get_transition_graph` and the `~/transition_event` topic, as `ros2 lifecycle` expects
//! them.
//!
//! The request/reply mapping is ros2-client's `Enhanced` one, as for its parameter services
//! (rmw_fastrtps' mapping: the request id travels as the sample identity).

use super::control::Control;
use super::lifecycle::{self, state, transition, Edge};
use super::now_ns;
use crate::ros::interfaces::*;
use crate::ros::names::to_client_name;
use anyhow::anyhow;
use ros2_client::dds::rustdds::mio1;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{Message, Node, Publisher, QosProfile, Server, ServiceMapping, ServiceTypeName};
use std::time::Duration;

/// rmw's services QoS: reliable, volatile, keep last 10.
fn service_qos() -> QosProfile {
    QosProfile::subscription_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Wait(Duration::from_millis(100)),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 10 })
}

/// A service server named `name` (a ROS name), as every service of the node makes it.
pub(super) fn server<Req: Message + Clone + 'static, Resp: Message + 'static>(
    node: &mut Node,
    name: &str,
    ty: ServiceTypeName,
) -> anyhow::Result<Server<Req, Resp>> {
    node.create_server(
        ServiceMapping::Enhanced,
        &to_client_name(name)?,
        &ty,
        service_qos(),
        service_qos(),
    )
    .map_err(|e| anyhow!("cannot create service {name}: {e:?}"))
}

struct LifecycleServices {
    change_state: Server<ChangeStateRequest, ChangeStateResponse>,
    get_state: Server<Empty, GetStateResponse>,
    get_available_states: Server<Empty, GetAvailableStatesResponse>,
    get_available_transitions: Server<Empty, TransitionsResponse>,
    get_transition_graph: Server<Empty, TransitionsResponse>,
    events: Publisher<TransitionEvent>,
}

pub(super) struct Services {
    reset: Server<Empty, TriggerResponse>,
    lifecycle: Option<LifecycleServices>,
    fqn: String,
}

/// Answers every waiting request of `server` with `answer`.
pub(super) fn answer<Req: Message + 'static, Resp: Message + 'static>(
    server: &Server<Req, Resp>,
    name: &str,
    mut answer: impl FnMut(Req) -> Resp,
) {
    loop {
        match server.receive_request() {
            Ok(Some((id, req))) => {
                if let Err(e) = server.send_response(id, answer(req)) {
                    tracing::warn!("{name}: cannot send the response: {e:?}");
                }
            }
            Ok(None) => return,
            Err(e) => {
                tracing::warn!("{name}: unreadable request: {e:?}");
                return;
            }
        }
    }
}

impl Services {
    /// `reset` is the resolved `~/reset` name.
    pub(super) fn new(
        node: &mut Node,
        fqn: &str,
        reset: &str,
        lifecycle: bool,
    ) -> anyhow::Result<Self> {
        let reset = server(node, reset, trigger_type())?;
        let private = |n: &str| format!("{}/{n}", fqn.trim_end_matches('/'));
        let lifecycle = if lifecycle {
            let qos = QosProfile::subscription_default()
                .reliability(Reliability::Reliable {
                    when_full: WhenFull::Wait(Duration::from_millis(20)),
                })
                .history(History::KeepLast { depth: 10 });
            let topic = node
                .create_topic(
                    &to_client_name(&private("transition_event"))?,
                    transition_event_type(),
                    &qos,
                )
                .map_err(|e| anyhow!("cannot create ~/transition_event: {e:?}"))?;
            let events = node
                .create_publisher(&topic, Some(qos))
                .map_err(|e| anyhow!("cannot publish ~/transition_event: {e:?}"))?;
            Some(LifecycleServices {
                change_state: server(
                    node,
                    &private("change_state"),
                    lifecycle_service_type("ChangeState"),
                )?,
                get_state: server(
                    node,
                    &private("get_state"),
                    lifecycle_service_type("GetState"),
                )?,
                get_available_states: server(
                    node,
                    &private("get_available_states"),
                    lifecycle_service_type("GetAvailableStates"),
                )?,
                get_available_transitions: server(
                    node,
                    &private("get_available_transitions"),
                    lifecycle_service_type("GetAvailableTransitions"),
                )?,
                get_transition_graph: server(
                    node,
                    &private("get_transition_graph"),
                    lifecycle_service_type("GetTransitionGraph"),
                )?,
                events,
            })
        } else {
            None
        };
        Ok(Services {
            reset,
            lifecycle,
            fqn: fqn.to_string(),
        })
    }

    /// Registers the servers on `poll` (tokens from 16) so that a request wakes the reader.
    pub(super) fn register(&mut self, poll: &mio1::Poll) -> std::io::Result<()> {
        let r = poll.registry();
        let i = mio1::Interest::READABLE;
        r.register(&mut self.reset, mio1::Token(16), i)?;
        if let Some(l) = self.lifecycle.as_mut() {
            r.register(&mut l.change_state, mio1::Token(17), i)?;
            r.register(&mut l.get_state, mio1::Token(18), i)?;
            r.register(&mut l.get_available_states, mio1::Token(19), i)?;
            r.register(&mut l.get_available_transitions, mio1::Token(20), i)?;
            r.register(&mut l.get_transition_graph, mio1::Token(21), i)?;
        }
        Ok(())
    }

    /// Answers every waiting request.
    pub(super) fn serve(&mut self, control: &mut Control, node: &mut Node) {
        answer(&self.reset, "~/reset", |_| control.reset());
        let Some(l) = &self.lifecycle else { return };
        answer(&l.get_state, "~/get_state", |_| GetStateResponse {
            current_state: lifecycle::state_msg(control.state()),
        });
        answer(&l.get_available_states, "~/get_available_states", |_| {
            GetAvailableStatesResponse {
                available_states: lifecycle::STATES.map(lifecycle::state_msg).to_vec(),
            }
        });
        answer(
            &l.get_available_transitions,
            "~/get_available_transitions",
            |_| TransitionsResponse {
                available_transitions: lifecycle::available(control.state())
                    .map(lifecycle::describe)
                    .collect(),
            },
        );
        answer(&l.get_transition_graph, "~/get_transition_graph", |_| {
            TransitionsResponse {
                available_transitions: lifecycle::graph().map(lifecycle::describe).collect(),
            }
        });
        let fqn = self.fqn.clone();
        answer(&l.change_state, "~/change_state", |req| {
            let success = change_state(control, node, &l.events, &fqn, &req.transition);
            ChangeStateResponse { success }
        });
    }
}

fn publish_event(events: &Publisher<TransitionEvent>, e: &Edge) {
    let ev = TransitionEvent {
        timestamp: now_ns().max(0) as u64,
        transition: Transition {
            id: e.id,
            label: e.label.into(),
        },
        start_state: lifecycle::state_msg(e.start),
        goal_state: lifecycle::state_msg(e.goal),
    };
    if let Err(e) = events.publish(ev) {
        tracing::warn!("cannot publish ~/transition_event: {e:?}");
    }
}

/// Runs one transition: the event into the transition state, the node's callback, the event
/// out of it. Returns whether the callback succeeded.
pub(super) fn change_state(
    control: &mut Control,
    node: &mut Node,
    events: &Publisher<TransitionEvent>,
    fqn: &str,
    req: &Transition,
) -> bool {
    let from = control.state();
    let Some(edge) = lifecycle::find(from, req) else {
        tracing::warn!(
            "{fqn}: transition {} ({:?}) is not available in state {}",
            req.id,
            req.label,
            lifecycle::state_label(from)
        );
        return false;
    };
    publish_event(events, edge);
    control.set_state(edge.goal);
    let result = match edge.id {
        transition::CONFIGURE => control.configure(node),
        transition::ACTIVATE => control.activate(),
        transition::DEACTIVATE => {
            control.deactivate();
            Ok(())
        }
        transition::CLEANUP
        | transition::UNCONFIGURED_SHUTDOWN
        | transition::INACTIVE_SHUTDOWN
        | transition::ACTIVE_SHUTDOWN => {
            control.cleanup();
            Ok(())
        }
        _ => Ok(()),
    };
    if let Err(e) = &result {
        tracing::error!("{fqn}: {} failed: {e:#}", edge.label);
    }
    let out = lifecycle::outcome(edge.goal, result.is_ok());
    publish_event(events, out);
    control.set_state(out.goal);
    tracing::info!(
        "{fqn}: {} -> {} ({})",
        lifecycle::state_label(from),
        lifecycle::state_label(out.goal),
        edge.label
    );
    if out.goal == state::FINALIZED {
        tracing::info!("{fqn}: finalized; the process keeps running until it is stopped");
    }
    result.is_ok()
}
