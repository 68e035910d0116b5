//! The engine: paired frames in, one set of output messages per model run out.
//!
//! Geometry is published in the query image's optical frame (its `frame_id`), obtained from the
//! window-frame-0 "world" through the query's predicted extrinsics, because that frame is one a
//! ROS user can already place. Each run is chained into the persistent odometry frame
//! ([`super::world`]), which odometry, path, map and TF are published in; TF never parents the
//! image frame. The scale is the model's, up to an unknown factor (WindowState says so), unless
//! depth images come in ([`Engine::push_depth`], `depth_scale`): then each run is scaled to
//! metres first, and the chain holds its scale at one. Track ids last across runs (`tracks`).

use super::depth_scale::{self, DepthImage, DepthPairing};
use super::image::RgbFrame;
use super::output::{self, DenseSource};
use super::preprocess::{preprocess, Preprocessed};
pub use super::tracks::track_grid;
use super::tracks::{RunTracks, TrackBook, WindowView};
use super::window::SlidingWindow;
use super::world::{chain, RunOutputs, World, WorldConfig};
use super::{DensePrediction, PipelineError, WindowInput, WindowModel};
use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::nav::{Odometry, Path};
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

/// Where tracks come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum TrackSource {
    /// The track head (VGGT's tracker): 2D tracks of a grid over the anchor frame at every
    /// window time, lifted to 3D through each frame's point map, with visibility.
    Tracker,
    /// The motion head: each anchor pixel's point moved by M_{t->q}.
    Motion,
    /// The motion head when the model has one, else the track head.
    #[default]
    Auto,
}

impl TrackSource {
    /// The node parameter's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            TrackSource::Tracker => "tracker",
            TrackSource::Motion => "motion",
            TrackSource::Auto => "auto",
        }
    }

    /// Whether the track head makes the tracks for a model with these heads.
    pub fn uses_tracker(self, has_motion: bool, has_tracker: bool) -> bool {
        match self {
            TrackSource::Tracker => true,
            TrackSource::Motion => false,
            TrackSource::Auto => !has_motion && has_tracker,
        }
    }
}

impl std::str::FromStr for TrackSource {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "tracker" => Ok(TrackSource::Tracker),
            "motion" => Ok(TrackSource::Motion),
            "auto" => Ok(TrackSource::Auto),
            other => Err(format!(
                "track source {other:?} is not one of tracker, motion, auto"
            )),
        }
    }
}

/// A track-head point whose visibility is under this is marked not visible.
pub const VISIBLE_THRESHOLD: f32 = 0.5;

/// Engine settings.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineConfig {
    /// Window size N.
    pub window: usize,
    /// Run every K frames.
    pub stride: usize,
    /// Pixels this filter drops are NaN in clouds, motion and depth, and start no track.
    pub conf_threshold: super::ConfidenceFilter,
    pub motion_source: MotionSource,
    pub track_mode: TrackMode,
    /// Motion head or track head.
    pub track_source: TrackSource,
    /// Spacing of the track grid in model-input pixels.
    pub track_step: usize,
    /// Largest model input height (VGGT: 518).
    pub max_height: usize,
    /// Name of the reconstruction world frame (the window's reference camera) on /tf.
    pub world_frame: String,
    /// Line width of the track markers, in output units.
    pub track_line_width: f64,
    /// The persistent odometry frame, path and map.
    pub world: WorldConfig,
    /// Largest stamp difference of a depth image and its colour frame, in nanoseconds.
    pub depth_slop_ns: i64,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            window: 8,
            stride: 1,
            conf_threshold: super::ConfidenceFilter::DEFAULT,
            motion_source: MotionSource::Oldest,
            track_mode: TrackMode::Query,
            track_source: TrackSource::Auto,
            track_step: 16,
            max_height: 518,
            world_frame: "dept3r_world".into(),
            track_line_width: 0.005,
            world: WorldConfig::default(),
            depth_slop_ns: super::SyncConfig::default().slop_ns,
        }
    }
}

/// Where the model runs unless told otherwise (the node's `device`, `dept3r replay --device`).
pub const DEFAULT_DEVICE: &str = "cpu";

/// Which output messages a run builds. An output whose publisher is off (a ROS topic disabled
/// by a parameter, a bag topic not wanted) is not computed at all. The iceoryx2 path writes the
/// dense outputs from [`Outputs::dense`] in place and needs none of them, except `tracks`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputSet {
    /// The organized cloud of the query frame.
    pub points: bool,
    /// The motion field (only with a motion head).
    pub motion: bool,
    /// Track line markers.
    pub markers: bool,
    /// The TrackArray (also what the iceoryx2 `tracks` service sends).
    pub tracks: bool,
    pub depth: bool,
    pub tf: bool,
    /// WindowState.
    pub state: bool,
    /// Odometry, path and map in the odometry frame.
    pub odom: bool,
    pub path: bool,
    pub map: bool,
}

