//! `dept3r_msgs`: the package in `msgs/` of this repository. The definition texts are the
//! package's own `.msg` files (comments included, as rosbag2 writes them), so the schema in a bag
//! and the interface a colcon build generates cannot drift apart.

use super::builtin::{Duration, Header, Time, DURATION, HEADER, TIME};
use super::geometry::{Point, Pose, POINT, POSE};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `dept3r_msgs/Track`: one point followed through the window.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Track {
    pub id: u64,
    pub u: f32,
    pub v: f32,
    pub stamps: Vec<Time>,
    pub positions: Vec<Point>,
    pub confidences: Vec<f32>,
    pub visible: Vec<bool>,
}

/// `dept3r_msgs/TrackArray`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrackArray {
    pub header: Header,
    pub anchor_stamp: Time,
    pub tracks: Vec<Track>,
}

/// `dept3r_msgs/WindowState`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct WindowState {
    pub header: Header,
    pub stamps: Vec<Time>,
    pub camera_poses: Vec<Pose>,
    pub intrinsics: Vec<f64>,
    pub input_width: u32,
    pub input_height: u32,
    pub query_index: u32,
    pub scale_convention: u8,
    pub inference_latency: Duration,
    pub window_index: u64,
    pub reset: bool,
    pub odom_frame: String,
    pub odom_from_world: Pose,
    pub odom_scale: f64,
    pub segment: u32,
    pub new_segment: bool,
    pub fit_correspondences: u32,
    pub fit_inliers: u32,
    pub fit_rms: f64,
}

impl WindowState {
    pub const SCALE_UP_TO_FACTOR: u8 = 0;
    pub const SCALE_METRIC: u8 = 1;
}

pub static TRACK: MsgDesc = MsgDesc {
    name: "dept3r_msgs/msg/Track",
    text: include_str!("../../msgs/msg/Track.msg"),
    deps: &[&TIME, &POINT],
};
pub static TRACK_ARRAY: MsgDesc = MsgDesc {
    name: "dept3r_msgs/msg/TrackArray",
    text: include_str!("../../msgs/msg/TrackArray.msg"),
    deps: &[&HEADER, &TIME, &TRACK],
};
pub static WINDOW_STATE: MsgDesc = MsgDesc {
    name: "dept3r_msgs/msg/WindowState",
    text: include_str!("../../msgs/msg/WindowState.msg"),
    deps: &[&HEADER, &TIME, &POSE, &DURATION],
};

impl RosMessage for Track {
    const DESC: &'static MsgDesc = &TRACK;
}
impl RosMessage for TrackArray {
    const DESC: &'static MsgDesc = &TRACK_ARRAY;
}
impl RosMessage for WindowState {
    const DESC: &'static MsgDesc = &WINDOW_STATE;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn definitions_name_their_fields_in_struct_order() {
        // The struct order must follow the .msg order; a cheap guard on the field names.
        let text = WINDOW_STATE.text;
        let fields: Vec<&str> = text
            .lines()
            .map(|l| l.split('#').next().unwrap_or("").trim())
            .filter(|l| !l.is_empty() && !l.contains('='))
            .filter_map(|l| l.split_whitespace().nth(1))
            .collect();
        assert_eq!(
            fields,
            [
                "header",
                "stamps",
                "camera_poses",
                "intrinsics",
                "input_width",
                "input_height",
                "query_index",
                "scale_convention",
                "inference_latency",
                "window_index",
                "reset",
                "odom_frame",
                "odom_from_world",
                "odom_scale",
                "segment",
                "new_segment",
                "fit_correspondences",
                "fit_inliers",
                "fit_rms"
            ]
        );
        let d = TrackArray::definition();
        assert!(d.contains("MSG: dept3r_msgs/Track\n"));
        assert!(d.contains("MSG: geometry_msgs/Point\n"));
    }
}
