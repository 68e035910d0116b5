//! The engine: paired frames in, one set of output messages per model run out.
//!
//! Geometry is published in the query image's optical frame (its `frame_id`), obtained from the
//! window-frame-0 "world" through the query's predicted extrinsics, because that frame is one a
//! ROS user can already place. TF announces the same world (the current window's reference
//! camera, which moves with the window) as `world_frame` → query camera. The scale is the
//! model's, up to an unknown factor (WindowState says so).

use super::image::RgbFrame;
use super::output::{self, DenseSource, Rigid};
use super::preprocess::{preprocess, Preprocessed};
use super::window::SlidingWindow;
use super::{WindowInput, WindowModel, WindowPrediction};
use crate::msgs::dept3r::{Track, TrackArray, WindowState};
use crate::msgs::geometry::Point;
use crate::msgs::sensor::{CameraInfo, Image, PointCloud2};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::MarkerArray;
use crate::msgs::{Header, Time};
use std::sync::Arc;
use std::time::Instant;

/// Which frame's points the motion field shows moving to the query time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum MotionSource {
    /// Window frame 0 (the longest motion in the window).
    #[default]
    Oldest,
    /// The frame before the query (frame-to-frame scene flow).
    Previous,
}

/// How track positions are produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum TrackMode {
    /// One forward pass per run (query = newest): tracks have the anchor position and the
    /// position at the query time.
    #[default]
    Query,
    /// One forward pass per window time (about N times the cost): tracks have a position at every
    /// time from the anchor to the query. Spelled as the node parameter value, `over_window`.
    #[value(name = "over_window")]
    OverWindow,
}

/// Engine settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineConfig {
    /// Window size N.
    pub window: usize,
    /// Run every K frames.
    pub stride: usize,
    /// Pixels with a confidence under this are NaN in clouds and depth, and start no track.
    /// VGGT confidences are `1 + exp(x)`, i.e. above 1.
    pub conf_threshold: f32,
    pub motion_source: MotionSource,
    pub track_mode: TrackMode,
    /// Spacing of the track grid in model-input pixels.
    pub track_step: usize,
    /// Largest model input height (VGGT: 518).
    pub max_height: usize,
    /// Name of the reconstruction world frame (the window's reference camera) on /tf.
    pub world_frame: String,
    /// Line width of the track markers, in output units.
    pub track_line_width: f64,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            window: 8,
            stride: 1,
            conf_threshold: 1.5,
            motion_source: MotionSource::Oldest,
            track_mode: TrackMode::Query,
            track_step: 16,
            max_height: 518,
            world_frame: "dept3r_world".into(),
            track_line_width: 0.005,
        }
    }
}

/// Where the model runs unless told otherwise (the node's `device`, `dept3r replay --device`).
pub const DEFAULT_DEVICE: &str = "cpu";

/// Everything one run publishes; all stamped with the query image's stamp.
#[derive(Debug, Clone)]
pub struct Outputs {
    pub stamp: Time,
    pub cloud: PointCloud2,
    /// `None` when the model has no motion head.
    pub motion: Option<PointCloud2>,
    pub markers: MarkerArray,
    pub tracks: TrackArray,
    pub depth: Image,
    pub tf: TFMessage,
    pub state: WindowState,
    /// Wall time of the forward pass(es).
    pub latency: std::time::Duration,
    /// The prediction and settings the dense outputs were made from, so a transport with its
    /// own memory (the iceoryx2 publisher, `crate::ipc`) can write them in place.
    pub dense: Arc<DenseSource>,
}

/// Why a frame did not enter the window. `reason` is a short stable key for counting.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejected {
    pub reason: &'static str,
    pub detail: String,
}

/// What one pushed frame did.
#[derive(Debug)]
pub enum Step {
    Rejected(Rejected),
    /// Entered the window; no run was due.
    Buffered,
    /// Entered the window and the model ran.
    Ran(Box<Outputs>),
}

