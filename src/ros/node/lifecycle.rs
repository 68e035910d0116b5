//! The managed-node state machine of lifecycle_msgs (the one rcl_lifecycle implements), with
//! its ids and labels as `ros2 lifecycle` shows them. The node's callbacks (load the model,
//! start and stop publishing, unload) run between the two events of each transition, in
//! [`super::control`].

use crate::ros::interfaces::{State, Transition, TransitionDescription};

/// lifecycle_msgs/msg/State ids.
pub mod state {
    pub const UNKNOWN: u8 = 0;
    pub const UNCONFIGURED: u8 = 1;
    pub const INACTIVE: u8 = 2;
    pub const ACTIVE: u8 = 3;
    pub const FINALIZED: u8 = 4;
    pub const CONFIGURING: u8 = 10;
    pub const CLEANINGUP: u8 = 11;
    pub const SHUTTINGDOWN: u8 = 12;
    pub const ACTIVATING: u8 = 13;
    pub const DEACTIVATING: u8 = 14;
    pub const ERRORPROCESSING: u8 = 15;
}

/// lifecycle_msgs/msg/Transition ids.
pub mod transition {
    pub const CREATE: u8 = 0;
    pub const CONFIGURE: u8 = 1;
    pub const CLEANUP: u8 = 2;
    pub const ACTIVATE: u8 = 3;
    pub const DEACTIVATE: u8 = 4;
    pub const UNCONFIGURED_SHUTDOWN: u8 = 5;
    pub const INACTIVE_SHUTDOWN: u8 = 6;
    pub const ACTIVE_SHUTDOWN: u8 = 7;
    pub const DESTROY: u8 = 8;
    pub const ON_CONFIGURE_SUCCESS: u8 = 10;
    pub const ON_CONFIGURE_FAILURE: u8 = 11;
    pub const ON_CONFIGURE_ERROR: u8 = 12;
    pub const ON_CLEANUP_SUCCESS: u8 = 20;
    pub const ON_CLEANUP_FAILURE: u8 = 21;
    pub const ON_CLEANUP_ERROR: u8 = 22;
    pub const ON_ACTIVATE_SUCCESS: u8 = 30;
    pub const ON_ACTIVATE_FAILURE: u8 = 31;
    pub const ON_ACTIVATE_ERROR: u8 = 32;
    pub const ON_DEACTIVATE_SUCCESS: u8 = 40;
    pub const ON_DEACTIVATE_FAILURE: u8 = 41;
    pub const ON_DEACTIVATE_ERROR: u8 = 42;
    pub const ON_SHUTDOWN_SUCCESS: u8 = 50;
    pub const ON_SHUTDOWN_FAILURE: u8 = 51;
    pub const ON_SHUTDOWN_ERROR: u8 = 52;
    pub const ON_ERROR_SUCCESS: u8 = 60;
    pub const ON_ERROR_FAILURE: u8 = 61;
    pub const ON_ERROR_ERROR: u8 = 62;
}

/// The label rcl_lifecycle gives a state id.
pub fn state_label(id: u8) -> &'static str {
    match id {
        state::UNCONFIGURED => "unconfigured",
        state::INACTIVE => "inactive",
        state::ACTIVE => "active",
        state::FINALIZED => "finalized",
        state::CONFIGURING => "configuring",
        state::CLEANINGUP => "cleaningup",
        state::SHUTTINGDOWN => "shuttingdown",
        state::ACTIVATING => "activating",
        state::DEACTIVATING => "deactivating",
        state::ERRORPROCESSING => "errorprocessing",
        _ => "unknown",
    }
}

pub fn state_msg(id: u8) -> State {
    State {
        id,
        label: state_label(id).into(),
    }
}

/// One edge of the graph: `id` (`label`) from `start` to `goal`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    pub id: u8,
    pub label: &'static str,
    pub start: u8,
    pub goal: u8,
}

const fn edge(id: u8, label: &'static str, start: u8, goal: u8) -> Edge {
    Edge {
        id,
        label,
        start,
        goal,
    }
}

use state as s;
use transition as t;