impl OutputSet {
    pub const ALL: OutputSet = OutputSet {
        points: true,
        motion: true,
        markers: true,
        tracks: true,
        depth: true,
        tf: true,
        state: true,
        odom: true,
        path: true,
        map: true,
    };
    pub const NONE: OutputSet = OutputSet {
        points: false,
        motion: false,
        markers: false,
        tracks: false,
        depth: false,
        tf: false,
        state: false,
        odom: false,
        path: false,
        map: false,
    };
}

impl Default for OutputSet {
    fn default() -> Self {
        OutputSet::ALL
    }
}

/// Everything one run publishes; all stamped with the query image's stamp. Each message is
/// `None` when its output is off in the engine's [`OutputSet`] (and `motion` also without a
/// motion head).
#[derive(Debug, Clone)]
pub struct Outputs {
    pub stamp: Time,
    /// The query image's header: the frame the geometry is published in.
    pub header: Header,
    /// Stamps of the window's frames, oldest first.
    pub stamps: Vec<Time>,
    /// Index of this run since the engine started.
    pub window_index: u64,
    /// Whether the window restarted (new camera) before this run.
    pub reset: bool,
    pub cloud: Option<PointCloud2>,
    pub motion: Option<PointCloud2>,
    pub markers: Option<MarkerArray>,
    pub tracks: Option<TrackArray>,
    pub depth: Option<Image>,
    pub tf: Option<TFMessage>,
    pub state: Option<WindowState>,
    pub odom: Option<Odometry>,
    pub path: Option<Path>,
    /// The accumulated map, when one is due at `map_rate`.
    pub map: Option<PointCloud2>,
    /// How this run was chained into the odometry frame.
    pub link: chain::Link,
    /// Wall time of the forward pass(es).
    pub latency: std::time::Duration,
    /// Metres per model unit this run was scaled by (from the depth images); `None`: the
    /// outputs are at the model's scale, up to a factor.
    pub scale: Option<f64>,
    /// The prediction and settings the dense outputs are made from, so a transport with its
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
    /// Entered the window, the model ran, and its prediction had a non-finite value: the
    /// window's outputs are dropped (the `detail` names the window frame by stamp), the run
    /// goes on.
    RunDropped(Rejected),
}

/// Drop reason of a run whose prediction holds a non-finite value.
pub const NON_FINITE_PREDICTION: &str = "non-finite model output";
/// Drop reason of a frame whose stamp is already in the window (the same image delivered
/// twice, by two transports or a republisher).
pub const DUPLICATE_STAMP: &str = "stamp already in the window";
/// Drop reason of an image without a frame_id: its outputs and TF would have no frame.
pub const EMPTY_FRAME_ID: &str = "image without frame_id";
/// Drop reason of a frame whose intrinsics are not finite once scaled to the model input.
pub const NON_FINITE_INTRINSICS: &str = "non-finite intrinsics after scaling";

struct Frame {
    header: Header,
    pre: Preprocessed,
    /// The measured depth at the model-input pixels (`depth_scale`).
    measured: Option<Vec<f32>>,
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
    runs: u64,
    resets: u64,
    reset_pending: bool,
    outputs: OutputSet,
    world: World,
    tracks: TrackBook,
    depth: DepthPairing,
}

impl<'m> Engine<'m> {
    pub fn new(model: &'m mut dyn WindowModel, cfg: EngineConfig) -> Result<Self, PipelineError> {
        let window = SlidingWindow::new(cfg.window, cfg.stride)?;
        if cfg.track_step == 0 {
            return Err(PipelineError::Config(
                "track grid step 0 is invalid: it must be at least 1 pixel".into(),
            ));
        }
        if cfg.track_source == TrackSource::Tracker && !model.has_tracker() {
            return Err(PipelineError::Config(
                "track source `tracker` needs a model with a track head (VGGT's track_head.* weights); use `motion` or `auto`".into(),
            ));
        }
        let mw = model.input_width();
        if mw == 0 || !mw.is_multiple_of(super::preprocess::PATCH) {
            return Err(PipelineError::Config(format!(
                "model input width {mw} is not a positive multiple of {}",
                super::preprocess::PATCH
            )));
        }
        Ok(Engine {
            model,
            window,
            camera: None,
            runs: 0,
            resets: 0,
            reset_pending: true,
            outputs: OutputSet::ALL,
            world: World::new(cfg.world.clone()),
            cfg,
            tracks: TrackBook::default(),
            depth: DepthPairing::default(),
        })
    }

    pub fn config(&self) -> &EngineConfig {
        &self.cfg
    }

    /// Selects the messages the next runs build (all by default).
    pub fn set_outputs(&mut self, outputs: OutputSet) {
        self.outputs = outputs;
    }

    pub fn outputs(&self) -> OutputSet {
        self.outputs
    }

    /// Number of model runs so far.
    pub fn runs(&self) -> u64 {
        self.runs
    }

    /// Number of window resets caused by a resolution or intrinsics change.
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Empties the window and starts a new segment: the next run is marked as a reset, as
    /// after a camera change (tracks and odometry restart from it).
    pub fn reset(&mut self) {
        self.window.reset();
        self.camera = None;
        self.reset_pending = true;
    }