struct Frame {
    seq: u64,
    header: Header,
    pre: Preprocessed,
}

/// Camera identity for reset detection: input size and K.
#[derive(Debug, Clone, PartialEq)]
struct CameraKey {
    width: u32,
    height: u32,
    k: [f64; 9],
}

/// The sliding-window engine.
pub struct Engine<'m> {
    model: &'m mut dyn WindowModel,
    cfg: EngineConfig,
    window: SlidingWindow<Frame>,
    camera: Option<CameraKey>,
    seq: u64,
    runs: u64,
    resets: u64,
    reset_pending: bool,
}

impl<'m> Engine<'m> {
    pub fn new(model: &'m mut dyn WindowModel, cfg: EngineConfig) -> anyhow::Result<Self> {
        let window = SlidingWindow::new(cfg.window, cfg.stride)?;
        if cfg.track_step == 0 {
            anyhow::bail!("track grid step 0 is invalid: it must be at least 1 pixel");
        }
        let mw = model.input_width();
        if mw == 0 || !mw.is_multiple_of(super::preprocess::PATCH) {
            anyhow::bail!(
                "model input width {mw} is not a positive multiple of {}",
                super::preprocess::PATCH
            );
        }
        Ok(Engine {
            model,
            cfg,
            window,
            camera: None,
            seq: 0,
            runs: 0,
            resets: 0,
            reset_pending: true,
        })
    }

    pub fn config(&self) -> &EngineConfig {
        &self.cfg
    }

    /// Number of model runs so far.
    pub fn runs(&self) -> u64 {
        self.runs
    }

    /// Number of window resets caused by a resolution or intrinsics change.
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Frames currently in the window.
    pub fn window_len(&self) -> usize {
        self.window.len()
    }

    /// Adds one decoded image with its CameraInfo. Bad CameraInfo rejects the frame; model
    /// failures are errors.
    pub fn push(
        &mut self,
        header: Header,
        image: &RgbFrame,
        info: &CameraInfo,
    ) -> anyhow::Result<Step> {
        if info.k.iter().any(|v| !v.is_finite()) || info.k[0] <= 0.0 || info.k[4] <= 0.0 {
            return Ok(Step::Rejected(Rejected {
                reason: "camera_info without intrinsics",
                detail: format!("K = {:?}", info.k),
            }));
        }
        // CameraInfo width/height 0 means "not set" for some drivers; otherwise it must match.
        if (info.width != 0 || info.height != 0)
            && (info.width, info.height) != (image.width, image.height)
        {
            return Ok(Step::Rejected(Rejected {
                reason: "camera_info size mismatch",
                detail: format!(
                    "image is {}x{}, camera_info says {}x{}",
                    image.width, image.height, info.width, info.height
                ),
            }));
        }
        let key = CameraKey {
            width: image.width,
            height: image.height,
            k: info.k,
        };
        if self.camera.as_ref() != Some(&key) {
            if self.camera.is_some() {
                self.resets += 1;
                tracing::info!(
                    "camera changed to {}x{} K={:?}: window reset",
                    key.width,
                    key.height,
                    key.k
                );
            }
            self.window.reset();
            self.reset_pending = true;
            self.camera = Some(key);
        }
        let k = [
            [info.k[0], info.k[1], info.k[2]],
            [info.k[3], info.k[4], info.k[5]],
            [info.k[6], info.k[7], info.k[8]],
        ];
        let pre = match preprocess(image, &k, self.model.input_width(), self.cfg.max_height) {
            Ok(p) => p,
            Err(e) => {
                return Ok(Step::Rejected(Rejected {
                    reason: "preprocess failed",
                    detail: format!("{e:#}"),
                }))
            }
        };
        let frame = Frame {
            seq: self.seq,
            header,
            pre,
        };
        self.seq += 1;
        if !self.window.push(frame) {
            return Ok(Step::Buffered);
        }
        self.run().map(|o| Step::Ran(Box::new(o)))
    }

