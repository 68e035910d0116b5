//! Replay: read images and CameraInfo from a bag (an `.mcap` or `.db3` file, or a rosbag2
//! directory, split or not), run the pipeline, write the outputs to a new bag (a `.mcap` file,
//! or a rosbag2 directory with its metadata.yaml, see [`BagWriter::create_output`]). The library function behind `dept3r replay`, taking the model as `&mut dyn WindowModel`
//! so tests can drive it with the deterministic test model.

use super::error::BagError;
use super::reader::{DataCrc, SkippedChunk, DEFAULT_RECORD_LENGTH_LIMIT};
use super::source::BagSource;
use super::writer::{BagWriter, Qos};
use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::sensor::{CameraInfo, CompressedImage, Image, PointCloud2};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::MarkerArray;
use crate::msgs::{from_cdr, RosMessage};
use crate::pipeline::depth_scale::DepthImage;
use crate::pipeline::engine::{Engine, EngineConfig, OutputSet, Outputs, Step};
use crate::pipeline::ingest::{
    Frame, ImageKind, Ingest, Ingested, NO_CAMERA_INFO, STALE_CAMERA_INFO,
};
use crate::pipeline::limits::ImageLimits;
use crate::pipeline::rectify::RectifyMode;
use crate::pipeline::sync::SyncConfig;
use crate::pipeline::topics::{default_node_fqn, OutputTopic};
use crate::pipeline::WindowModel;
use anyhow::Context;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[cfg(feature = "ipc")]
use crate::ipc::OutputPublisher;

/// A build without the `ipc` feature has no iceoryx2: asking for its outputs is an error at
/// start-up rather than a replay that silently publishes nothing.
#[cfg(not(feature = "ipc"))]
enum OutputPublisher {}

#[cfg(not(feature = "ipc"))]
impl OutputPublisher {
    fn new(prefix: &str, node: &str) -> anyhow::Result<Self> {
        anyhow::bail!(
            "iceoryx2 outputs ({prefix}/{node}) need the `ipc` feature, which this build lacks"
        )
    }

    fn publish(&mut self, _outputs: &Outputs) -> anyhow::Result<()> {
        match *self {}
    }
}

/// Replay settings.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Image topic (`sensor_msgs/Image` or `CompressedImage`); default: the first one in the bag.
    pub image_topic: Option<String>,
    /// CameraInfo topic; default: the first CameraInfo topic in the bag's namespace of the image
    /// topic, else the first CameraInfo topic.
    pub info_topic: Option<String>,
    /// Depth topic (sensor_msgs/Image 16UC1 or 32FC1, registered to the image): the outputs
    /// of the runs it scales are in metres (`pipeline::depth_scale`).
    pub depth_topic: Option<String>,
    /// Skip images logged earlier than this many seconds after the bag's first message.
    pub start: Option<f64>,
    /// Stop at images logged later than this many seconds after the bag's first message.
    pub end: Option<f64>,
    /// Stop after this many images of the image topic (within the time range).
    pub max_frames: Option<usize>,
    /// Largest MCAP record accepted from the input.
    pub record_length_limit: usize,
    /// Show a progress bar (only drawn when stderr is a terminal).
    pub progress: bool,
    /// The node name the output topics are resolved under (`/dept3r/points`, ...), as
    /// `dept3r_node` would publish them; `/tf` is global.
    pub namespace: String,
    pub engine: EngineConfig,
    /// Which outputs are built and written (all by default); a topic that is off gets no
    /// messages.
    pub outputs: OutputSet,
    pub sync: SyncConfig,
    /// Undistortion of the images by their CameraInfo.
    pub rectify: RectifyMode,
    /// Also publish every output over iceoryx2 shared memory (`crate::ipc`), written in place.
    pub ipc: Option<IpcTarget>,
    /// Any integrity failure of the input (skipped chunk, bad data CRC, truncation) is an
    /// error ([`BagError::Integrity`]) instead of a warning in the summary.
    pub strict: bool,
    /// Set (by a signal handler, say) to stop after the current message: the output is
    /// completed with what was written and the summary says `interrupted`.
    pub interrupt: Option<Arc<AtomicBool>>,
    /// Also write the input images that entered the window (as read, on their own topic) and
    /// the CameraInfo each was paired with (on the camera_info topic, at the image's log
    /// time), so a viewer shows the inputs beside the outputs.
    pub with_inputs: bool,
}