    /// The persistent world (chain, path, map, base chain).
    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    /// Carries the world of an earlier engine (the node rebuilds the engine for new
    /// settings), so odometry goes on where it was; this engine's world settings apply.
    pub fn set_world(&mut self, mut world: World) {
        world.reconfigure(self.cfg.world.clone());
        self.world = world;
    }

    /// The world, for the next engine.
    pub fn into_world(self) -> World {
        self.world
    }

    /// Frames currently in the window.
    pub fn window_len(&self) -> usize {
        self.window.len()
    }

    /// Adds a measured depth image (registered to the colour image): it joins the window
    /// frame of its stamp, now or when that frame comes. Returns the depth images dropped
    /// since the last call, each with its reason (another size, no frame of its stamp).
    pub fn push_depth(&mut self, depth: DepthImage) -> Vec<Rejected> {
        let slop = self.cfg.depth_slop_ns;
        let size = self.camera.as_ref().map(|c| (c.width, c.height));
        let frame = self.window.frames_mut().iter_mut().find(|f| {
            f.measured.is_none() && depth_scale::within(f.header.stamp, depth.stamp, slop)
        });
        match (frame, size) {
            (Some(f), Some(size)) => {
                self.depth.seen = true;
                match depth.sample(&f.pre, size) {
                    Ok(m) => f.measured = Some(m),
                    Err(r) => self.depth.drop_depth(r),
                }
            }
            _ => {
                let newest = self.window.frames().back().map(|f| f.header.stamp);
                self.depth.keep(depth, newest, slop);
            }
        }
        self.depth.take_drops()
    }

