//! `geometry_msgs`: all float64.

use super::builtin::{Header, HEADER};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Quaternion` (x, y, z, w). `Default` is the identity, not all zeros, because a
/// zero quaternion is invalid for TF and makes RViz warn.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

impl From<&nalgebra::UnitQuaternion<f64>> for Quaternion {
    fn from(q: &nalgebra::UnitQuaternion<f64>) -> Self {
        Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }
    }
}

/// The pose of a frame whose coordinates `iso` maps into the parent frame.
impl From<&nalgebra::Isometry3<f64>> for Pose {
    fn from(iso: &nalgebra::Isometry3<f64>) -> Self {
        let t = &iso.translation.vector;
        Pose {
            position: Point {
                x: t.x,
                y: t.y,
                z: t.z,
            },
            orientation: (&iso.rotation).into(),
        }
    }
}

/// The transform of a child frame whose coordinates `iso` maps into the parent frame.
impl From<&nalgebra::Isometry3<f64>> for Transform {
    fn from(iso: &nalgebra::Isometry3<f64>) -> Self {
        let t = &iso.translation.vector;
        Transform {
            translation: Vector3 {
                x: t.x,
                y: t.y,
                z: t.z,
            },
            rotation: (&iso.rotation).into(),
        }
    }
}

/// `geometry_msgs/PoseArray`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseArray {
    pub header: Header,
    pub poses: Vec<Pose>,
}

/// `geometry_msgs/PointStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointStamped {
    pub header: Header,
    pub point: Point,
}

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`: the pose of `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

pub static POINT: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/Point",
    text: "float64 x\nfloat64 y\nfloat64 z\n",
    deps: &[],
};
pub static VECTOR3: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/Vector3",
    text: "float64 x\nfloat64 y\nfloat64 z\n",
    deps: &[],
};
pub static QUATERNION: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/Quaternion",
    text: "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    deps: &[],
};
pub static POSE: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/Pose",
    text: "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    deps: &[&POINT, &QUATERNION],
};
pub static POSE_ARRAY: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/PoseArray",
    text: "std_msgs/Header header\ngeometry_msgs/Pose[] poses\n",
    deps: &[&HEADER, &POSE],
};
pub static POINT_STAMPED: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/PointStamped",
    text: "std_msgs/Header header\ngeometry_msgs/Point point\n",
    deps: &[&HEADER, &POINT],
};
pub static TRANSFORM: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/Transform",
    text: "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    deps: &[&VECTOR3, &QUATERNION],
};
pub static TRANSFORM_STAMPED: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/TransformStamped",
    text: "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    deps: &[&HEADER, &TRANSFORM],
};

impl RosMessage for Point {
    const DESC: &'static MsgDesc = &POINT;
}
impl RosMessage for Vector3 {
    const DESC: &'static MsgDesc = &VECTOR3;
}
impl RosMessage for Quaternion {
    const DESC: &'static MsgDesc = &QUATERNION;
}
impl RosMessage for Pose {
    const DESC: &'static MsgDesc = &POSE;
}
impl RosMessage for PoseArray {
    const DESC: &'static MsgDesc = &POSE_ARRAY;
}
impl RosMessage for PointStamped {
    const DESC: &'static MsgDesc = &POINT_STAMPED;
}
impl RosMessage for Transform {
    const DESC: &'static MsgDesc = &TRANSFORM;
}
impl RosMessage for TransformStamped {
    const DESC: &'static MsgDesc = &TRANSFORM_STAMPED;
}