/// Where a replay publishes its zero-copy outputs: services `<prefix>/<node>/<output>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IpcTarget {
    pub prefix: String,
    pub node: String,
    /// How long the publisher stays up after the last output. iceoryx2 subscribers pick up a
    /// publisher's connection when they next look, so samples of a publisher that is already
    /// gone can be missed; a short linger lets running consumers collect the last ones.
    pub linger: Duration,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            image_topic: None,
            info_topic: None,
            depth_topic: None,
            start: None,
            end: None,
            max_frames: None,
            record_length_limit: DEFAULT_RECORD_LENGTH_LIMIT,
            progress: true,
            namespace: default_node_fqn(),
            engine: EngineConfig::default(),
            outputs: OutputSet::ALL,
            sync: SyncConfig::default(),
            rectify: RectifyMode::default(),
            ipc: None,
            strict: false,
            interrupt: None,
            with_inputs: false,
        }
    }
}

/// What a replay did.
#[derive(Debug, Clone, Default)]
pub struct ReplaySummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub image_topic: Option<String>,
    pub info_topic: Option<String>,
    /// All messages read from the input.
    pub messages_read: u64,
    /// Images on the image topic within the time range.
    pub frames_read: u64,
    /// Images that entered the window.
    pub frames_used: u64,
    /// Dropped images by cause (a [`DecodeError::cause`](crate::pipeline::DecodeError::cause),
    /// [`NO_CAMERA_INFO`] or an engine rejection reason).
    pub dropped: BTreeMap<String, u64>,
    /// The first drop of each cause, with the offending value and the image's index on the
    /// image topic (from 0, counting every image read).
    pub first_drop: BTreeMap<String, String>,
    /// Model runs whose outputs were dropped (a non-finite prediction), by cause. Their frames
    /// count as used.
    pub windows_dropped: BTreeMap<String, u64>,
    /// The first dropped run of each cause, naming its query image's index and stamp.
    pub first_window_drop: BTreeMap<String, String>,
    /// CameraInfo messages that could not be decoded.
    pub bad_camera_infos: u64,
    /// Depth images read from the depth topic.
    pub depth_read: u64,
    /// Depth images dropped, by cause (a `pipeline::depth_scale` reason), and the first of each.
    pub depth_dropped: BTreeMap<String, u64>,
    pub first_depth_drop: BTreeMap<String, String>,
    /// Runs scaled to metres by the depth images.
    pub metric_windows: u64,
    /// Model runs (one per output set).
    pub windows: u64,
    pub resets: u64,
    /// Segments of the odometry chain ([`crate::pipeline::world`]).
    pub segments: u64,
    pub latencies: Vec<Duration>,
    pub messages_written: u64,
    /// Output sets published over iceoryx2 (with `ReplayOptions::ipc`).
    pub ipc_published: u64,
    /// Set when the input was cut short; the outputs cover the part before the cut.
    pub truncated: Option<String>,
    /// Damaged input chunks that were skipped (offset and reason).
    pub skipped_chunks: Vec<SkippedChunk>,
    pub data_crc: DataCrc,
    /// Input messages skipped one by one (sqlite3 rows that cannot be a message: unknown
    /// topic id, oversized or non-blob data; per-message compression that fails), with the
    /// first one named.
    pub skipped_messages: u64,
    pub first_skipped_message: Option<String>,
    /// Where the input's metadata.yaml disagrees with its files (message counts).
    pub metadata_mismatches: Vec<String>,
    /// Input images and CameraInfo copied to the output ([`ReplayOptions::with_inputs`]).
    pub inputs_written: u64,
    /// The replay was stopped by [`ReplayOptions::interrupt`]; the outputs cover the part
    /// before.
    pub interrupted: bool,
    /// The output's topics as the writer recorded them, with their message counts.
    pub written_topics: Vec<super::viewing::WrittenTopic>,
    /// The namespace the output topics were resolved under and the odometry frame, for
    /// [`ReplaySummary::viewing_guide`].
    pub namespace: String,
    pub odom_frame: String,
}

impl ReplaySummary {
    pub fn frames_dropped(&self) -> u64 {
        self.dropped.values().sum()
    }