/// The transitions a user triggers, from a primary state to a transition state.
pub const TRIGGERS: [Edge; 7] = [
    edge(t::CONFIGURE, "configure", s::UNCONFIGURED, s::CONFIGURING),
    edge(t::CLEANUP, "cleanup", s::INACTIVE, s::CLEANINGUP),
    edge(t::ACTIVATE, "activate", s::INACTIVE, s::ACTIVATING),
    edge(t::DEACTIVATE, "deactivate", s::ACTIVE, s::DEACTIVATING),
    edge(
        t::UNCONFIGURED_SHUTDOWN,
        "shutdown",
        s::UNCONFIGURED,
        s::SHUTTINGDOWN,
    ),
    edge(
        t::INACTIVE_SHUTDOWN,
        "shutdown",
        s::INACTIVE,
        s::SHUTTINGDOWN,
    ),
    edge(t::ACTIVE_SHUTDOWN, "shutdown", s::ACTIVE, s::SHUTTINGDOWN),
];

/// The transitions that end a transition state, by the callback's outcome.
pub const OUTCOMES: [Edge; 15] = [
    edge(
        t::ON_CONFIGURE_SUCCESS,
        "transition_success",
        s::CONFIGURING,
        s::INACTIVE,
    ),
    edge(
        t::ON_CONFIGURE_FAILURE,
        "transition_failure",
        s::CONFIGURING,
        s::UNCONFIGURED,
    ),
    edge(
        t::ON_CONFIGURE_ERROR,
        "transition_error",
        s::CONFIGURING,
        s::ERRORPROCESSING,
    ),
    edge(
        t::ON_CLEANUP_SUCCESS,
        "transition_success",
        s::CLEANINGUP,
        s::UNCONFIGURED,
    ),
    edge(
        t::ON_CLEANUP_FAILURE,
        "transition_failure",
        s::CLEANINGUP,
        s::INACTIVE,
    ),
    edge(
        t::ON_CLEANUP_ERROR,
        "transition_error",
        s::CLEANINGUP,
        s::ERRORPROCESSING,
    ),
    edge(
        t::ON_ACTIVATE_SUCCESS,
        "transition_success",
        s::ACTIVATING,
        s::ACTIVE,
    ),
    edge(
        t::ON_ACTIVATE_FAILURE,
        "transition_failure",
        s::ACTIVATING,
        s::INACTIVE,
    ),
    edge(
        t::ON_ACTIVATE_ERROR,
        "transition_error",
        s::ACTIVATING,
        s::ERRORPROCESSING,
    ),
    edge(
        t::ON_DEACTIVATE_SUCCESS,
        "transition_success",
        s::DEACTIVATING,
        s::INACTIVE,
    ),
    edge(
        t::ON_DEACTIVATE_FAILURE,
        "transition_failure",
        s::DEACTIVATING,
        s::ACTIVE,
    ),
    edge(
        t::ON_DEACTIVATE_ERROR,
        "transition_error",
        s::DEACTIVATING,
        s::ERRORPROCESSING,
    ),
    edge(
        t::ON_SHUTDOWN_SUCCESS,
        "transition_success",
        s::SHUTTINGDOWN,
        s::FINALIZED,
    ),
    edge(
        t::ON_SHUTDOWN_FAILURE,
        "transition_failure",
        s::SHUTTINGDOWN,
        s::FINALIZED,
    ),
    edge(
        t::ON_SHUTDOWN_ERROR,
        "transition_error",
        s::SHUTTINGDOWN,
        s::ERRORPROCESSING,
    ),
];

/// How error processing ends (the node cleans up and returns to unconfigured).
pub const ERROR_OUTCOMES: [Edge; 2] = [
    edge(
        t::ON_ERROR_SUCCESS,
        "transition_success",
        s::ERRORPROCESSING,
        s::UNCONFIGURED,
    ),
    edge(
        t::ON_ERROR_FAILURE,
        "transition_failure",
        s::ERRORPROCESSING,
        s::FINALIZED,
    ),
];

/// The states `get_available_states` lists.
pub const STATES: [u8; 11] = [
    s::UNKNOWN,
    s::UNCONFIGURED,
    s::INACTIVE,
    s::ACTIVE,
    s::FINALIZED,
    s::CONFIGURING,
    s::CLEANINGUP,
    s::SHUTTINGDOWN,
    s::ACTIVATING,
    s::DEACTIVATING,
    s::ERRORPROCESSING,
];

