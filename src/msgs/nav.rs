//! `nav_msgs`: the odometry outputs.

use super::builtin::{Header, HEADER};
use super::geometry::{
    PoseStamped, PoseWithCovariance, TwistWithCovariance, POSE_STAMPED, POSE_WITH_COVARIANCE,
    TWIST_WITH_COVARIANCE,
};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `nav_msgs/Odometry`: the pose of `child_frame_id` in `header.frame_id`, and its twist in
/// `child_frame_id`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `nav_msgs/Path`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Path {
    pub header: Header,
    pub poses: Vec<PoseStamped>,
}

pub static ODOMETRY: MsgDesc = MsgDesc {
    name: "nav_msgs/msg/Odometry",
    text: "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
    deps: &[&HEADER, &POSE_WITH_COVARIANCE, &TWIST_WITH_COVARIANCE],
};
pub static PATH: MsgDesc = MsgDesc {
    name: "nav_msgs/msg/Path",
    text: "std_msgs/Header header\ngeometry_msgs/PoseStamped[] poses\n",
    deps: &[&HEADER, &POSE_STAMPED],
};

impl RosMessage for Odometry {
    const DESC: &'static MsgDesc = &ODOMETRY;
}
impl RosMessage for Path {
    const DESC: &'static MsgDesc = &PATH;
}