    /// Where to look at the output: the file, the viewers and their layouts, the fixed frame
    /// and what each written topic carries.
    pub fn viewing_guide(&self) -> super::viewing::ViewingGuide<'_> {
        super::viewing::ViewingGuide {
            output: &self.output,
            topics: &self.written_topics,
            namespace: &self.namespace,
            odom_frame: &self.odom_frame,
            image_topic: self.image_topic.as_deref(),
            info_topic: self.info_topic.as_deref(),
        }
    }

    pub fn mean_latency(&self) -> Option<Duration> {
        let n = self.latencies.len() as u32;
        (n > 0).then(|| self.latencies.iter().sum::<Duration>() / n)
    }

    /// 95th percentile (nearest rank).
    pub fn p95_latency(&self) -> Option<Duration> {
        let mut v = self.latencies.clone();
        v.sort();
        let n = v.len();
        (n > 0).then(|| v[((n as f64 * 0.95).ceil() as usize).clamp(1, n) - 1])
    }

    fn drop_frame(&mut self, cause: &str, detail: &str) {
        *self.dropped.entry(cause.to_string()).or_insert(0) += 1;
        self.first_drop
            .entry(cause.to_string())
            .or_insert_with(|| detail.to_string());
    }

    fn drop_depth(&mut self, r: &crate::pipeline::engine::Rejected) {
        tracing::debug!("depth dropped: {}: {}", r.reason, r.detail);
        *self.depth_dropped.entry(r.reason.to_string()).or_insert(0) += 1;
        self.first_depth_drop
            .entry(r.reason.to_string())
            .or_insert_with(|| r.detail.clone());
    }

    fn drop_window(&mut self, cause: &str, detail: &str) {
        *self.windows_dropped.entry(cause.to_string()).or_insert(0) += 1;
        self.first_window_drop
            .entry(cause.to_string())
            .or_insert_with(|| detail.to_string());
    }

    /// One line per drop cause with its count and first occurrence; "no image read" when
    /// nothing was dropped either.
    pub fn drop_causes(&self) -> String {
        if self.dropped.is_empty() {
            return format!("{} images read, none dropped", self.frames_read);
        }
        self.dropped
            .iter()
            .map(|(cause, n)| match self.first_drop.get(cause) {
                Some(d) => format!("dropped {n}: {cause} (first: {d})"),
                None => format!("dropped {n}: {cause}"),
            })
            .collect::<Vec<_>>()
            .join("; ")
    }
}

impl fmt::Display for ReplaySummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "replay {} -> {}",
            self.input.display(),
            self.output.display()
        )?;
        writeln!(
            f,
            "  topics: image {}, camera_info {}",
            self.image_topic.as_deref().unwrap_or("(none)"),
            self.info_topic.as_deref().unwrap_or("(none)")
        )?;
        writeln!(
            f,
            "  frames: {} read, {} used, {} dropped",
            self.frames_read,
            self.frames_used,
            self.frames_dropped()
        )?;
        for (cause, n) in &self.dropped {
            match self.first_drop.get(cause) {
                Some(d) => writeln!(f, "    dropped {n}: {cause} (first: {d})")?,
                None => writeln!(f, "    dropped {n}: {cause}")?,
            }
        }
        if self.bad_camera_infos > 0 {
            writeln!(
                f,
                "  undecodable camera_info messages: {}",
                self.bad_camera_infos
            )?;
        }
        writeln!(
            f,
            "  windows: {} ({} resets), {} messages written",
            self.windows, self.resets, self.messages_written
        )?;
        if self.windows > 0 {
            writeln!(f, "  odometry: {} segments", self.segments)?;
        }
        if self.depth_read > 0 {
            writeln!(
                f,
                "  depth: {} images read, {} runs in metres",
                self.depth_read, self.metric_windows
            )?;
        }
        for (cause, n) in &self.depth_dropped {
            let first = self.first_depth_drop.get(cause).map(String::as_str);
            writeln!(
                f,
                "    depth dropped {n}: {cause} (first: {})",
                first.unwrap_or("?")
            )?;
        }
        if self.inputs_written > 0 {
            writeln!(
                f,
                "  inputs: {} input messages (images, camera_info) copied to the output",
                self.inputs_written
            )?;
        }
        for (cause, n) in &self.windows_dropped {
            match self.first_window_drop.get(cause) {
                Some(d) => writeln!(f, "    windows dropped {n}: {cause} (first: {d})")?,
                None => writeln!(f, "    windows dropped {n}: {cause}")?,
            }
        }
        if self.ipc_published > 0 {
            writeln!(
                f,
                "  iceoryx2: {} output sets published",
                self.ipc_published
            )?;
        }
        match (self.mean_latency(), self.p95_latency()) {
            (Some(m), Some(p)) => writeln!(
                f,
                "  latency: mean {:.1} ms, p95 {:.1} ms",
                m.as_secs_f64() * 1e3,
                p.as_secs_f64() * 1e3
            )?,
            _ => writeln!(f, "  latency: no model runs")?,
        }
        if let Some(t) = &self.truncated {
            writeln!(
                f,
                "  WARNING: input truncated, processed up to the cut: {t}"
            )?;
        }
        if !self.skipped_chunks.is_empty() {
            writeln!(
                f,
                "  WARNING: {} damaged input chunk(s) skipped:",
                self.skipped_chunks.len()
            )?;
            for c in &self.skipped_chunks {
                writeln!(f, "    skipped chunk at {c}")?;
            }
        }
        if self.skipped_messages > 0 {
            writeln!(
                f,
                "  WARNING: {} input message(s) skipped, first: {}",
                self.skipped_messages,
                self.first_skipped_message.as_deref().unwrap_or("?")
            )?;
        }
        for m in &self.metadata_mismatches {
            writeln!(f, "  WARNING: {m}")?;
        }
        if let DataCrc::Bad { .. } = self.data_crc {
            writeln!(f, "  WARNING: input data section CRC {}", self.data_crc)?;
        }
        if self.interrupted {
            writeln!(
                f,
                "  interrupted: stopped early, output complete up to there"
            )?;
        }
        Ok(())
    }
}

