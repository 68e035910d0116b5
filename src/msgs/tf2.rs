//! `tf2_msgs`.

use super::geometry::{TransformStamped, TRANSFORM_STAMPED};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `tf2_msgs/TFMessage`, what `/tf` and `/tf_static` carry.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TFMessage {
    pub transforms: Vec<TransformStamped>,
}

pub static TF_MESSAGE: MsgDesc = MsgDesc {
    name: "tf2_msgs/msg/TFMessage",
    text: "geometry_msgs/TransformStamped[] transforms\n",
    deps: &[&TRANSFORM_STAMPED],
};

impl RosMessage for TFMessage {
    const DESC: &'static MsgDesc = &TF_MESSAGE;
}
