//! The chained trajectory against ground truth: a bag with `/ground_truth/tf` (what
//! `dept3r synth --bag` writes) is replayed, the published `~/odom` poses are matched to the
//! ground-truth camera poses by stamp, aligned by one similarity (Umeyama), and the RMS
//! position error (ATE) is reported as a fraction of the ground-truth path length.
//!
//! [`OracleWindowModel`] is the evaluation's oracle in the form the pipeline runs: every
//! window's ground truth (poses and depth of the bag's frames), each window at its own
//! arbitrary scale, as a model of unknown scale would give. Its error is the chaining's own.

use crate::bag::{replay, BagReader, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use crate::geometry::align::umeyama_sim3;
use crate::msgs::geometry::Transform;
use crate::msgs::nav::Odometry;
use crate::msgs::sensor::{CameraInfo, Image};
use crate::msgs::tf2::TFMessage;
use crate::msgs::{from_cdr, Time};
use crate::pipeline::image::RgbFrame;
use crate::pipeline::preprocess::preprocess;
use crate::pipeline::topics::OutputTopic;
use crate::pipeline::{DensePrediction, EngineConfig, WindowInput, WindowModel};
use anyhow::{bail, Context};
use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3};
use std::collections::BTreeMap;
use std::path::Path;

/// The ground-truth topics of a synthetic bag.
pub const GROUND_TRUTH_TF: &str = "/ground_truth/tf";
pub const GROUND_TRUTH_DEPTH: &str = "/ground_truth/depth";

/// The chained trajectory's error.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryError {
    /// Odometry poses matched to a ground-truth pose by stamp.
    pub matched: usize,
    /// Segments of the chain (WindowState.new_segment count).
    pub segments: usize,
    /// Ground-truth path length over the matched poses, metres.
    pub path_length: f64,
    /// RMS position error after the similarity alignment, metres.
    pub rmse: f64,
}

impl TrajectoryError {
    /// The RMSE as a fraction of the path length.
    pub fn fraction(&self) -> f64 {
        self.rmse / self.path_length.max(f64::MIN_POSITIVE)
    }
}

impl std::fmt::Display for TrajectoryError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "ATE {:.4} m RMSE over {} poses ({} segments), path {:.3} m: {:.3}% of the path",
            self.rmse,
            self.matched,
            self.segments,
            self.path_length,
            100.0 * self.fraction()
        )
    }
}

fn isometry(t: &Transform) -> Isometry3<f64> {
    let r = &t.rotation;
    Isometry3::from_parts(
        Translation3::new(t.translation.x, t.translation.y, t.translation.z),
        UnitQuaternion::from_quaternion(Quaternion::new(r.w, r.x, r.y, r.z)),
    )
}

/// Every message of `topic` in a bag, decoded, in log order.
fn messages<M: crate::msgs::RosMessage>(bag: &Path, topic: &str) -> anyhow::Result<Vec<M>> {
    let mut r = BagReader::open(bag, DEFAULT_RECORD_LENGTH_LIMIT)?;
    let mut out = Vec::new();
    while let Some(m) = r.next_message()? {
        if m.channel.topic == topic {
            out.push(from_cdr(&m.data).with_context(|| format!("{topic} in {}", bag.display()))?);
        }
    }
    Ok(out)
}

/// The ground-truth camera poses (world from camera) of a bag, by stamp.
pub fn ground_truth_poses(bag: &Path) -> anyhow::Result<BTreeMap<Time, Isometry3<f64>>> {
    let mut poses = BTreeMap::new();
    for m in messages::<TFMessage>(bag, GROUND_TRUTH_TF)? {
        for t in &m.transforms {
            poses.insert(t.header.stamp, isometry(&t.transform));
        }
    }
    if poses.is_empty() {
        bail!("{} has no {GROUND_TRUTH_TF}", bag.display());
    }
    Ok(poses)
}

