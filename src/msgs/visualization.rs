//! `visualization_msgs/Marker` and `MarkerArray`.
//!
//! The wire layout is the same in Humble and Jazzy (both have the texture, UV and mesh-file
//! fields); the `jazzy` feature only switches the definition text to Jazzy's, which adds the
//! constant `ARROW_STRIP = 12`.

use super::builtin::{ColorRGBA, Duration, Header, COLOR_RGBA, DURATION, HEADER};
use super::geometry::{Point, Pose, Vector3, POINT, POSE, VECTOR3};
use super::sensor::{CompressedImage, COMPRESSED_IMAGE};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `visualization_msgs/UVCoordinate`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UVCoordinate {
    pub u: f32,
    pub v: f32,
}

/// `visualization_msgs/MeshFile`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MeshFile {
    pub filename: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `visualization_msgs/Marker`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    pub header: Header,
    pub ns: String,
    pub id: i32,
    #[serde(rename = "type")]
    pub type_: i32,
    pub action: i32,
    pub pose: Pose,
    pub scale: Vector3,
    pub color: ColorRGBA,
    pub lifetime: Duration,
    pub frame_locked: bool,
    pub points: Vec<Point>,
    pub colors: Vec<ColorRGBA>,
    pub texture_resource: String,
    pub texture: CompressedImage,
    pub uv_coordinates: Vec<UVCoordinate>,
    pub text: String,
    pub mesh_resource: String,
    pub mesh_file: MeshFile,
    pub mesh_use_embedded_materials: bool,
}

impl Marker {
    pub const ARROW: i32 = 0;
    pub const CUBE: i32 = 1;
    pub const SPHERE: i32 = 2;
    pub const CYLINDER: i32 = 3;
    pub const LINE_STRIP: i32 = 4;
    pub const LINE_LIST: i32 = 5;
    pub const CUBE_LIST: i32 = 6;
    pub const SPHERE_LIST: i32 = 7;
    pub const POINTS: i32 = 8;
    pub const TEXT_VIEW_FACING: i32 = 9;
    pub const MESH_RESOURCE: i32 = 10;
    pub const TRIANGLE_LIST: i32 = 11;
    /// Jazzy and later only; a Humble RViz ignores it.
    #[cfg(feature = "jazzy")]
    pub const ARROW_STRIP: i32 = 12;
    pub const ADD: i32 = 0;
    pub const MODIFY: i32 = 0;
    pub const DELETE: i32 = 2;
    pub const DELETEALL: i32 = 3;
}

/// `visualization_msgs/MarkerArray`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct MarkerArray {
    pub markers: Vec<Marker>,
}

pub static UV_COORDINATE: MsgDesc = MsgDesc {
    name: "visualization_msgs/msg/UVCoordinate",
    text: "float32 u\nfloat32 v\n",
    deps: &[],
};
pub static MESH_FILE: MsgDesc = MsgDesc {
    name: "visualization_msgs/msg/MeshFile",
    text: "string filename\nuint8[] data\n",
    deps: &[],
};

// `concat!` takes only literals, hence macros for the shared parts of the two variants.
macro_rules! marker_types_text {
    () => {
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\n"
    };
}
macro_rules! marker_fields_text {
    () => {
        "int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials\n"
    };
}

/// Humble's Marker definition text.
pub const MARKER_TEXT_HUMBLE: &str = concat!(marker_types_text!(), marker_fields_text!());
/// Jazzy's Marker definition text (adds `ARROW_STRIP`).
pub const MARKER_TEXT_JAZZY: &str = concat!(
    marker_types_text!(),
    "int32 ARROW_STRIP=12\n",
    marker_fields_text!()
);

/// Whether the compiled definitions are Jazzy's (`jazzy` feature) or Humble's.
pub const DISTRO: &str = if cfg!(feature = "jazzy") {
    "jazzy"
} else {
    "humble"
};

const MARKER_DEPS: &[&MsgDesc] = &[
    &HEADER,
    &POSE,
    &VECTOR3,
    &COLOR_RGBA,
    &DURATION,
    &POINT,
    &COMPRESSED_IMAGE,
    &UV_COORDINATE,
    &MESH_FILE,
];

/// Both distros' descriptions are always compiled, so the tests can check both texts; the
/// `jazzy` feature picks which one the types use.
pub static MARKER_HUMBLE: MsgDesc = MsgDesc {
    name: "visualization_msgs/msg/Marker",
    text: MARKER_TEXT_HUMBLE,
    deps: MARKER_DEPS,
};
pub static MARKER_JAZZY: MsgDesc = MsgDesc {
    name: "visualization_msgs/msg/Marker",
    text: MARKER_TEXT_JAZZY,
    deps: MARKER_DEPS,
};
pub static MARKER_ARRAY_HUMBLE: MsgDesc = MsgDesc {
    name: "visualization_msgs/msg/MarkerArray",
    text: "visualization_msgs/Marker[] markers\n",
    deps: &[&MARKER_HUMBLE],
};
pub static MARKER_ARRAY_JAZZY: MsgDesc = MsgDesc {
    name: "visualization_msgs/msg/MarkerArray",
    text: "visualization_msgs/Marker[] markers\n",
    deps: &[&MARKER_JAZZY],
};

#[cfg(not(feature = "jazzy"))]
pub static MARKER: &MsgDesc = &MARKER_HUMBLE;
#[cfg(feature = "jazzy")]
pub static MARKER: &MsgDesc = &MARKER_JAZZY;
#[cfg(not(feature = "jazzy"))]
pub static MARKER_ARRAY: &MsgDesc = &MARKER_ARRAY_HUMBLE;
#[cfg(feature = "jazzy")]
pub static MARKER_ARRAY: &MsgDesc = &MARKER_ARRAY_JAZZY;

impl RosMessage for UVCoordinate {
    const DESC: &'static MsgDesc = &UV_COORDINATE;
}
impl RosMessage for MeshFile {
    const DESC: &'static MsgDesc = &MESH_FILE;
}
impl RosMessage for Marker {
    const DESC: &'static MsgDesc = MARKER;
}
impl RosMessage for MarkerArray {
    const DESC: &'static MsgDesc = MARKER_ARRAY;
}