    /// Adds one decoded image with its CameraInfo. Bad CameraInfo (also one whose intrinsics
    /// overflow once scaled) rejects the frame; a prediction with a non-finite value drops the
    /// run ([`Step::RunDropped`]); model failures and predictions that do not fit the input are
    /// errors.
    pub fn push(
        &mut self,
        header: Header,
        image: &RgbFrame,
        info: &CameraInfo,
    ) -> Result<Step, PipelineError> {
        if self
            .window
            .frames()
            .iter()
            .any(|f| f.header.stamp == header.stamp)
        {
            return Ok(Step::Rejected(Rejected {
                reason: DUPLICATE_STAMP,
                detail: format!(
                    "stamp {}.{:09} (frame {:?}) is already in the window",
                    header.stamp.sec, header.stamp.nanosec, header.frame_id
                ),
            }));
        }
        if header.frame_id.is_empty() {
            return Ok(Step::Rejected(Rejected {
                reason: EMPTY_FRAME_ID,
                detail: format!(
                    "image stamped {}.{:09} has an empty header.frame_id",
                    header.stamp.sec, header.stamp.nanosec
                ),
            }));
        }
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
        let k = [
            [info.k[0], info.k[1], info.k[2]],
            [info.k[3], info.k[4], info.k[5]],
            [info.k[6], info.k[7], info.k[8]],
        ];
        // Before the camera key: a frame that is dropped must not reset the window.
        let pre = match preprocess(image, &k, self.model.input_width(), self.cfg.max_height) {
            Ok(p) => p,
            Err(e) => {
                return Ok(Step::Rejected(Rejected {
                    reason: "preprocess failed",
                    detail: format!("{e:#}"),
                }))
            }
        };
        // A finite but huge focal length (1e308) overflows once scaled, or once the model takes
        // it as f32; the model would turn it into NaN outputs.
        if pre.k.iter().flatten().any(|v| !(*v as f32).is_finite())
            || pre.k[0][0] <= 0.0
            || pre.k[1][1] <= 0.0
        {
            return Ok(Step::Rejected(Rejected {
                reason: NON_FINITE_INTRINSICS,
                detail: format!(
                    "K = {:?} scaled to the {}x{} model input is {:?}",
                    info.k, pre.width, pre.height, pre.k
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
        let measured = match self.depth.take(header.stamp, self.cfg.depth_slop_ns) {
            Some(d) => d
                .sample(&pre, (image.width, image.height))
                .map_err(|r| self.depth.drop_depth(r))
                .ok(),
            None => None,
        };
        let frame = Frame {
            header,
            pre,
            measured,
        };
        if !self.window.push(frame) {
            return Ok(Step::Buffered);
        }
        self.run()
    }

    fn run(&mut self) -> Result<Step, PipelineError> {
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
            track_queries: None,
        };
        let tracker = self
            .cfg
            .track_source
            .uses_tracker(self.model.has_motion(), self.model.has_tracker());
        if self.reset_pending {
            self.tracks.end_all();
        }
        let seeds = self
            .tracks
            .seeds(frames[0].header.stamp, (h, w), self.cfg.track_step);
        if tracker && (self.outputs.tracks || self.outputs.markers) {
            input.track_queries = Some(seeds.pixels().to_vec());
        }
        let start = Instant::now();
        // Over-window mode: one pass per query time t, kept for the track positions.
        let mut per_query: Vec<DensePrediction> = Vec::new();
        if self.cfg.track_mode == TrackMode::OverWindow && self.model.has_motion() && !tracker {
            for t in 0..q {
                input.query = t;
                let p = self.model.predict(&input).map_err(PipelineError::Model)?;
                if let Some(d) = checked(&p, (s, h, w), frames)? {
                    return Ok(Step::RunDropped(d));
                }
                per_query.push(p);
            }
            input.query = q;
        }
        let mut pred = self.model.predict(&input).map_err(PipelineError::Model)?;
        if let Some(d) = checked(&pred, (s, h, w), frames)? {
            return Ok(Step::RunDropped(d));
        }
        let latency = start.elapsed();
        // The scale goes into the prediction before any output is built from it.
        let measured = frames.iter().enumerate();
        let measured = measured.filter_map(|(i, f)| f.measured.as_deref().map(|m| (i, m)));
        let fit = depth_scale::fit_scale(measured, &pred, self.cfg.conf_threshold);
        self.depth.note_scale(&fit);
        if let Some(sc) = fit.scale {
            for p in std::iter::once(&mut pred).chain(per_query.iter_mut()) {
                depth_scale::apply_scale(p, sc);
            }
        }
        let reset = std::mem::replace(&mut self.reset_pending, false);
        self.world.set_metric(fit.scale.is_some());
        let world = {
            let stamps: Vec<Time> = frames.iter().map(|f| f.header.stamp).collect();
            let world_from_cam: Vec<_> = pred.extrinsics.iter().map(|e| e.inverse()).collect();
            let g = chain::RunGeometry {
                stamps: &stamps,
                world_from_cam: &world_from_cam,
                points: &pred.world_points,
                conf: &pred.world_points_conf,
                motion: pred.motion.as_deref(),
                height: h,
                width: w,
                conf_threshold: self.cfg.conf_threshold,
                reset,
            };
            let on = self.outputs;
            let (query, oldest) = (&frames[q].header, &frames[0].pre.rgb);
            self.world
                .run(&g, query, oldest, [on.tf, on.odom, on.path, on.map])
        };
        let stamps: Vec<Time> = frames.iter().map(|f| f.header.stamp).collect();
        let tracks = (self.outputs.tracks || self.outputs.markers).then(|| {
            let view = WindowView {
                stamps: &stamps,
                anchor: &frames[0].pre,
                conf_threshold: self.cfg.conf_threshold,
                handoff: (self.cfg.stride < s).then_some(self.cfg.stride),
            };
            self.tracks.follow(&view, &pred, &per_query, seeds)
        });
        let run = Run {
            cfg: &self.cfg,
            on: self.outputs,
            frames,
            window_index: self.runs,
            reset,
            world: &world,
            scale: fit.scale,
        };
        let out = run.assemble(pred, tracks, latency);
        self.runs += 1;
        Ok(Step::Ran(Box::new(out)))
    }
}

/// Validates a prediction: a prediction that does not fit the input is an error (the model is
/// wrong for this pipeline); one with a non-finite value is a dropped run, described by the
/// offending buffer, value and window frame (by stamp: the window index means nothing to a
/// reader of the bag).
fn checked(
    p: &DensePrediction,
    shape: (usize, usize, usize),
    frames: &std::collections::VecDeque<Frame>,
) -> Result<Option<Rejected>, PipelineError> {
    let stamp = |f: usize| {
        frames
            .get(f)
            .map(|fr| format!("{:?}", fr.header.stamp))
            .unwrap_or_else(|| "?".into())
    };
    let query = frames.back().map(|f| f.header.stamp);
    let dropped = |what: String| {
        Some(Rejected {
            reason: NON_FINITE_PREDICTION,
            detail: format!("{what}; window of {} frames up to stamp {query:?}", shape.0),
        })
    };
    match p.validate(shape) {
        Ok(()) => {}
        Err(super::InvalidPrediction::NonFinitePose { frame, pose }) => {
            return Ok(dropped(format!(
                "extrinsics of the frame stamped {} are not finite: {pose}",
                stamp(frame)
            )))
        }
        Err(e) => return Err(e.into()),
    }
    let (s, hw) = (shape.0, shape.1 * shape.2);
    let per_pixel: [(&str, &[f32], usize); 4] = [
        ("depth", &p.depth, 1),
        ("depth_conf", &p.depth_conf, 1),
        ("world_points", &p.world_points, 3),
        ("world_points_conf", &p.world_points_conf, 1),
    ];
    let motion = [("motion", &p.motion, 3), ("motion_conf", &p.motion_conf, 1)];
    let buffers = per_pixel.into_iter().chain(
        motion
            .into_iter()
            .filter_map(|(n, b, c)| b.as_deref().map(|b| (n, b, c))),
    );
    for (name, buf, channels) in buffers {
        // Chunks keep the common all-finite case a vectorised pass.
        let Some(chunk) = buf
            .chunks(4096)
            .position(|c| !c.iter().all(|v| v.is_finite()))
        else {
            continue;
        };
        let i = chunk * 4096
            + buf[chunk * 4096..]
                .iter()
                .position(|v| !v.is_finite())
                .unwrap_or(0);
        let px = i / channels;
        let (f, rem) = (px / hw.max(1), px % hw.max(1));
        return Ok(dropped(format!(
            "{name} is {} at pixel ({}, {}) of the frame stamped {}",
            buf[i],
            rem % shape.2.max(1),
            rem / shape.2.max(1),
            stamp(f.min(s.saturating_sub(1)))
        )));
    }
    // Predicted intrinsics are not checked: they only fill WindowState, and a model's
    // degenerate field of view (the random-weight fixture predicts an infinite fy) leaves the
    // geometry usable.
    Ok(None)
}

/// One model run's context for building its outputs.
struct Run<'a> {
    cfg: &'a EngineConfig,
    on: OutputSet,
    frames: &'a std::collections::VecDeque<Frame>,
    window_index: u64,
    reset: bool,
    world: &'a RunOutputs,
    scale: Option<f64>,
}

impl Run<'_> {
    fn assemble(
        &self,
        pred: DensePrediction,
        tracks: Option<RunTracks>,
        latency: std::time::Duration,
    ) -> Outputs {
        let frames = self.frames;
        let q = frames.len() - 1;
        let query = &frames[q];
        let header = query.header.clone();
        let world_header = Header {
            stamp: header.stamp,
            frame_id: self.cfg.world_frame.clone(),
        };
        let cam_from_world = pred.extrinsics[q];
        let on = self.on;
        let tf = self.world.tf.clone();
        let (markers, tracks) = match tracks {
            Some(t) => (
                on.markers.then(|| {
                    output::track_markers(&header, &t, self.reset, self.cfg.track_line_width)
                }),
                on.tracks.then(|| TrackArray {
                    header: header.clone(),
                    anchor_stamp: frames[0].header.stamp,
                    tracks: t.tracks,
                }),
            ),
            None => (None, None),
        };
        let state = on
            .state
            .then(|| self.state(world_header, &pred, latency, query));
        let dense = DenseSource {
            query_rgb: std::sync::Arc::clone(&query.pre.rgb),
            cam_from_world,
            height: query.pre.height,
            width: query.pre.width,
            query: q,
            motion_source: match self.cfg.motion_source {
                MotionSource::Oldest => 0,
                MotionSource::Previous => q.saturating_sub(1),
            },
            conf_threshold: self.cfg.conf_threshold,
            prediction: pred,
        };
        Outputs {
            stamp: header.stamp,
            stamps: frames.iter().map(|f| f.header.stamp).collect(),
            window_index: self.window_index,
            reset: self.reset,
            cloud: on.points.then(|| dense.points_message(header.clone())),
            motion: if on.motion {
                dense.motion_message(header.clone())
            } else {
                None
            },
            depth: on.depth.then(|| dense.depth_message(header.clone())),
            header,
            markers,
            tracks,
            tf,
            state,
            odom: self.world.odom.clone(),
            path: self.world.path.clone(),
            map: self.world.map.clone(),
            link: self.world.placement.link.clone(),
            latency,
            scale: self.scale,
            dense: Arc::new(dense),
        }
    }

    fn state(
        &self,
        header: Header,
        pred: &DensePrediction,
        latency: std::time::Duration,
        query: &Frame,
    ) -> WindowState {
        WindowState {
            header,
            stamps: self.frames.iter().map(|f| f.header.stamp).collect(),
            camera_poses: pred
                .extrinsics
                .iter()
                .map(|e| (&e.inverse()).into())
                .collect(),
            intrinsics: pred
                .intrinsics
                .iter()
                .flat_map(|k| (0..9).map(|i| k[(i / 3, i % 3)]))
                .collect(),
            input_width: query.pre.width as u32,
            input_height: query.pre.height as u32,
            query_index: (self.frames.len() - 1) as u32,
            scale_convention: match self.scale {
                Some(_) => WindowState::SCALE_METRIC,
                None => WindowState::SCALE_UP_TO_FACTOR,
            },
            inference_latency: latency.into(),
            window_index: self.window_index,
            reset: self.reset,
            ..self.world_state()
        }
    }

    /// WindowState's fields about the odometry frame.
    fn world_state(&self) -> WindowState {
        let p = &self.world.placement;
        let s = &p.odom_from_world;
        WindowState {
            odom_frame: self.cfg.world.odom_frame.clone(),
            odom_from_world: (&s.rigid_part()).into(),
            odom_scale: s.scale,
            segment: p.link.segment,
            new_segment: p.link.new_segment,
            fit_correspondences: p.link.correspondences,
            fit_inliers: p.link.inliers,
            fit_rms: p.link.rms,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::test_model::PlaneModel;
    use crate::pipeline::InvalidPrediction;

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
                Step::Rejected(r) | Step::RunDropped(r) => panic!("{r:?}"),
            }
        }
        assert_eq!(
            ran.iter().map(|o| o.stamp.sec).collect::<Vec<_>>(),
            [2, 4, 6]
        );
        let o = &ran[0];
        let (cloud, tf, state) = (
            o.cloud.as_ref().unwrap(),
            o.tf.as_ref().unwrap(),
            o.state.as_ref().unwrap(),
        );
        // 56x28 scaled to width 28 is 28x14.
        assert_eq!((cloud.width, cloud.height), (28, 14));
        assert_eq!(cloud.header, header(2));
        assert_eq!(o.depth.as_ref().unwrap().header.stamp, o.stamp);
        // TF parents the odometry frame to the image frame, never the other way.
        assert_eq!(tf.transforms[0].header.frame_id, "cam");
        assert_eq!(tf.transforms[0].child_frame_id, "dept3r_odom");
        assert_eq!(state.odom_frame, "dept3r_odom");
        assert!(state.new_segment && state.segment == 1);
        let odom = o.odom.as_ref().unwrap();
        assert_eq!(
            (odom.header.frame_id.as_str(), odom.child_frame_id.as_str()),
            ("dept3r_odom", "cam")
        );
        assert_eq!(o.path.as_ref().unwrap().poses.len(), 1);
        assert!(o.map.as_ref().is_some_and(|m| m.width > 0));
        // The plane model's runs are identical: they chain without a new segment, and the
        // path does not move.
        let s1 = ran[1].state.as_ref().unwrap();
        assert!(!s1.new_segment && s1.segment == 1, "{s1:?}");
        assert!(s1.fit_inliers >= 50, "{s1:?}");
        let path = ran[2].path.as_ref().unwrap();
        assert_eq!(path.poses.len(), 3);
        let (a, b) = (&path.poses[0].pose.position, &path.poses[2].pose.position);
        assert!((a.x - b.x).abs() + (a.y - b.y).abs() + (a.z - b.z).abs() < 1e-9);
        assert_eq!(state.stamps.len(), 3);
        assert_eq!(state.stamps, o.stamps);
        assert_eq!(state.query_index, 2);
        assert!(state.reset && o.reset);
        assert!(!ran[1].state.as_ref().unwrap().reset);
        // Plane model: motion 0.01 x per frame, anchor = oldest, query two frames later.
        let t = &o.tracks.as_ref().unwrap().tracks[0];
        assert_eq!(t.positions.len(), 2);
        assert!((t.positions[1].x - t.positions[0].x - 0.02).abs() < 1e-6);
        assert_eq!(
            t.stamps,
            vec![Time { sec: 0, nanosec: 0 }, Time { sec: 2, nanosec: 0 }]
        );
        assert_eq!(
            o.markers.as_ref().unwrap().markers[0].action,
            crate::msgs::visualization::Marker::DELETEALL
        );
        assert!(o.motion.is_some());
    }

    /// Tracker tracks: a position at every window time, lifted through that frame's points,
    /// confidence vis x conf, hidden where vis is low; `auto` picks the tracker only without a
    /// motion head; `tracker` without a track head is a clear error.
    #[test]
    fn tracker_tracks_follow_every_frame_and_mark_hidden_points() {
        let run = |motion: Option<[f32; 3]>, source: TrackSource| {
            let mut m = PlaneModel::new(28);
            m.motion = motion;
            m.tracker = true;
            let cfg = EngineConfig {
                window: 3,
                track_step: 7,
                track_source: source,
                ..Default::default()
            };
            let mut e = Engine::new(&mut m, cfg).unwrap();
            let mut out = None;
            for t in 0..3 {
                if let Step::Ran(o) = e
                    .push(header(t), &frame(56, 28), &info(56, 28, 50.0))
                    .unwrap()
                {
                    out = Some(*o);
                }
            }
            out.unwrap().tracks.unwrap()
        };
        let tracks = run(None, TrackSource::Auto);
        // 28x14 input, step 7: x in 3, 10, 17, 24 and y in 3, 10; row 0 is low-confidence
        // in the plane model but the grid starts at row 3, so all 8 start.
        assert_eq!(tracks.tracks.len(), 8);
        let t = &tracks.tracks[0];
        assert_eq!(t.positions.len(), 3);
        assert_eq!(t.stamps.len(), 3);
        assert_eq!(t.visible, vec![true, false, true]);
        assert!((t.confidences[0] - 0.9 * 0.8).abs() < 1e-6);
        assert!((t.confidences[1] - PlaneModel::HIDDEN_VIS * 0.8).abs() < 1e-6);
        // One pixel per frame at fx = 25 (50 scaled to the 28-wide input) on the depth-1 plane.
        let dx = t.positions[2].x - t.positions[0].x;
        assert!((dx - 2.0 / 25.0).abs() < 1e-5, "{dx}");
        // With a motion head, auto uses it (two positions) and tracker forces the track head.
        assert_eq!(
            run(Some([0.01, 0.0, 0.0]), TrackSource::Auto).tracks[0]
                .positions
                .len(),
            2
        );
        assert_eq!(
            run(Some([0.01, 0.0, 0.0]), TrackSource::Tracker).tracks[0]
                .positions
                .len(),
            3
        );
        let mut m = PlaneModel::new(28);
        let err = Engine::new(
            &mut m,
            EngineConfig {
                track_source: TrackSource::Tracker,
                ..Default::default()
            },
        )
        .err()
        .unwrap();
        assert!(err.to_string().contains("track head"), "{err}");
        assert_eq!(track_grid(14, 28, 7).len(), 8);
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
        let t = &o.tracks.as_ref().unwrap().tracks[0];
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

    #[test]
    fn disabled_outputs_are_not_built() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 2,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        e.set_outputs(OutputSet {
            points: false,
            tf: false,
            markers: false,
            ..OutputSet::ALL
        });
        e.push(header(0), &frame(28, 28), &info(28, 28, 20.0))
            .unwrap();
        let Step::Ran(o) = e
            .push(header(1), &frame(28, 28), &info(28, 28, 20.0))
            .unwrap()
        else {
            panic!("a full window runs");
        };
        assert!(o.cloud.is_none() && o.tf.is_none() && o.markers.is_none());
        assert!(o.motion.is_some() && o.depth.is_some() && o.state.is_some());
        assert!(!o.tracks.as_ref().unwrap().tracks.is_empty());
        // The in-place source is still there for the iceoryx2 path.
        assert!(o.dense.has_motion());
        e.set_outputs(OutputSet::NONE);
        let Step::Ran(o) = e
            .push(header(2), &frame(28, 28), &info(28, 28, 20.0))
            .unwrap()
        else {
            panic!("stride 1 runs every frame");
        };
        assert!(o.motion.is_none() && o.depth.is_none() && o.state.is_none());
        assert!(o.tracks.is_none());
        assert_eq!(o.header, header(2));
        assert_eq!(o.window_index, 1);
    }

    #[test]
    fn a_stamp_already_in_the_window_is_dropped() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 3,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        let push = |e: &mut Engine, s| e.push(header(s), &frame(14, 14), &info(14, 14, 20.0));
        assert!(matches!(push(&mut e, 0).unwrap(), Step::Buffered));
        assert!(matches!(push(&mut e, 1).unwrap(), Step::Buffered));
        let Step::Rejected(r) = push(&mut e, 1).unwrap() else {
            panic!("a repeated stamp entered the window");
        };
        assert_eq!(r.reason, DUPLICATE_STAMP);
        assert_eq!((e.resets(), e.window_len()), (0, 2));
        assert!(matches!(push(&mut e, 2).unwrap(), Step::Ran(_)));
        // Stamp 0 has slid out of the window: it is not a duplicate any more.
        assert!(matches!(push(&mut e, 3).unwrap(), Step::Ran(_)));
        assert!(matches!(push(&mut e, 0).unwrap(), Step::Ran(_)));
    }