/// Compares the `~/odom` poses of `output` (a replay of `input` under `namespace`) with
/// `input`'s ground truth.
pub fn trajectory_error(
    input: &Path,
    output: &Path,
    namespace: &str,
) -> anyhow::Result<TrajectoryError> {
    let truth = ground_truth_poses(input)?;
    let odom: Vec<Odometry> = messages(output, &OutputTopic::Odom.resolve(namespace))?;
    let states: Vec<crate::msgs::dept3r::WindowState> =
        messages(output, &OutputTopic::WindowState.resolve(namespace))?;
    let (mut est, mut gt) = (Vec::new(), Vec::new());
    for o in &odom {
        if let Some(g) = truth.get(&o.header.stamp) {
            let p = &o.pose.pose.position;
            est.push(Vector3::new(p.x, p.y, p.z));
            gt.push(g.translation.vector);
        }
    }
    if est.len() < 3 {
        bail!(
            "{} odometry poses of {} match a ground-truth stamp; at least 3 are needed",
            est.len(),
            output.display()
        );
    }
    let fit = umeyama_sim3(&est, &gt).context("the odometry positions are degenerate")?;
    let se: f64 = est
        .iter()
        .zip(&gt)
        .map(|(e, g)| (fit.apply(e) - g).norm_squared())
        .sum();
    let path_length = gt.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    Ok(TrajectoryError {
        matched: est.len(),
        segments: states.iter().filter(|s| s.new_segment).count(),
        path_length,
        rmse: (se / est.len() as f64).sqrt(),
    })
}

/// Replays `input` through `model` into the bag `out` and compares the chained trajectory
/// with the ground truth.
pub fn evaluate_odometry(
    input: &Path,
    out: &Path,
    model: &mut dyn WindowModel,
    engine: EngineConfig,
) -> anyhow::Result<TrajectoryError> {
    let opts = ReplayOptions {
        progress: false,
        engine,
        ..ReplayOptions::default()
    };
    let namespace = opts.namespace.clone();
    replay(input, out, model, &opts)?;
    trajectory_error(input, out, &namespace)
}

/// One ground-truth frame as the oracle knows it.
struct OracleFrame {
    /// The model input the pipeline makes of the frame (to recognise it in a window).
    chw: Vec<f32>,
    world_from_cam: Isometry3<f64>,
    /// `[H, W, 3]` camera-frame points at the model input's pixels, `None` where the ground
    /// truth has no depth.
    points: Vec<Option<Vector3<f64>>>,
    depth: Vec<f32>,
}

/// The ground truth of a bag as a window model: poses and points of the frames in each
/// window, relative to the window's first frame, each window at its own scale (1 + 0.3
/// sin(run)), without a motion head. Frames are recognised by their model input.
pub struct OracleWindowModel {
    width: usize,
    height: usize,
    frames: Vec<OracleFrame>,
    runs: usize,
}

