//! `sensor_msgs`: images, camera calibration and point clouds.

use super::builtin::{Header, HEADER};
use super::{MsgDesc, RosMessage};
use serde::{Deserialize, Serialize};

/// `sensor_msgs/Image`. Note `is_bigendian` is a `uint8` here but a `bool` in PointCloud2.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    /// Row length in bytes (may exceed width × bytes per pixel).
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/CompressedImage`; `format` is e.g. `jpeg`, `png` or `rgb8; jpeg compressed bgr8`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`. `k` is the row-major 3×3 intrinsic matrix of the raw image.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// A distortion-free pinhole camera: `k` row-major, plumb_bob with zero coefficients,
    /// R = I and P = [K | 0].
    pub fn pinhole(header: Header, width: u32, height: u32, k: [f64; 9]) -> Self {
        CameraInfo {
            header,
            height,
            width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ],
            ..Default::default()
        }
    }

    /// [`CameraInfo::pinhole`] with focal length `f` and the principal point at the centre.
    pub fn centred(header: Header, width: u32, height: u32, f: f64) -> Self {
        let (cx, cy) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
        Self::pinhole(
            header,
            width,
            height,
            [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0],
        )
    }
}

/// `sensor_msgs/PointField`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

impl PointField {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;

    /// A scalar FLOAT32 field at `offset`.
    pub fn f32(name: &str, offset: u32) -> Self {
        PointField {
            name: name.into(),
            offset,
            datatype: Self::FLOAT32,
            count: 1,
        }
    }
}

/// `sensor_msgs/PointCloud2`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    pub is_dense: bool,
}

pub static IMAGE: MsgDesc = MsgDesc {
    name: "sensor_msgs/msg/Image",
    text: "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    deps: &[&HEADER],
};
pub static COMPRESSED_IMAGE: MsgDesc = MsgDesc {
    name: "sensor_msgs/msg/CompressedImage",
    text: "std_msgs/Header header\nstring format\nuint8[] data\n",
    deps: &[&HEADER],
};
pub static REGION_OF_INTEREST: MsgDesc = MsgDesc {
    name: "sensor_msgs/msg/RegionOfInterest",
    text: "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    deps: &[],
};
pub static CAMERA_INFO: MsgDesc = MsgDesc {
    name: "sensor_msgs/msg/CameraInfo",
    text: "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
    deps: &[&HEADER, &REGION_OF_INTEREST],
};
pub static POINT_FIELD: MsgDesc = MsgDesc {
    name: "sensor_msgs/msg/PointField",
    text: "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    deps: &[],
};
pub static POINT_CLOUD2: MsgDesc = MsgDesc {
    name: "sensor_msgs/msg/PointCloud2",
    text: "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
    deps: &[&HEADER, &POINT_FIELD],
};

impl RosMessage for Image {
    const DESC: &'static MsgDesc = &IMAGE;
}
impl RosMessage for CompressedImage {
    const DESC: &'static MsgDesc = &COMPRESSED_IMAGE;
}
impl RosMessage for RegionOfInterest {
    const DESC: &'static MsgDesc = &REGION_OF_INTEREST;
}
impl RosMessage for CameraInfo {
    const DESC: &'static MsgDesc = &CAMERA_INFO;
}
impl RosMessage for PointField {
    const DESC: &'static MsgDesc = &POINT_FIELD;
}
impl RosMessage for PointCloud2 {
    const DESC: &'static MsgDesc = &POINT_CLOUD2;
}