/// Output channel ids.
struct Topics {
    points: u16,
    motion: u16,
    markers: u16,
    tracks: u16,
    depth: u16,
    tf: u16,
    state: u16,
    odom: u16,
    path: u16,
    map: u16,
}

impl Topics {
    fn add(w: &mut BagWriter, ns: &str) -> Result<Self, BagError> {
        Self::try_add(w, ns).map_err(BagError::Write)
    }

    fn try_add(w: &mut BagWriter, ns: &str) -> anyhow::Result<Self> {
        let t = |o: OutputTopic| o.resolve(ns);
        let q = Qos::default();
        Ok(Topics {
            points: w.add_topic::<PointCloud2>(&t(OutputTopic::Points), &q)?,
            motion: w.add_topic::<PointCloud2>(&t(OutputTopic::Motion), &q)?,
            markers: w.add_topic::<MarkerArray>(&t(OutputTopic::TrackMarkers), &q)?,
            tracks: w.add_topic::<TrackArray>(&t(OutputTopic::Tracks), &q)?,
            depth: w.add_topic::<Image>(&t(OutputTopic::Depth), &q)?,
            tf: w.add_topic::<TFMessage>(
                &t(OutputTopic::Tf),
                &Qos {
                    depth: 100,
                    ..Qos::default()
                },
            )?,
            state: w.add_topic::<WindowState>(&t(OutputTopic::WindowState), &q)?,
            odom: w.add_topic::<crate::msgs::nav::Odometry>(&t(OutputTopic::Odom), &q)?,
            path: w.add_topic::<crate::msgs::nav::Path>(&t(OutputTopic::Path), &q)?,
            map: w.add_topic::<PointCloud2>(&t(OutputTopic::Map), &q)?,
        })
    }

    /// Writes the outputs that are on in `on` (the engine may have built tracks for iceoryx2
    /// only).
    fn write(
        &self,
        w: &mut BagWriter,
        o: &Outputs,
        on: OutputSet,
        log_time: u64,
    ) -> anyhow::Result<()> {
        fn put<M: RosMessage>(
            w: &mut BagWriter,
            channel: u16,
            on: bool,
            msg: &Option<M>,
            log_time: u64,
        ) -> anyhow::Result<()> {
            match msg {
                Some(m) if on => w.write(channel, m, log_time),
                _ => Ok(()),
            }
        }
        put(w, self.points, on.points, &o.cloud, log_time)?;
        put(w, self.motion, on.motion, &o.motion, log_time)?;
        put(w, self.markers, on.markers, &o.markers, log_time)?;
        put(w, self.tracks, on.tracks, &o.tracks, log_time)?;
        put(w, self.depth, on.depth, &o.depth, log_time)?;
        put(w, self.tf, on.tf, &o.tf, log_time)?;
        put(w, self.state, on.state, &o.state, log_time)?;
        put(w, self.odom, on.odom, &o.odom, log_time)?;
        put(w, self.path, on.path, &o.path, log_time)?;
        put(w, self.map, on.map, &o.map, log_time)
    }
}

struct Run<'a, 'm> {
    engine: Engine<'m>,
    writer: &'a mut BagWriter,
    topics: &'a Topics,
    summary: &'a mut ReplaySummary,
    ipc: Option<OutputPublisher>,
    /// What is written to the bag.
    outputs: OutputSet,
    /// The input copy's channels ([`ReplayOptions::with_inputs`]).
    inputs: Option<InputChannels>,
}