impl OracleWindowModel {
    /// Reads `bag` (rgb8 images, their CameraInfo, `/ground_truth/depth` and
    /// `/ground_truth/tf`, all of the same stamps) for a model input `width` pixels wide.
    pub fn from_bag(bag: &Path, width: usize) -> anyhow::Result<Self> {
        let poses = ground_truth_poses(bag)?;
        let depths: BTreeMap<Time, Image> = messages::<Image>(bag, GROUND_TRUTH_DEPTH)?
            .into_iter()
            .map(|d| (d.header.stamp, d))
            .collect();
        let infos: BTreeMap<Time, CameraInfo> = messages::<CameraInfo>(bag, "/camera/camera_info")?
            .into_iter()
            .map(|c| (c.header.stamp, c))
            .collect();
        let max_height = EngineConfig::default().max_height;
        let mut frames = Vec::new();
        let mut shape = (0, 0);
        for img in messages::<Image>(bag, "/camera/image_raw")? {
            let stamp = img.header.stamp;
            let (Some(pose), Some(depth), Some(info)) =
                (poses.get(&stamp), depths.get(&stamp), infos.get(&stamp))
            else {
                bail!("image stamped {stamp:?} lacks its ground truth or camera_info");
            };
            if img.encoding != "rgb8" || depth.encoding != "32FC1" {
                bail!(
                    "the oracle reads rgb8 images and 32FC1 depth, got {} and {}",
                    img.encoding,
                    depth.encoding
                );
            }
            let k = [
                [info.k[0], info.k[1], info.k[2]],
                [info.k[3], info.k[4], info.k[5]],
                [info.k[6], info.k[7], info.k[8]],
            ];
            let rgb = RgbFrame {
                width: img.width,
                height: img.height,
                data: img.data.clone(),
            };
            let pre = preprocess(&rgb, &k, width, max_height)?;
            shape = (pre.height, pre.width);
            let d = |u: f64, v: f64| -> Option<f32> {
                let (x, y) = (u.round(), v.round());
                if x < 0.0 || y < 0.0 || x >= depth.width as f64 || y >= depth.height as f64 {
                    return None;
                }
                let o = 4 * (y as usize * depth.width as usize + x as usize);
                let z = f32::from_le_bytes(depth.data.get(o..o + 4)?.try_into().ok()?);
                (z.is_finite() && z > 0.0).then_some(z)
            };
            let kinv = Matrix3::from_fn(|r, c| pre.k[r][c])
                .try_inverse()
                .context("singular intrinsics")?;
            let mut points = Vec::with_capacity(pre.height * pre.width);
            let mut zs = Vec::with_capacity(pre.height * pre.width);
            for y in 0..pre.height {
                for x in 0..pre.width {
                    let (u, v) = pre.to_input_pixel(x as f64, y as f64);
                    let z = d(u, v);
                    zs.push(z.unwrap_or(0.0));
                    points.push(z.map(|z| kinv * Vector3::new(x as f64, y as f64, 1.0) * z as f64));
                }
            }
            frames.push(OracleFrame {
                chw: pre.chw,
                world_from_cam: *pose,
                points,
                depth: zs,
            });
        }
        if frames.is_empty() {
            bail!("{} has no /camera/image_raw", bag.display());
        }
        Ok(OracleWindowModel {
            width,
            height: shape.0,
            frames,
            runs: 0,
        })
    }
}

impl WindowModel for OracleWindowModel {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        let (s, h, w) = (input.frames, input.height, input.width);
        anyhow::ensure!(
            (h, w) == (self.height, self.width),
            "oracle built for {}x{} inputs, got {w}x{h}",
            self.width,
            self.height
        );
        let n = 3 * h * w;
        let mut idx = Vec::with_capacity(s);
        for f in 0..s {
            let chw = &input.images[f * n..(f + 1) * n];
            let i = self
                .frames
                .iter()
                .position(|g| g.chw == chw)
                .with_context(|| format!("window frame {f} is none of the bag's frames"))?;
            idx.push(i);
        }
        let scale = 1.0 + 0.3 * (self.runs as f64).sin();
        self.runs += 1;
        let first_from_world = self.frames[idx[0]].world_from_cam.inverse();
        let hw = h * w;
        let mut extrinsics = Vec::with_capacity(s);
        let mut world_points = vec![0f32; s * hw * 3];
        let mut conf = vec![0f32; s * hw];
        let mut depth = vec![0f32; s * hw];
        for (f, &i) in idx.iter().enumerate() {
            let g = &self.frames[i];
            let mut first_from_cam = first_from_world * g.world_from_cam;
            for (k, p) in g.points.iter().enumerate() {
                depth[f * hw + k] = g.depth[k] * scale as f32;
                if let Some(p) = p {
                    let q = first_from_cam * nalgebra::Point3::from(*p);
                    for c in 0..3 {
                        world_points[3 * (f * hw + k) + c] = (q[c] * scale) as f32;
                    }
                    conf[f * hw + k] = 2.0;
                }
            }
            first_from_cam.translation.vector *= scale;
            extrinsics.push(first_from_cam.inverse());
        }
        Ok(DensePrediction {
            frames: s,
            height: h,
            width: w,
            extrinsics,
            intrinsics: input
                .intrinsics
                .iter()
                .map(|k| Matrix3::from_fn(|r, c| k[r][c]))
                .collect(),
            depth,
            depth_conf: conf.clone(),
            world_points,
            world_points_conf: conf,
            motion: None,
            motion_conf: None,
            tracks: None,
        })
    }

    fn has_motion(&self) -> bool {
        false
    }

    fn input_width(&self) -> usize {
        self.width
    }
}