pub fn describe(e: &Edge) -> TransitionDescription {
    TransitionDescription {
        transition: Transition {
            id: e.id,
            label: e.label.into(),
        },
        start_state: state_msg(e.start),
        goal_state: state_msg(e.goal),
    }
}

/// The transitions a user may trigger in `current`.
pub fn available(current: u8) -> impl Iterator<Item = &'static Edge> {
    TRIGGERS.iter().filter(move |e| e.start == current)
}

/// Every edge, for `get_transition_graph`.
pub fn graph() -> impl Iterator<Item = &'static Edge> {
    TRIGGERS.iter().chain(&OUTCOMES).chain(&ERROR_OUTCOMES)
}

/// The transition a ChangeState request names in `current`: by id, or by label when the id is
/// 0 (`create`, which is never available once the node exists), as rclcpp_lifecycle does.
pub fn find(current: u8, req: &Transition) -> Option<&'static Edge> {
    if req.id == t::CREATE {
        available(current).find(|e| !req.label.is_empty() && e.label == req.label)
    } else {
        available(current).find(|e| e.id == req.id)
    }
}

/// The outcome edge of the transition state `during`, for a callback that succeeded or not.
pub fn outcome(during: u8, success: bool) -> &'static Edge {
    let label = if success {
        "transition_success"
    } else {
        "transition_failure"
    };
    OUTCOMES
        .iter()
        .find(|e| e.start == during && e.label == label)
        .expect("every transition state has a success and a failure outcome")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tr(id: u8, label: &str) -> Transition {
        Transition {
            id,
            label: label.into(),
        }
    }

    #[test]
    fn the_primary_path_and_its_ids() {
        let cfg = find(s::UNCONFIGURED, &tr(1, "")).unwrap();
        assert_eq!((cfg.label, cfg.goal), ("configure", s::CONFIGURING));
        assert_eq!(outcome(cfg.goal, true).goal, s::INACTIVE);
        assert_eq!(outcome(cfg.goal, true).id, 10);
        assert_eq!(outcome(cfg.goal, false).goal, s::UNCONFIGURED);
        let act = find(s::INACTIVE, &tr(3, "")).unwrap();
        assert_eq!(outcome(act.goal, true).goal, s::ACTIVE);
        let deact = find(s::ACTIVE, &tr(4, "")).unwrap();
        assert_eq!(outcome(deact.goal, true).goal, s::INACTIVE);
        let clean = find(s::INACTIVE, &tr(2, "")).unwrap();
        assert_eq!(outcome(clean.goal, true).goal, s::UNCONFIGURED);
        for (from, id) in [(s::UNCONFIGURED, 5), (s::INACTIVE, 6), (s::ACTIVE, 7)] {
            let e = find(from, &tr(id, "")).unwrap();
            assert_eq!(outcome(e.goal, true).goal, s::FINALIZED);
        }
    }

    #[test]
    fn unavailable_transitions_are_refused_and_labels_resolve() {
        assert!(find(s::UNCONFIGURED, &tr(3, "activate")).is_none());
        assert!(find(s::ACTIVE, &tr(1, "")).is_none());
        assert!(find(s::FINALIZED, &tr(0, "configure")).is_none());
        assert_eq!(find(s::ACTIVE, &tr(0, "shutdown")).unwrap().id, 7);
        assert_eq!(find(s::INACTIVE, &tr(0, "activate")).unwrap().id, 3);
        assert!(find(s::INACTIVE, &tr(0, "")).is_none());
        let labels: Vec<&str> = available(s::INACTIVE).map(|e| e.label).collect();
        assert_eq!(labels, ["cleanup", "activate", "shutdown"]);
    }

    #[test]
    fn labels_are_rcl_lifecycles() {
        let labels: Vec<&str> = STATES.iter().map(|id| state_label(*id)).collect();
        assert_eq!(
            labels,
            [
                "unknown",
                "unconfigured",
                "inactive",
                "active",
                "finalized",
                "configuring",
                "cleaningup",
                "shuttingdown",
                "activating",
                "deactivating",
                "errorprocessing"
            ]
        );
        assert_eq!(graph().count(), 24);
    }
}
