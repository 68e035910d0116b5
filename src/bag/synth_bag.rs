//! A synthetic sequence (src/synth) as a ROS 2 bag: what a camera driver would record, plus the
//! exact ground truth on separate topics.
//!
//! Topics: `/camera/image_raw` (sensor_msgs/Image, rgb8), `/camera/camera_info` (pinhole,
//! no distortion), `/ground_truth/depth` (32FC1 Image, metres along the optical axis) and
//! `/ground_truth/tf` (tf2_msgs/TFMessage: `world` -> the camera's optical frame). Frames are
//! stamped `start + k / fps`.

use std::path::Path;

use nalgebra::Matrix3;

use super::{BagWriter, Qos};
use crate::msgs::geometry::{Quaternion, Transform, TransformStamped, Vector3};
use crate::msgs::sensor::{CameraInfo, Image};
use crate::msgs::tf2::TFMessage;
use crate::msgs::{Header, Time};
use crate::synth::Sequence;

/// Topic names and stamping of [`write_synthetic_bag`].
#[derive(Clone, Debug)]
pub struct SynthBagOptions {
    pub image_topic: String,
    pub info_topic: String,
    pub frame_id: String,
    pub fps: f64,
    /// Stamp of frame 0, in nanoseconds since the epoch.
    pub start_ns: u64,
}

impl Default for SynthBagOptions {
    fn default() -> Self {
        Self {
            image_topic: "/camera/image_raw".into(),
            info_topic: "/camera/camera_info".into(),
            frame_id: "camera_optical_frame".into(),
            fps: 10.0,
            start_ns: 1_700_000_000_000_000_000,
        }
    }
}

fn stamp(ns: u64) -> Time {
    Time {
        sec: (ns / 1_000_000_000) as i32,
        nanosec: (ns % 1_000_000_000) as u32,
    }
}

fn camera_info(header: Header, k: &Matrix3<f64>, width: usize, height: usize) -> CameraInfo {
    let k = std::array::from_fn(|i| k[(i / 3, i % 3)]);
    CameraInfo::pinhole(header, width as u32, height as u32, k)
}

/// Writes `seq` to `path`; returns the number of messages.
pub fn write_synthetic_bag(
    seq: &Sequence,
    path: &Path,
    opts: &SynthBagOptions,
) -> anyhow::Result<u64> {
    anyhow::ensure!(opts.fps > 0.0, "fps must be positive, got {}", opts.fps);
    let (w, h) = (seq.config.width, seq.config.height);
    let mut bag = BagWriter::create(path)?;
    let sensor = Qos {
        reliable: false,
        transient_local: false,
        depth: 5,
    };
    let image = bag.add_topic::<Image>(&opts.image_topic, &sensor)?;
    let info = bag.add_topic::<CameraInfo>(&opts.info_topic, &sensor)?;
    let depth = bag.add_topic::<Image>("/ground_truth/depth", &Qos::default())?;
    let tf = bag.add_topic::<TFMessage>("/ground_truth/tf", &Qos::default())?;
    let ks = seq.intrinsics();
    let exts = seq.extrinsics();
    for (k, frame) in seq.frames.iter().enumerate() {
        let t_ns = opts.start_ns + (k as f64 * 1e9 / opts.fps).round() as u64;
        let header = Header {
            stamp: stamp(t_ns),
            frame_id: opts.frame_id.clone(),
        };
        bag.write(
            image,
            &Image {
                header: header.clone(),
                height: h as u32,
                width: w as u32,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: (3 * w) as u32,
                data: frame.rgb.clone(),
            },
            t_ns,
        )?;
        bag.write(info, &camera_info(header.clone(), &ks[k], w, h), t_ns)?;
        bag.write(
            depth,
            &Image {
                header: header.clone(),
                height: h as u32,
                width: w as u32,
                encoding: "32FC1".into(),
                is_bigendian: 0,
                step: (4 * w) as u32,
                data: frame.depth.iter().flat_map(|d| d.to_le_bytes()).collect(),
            },
            t_ns,
        )?;
        // The extrinsic is camera-from-world; TF wants the camera's pose in the world.
        let world_from_cam = exts[k].inverse();
        let p = world_from_cam.translation.vector;
        let q = world_from_cam.rotation;
        bag.write(
            tf,
            &TFMessage {
                transforms: vec![TransformStamped {
                    header: Header {
                        stamp: stamp(t_ns),
                        frame_id: "world".into(),
                    },
                    child_frame_id: opts.frame_id.clone(),
                    transform: Transform {
                        translation: Vector3 {
                            x: p[0],
                            y: p[1],
                            z: p[2],
                        },
                        rotation: Quaternion {
                            x: q.i,
                            y: q.j,
                            z: q.k,
                            w: q.w,
                        },
                    },
                }],
            },
            t_ns,
        )?;
    }
    let n = bag.messages();
    bag.finish()?;
    Ok(n)
}