    fn run(&mut self) -> anyhow::Result<Outputs> {
        let frames = self.window.frames();
        let s = frames.len();
        let (h, w) = (frames[0].pre.height, frames[0].pre.width);
        let mut images = Vec::with_capacity(s * 3 * h * w);
        for f in frames {
            images.extend_from_slice(&f.pre.chw);
        }
        let q = s - 1;
        let mut input = WindowInput {
            images,
            frames: s,
            height: h,
            width: w,
            intrinsics: frames.iter().map(|f| f.pre.k).collect(),
            query: q,
        };
        let start = Instant::now();
        // Over-window mode: one pass per query time t, kept for the track positions.
        let mut per_query: Vec<WindowPrediction> = Vec::new();
        if self.cfg.track_mode == TrackMode::OverWindow && self.model.has_motion() {
            for t in 0..q {
                input.query = t;
                let p = self.model.predict(&input)?;
                p.validate(&input)?;
                per_query.push(p);
            }
            input.query = q;
        }
        let pred = self.model.predict(&input)?;
        pred.validate(&input)?;
        let latency = start.elapsed();
        let reset = std::mem::replace(&mut self.reset_pending, false);
        let out = assemble(
            &self.cfg, frames, pred, &per_query, latency, self.runs, reset,
        );
        self.runs += 1;
        Ok(out)
    }
}

fn vec3(buf: &[f32], i: usize) -> [f32; 3] {
    [buf[3 * i], buf[3 * i + 1], buf[3 * i + 2]]
}

fn to_point(p: [f32; 3]) -> Point {
    Point {
        x: p[0] as f64,
        y: p[1] as f64,
        z: p[2] as f64,
    }
}