/// Where the input copy goes: the image topic (in its own type) and the camera_info topic,
/// added when the first frame is used.
#[derive(Default)]
struct InputChannels {
    image: Option<u16>,
    info: Option<u16>,
    image_topic: String,
    info_topic: String,
}

impl InputChannels {
    fn write(&mut self, w: &mut BagWriter, tag: &Tag, info: &CameraInfo) -> anyhow::Result<u64> {
        let Some(raw) = &tag.raw else {
            return Ok(0);
        };
        let q = Qos::default();
        let image = match self.image {
            Some(c) => c,
            None => {
                let c = match tag.kind {
                    ImageKind::Raw => w.add_topic::<Image>(&self.image_topic, &q)?,
                    ImageKind::Compressed => {
                        w.add_topic::<CompressedImage>(&self.image_topic, &q)?
                    }
                };
                *self.image.insert(c)
            }
        };
        w.write_cdr(image, raw, tag.log_time)?;
        if self.info_topic.is_empty() {
            return Ok(1);
        }
        let ch = match self.info {
            Some(c) => c,
            None => *self
                .info
                .insert(w.add_topic::<CameraInfo>(&self.info_topic, &q)?),
        };
        w.write(ch, info, tag.log_time)?;
        Ok(2)
    }
}

/// What the replay carries with each image through the pairing: its log time and its index on
/// the image topic, so a drop names the image a reader of the bag can find; with
/// [`ReplayOptions::with_inputs`], the message itself, for the input copy.
#[derive(Debug, Clone)]
struct Tag {
    log_time: u64,
    index: u64,
    kind: ImageKind,
    raw: Option<Arc<[u8]>>,
}

impl Run<'_, '_> {
    /// A depth image for the engine; an undecodable or bad one is counted.
    fn push_depth(&mut self, cdr: &[u8], log_time: u64) {
        self.summary.depth_read += 1;
        let depth = from_cdr::<Image>(cdr)
            .map_err(|e| crate::pipeline::engine::Rejected {
                reason: crate::pipeline::depth_scale::UNDECODABLE_DEPTH,
                detail: format!("{e} (log time {log_time})"),
            })
            .and_then(|m| DepthImage::from_msg(&m));
        let drops = match depth {
            Ok(d) => self.engine.push_depth(d),
            Err(r) => vec![r],
        };
        for r in &drops {
            self.summary.drop_depth(r);
        }
    }

