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

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// A row-major 6x6 covariance (`float64[36]`), written as a fixed array (no length), which
/// serde's own arrays stop short of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance6(pub [f64; 36]);

impl Default for Covariance6 {
    fn default() -> Self {
        Covariance6([0.0; 36])
    }
}

impl Serialize for Covariance6 {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance6 {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Covariance6;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64 values")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<Covariance6, A::Error> {
                let mut out = [0.0; 36];
                for (i, v) in out.iter_mut().enumerate() {
                    *v = a
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance6(out))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance6,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance6,
}

pub static POSE_STAMPED: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/PoseStamped",
    text: "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    deps: &[&HEADER, &POSE],
};
pub static TWIST: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/Twist",
    text: "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    deps: &[&VECTOR3],
};
pub static POSE_WITH_COVARIANCE: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/PoseWithCovariance",
    text: "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
    deps: &[&POSE],
};
pub static TWIST_WITH_COVARIANCE: MsgDesc = MsgDesc {
    name: "geometry_msgs/msg/TwistWithCovariance",
    text: "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
    deps: &[&TWIST],
};

impl RosMessage for PoseStamped {
    const DESC: &'static MsgDesc = &POSE_STAMPED;
}
impl RosMessage for Twist {
    const DESC: &'static MsgDesc = &TWIST;
}
impl RosMessage for PoseWithCovariance {
    const DESC: &'static MsgDesc = &POSE_WITH_COVARIANCE;
}
impl RosMessage for TwistWithCovariance {
    const DESC: &'static MsgDesc = &TWIST_WITH_COVARIANCE;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What a predicted pose becomes on /tf: 90° about z, then a translation.
    #[test]
    fn a_pose_becomes_a_transform_with_a_unit_quaternion() {
        let pose = crate::geometry::isometry_from_rows(&[
            0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0,
        ]);
        let t: Transform = (&pose).into();
        assert_eq!((t.translation.x, t.translation.z), (1.0, 3.0));
        let q = t.rotation;
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!((q.z - s).abs() < 1e-9 && (q.w - s).abs() < 1e-9, "{q:?}");
        let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        assert!((n - 1.0).abs() < 1e-12);
    }
}