fn assemble(
    cfg: &EngineConfig,
    frames: &std::collections::VecDeque<Frame>,
    pred: WindowPrediction,
    per_query: &[WindowPrediction],
    latency: std::time::Duration,
    window_index: u64,
    reset: bool,
) -> Outputs {
    let s = frames.len();
    let q = s - 1;
    let query = &frames[q];
    let (h, w) = (query.pre.height, query.pre.width);
    let hw = h * w;
    let thr = cfg.conf_threshold;
    let header = query.header.clone();
    let cam_from_world = Rigid::from_3x4(&pred.extrinsics[q]);

    // Query-frame cloud in the query camera frame.
    let qpts: Vec<[f32; 3]> = (0..hw)
        .map(|i| cam_from_world.apply(vec3(&pred.world_points, q * hw + i)))
        .collect();
    let cloud = output::organized_cloud(
        header.clone(),
        h,
        w,
        &qpts,
        &query.pre.rgb,
        &pred.world_points_conf[q * hw..(q + 1) * hw],
        thr,
    );

    // Motion field of the source frame.
    let src = match cfg.motion_source {
        MotionSource::Oldest => 0,
        MotionSource::Previous => q.saturating_sub(1),
    };
    let motion = match (&pred.motion, &pred.motion_conf) {
        (Some(m), Some(mc)) => {
            let pts: Vec<[f32; 3]> = (0..hw)
                .map(|i| cam_from_world.apply(vec3(&pred.world_points, src * hw + i)))
                .collect();
            let d: Vec<[f32; 3]> = (0..hw)
                .map(|i| cam_from_world.rotate(vec3(m, src * hw + i)))
                .collect();
            let conf: Vec<f32> = (0..hw)
                .map(|i| mc[src * hw + i].min(pred.world_points_conf[src * hw + i]))
                .collect();
            Some(output::motion_cloud(
                header.clone(),
                h,
                w,
                &pts,
                &d,
                &conf,
                thr,
            ))
        }
        _ => None,
    };

    let depth = output::depth_image(
        header.clone(),
        h,
        w,
        &pred.depth[q * hw..(q + 1) * hw],
        &pred.depth_conf[q * hw..(q + 1) * hw],
        thr,
    );

    let world_header = Header {
        stamp: header.stamp,
        frame_id: cfg.world_frame.clone(),
    };
    let world_from_cam = cam_from_world.inverse();
    let tf = output::transform(world_header.clone(), &header.frame_id, &world_from_cam);

    // Tracks from a grid over the anchor (oldest) frame.
    let anchor = &frames[0];
    let step = cfg.track_step;
    let mut slots: Vec<Option<Vec<Point>>> = Vec::new();
    let mut tracks = Vec::new();
    let mut slot = 0u64;
    for y in (step / 2..h).step_by(step) {
        for x in (step / 2..w).step_by(step) {
            let i = y * w + x;
            let c0 = pred.world_points_conf[i];
            let p0 = vec3(&pred.world_points, i);
            if c0 < thr || !p0.iter().all(|v| v.is_finite()) {
                slots.push(None);
                slot += 1;
                continue;
            }
            let mut stamps = vec![anchor.header.stamp];
            let mut positions = vec![to_point(cam_from_world.apply(p0))];
            let mut confidences = vec![c0];
            let mut add = |t: usize, p: &WindowPrediction| {
                if let (Some(m), Some(mc)) = (&p.motion, &p.motion_conf) {
                    let d = vec3(m, i);
                    let pt = [p0[0] + d[0], p0[1] + d[1], p0[2] + d[2]];
                    stamps.push(frames[t].header.stamp);
                    positions.push(to_point(cam_from_world.apply(pt)));
                    confidences.push(mc[i]);
                }
            };
            for (t, p) in per_query.iter().enumerate().skip(1) {
                add(t, p);
            }
            if q > 0 {
                add(q, &pred);
            }
            let (u, v) = anchor.pre.to_input_pixel(x as f64, y as f64);
            slots.push(Some(positions.clone()));
            tracks.push(Track {
                id: (anchor.seq << 32) | slot,
                u: u as f32,
                v: v as f32,
                stamps,
                positions,
                confidences,
            });
            slot += 1;
        }
    }
    let markers = output::track_markers(&header, &slots, reset, cfg.track_line_width);
    let tracks = TrackArray {
        header: header.clone(),
        anchor_stamp: anchor.header.stamp,
        tracks,
    };

    let state = WindowState {
        header: world_header,
        stamps: frames.iter().map(|f| f.header.stamp).collect(),
        camera_poses: pred
            .extrinsics
            .iter()
            .map(|e| Rigid::from_3x4(e).inverse().pose())
            .collect(),
        intrinsics: pred
            .intrinsics
            .iter()
            .flat_map(|k| k.iter().flatten().copied())
            .collect(),
        input_width: w as u32,
        input_height: h as u32,
        query_index: q as u32,
        scale_convention: WindowState::SCALE_UP_TO_FACTOR,
        inference_latency: latency.into(),
        window_index,
        reset,
    };
    Outputs {
        stamp: header.stamp,
        cloud,
        motion,
        markers,
        tracks,
        depth,
        tf,
        state,
        latency,
        dense: Arc::new(DenseSource {
            query_rgb: query.pre.rgb.clone(),
            cam_from_world,
            height: h,
            width: w,
            query: q,
            motion_source: src,
            conf_threshold: thr,
            prediction: pred,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::test_model::PlaneModel;

    fn frame(w: u32, h: u32) -> RgbFrame {
        RgbFrame {
            width: w,
            height: h,
            data: vec![128; (w * h * 3) as usize],
        }
    }

    fn info(w: u32, h: u32, f: f64) -> CameraInfo {
        CameraInfo::centred(Default::default(), w, h, f)
    }

    fn header(sec: i32) -> Header {
        Header {
            stamp: Time { sec, nanosec: 0 },
            frame_id: "cam".into(),
        }
    }

    #[test]
    fn runs_when_full_and_stamps_with_the_query() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 3,
            stride: 2,
            track_step: 7,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        let mut ran = Vec::new();
        for t in 0..7 {
            match e
                .push(header(t), &frame(56, 28), &info(56, 28, 50.0))
                .unwrap()
            {
                Step::Ran(o) => ran.push(*o),
                Step::Buffered => {}
                Step::Rejected(r) => panic!("{r:?}"),
            }
        }
        assert_eq!(
            ran.iter().map(|o| o.stamp.sec).collect::<Vec<_>>(),
            [2, 4, 6]
        );
        let o = &ran[0];
        // 56x28 scaled to width 28 is 28x14.
        assert_eq!((o.cloud.width, o.cloud.height), (28, 14));
        assert_eq!(o.cloud.header, header(2));
        assert_eq!(o.depth.header.stamp, o.stamp);
        assert_eq!(o.tf.transforms[0].header.frame_id, "dept3r_world");
        assert_eq!(o.tf.transforms[0].child_frame_id, "cam");
        assert_eq!(o.state.stamps.len(), 3);
        assert_eq!(o.state.query_index, 2);
        assert!(o.state.reset);
        assert!(!ran[1].state.reset);
        // Plane model: motion 0.01 x per frame, anchor = oldest, query two frames later.
        let t = &o.tracks.tracks[0];
        assert_eq!(t.positions.len(), 2);
        assert!((t.positions[1].x - t.positions[0].x - 0.02).abs() < 1e-6);
        assert_eq!(
            t.stamps,
            vec![Time { sec: 0, nanosec: 0 }, Time { sec: 2, nanosec: 0 }]
        );
        assert_eq!(
            o.markers.markers[0].action,
            crate::msgs::visualization::Marker::DELETEALL
        );
        assert!(o.motion.is_some());
    }

    #[test]
    fn intrinsics_change_resets_and_bad_info_is_rejected() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 2,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        assert!(matches!(
            e.push(header(0), &frame(28, 28), &info(28, 28, 20.0))
                .unwrap(),
            Step::Buffered
        ));
        assert!(matches!(
            e.push(header(1), &frame(28, 28), &info(28, 28, 21.0))
                .unwrap(),
            Step::Buffered
        ));
        assert_eq!(e.resets(), 1);
        assert!(matches!(
            e.push(header(2), &frame(28, 28), &info(28, 28, 21.0))
                .unwrap(),
            Step::Ran(_)
        ));
        let r = e
            .push(header(3), &frame(28, 28), &info(30, 28, 21.0))
            .unwrap();
        assert!(matches!(r, Step::Rejected(ref r) if r.reason == "camera_info size mismatch"));
        let r = e
            .push(header(3), &frame(28, 28), &CameraInfo::default())
            .unwrap();
        assert!(matches!(r, Step::Rejected(ref r) if r.reason == "camera_info without intrinsics"));
    }

    #[test]
    fn over_window_mode_has_a_position_per_time() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 4,
            track_mode: TrackMode::OverWindow,
            motion_source: MotionSource::Previous,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        let mut last = None;
        for t in 0..4 {
            if let Step::Ran(o) = e
                .push(header(t), &frame(28, 28), &info(28, 28, 20.0))
                .unwrap()
            {
                last = Some(o);
            }
        }
        let o = last.unwrap();
        let t = &o.tracks.tracks[0];
        assert_eq!(t.positions.len(), 4);
        assert_eq!(t.stamps.len(), 4);
        for k in 1..4 {
            assert!((t.positions[k].x - t.positions[0].x - 0.01 * k as f64).abs() < 1e-6);
        }
        drop(e);
        assert_eq!(m.calls, 4);
        // Previous-frame source: dx is one step.
        let c = o.motion.unwrap();
        let i = 5 * 28 + 5;
        let off = i * 28 + 12;
        assert!((f32::from_le_bytes(c.data[off..off + 4].try_into().unwrap()) - 0.01).abs() < 1e-6);
    }
}