    /// Outputs are written at the log time of the image that ran them.
    fn handle(&mut self, p: Ingested<Tag>) -> Result<(), BagError> {
        match p {
            Ingested::Unpaired { header, tag } => {
                let detail = format!(
                    "image #{} stamped {:?} at log time {}",
                    tag.index, header.stamp, tag.log_time
                );
                self.summary.drop_frame(NO_CAMERA_INFO, &detail);
            }
            Ingested::StaleInfo {
                header,
                info_stamp_ns,
                tag,
            } => {
                let detail = format!(
                    "image #{} stamped {:?} at log time {}: the latest camera_info is stamped \
                     {:?} (beyond info_max_age)",
                    tag.index,
                    header.stamp,
                    tag.log_time,
                    crate::msgs::Time::from_nanos(info_stamp_ns)
                );
                self.summary.drop_frame(STALE_CAMERA_INFO, &detail);
            }
            Ingested::Undecodable { header, error, tag } => {
                let at = match header {
                    Some(h) => format!("stamped {:?}, frame {:?}", h.stamp, h.frame_id),
                    None => "header unreadable".into(),
                };
                let detail = format!(
                    "{error} (image #{}, {at}, log time {})",
                    tag.index, tag.log_time
                );
                tracing::debug!("image dropped: {detail}");
                self.summary.drop_frame(error.cause(), &detail);
            }
            Ingested::Frame(Frame {
                header,
                rgb,
                info,
                tag,
                ..
            }) => {
                let at = format!(
                    "image #{} stamped {:?}, log time {}",
                    tag.index, header.stamp, tag.log_time
                );
                let step = self.engine.push(header, &rgb, &info)?;
                if !matches!(step, Step::Rejected(_)) {
                    if let Some(inputs) = &mut self.inputs {
                        self.summary.inputs_written += inputs
                            .write(self.writer, &tag, &info)
                            .map_err(BagError::Write)?;
                    }
                }
                match step {
                    Step::Rejected(r) => {
                        let detail = format!("{} ({at})", r.detail);
                        tracing::debug!("frame dropped: {}: {detail}", r.reason);
                        self.summary.drop_frame(r.reason, &detail);
                    }
                    Step::Buffered => self.summary.frames_used += 1,
                    Step::RunDropped(r) => {
                        self.summary.frames_used += 1;
                        let detail = format!("{} (query {at})", r.detail);
                        tracing::warn!("window dropped: {}: {detail}", r.reason);
                        self.summary.drop_window(r.reason, &detail);
                    }
                    Step::Ran(o) => {
                        self.summary.frames_used += 1;
                        self.summary.windows += 1;
                        self.summary.segments += u64::from(o.link.new_segment);
                        self.summary.metric_windows += u64::from(o.scale.is_some());
                        self.summary.latencies.push(o.latency);
                        self.topics
                            .write(self.writer, &o, self.outputs, tag.log_time)
                            .map_err(BagError::Write)?;
                        // A complete chunk per window: a kill loses at most the current window.
                        self.writer.flush().map_err(BagError::Write)?;
                        if let Some(p) = &mut self.ipc {
                            p.publish(&o).map_err(|e| BagError::Ipc(e.into()))?;
                            self.summary.ipc_published += 1;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

fn namespace_of(topic: &str) -> &str {
    let t = topic.trim_end_matches("/compressed");
    t.rsplit_once('/').map(|(ns, _)| ns).unwrap_or("")
}

/// Replays `input` (an `.mcap` or a rosbag2 directory) into a new bag at `output`.
///
/// Errors ([`BagError`]): the input is not MCAP or is corrupt, it has no messages, or no usable
/// image topic, or no image of it could be used (every one dropped: the error lists the drop
/// causes), or the model fails. A run whose prediction has a non-finite value is dropped and
/// counted ([`ReplaySummary::windows_dropped`]), not an error. A truncated input is not an error: it is processed up to the cut and
/// [`ReplaySummary::truncated`] says so. The output appears only when complete.
pub fn replay(
    input: &Path,
    output: &Path,
    model: &mut dyn WindowModel,
    opts: &ReplayOptions,
) -> Result<ReplaySummary, BagError> {
    if let (Ok(a), Ok(b)) = (input.canonicalize(), output.canonicalize()) {
        if a == b {
            return Err(BagError::Options(format!(
                "output {} would overwrite the input",
                output.display()
            )));
        }
    }
    if let (Some(s), Some(e)) = (opts.start, opts.end) {
        if e < s {
            return Err(BagError::Options(format!(
                "--end {e} is before --start {s}"
            )));
        }
    }
    let mut reader = BagSource::open(input, opts.record_length_limit).map_err(BagError::Read)?;
    if reader.profile() != "ros2" {
        tracing::warn!(
            "{} has MCAP profile {:?}, not \"ros2\"; decoding ROS 2 channels anyway",
            reader.path().display(),
            reader.profile()
        );
    }
    let mut summary = ReplaySummary {
        input: reader.path().to_path_buf(),
        output: output.to_path_buf(),
        image_topic: opts.image_topic.clone(),
        info_topic: opts.info_topic.clone(),
        namespace: opts.namespace.clone(),
        odom_frame: opts.engine.world.odom_frame.clone(),
        ..Default::default()
    };
    let mut writer = BagWriter::create_output(output, None).map_err(BagError::Write)?;
    let topics = Topics::add(&mut writer, &opts.namespace)?;
    let bar = if opts.progress && std::io::stderr().is_terminal() {
        let b = indicatif::ProgressBar::new(reader.size());
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {bytes}/{total_bytes} {msg} [{elapsed_precise}<{eta}]",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let limits = ImageLimits::for_model(model.input_width(), opts.engine.max_height);
    let mut engine = Engine::new(
        model,
        EngineConfig {
            depth_slop_ns: opts.sync.slop_ns,
            ..opts.engine.clone()
        },
    )?;
    // The iceoryx2 tracks service sends the TrackArray, so it is built whenever iceoryx2 is on.
    engine.set_outputs(OutputSet {
        tracks: opts.outputs.tracks || opts.ipc.is_some(),
        ..opts.outputs
    });
    let mut run = Run {
        engine,
        outputs: opts.outputs,
        writer: &mut writer,
        topics: &topics,
        summary: &mut summary,
        inputs: opts.with_inputs.then(InputChannels::default),
        ipc: match &opts.ipc {
            Some(t) => Some(
                OutputPublisher::new(&t.prefix, &t.node).map_err(|e| BagError::Ipc(e.into()))?,
            ),
            None => None,
        },
    };
    let mut ingest: Ingest<Tag> = Ingest::new(opts.sync)
        .with_limits(limits)
        .with_rectify(opts.rectify);
    let mut topics_seen: BTreeSet<(String, String)> = BTreeSet::new();
    let mut first_log: Option<u64> = None;
    let (start_ns, end_ns) = (
        opts.start.map(|s| (s * 1e9) as u64),
        opts.end.map(|e| (e * 1e9) as u64),
    );
    let mut image_topic = opts.image_topic.clone();
    let mut info_topic = opts.info_topic.clone();
    let mut fallback_info: Option<String> = None;
    let mut last_bar = 0u64;

    let interrupted = || {
        opts.interrupt
            .as_ref()
            .is_some_and(|f| f.load(Ordering::Relaxed))
    };
    while let Some(msg) = reader.next_message().map_err(BagError::Read)? {
        if opts.strict {
            if let Some(p) = reader.integrity_problem() {
                return Err(BagError::Integrity(p));
            }
        }
        if interrupted() {
            tracing::warn!("interrupted: completing the output with what was written");
            run.summary.interrupted = true;
            break;
        }
        run.summary.messages_read += 1;
        let ch = &msg.channel;
        let schema = ch.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
        if topics_seen.insert((ch.topic.clone(), schema.to_string())) {
            if image_topic.is_none() && ImageKind::from_type_name(schema).is_some() {
                tracing::info!("using image topic {} ({schema})", ch.topic);
                image_topic = Some(ch.topic.clone());
            }
            // Never the image topic itself: `--image-topic` naming a CameraInfo topic must reach
            // the image type check below, not be read as the intrinsics.
            if info_topic.is_none()
                && schema == CameraInfo::type_name()
                && image_topic.as_deref() != Some(ch.topic.as_str())
            {
                let fits = image_topic
                    .as_deref()
                    .is_none_or(|t| namespace_of(t) == namespace_of(&ch.topic));
                if fits {
                    tracing::info!("using camera_info topic {}", ch.topic);
                    info_topic = Some(ch.topic.clone());
                } else if fallback_info.is_none() {
                    fallback_info = Some(ch.topic.clone());
                }
            }
        }
        // No CameraInfo beside the image topic: take the first one seen elsewhere, from its
        // first message on, rather than dropping every frame.
        if info_topic.is_none() && fallback_info.as_deref() == Some(ch.topic.as_str()) {
            tracing::warn!(
                "no camera_info topic beside {}; using {}",
                image_topic.as_deref().unwrap_or("the image topic"),
                ch.topic
            );
            info_topic = fallback_info.take();
        }
        let first = *first_log.get_or_insert(msg.log_time);
        let rel = msg.log_time.saturating_sub(first);
        let bytes = reader.bytes_read();
        if bytes - last_bar > 1 << 16 {
            bar.set_position(bytes);
            bar.set_message(format!(
                "{} frames, {} windows",
                run.summary.frames_read, run.summary.windows
            ));
            last_bar = bytes;
        }

        if Some(ch.topic.as_str()) == info_topic.as_deref() {
            if schema != CameraInfo::type_name() || ch.message_encoding != "cdr" {
                return Err(BagError::TopicType {
                    role: "camera_info",
                    topic: ch.topic.clone(),
                    found: schema.to_string(),
                    encoding: ch.message_encoding.clone(),
                    expected: CameraInfo::type_name().to_string(),
                });
            }
            if let Some(inputs) = &mut run.inputs {
                if inputs.info_topic.is_empty() {
                    inputs.info_topic = ch.topic.clone();
                }
            }
            match from_cdr::<CameraInfo>(&msg.data) {
                Ok(info) => {
                    if let Some(p) = ingest.push_info(info) {
                        run.handle(p)?;
                    }
                }
                Err(e) => {
                    tracing::warn!("undecodable camera_info at log time {}: {e}", msg.log_time);
                    run.summary.bad_camera_infos += 1;
                }
            }
            continue;
        }
        if Some(ch.topic.as_str()) == opts.depth_topic.as_deref() {
            if schema != Image::type_name() || ch.message_encoding != "cdr" {
                return Err(BagError::TopicType {
                    role: "depth",
                    topic: ch.topic.clone(),
                    found: schema.to_string(),
                    encoding: ch.message_encoding.clone(),
                    expected: Image::type_name().to_string(),
                });
            }
            run.push_depth(&msg.data, msg.log_time);
            continue;
        }
        if Some(ch.topic.as_str()) != image_topic.as_deref() {
            continue;
        }
        let kind = match ImageKind::from_type_name(schema) {
            Some(k) if ch.message_encoding == "cdr" => k,
            _ => {
                return Err(BagError::TopicType {
                    role: "image",
                    topic: ch.topic.clone(),
                    found: schema.to_string(),
                    encoding: ch.message_encoding.clone(),
                    expected: format!("{} or {}", Image::type_name(), CompressedImage::type_name()),
                })
            }
        };
        if end_ns.is_some_and(|e| rel > e) {
            break;
        }
        if start_ns.is_some_and(|s| rel < s) {
            continue;
        }
        if opts
            .max_frames
            .is_some_and(|m| run.summary.frames_read >= m as u64)
        {
            break;
        }
        if let Some(inputs) = &mut run.inputs {
            if inputs.image_topic.is_empty() {
                inputs.image_topic = ch.topic.clone();
            }
        }
        let tag = Tag {
            log_time: msg.log_time,
            index: run.summary.frames_read,
            kind,
            raw: run.inputs.is_some().then(|| Arc::from(&msg.data[..])),
        };
        run.summary.frames_read += 1;
        for p in ingest.push_cdr(kind, &msg.data, tag) {
            run.handle(p)?;
        }
    }
    if opts.strict {
        if let Some(p) = reader.integrity_problem() {
            return Err(BagError::Integrity(p));
        }
    }
    if !run.summary.interrupted {
        if let Some(p) = ingest.flush() {
            run.handle(p)?;
        }
    }
    run.summary.resets = run.engine.resets();
    if let (Some(t), 0) = (&opts.depth_topic, run.summary.depth_read) {
        tracing::warn!("no message on the depth topic {t}: the outputs are at the model's scale");
    }
    if let (Some(_), Some(t)) = (&run.ipc, &opts.ipc) {
        std::thread::sleep(t.linger);
    }
    drop(run);
    bar.finish_and_clear();
    summary.truncated = reader.truncated();
    summary.skipped_chunks = reader.skipped_chunks();
    summary.data_crc = reader.data_crc();
    (summary.skipped_messages, summary.first_skipped_message) = reader.skipped_messages();
    summary.metadata_mismatches = reader.metadata_mismatches();
    for m in &summary.metadata_mismatches {
        tracing::warn!("{}: {m}", summary.input.display());
    }
    if opts.strict {
        if let Some(p) = reader.integrity_problem() {
            return Err(BagError::Integrity(p));
        }
    }
    summary.image_topic = image_topic;
    summary.info_topic = info_topic;
    let seen = || {
        topics_seen
            .iter()
            .map(|(t, s)| format!("{t} ({s})"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if summary.messages_read == 0 {
        return Err(BagError::NoMessages {
            path: summary.input.clone(),
            truncated: summary.truncated.clone(),
        });
    }
    let missing = match &summary.image_topic {
        None => Some(None),
        Some(t) if !topics_seen.iter().any(|(x, _)| x == t) => Some(Some(t.clone())),
        _ => None,
    };
    if let Some(topic) = missing {
        return Err(BagError::NoImageTopic {
            path: summary.input.clone(),
            topic,
            topics: seen(),
        });
    }
    if summary.frames_used == 0 {
        return Err(BagError::NoFramesUsed(Box::new(summary)));
    }
    summary.messages_written = writer.messages();
    summary.written_topics = writer.written_topics();
    summary.output = writer
        .finish()
        .with_context(|| format!("cannot complete output {}", output.display()))
        .map_err(BagError::Write)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_statistics() {
        let mut s = ReplaySummary::default();
        assert!(s.mean_latency().is_none());
        s.latencies = (1..=20).map(Duration::from_millis).collect();
        assert_eq!(s.mean_latency().unwrap(), Duration::from_micros(10_500));
        assert_eq!(s.p95_latency().unwrap(), Duration::from_millis(19));
        s.drop_frame("x", "first x");
        s.drop_frame("x", "second x");
        assert_eq!(s.frames_dropped(), 2);
        let text = s.to_string();
        assert!(
            text.contains("dropped 2: x (first: first x)") && text.contains("p95 19.0 ms"),
            "{text}"
        );
    }

    #[test]
    fn namespaces_pair_image_and_info_topics() {
        assert_eq!(namespace_of("/cam/image_raw"), "/cam");
        assert_eq!(namespace_of("/cam/image_raw/compressed"), "/cam");
        assert_eq!(namespace_of("/cam/camera_info"), "/cam");
    }
}