    #[test]
    fn overflowing_intrinsics_drop_the_frame_without_a_reset() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 2,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        assert!(matches!(
            e.push(header(0), &frame(14, 14), &info(14, 14, 20.0))
                .unwrap(),
            Step::Buffered
        ));
        // Finite in the CameraInfo, inf once scaled 2x up to the model width.
        for f in [1e308, f64::MAX] {
            let r = e.push(header(1), &frame(14, 14), &info(14, 14, f)).unwrap();
            let Step::Rejected(r) = r else {
                panic!("{r:?}");
            };
            assert_eq!(r.reason, NON_FINITE_INTRINSICS);
            assert!(r.detail.contains("e308"), "{}", r.detail);
        }
        assert_eq!((e.resets(), e.window_len()), (0, 1));
        assert!(matches!(
            e.push(header(2), &frame(14, 14), &info(14, 14, 20.0))
                .unwrap(),
            Step::Ran(_)
        ));
    }

    #[test]
    fn a_non_finite_prediction_drops_the_run_and_the_next_one_runs() {
        let mut m = PlaneModel::new(28);
        m.nan_calls = vec![2];
        let cfg = EngineConfig {
            window: 2,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        let mut steps = Vec::new();
        for t in 0..4 {
            steps.push(
                e.push(header(t), &frame(28, 28), &info(28, 28, 20.0))
                    .unwrap(),
            );
        }
        assert!(matches!(steps[0], Step::Buffered));
        assert!(matches!(steps[1], Step::Ran(_)));
        let Step::RunDropped(r) = &steps[2] else {
            panic!("{:?}", steps[2]);
        };
        assert_eq!(r.reason, NON_FINITE_PREDICTION);
        // Pixel (1, 1) of window frame 0, which is the frame stamped 1 s.
        assert!(
            r.detail
                .contains("depth is NaN at pixel (1, 1) of the frame stamped Time { sec: 1"),
            "{}",
            r.detail
        );
        let Step::Ran(o) = &steps[3] else {
            panic!("{:?}", steps[3]);
        };
        // Dropped runs do not count as runs.
        assert_eq!((o.window_index, e.runs()), (1, 2));
    }

    /// A depth image joins the frame of its stamp (before or after it), scales the run to
    /// metres (clouds, depth, tracks, TF, WindowState), and bad ones are dropped with a reason.
    #[test]
    fn depth_images_scale_the_run_to_metres_and_bad_ones_are_dropped() {
        use super::depth_scale::{DEPTH_SIZE, DEPTH_UNPAIRED};
        let depth = |sec: i32, w: u32, h: u32, v: f32| DepthImage {
            stamp: Time { sec, nanosec: 0 },
            width: w,
            height: h,
            metres: vec![v; (w * h) as usize],
        };
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 3,
            track_step: 7,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        // Before its frame, at twice the image size.
        assert!(e.push_depth(depth(0, 112, 56, 2.0)).is_empty());
        e.push(header(0), &frame(56, 28), &info(56, 28, 50.0))
            .unwrap();
        e.push(header(1), &frame(56, 28), &info(56, 28, 50.0))
            .unwrap();
        // After its frame; and one of another size, one without a frame.
        assert!(e.push_depth(depth(1, 56, 28, 2.0)).is_empty());
        let bad = e.push_depth(depth(0, 50, 28, 2.0));
        assert_eq!(bad.len(), 1);
        assert_eq!(bad[0].reason, DEPTH_UNPAIRED, "frame 0 already has one");
        let Step::Ran(o) = e
            .push(header(2), &frame(56, 28), &info(56, 28, 50.0))
            .unwrap()
        else {
            panic!("a full window runs");
        };
        assert_eq!(o.scale, Some(2.0));
        let state = o.state.as_ref().unwrap();
        assert_eq!(state.scale_convention, WindowState::SCALE_METRIC);
        let c = o.cloud.as_ref().unwrap();
        let z = |i: usize| f32::from_le_bytes(c.data[i * 20 + 8..i * 20 + 12].try_into().unwrap());
        assert_eq!(z(28 + 3), 2.0);
        let d = o.depth.as_ref().unwrap();
        assert_eq!(&d.data[4 * 40..4 * 41], &2.0f32.to_le_bytes());
        // Tracks lie on the scaled plane, and their motion is scaled too (0.01 per frame).
        let t = &o.tracks.as_ref().unwrap().tracks[0];
        assert!((t.positions[0].z - 2.0).abs() < 1e-6);
        assert!((t.positions[1].x - t.positions[0].x - 0.04).abs() < 1e-6);
        let bad = e.push_depth(depth(2, 50, 28, 2.0));
        assert_eq!(bad[0].reason, DEPTH_SIZE);
        assert!(bad[0].detail.contains("50x28"), "{}", bad[0].detail);
        // A run with depth in too few frames... here none: up to a factor again.
        let mut m = PlaneModel::new(28);
        let mut e = Engine::new(
            &mut m,
            EngineConfig {
                window: 2,
                ..Default::default()
            },
        )
        .unwrap();
        e.push(header(0), &frame(56, 28), &info(56, 28, 50.0))
            .unwrap();
        let Step::Ran(o) = e
            .push(header(1), &frame(56, 28), &info(56, 28, 50.0))
            .unwrap()
        else {
            panic!("a full window runs");
        };
        assert_eq!(o.scale, None);
        assert_eq!(
            o.state.unwrap().scale_convention,
            WindowState::SCALE_UP_TO_FACTOR
        );
    }

    /// Track ids carry from run to run; a reset ends them and new ids start.
    #[test]
    fn track_ids_carry_across_runs_until_a_reset() {
        let mut m = PlaneModel::new(28);
        let cfg = EngineConfig {
            window: 3,
            stride: 1,
            track_step: 7,
            ..Default::default()
        };
        let mut e = Engine::new(&mut m, cfg).unwrap();
        let mut ids = Vec::new();
        for t in 0..7 {
            if t == 4 {
                e.reset();
            }
            if let Step::Ran(o) = e
                .push(header(t), &frame(56, 28), &info(56, 28, 50.0))
                .unwrap()
            {
                let set: Vec<u64> = o.tracks.unwrap().tracks.iter().map(|t| t.id).collect();
                ids.push(set);
            }
        }
        // Runs at 2, 3 (carried), then the reset empties the window: the next run is at 6.
        assert_eq!(ids.len(), 3);
        assert_eq!(ids[0], ids[1]);
        assert!(ids[2].iter().all(|i| !ids[1].contains(i)));
    }

    /// The plane model, failing or returning a prediction of the wrong size on request.
    struct Faulty(PlaneModel, bool);

    impl WindowModel for Faulty {
        fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
            anyhow::ensure!(!self.1, "out of memory");
            let mut p = self.0.predict(input)?;
            p.depth.pop();
            Ok(p)
        }
        fn has_motion(&self) -> bool {
            true
        }
        fn input_width(&self) -> usize {
            self.0.width
        }
    }

    #[test]
    fn errors_say_what_failed() {
        let cfg = EngineConfig {
            window: 2,
            ..Default::default()
        };
        for fails in [true, false] {
            let mut m = Faulty(PlaneModel::new(28), fails);
            let mut e = Engine::new(&mut m, cfg.clone()).unwrap();
            e.push(header(0), &frame(28, 28), &info(28, 28, 20.0))
                .unwrap();
            let err = e
                .push(header(1), &frame(28, 28), &info(28, 28, 20.0))
                .unwrap_err();
            if fails {
                assert!(matches!(err, PipelineError::Model(_)), "{err:?}");
                assert!(err.to_string().contains("out of memory"), "{err}");
            } else {
                assert!(
                    matches!(
                        err,
                        PipelineError::Prediction(InvalidPrediction::Length { name: "depth", .. })
                    ),
                    "{err:?}"
                );
            }
        }
        let mut m = PlaneModel::new(28);
        let bad = EngineConfig {
            track_step: 0,
            ..cfg
        };
        assert!(matches!(
            Engine::new(&mut m, bad),
            Err(PipelineError::Config(_))
        ));
    }
}
