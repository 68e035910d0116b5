//! The ROS 2 interfaces the node serves beyond its topics, as CDR structs in IDL field order:
//! std_srvs/srv/Trigger (`~/reset`), lifecycle_msgs (managed-node mode) and
//! rosgraph_msgs/msg/Clock (`use_sim_time`). They are transport types of the node only, so they
//! live here rather than in `crate::msgs` (the message definitions bags carry).
//!
//! An IDL struct without members (the request of GetState, Trigger, ...) is serialized by
//! rosidl as one `uint8 structure_needs_at_least_one_member`.

use ros2_client::builtin_interfaces::Time;
use ros2_client::{Message, MessageTypeName, ServiceTypeName};
use serde::{Deserialize, Serialize};

/// The request of a service without request fields.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Empty {
    pub structure_needs_at_least_one_member: u8,
}
impl Message for Empty {}

/// std_srvs/srv/Trigger response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TriggerResponse {
    pub success: bool,
    pub message: String,
}
impl Message for TriggerResponse {}

pub fn trigger_type() -> ServiceTypeName {
    ServiceTypeName::new("std_srvs", "Trigger")
}

/// rosgraph_msgs/msg/Clock.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}
impl Message for Clock {}

pub fn clock_type() -> MessageTypeName {
    MessageTypeName::new("rosgraph_msgs", "Clock")
}

/// lifecycle_msgs/msg/State.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct State {
    pub id: u8,
    pub label: String,
}
impl Message for State {}

/// lifecycle_msgs/msg/Transition.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Transition {
    pub id: u8,
    pub label: String,
}
impl Message for Transition {}

/// lifecycle_msgs/msg/TransitionDescription.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionDescription {
    pub transition: Transition,
    pub start_state: State,
    pub goal_state: State,
}
impl Message for TransitionDescription {}

/// lifecycle_msgs/msg/TransitionEvent.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionEvent {
    /// Nanoseconds (rcl_lifecycle stamps it with the node's clock).
    pub timestamp: u64,
    pub transition: Transition,
    pub start_state: State,
    pub goal_state: State,
}
impl Message for TransitionEvent {}

pub fn transition_event_type() -> MessageTypeName {
    MessageTypeName::new("lifecycle_msgs", "TransitionEvent")
}

/// lifecycle_msgs/srv/ChangeState request.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateRequest {
    pub transition: Transition,
}
impl Message for ChangeStateRequest {}

/// lifecycle_msgs/srv/ChangeState response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateResponse {
    pub success: bool,
}
impl Message for ChangeStateResponse {}

/// lifecycle_msgs/srv/GetState response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetStateResponse {
    pub current_state: State,
}
impl Message for GetStateResponse {}

/// lifecycle_msgs/srv/GetAvailableStates response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetAvailableStatesResponse {
    pub available_states: Vec<State>,
}
impl Message for GetAvailableStatesResponse {}

/// lifecycle_msgs/srv/GetAvailableTransitions and GetTransitionGraph response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionsResponse {
    pub available_transitions: Vec<TransitionDescription>,
}
impl Message for TransitionsResponse {}

pub fn lifecycle_service_type(name: &str) -> ServiceTypeName {
    ServiceTypeName::new("lifecycle_msgs", name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dds_type_names_are_the_ros_ones() {
        let t = lifecycle_service_type("ChangeState");
        assert_eq!(
            (t.package_name(), t.type_name()),
            ("lifecycle_msgs", "ChangeState")
        );
        let t = trigger_type();
        assert_eq!((t.package_name(), t.type_name()), ("std_srvs", "Trigger"));
        assert_eq!(
            transition_event_type().dds_msg_type(),
            "lifecycle_msgs::msg::dds_::TransitionEvent_"
        );
        assert_eq!(
            clock_type().dds_msg_type(),
            "rosgraph_msgs::msg::dds_::Clock_"
        );
    }

    #[test]
    fn cdr_layout_follows_the_idl() {
        let ev = TransitionEvent {
            timestamp: 7,
            transition: Transition {
                id: 1,
                label: "configure".into(),
            },
            start_state: State {
                id: 1,
                label: "unconfigured".into(),
            },
            goal_state: State {
                id: 10,
                label: "configuring".into(),
            },
        };
        let bytes = cdr_encoding::to_vec::<_, byteorder::LittleEndian>(&ev).unwrap();
        // u64, then u8 id, pad to 4, u32 length 10 + "configure\0".
        assert_eq!(&bytes[..8], &7u64.to_le_bytes());
        assert_eq!(bytes[8], 1);
        assert_eq!(&bytes[12..16], &10u32.to_le_bytes());
        assert_eq!(&bytes[16..26], b"configure\0");
    }
}
