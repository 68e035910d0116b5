//! The `dept3r_node` runtime: DDS reading on the calling thread, the model on a worker thread,
//! a bounded latest-wins queue between them, `/diagnostics` at 1 Hz, parameter services on a
//! spinner thread, and a clean shutdown when the `shutdown` flag is raised.
//!
//! Threads:
//! - **reader** (the caller of [`run`]): waits on the input subscriptions with mio, decodes
//!   images, pairs them with CameraInfo and queues the pairs. It never waits on inference: when
//!   the queue is full the oldest pair is dropped and counted. It also publishes diagnostics.
//! - **worker**: owns the model and the [`Engine`]; preprocesses, runs the model, publishes.
//! - **spinner**: ros2-client's parameter services (`ros2 param`) and graph events.

use super::args::RosArgs;
use super::dds::DdsEnv;
use super::names::{to_client_name, NodeId};
use super::params::{self, Change, Settings};
use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::diagnostic::{DiagnosticArray, DiagnosticStatus, KeyValue};
use crate::msgs::sensor::{CameraInfo, CompressedImage, Image, PointCloud2};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::MarkerArray;
use crate::msgs::{Header, RosMessage, Time};
use crate::pipeline::engine::{Engine, Step};
use crate::pipeline::image::{DecodeError, RgbFrame};
use crate::pipeline::ingest::{ImageMessage, Ingest, Ingested};
use crate::pipeline::sync::SyncConfig;
use crate::pipeline::WindowModel;
use anyhow::{anyhow, Context as _};
use ros2_client::dds::rustdds::mio1;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, NodeName, NodeOptions, ParameterValue, QosProfile};
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant, SystemTime};

/// Default node name and namespace.
pub const DEFAULT_NAME: &str = "dept3r";
pub const DEFAULT_NAMESPACE: &str = "/";

/// Resolved topic names (all absolute).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    pub image: String,
    pub image_compressed: String,
    pub camera_info: String,
    pub points: String,
    pub motion: String,
    pub tracks: String,
    pub track_array: String,
    pub depth: String,
    pub window: String,
    pub tf: String,
    pub diagnostics: String,
}

/// Everything decided from the command line before any DDS traffic.
#[derive(Debug, Clone)]
pub struct Launch {
    pub id: NodeId,
    pub ros: RosArgs,
    pub values: BTreeMap<String, ParameterValue>,
    pub settings: Settings,
    pub topics: Topics,
}

impl Launch {
    /// Resolves the node name, namespace, parameters and topic names.
    pub fn new(ros: RosArgs) -> anyhow::Result<Self> {
        let name = ros.node_name(DEFAULT_NAME);
        let ns = ros.namespace(DEFAULT_NAME, DEFAULT_NAMESPACE);
        let id = NodeId::new(&ns, &name)?;
        let values = params::initial_values(&ros, &id.fully_qualified())?;
        let settings = Settings::from_values(&values);
        let r = |n: &str| id.resolve(n, &ros.remaps);
        let image = r("image")?;
        // image_transport convention: the compressed stream is <image>/compressed, unless
        // `image/compressed` itself is remapped.
        let image_compressed = {
            let direct = id.expand("image/compressed")?;
            let remapped = r("image/compressed")?;
            if remapped != direct {
                remapped
            } else {
                format!("{image}/compressed")
            }
        };
        let topics = Topics {
            camera_info: r("camera_info")?,
            points: r("~/points")?,
            motion: r("~/motion")?,
            tracks: r("~/tracks")?,
            track_array: r("~/track_array")?,
            depth: r("~/depth")?,
            window: r("~/window")?,
            tf: r("/tf")?,
            diagnostics: r("/diagnostics")?,
            image,
            image_compressed,
        };
        Ok(Launch {
            id,
            ros,
            values,
            settings,
            topics,
        })
    }
}

/// Sensor-data QoS: best effort, volatile, keep last 5.
pub fn sensor_qos() -> QosProfile {
    QosProfile::subscription_default().history(History::KeepLast { depth: 5 })
}

/// Reliable, keep last `depth`, waiting at most 20 ms for window space (so a slow reader
/// cannot stall the worker for long).
pub fn reliable_qos(depth: usize) -> QosProfile {
    QosProfile::subscription_default()
        .reliability(Reliability::Reliable {
            when_full: WhenFull::Wait(Duration::from_millis(20)),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
}

/// QoS of the large outputs.
pub fn large_qos(s: &Settings) -> QosProfile {
    if s.output_reliable {
        reliable_qos(s.output_depth)
    } else {
        QosProfile::subscription_default().history(History::KeepLast {
            depth: s.output_depth,
        })
    }
}

/// `pkg/msg/Type` as a ros2-client type name.
pub fn type_name<M: RosMessage>() -> MessageTypeName {
    let n = M::type_name();
    let (pkg, ty) = n.split_once("/msg/").unwrap_or(("", n));
    MessageTypeName::new(pkg, ty)
}

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// A bounded sample of recent values for percentiles.
#[derive(Debug, Default, Clone)]
pub struct Recent(VecDeque<f64>);

impl Recent {
    const CAP: usize = 512;
    pub fn push(&mut self, v: f64) {
        if self.0.len() == Self::CAP {
            self.0.pop_front();
        }
        self.0.push_back(v);
    }
    /// Nearest-rank percentile, `None` when empty.
    pub fn percentile(&self, p: f64) -> Option<f64> {
        let mut v: Vec<f64> = self.0.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        Some(v[((n as f64 * p).ceil() as usize).clamp(1, n) - 1])
    }
    pub fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.0.iter().copied()
    }
}

/// Counters shared by the threads (and returned by [`run`]).
#[derive(Debug, Default, Clone)]
pub struct Stats {
    pub images: u64,
    pub camera_infos: u64,
    pub windows: u64,
    /// Pairs dropped because the worker was busy (queue full).
    pub queue_dropped: u64,
    /// Images that had no CameraInfo.
    pub no_camera_info: u64,
    /// Rejected input by cause.
    pub bad_input: BTreeMap<String, u64>,
    pub model_errors: u64,
    pub publish_errors: u64,
    pub resets: u64,
    pub inference_ms: Recent,
    pub end_to_end_ms: Recent,
    /// Per-window node cost: everything but the model forward.
    pub overhead_ms: Recent,
    /// Per-image reader cost: CDR take and image decode.
    pub decode_ms: Recent,
    /// Per-frame preprocessing (measured on frames that only entered the window).
    pub preprocess_ms: Recent,
    pub window_fill: usize,
    pub window_size: usize,
    pub last_camera_info: Option<Instant>,
    pub worker_error: Option<String>,
}

impl Stats {
    /// Counts a bad input; the first of each cause is logged with its detail.
    pub fn bad(&mut self, cause: &str, detail: &str) {
        let n = self.bad_input.entry(cause.to_string()).or_insert(0);
        *n += 1;
        if *n == 1 {
            tracing::warn!(
                "bad input: {cause}: {detail} (logged once; further ones are counted in \
                 /diagnostics)"
            );
        }
    }

    fn model_error(&mut self, e: &anyhow::Error) {
        self.model_errors += 1;
        if self.model_errors == 1 {
            tracing::error!("model run failed: {e:#} (logged once; counted in /diagnostics)");
        }
    }
}

type Shared<T> = Arc<Mutex<T>>;

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// One paired frame for the worker.
struct Work {
    header: Header,
    rgb: RgbFrame,
    info: Box<CameraInfo>,
    /// Reader-side cost (decode, pairing), counted into the window overhead.
    decode: Duration,
}

/// A bounded queue that drops its oldest entry when full.
struct Queue {
    items: Mutex<(VecDeque<Work>, bool)>,
    ready: Condvar,
    cap: usize,
}

impl Queue {
    fn new(cap: usize) -> Self {
        Queue {
            items: Mutex::new((VecDeque::new(), false)),
            ready: Condvar::new(),
            cap: cap.max(1),
        }
    }

    /// Returns how many entries were dropped to make room.
    fn push(&self, w: Work) -> u64 {
        let mut g = lock(&self.items);
        let mut dropped = 0;
        while g.0.len() >= self.cap {
            g.0.pop_front();
            dropped += 1;
        }
        g.0.push_back(w);
        self.ready.notify_one();
        dropped
    }

    /// The next entry; `None` once closed (queued work is abandoned).
    fn pop(&self) -> Option<Work> {
        let mut g = lock(&self.items);
        loop {
            if g.1 {
                return None;
            }
            if let Some(w) = g.0.pop_front() {
                return Some(w);
            }
            g = self.ready.wait(g).unwrap_or_else(|p| p.into_inner());
        }
    }

    fn close(&self) {
        lock(&self.items).1 = true;
        self.ready.notify_all();
    }
}

/// The live-changeable parameters, as last set.
struct Live {
    values: Mutex<BTreeMap<String, ParameterValue>>,
    generation: AtomicU64,
}

struct Outputs {
    points: ros2_client::Publisher<PointCloud2>,
    motion: ros2_client::Publisher<PointCloud2>,
    tracks: ros2_client::Publisher<MarkerArray>,
    track_array: ros2_client::Publisher<TrackArray>,
    depth: ros2_client::Publisher<Image>,
    window: ros2_client::Publisher<WindowState>,
    tf: ros2_client::Publisher<TFMessage>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Summary {
    pub fqn: String,
    pub stats: Stats,
}

/// Runs the node until `shutdown` is set. `model` is moved to the worker thread.
pub fn run(
    launch: &Launch,
    env: &DdsEnv,
    model: Box<dyn WindowModel>,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<Summary> {
    for w in &env.warnings {
        tracing::warn!("{w}");
    }
    for i in &launch.ros.ignored {
        tracing::warn!("--ros-args {i} is not supported and is ignored");
    }
    let s = launch.settings.clone();
    let ipc_node = s.ipc_enable.then(|| launch.id.fully_qualified());
    let t = &launch.topics;
    let context = env.context()?;
    let live = Arc::new(Live {
        values: Mutex::new(launch.values.clone()),
        generation: AtomicU64::new(0),
    });

    let mut opts = NodeOptions::new()
        .enable_rosout(true)
        .start_parameter_services(true);
    for (name, v) in &launch.values {
        opts = opts.declare_parameter(name, v.clone());
    }
    let validator_live = live.clone();
    // ros2-client runs the validator on the declared values at node creation too; start-up
    // parameters are refused only after that.
    let started = Arc::new(AtomicBool::new(false));
    let started_v = started.clone();
    let started_a = started.clone();
    let opts = opts
        .parameter_validator(Box::new(move |name, value| {
            if name == "use_sim_time" {
                return Err("use_sim_time is not supported by this node".into());
            }
            let decls = params::declarations();
            if let Some(d) = decls.iter().find(|d| d.name == name) {
                if d.change == Change::Startup && started_v.load(Ordering::SeqCst) {
                    return Err(format!(
                        "parameter {name} is fixed at start-up; restart the node to change it"
                    ));
                }
            }
            params::validate(name, value).map(|_| ())
        }))
        .parameter_set_action(Box::new(move |name, value| {
            let v = params::validate(name, value)?;
            lock(&validator_live.values).insert(name.to_string(), v);
            validator_live.generation.fetch_add(1, Ordering::SeqCst);
            if started_a.load(Ordering::SeqCst) {
                tracing::info!("parameter {name} set to {value:?}");
            }
            Ok(())
        }));
    let node_name = NodeName::new(&launch.id.namespace, &launch.id.name)
        .map_err(|e| anyhow!("node name {}: {e:?}", launch.id.fully_qualified()))?;
    let mut node = context
        .new_node(node_name, opts)
        .map_err(|e| anyhow!("cannot create node {}: {e:?}", launch.id.fully_qualified()))?;
    started.store(true, Ordering::SeqCst);

    macro_rules! publisher {
        ($ty:ty, $topic:expr, $qos:expr) => {{
            let qos = $qos;
            let topic = node
                .create_topic(&to_client_name($topic)?, type_name::<$ty>(), &qos)
                .map_err(|e| anyhow!("cannot create topic {}: {e:?}", $topic))?;
            node.create_publisher::<$ty>(&topic, Some(qos))
                .map_err(|e| anyhow!("cannot create publisher on {}: {e:?}", $topic))?
        }};
    }
    macro_rules! subscription {
        ($ty:ty, $topic:expr) => {{
            let qos = sensor_qos();
            let topic = node
                .create_topic(&to_client_name($topic)?, type_name::<$ty>(), &qos)
                .map_err(|e| anyhow!("cannot create topic {}: {e:?}", $topic))?;
            node.create_subscription::<$ty>(&topic, Some(qos))
                .map_err(|e| anyhow!("cannot subscribe to {}: {e:?}", $topic))?
        }};
    }
    let outputs = Outputs {
        points: publisher!(PointCloud2, &t.points, large_qos(&s)),
        motion: publisher!(PointCloud2, &t.motion, large_qos(&s)),
        tracks: publisher!(MarkerArray, &t.tracks, reliable_qos(10)),
        track_array: publisher!(TrackArray, &t.track_array, large_qos(&s)),
        depth: publisher!(Image, &t.depth, large_qos(&s)),
        window: publisher!(WindowState, &t.window, reliable_qos(10)),
        tf: publisher!(TFMessage, &t.tf, reliable_qos(100)),
    };
    let diagnostics = publisher!(DiagnosticArray, &t.diagnostics, reliable_qos(10));
    let mut image_sub = subscription!(Image, &t.image);
    let mut info_sub = subscription!(CameraInfo, &t.camera_info);
    let mut compressed_sub = if s.subscribe_compressed {
        Some(subscription!(CompressedImage, &t.image_compressed))
    } else {
        None
    };

    let spinner = node
        .spinner()
        .map_err(|e| anyhow!("cannot start the parameter services: {e:?}"))?;
    let spin_thread = std::thread::Builder::new()
        .name("dept3r-spin".into())
        .spawn(move || {
            if let Err(e) = futures::executor::block_on(spinner.spin()) {
                tracing::warn!("spinner stopped: {e:?}");
            }
        })?;

    let stats: Shared<Stats> = Arc::new(Mutex::new(Stats {
        window_size: s.window_size,
        ..Default::default()
    }));
    let queue = Arc::new(Queue::new(s.queue_size));
    let worker = {
        let (stats, queue, live, s) = (stats.clone(), queue.clone(), live.clone(), s.clone());
        std::thread::Builder::new()
            .name("dept3r-worker".into())
            .spawn(move || {
                // A bug in the pipeline must not take the node down silently: report it.
                let st = stats.clone();
                let q = queue.clone();
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    worker(model, s, outputs, queue, stats, live, ipc_node)
                }));
                if let Err(p) = r {
                    let msg = p
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "panic".into());
                    tracing::error!("worker stopped: {msg}");
                    lock(&st).worker_error = Some(msg);
                    while q.pop().is_some() {}
                }
            })?
    };

    tracing::info!(
        "node {} on domain {}: image {} camera_info {}{} -> {}, {}, {}, {}, {}, {}, {}",
        launch.id.fully_qualified(),
        env.domain_id,
        t.image,
        t.camera_info,
        if s.subscribe_compressed {
            format!(" compressed {}", t.image_compressed)
        } else {
            String::new()
        },
        t.points,
        t.motion,
        t.tracks,
        t.track_array,
        t.depth,
        t.window,
        t.tf
    );

    let mut poll = mio1::Poll::new()?;
    let mut events = mio1::Events::with_capacity(16);
    const IMAGE: mio1::Token = mio1::Token(0);
    const INFO: mio1::Token = mio1::Token(1);
    const COMPRESSED: mio1::Token = mio1::Token(2);
    poll.registry()
        .register(&mut image_sub, IMAGE, mio1::Interest::READABLE)?;
    poll.registry()
        .register(&mut info_sub, INFO, mio1::Interest::READABLE)?;
    if let Some(c) = compressed_sub.as_mut() {
        poll.registry()
            .register(c, COMPRESSED, mio1::Interest::READABLE)?;
    }

    let mut ingest: Ingest<()> = Ingest::new(SyncConfig {
        slop_ns: s.sync_slop_ns,
        ..Default::default()
    });
    let handle = |p: Ingested<()>| match p {
        Ingested::Unpaired { header: h, .. } => {
            let mut st = lock(&stats);
            st.no_camera_info += 1;
            if st.no_camera_info == 1 {
                tracing::warn!(
                    "no camera_info received on {} yet; image {} stamped {}.{:09} dropped \
                     (logged once; counted in /diagnostics)",
                    t.camera_info,
                    h.frame_id,
                    h.stamp.sec,
                    h.stamp.nanosec
                );
            }
        }
        Ingested::Undecodable { header, error, .. } => {
            let detail = match header {
                Some(h) => format!("{error} (frame {:?})", h.frame_id),
                None => error.to_string(),
            };
            lock(&stats).bad(error.cause(), &detail);
        }
        Ingested::Frame(f) => {
            lock(&stats)
                .decode_ms
                .push(f.decode_time.as_secs_f64() * 1e3);
            let dropped = queue.push(Work {
                header: f.header,
                rgb: f.rgb,
                info: f.info,
                decode: f.decode_time,
            });
            if dropped > 0 {
                lock(&stats).queue_dropped += dropped;
            }
        }
    };

    let start = Instant::now();
    let mut next_diag = start + Duration::from_secs(1);
    let mut last = (Instant::now(), 0u64, 0u64);
    let mut diag_seq = 0u64;
    while !shutdown.load(Ordering::SeqCst) {
        let wait = next_diag
            .saturating_duration_since(Instant::now())
            .min(Duration::from_millis(100));
        if let Err(e) = poll.poll(&mut events, Some(wait)) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(e).context("waiting on the input subscriptions");
            }
        }
        // Edge-triggered: drain every subscription until empty, whatever woke us.
        loop {
            let mut any = false;
            match info_sub.take() {
                Ok(Some((info, _))) => {
                    any = true;
                    {
                        let mut st = lock(&stats);
                        st.camera_infos += 1;
                        st.last_camera_info = Some(Instant::now());
                    }
                    if let Some(p) = ingest.push_info(info) {
                        handle(p);
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    any = true;
                    lock(&stats).bad("undecodable camera_info", &format!("{e:?}"));
                }
            }
            let mut got: Option<Result<ImageMessage, DecodeError>> = None;
            match image_sub.take() {
                Ok(Some((img, _))) => got = Some(Ok(ImageMessage::Raw(img))),
                Ok(None) => {}
                Err(e) => got = Some(Err(DecodeError::Message(format!("{e:?}")))),
            }
            if got.is_none() {
                if let Some(c) = compressed_sub.as_ref() {
                    match c.take() {
                        Ok(Some((img, _))) => got = Some(Ok(ImageMessage::Compressed(img))),
                        Ok(None) => {}
                        Err(e) => got = Some(Err(DecodeError::Message(format!("{e:?}")))),
                    }
                }
            }
            if let Some(g) = got {
                any = true;
                lock(&stats).images += 1;
                let out = match g {
                    Ok(msg) => ingest.push_image(&msg, ()),
                    Err(error) => vec![Ingested::Undecodable {
                        header: None,
                        error,
                        tag: (),
                    }],
                };
                for p in out {
                    handle(p);
                }
            }
            if !any {
                break;
            }
        }
        if Instant::now() >= next_diag {
            next_diag += Duration::from_secs(1);
            if next_diag < Instant::now() {
                next_diag = Instant::now() + Duration::from_secs(1);
            }
            let msg = {
                let st = lock(&stats);
                let dt = last.0.elapsed().as_secs_f64().max(1e-3);
                let rates = (
                    (st.images - last.1) as f64 / dt,
                    (st.windows - last.2) as f64 / dt,
                );
                last = (Instant::now(), st.images, st.windows);
                diagnostics_message(&launch.id.fully_qualified(), &st, rates, diag_seq)
            };
            diag_seq += 1;
            if diagnostics.publish(msg).is_err() {
                lock(&stats).publish_errors += 1;
            }
        }
    }

    tracing::info!("shutting down: finishing the window in flight, abandoning queued frames");
    queue.close();
    if worker.join().is_err() {
        tracing::error!("worker thread panicked");
    }
    node.stop_spinner();
    let _ = spin_thread.join();
    let stats = lock(&stats).clone();
    drop(image_sub);
    drop(info_sub);
    drop(compressed_sub);
    drop(diagnostics);
    drop(node);
    drop(context);
    let bad: Vec<String> = stats
        .bad_input
        .iter()
        .map(|(k, v)| format!("{k} x{v}"))
        .collect();
    tracing::info!(
        "stopped: {} images, {} windows, {} queue drops, {} without camera_info, bad input: [{}]",
        stats.images,
        stats.windows,
        stats.queue_dropped,
        stats.no_camera_info,
        bad.join(", ")
    );
    Ok(Summary {
        fqn: launch.id.fully_qualified(),
        stats,
    })
}

fn ms(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.2}")).unwrap_or_else(|| "n/a".into())
}

/// The `/diagnostics` message for the current counters; `rates` = (input, output) per second.
pub fn diagnostics_message(fqn: &str, st: &Stats, rates: (f64, f64), _seq: u64) -> DiagnosticArray {
    let kv = |k: &str, v: String| KeyValue {
        key: k.to_string(),
        value: v,
    };
    let info_age = st.last_camera_info.map(|t| t.elapsed().as_secs_f64());
    let mut values = vec![
        kv("input rate (Hz)", format!("{:.2}", rates.0)),
        kv("output rate (Hz)", format!("{:.2}", rates.1)),
        kv("images received", st.images.to_string()),
        kv("camera_infos received", st.camera_infos.to_string()),
        kv("windows published", st.windows.to_string()),
        kv(
            "inference latency p50 (ms)",
            ms(st.inference_ms.percentile(0.5)),
        ),
        kv(
            "inference latency p95 (ms)",
            ms(st.inference_ms.percentile(0.95)),
        ),
        kv(
            "end-to-end latency p50 (ms)",
            ms(st.end_to_end_ms.percentile(0.5)),
        ),
        kv(
            "end-to-end latency p95 (ms)",
            ms(st.end_to_end_ms.percentile(0.95)),
        ),
        kv(
            "node overhead per window p50 (ms)",
            ms(st.overhead_ms.percentile(0.5)),
        ),
        kv(
            "node overhead per window p95 (ms)",
            ms(st.overhead_ms.percentile(0.95)),
        ),
        kv("image decode p50 (ms)", ms(st.decode_ms.percentile(0.5))),
        kv(
            "frame preprocessing p50 (ms)",
            ms(st.preprocess_ms.percentile(0.5)),
        ),
        kv("queue drops", st.queue_dropped.to_string()),
        kv(
            "window fill",
            format!("{}/{}", st.window_fill, st.window_size),
        ),
        kv("window resets", st.resets.to_string()),
        kv("images without camera_info", st.no_camera_info.to_string()),
        kv(
            "camera_info age (s)",
            info_age
                .map(|a| format!("{a:.1}"))
                .unwrap_or_else(|| "never received".into()),
        ),
        kv("model errors", st.model_errors.to_string()),
        kv("publish errors", st.publish_errors.to_string()),
    ];
    for (cause, n) in &st.bad_input {
        values.push(kv(&format!("bad input: {cause}"), n.to_string()));
    }
    let bad_total: u64 = st.bad_input.values().sum();
    let (level, message) = if let Some(e) = &st.worker_error {
        (DiagnosticStatus::ERROR, format!("worker stopped: {e}"))
    } else if st.images > 0 && st.camera_infos == 0 {
        (DiagnosticStatus::WARN, "camera_info missing".to_string())
    } else if st.model_errors > 0 {
        (
            DiagnosticStatus::WARN,
            format!("{} model errors", st.model_errors),
        )
    } else if bad_total > 0 {
        (
            DiagnosticStatus::WARN,
            format!("{bad_total} bad input messages"),
        )
    } else if st.images == 0 {
        (DiagnosticStatus::OK, "waiting for images".to_string())
    } else {
        (DiagnosticStatus::OK, "running".to_string())
    };
    DiagnosticArray {
        header: Header {
            stamp: Time::from_nanos(now_ns()),
            frame_id: String::new(),
        },
        status: vec![DiagnosticStatus {
            level,
            name: format!("{}: pipeline", fqn.trim_start_matches('/')),
            message,
            hardware_id: fqn.to_string(),
            values,
        }],
    }
}

fn worker(
    mut model: Box<dyn WindowModel>,
    mut s: Settings,
    out: Outputs,
    queue: Arc<Queue>,
    stats: Shared<Stats>,
    live: Arc<Live>,
    ipc_node: Option<String>,
) {
    // iceoryx2 ports are not Send, so the publisher lives on this thread.
    let mut ipc = ipc_node.and_then(|name| {
        match crate::ipc::OutputPublisher::new(crate::ipc::DEFAULT_PREFIX, &name) {
            Ok(p) => {
                tracing::info!(
                    "iceoryx2 outputs under {}/{}",
                    crate::ipc::DEFAULT_PREFIX,
                    name.trim_matches('/')
                );
                Some(p)
            }
            Err(e) => {
                tracing::error!("ipc.enable: cannot create the iceoryx2 publisher: {e:#}");
                lock(&stats).worker_error = Some(format!("iceoryx2: {e:#}"));
                None
            }
        }
    });
    let mut seen_gen = live.generation.load(Ordering::SeqCst);
    loop {
        let cfg = s.engine();
        let mut engine = match Engine::new(model.as_mut(), cfg.clone()) {
            Ok(e) => e,
            Err(e) => {
                tracing::error!("cannot start the engine: {e:#}");
                lock(&stats).worker_error = Some(format!("{e:#}"));
                // Keep draining so the reader side stays responsive until shutdown.
                while queue.pop().is_some() {}
                return;
            }
        };
        {
            let mut st = lock(&stats);
            st.window_size = cfg.window;
            st.window_fill = 0;
        }
        let mut carried = Duration::ZERO;
        let mut rebuild = false;
        loop {
            let Some(w) = queue.pop() else { return };
            let g = live.generation.load(Ordering::SeqCst);
            if g != seen_gen {
                seen_gen = g;
                let next = Settings::from_values(&lock(&live.values));
                if next.engine() != cfg {
                    tracing::info!("window settings changed: they apply from the next window");
                    rebuild = true;
                }
                s = next;
            }
            engine.set_outputs(output_set(s.publish, ipc.is_some()));
            let t0 = Instant::now();
            let resets_before = engine.resets();
            let step = engine.push(w.header, &w.rgb, &w.info);
            let fill = engine.window_len();
            let resets = engine.resets() - resets_before;
            match step {
                Ok(Step::Rejected(r)) => lock(&stats).bad(r.reason, &r.detail),
                Ok(Step::Buffered) => {
                    let pre = t0.elapsed();
                    carried += w.decode + pre;
                    lock(&stats).preprocess_ms.push(pre.as_secs_f64() * 1e3);
                }
                Ok(Step::Ran(o)) => {
                    let forward = o.latency;
                    let stamp = o.stamp;
                    let mut ipc_errors = 0;
                    if let Some(p) = ipc.as_mut() {
                        if let Err(e) = p.publish(&o) {
                            tracing::warn!("iceoryx2 publish failed: {e:#}");
                            ipc_errors = 1;
                        }
                    }
                    let errors = publish(&out, *o, s.publish) + ipc_errors;
                    let total = carried + w.decode + t0.elapsed();
                    carried = Duration::ZERO;
                    let e2e = (now_ns() - stamp.to_nanos()) as f64 / 1e6;
                    let mut st = lock(&stats);
                    st.windows += 1;
                    st.publish_errors += errors;
                    st.inference_ms.push(forward.as_secs_f64() * 1e3);
                    st.overhead_ms
                        .push(total.saturating_sub(forward).as_secs_f64() * 1e3);
                    st.end_to_end_ms.push(e2e);
                    if rebuild {
                        break;
                    }
                }
                Err(e) => lock(&stats).model_error(&e.into()),
            }
            let mut st = lock(&stats);
            st.window_fill = fill;
            st.resets += resets;
            drop(st);
            if rebuild && fill == 0 {
                break;
            }
        }
    }
}

/// The messages the engine builds: those whose topic is on, and the tracks the iceoryx2
/// `tracks` service sends.
fn output_set(on: params::Publish, ipc: bool) -> crate::pipeline::OutputSet {
    crate::pipeline::OutputSet {
        points: on.points,
        motion: on.motion,
        markers: on.tracks,
        tracks: on.track_array || ipc,
        depth: on.depth,
        tf: on.tf,
        state: on.window,
    }
}

/// Publishes one run's outputs; returns the number of failed publishes.
fn publish(out: &Outputs, o: crate::pipeline::Outputs, on: params::Publish) -> u64 {
    let mut errors = 0;
    let mut count = |r: bool| {
        if !r {
            errors += 1;
        }
    };
    if let (true, Some(m)) = (on.points, o.cloud) {
        count(out.points.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.motion, o.motion) {
        count(out.motion.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.tracks, o.markers) {
        count(out.tracks.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.track_array, o.tracks) {
        count(out.track_array.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.depth, o.depth) {
        count(out.depth.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.window, o.state) {
        count(out.window.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.tf, o.tf) {
        count(out.tf.publish(m).is_ok());
    }
    if errors > 0 {
        tracing::debug!("{errors} publishes failed");
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;

    fn launch(args: &[&str]) -> anyhow::Result<Launch> {
        let argv: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        let (_, ros) = super::super::args::split(&argv)?;
        Launch::new(ros)
    }

    #[test]
    fn default_topics_are_absolute_and_private() {
        let l = launch(&[]).unwrap();
        assert_eq!(l.id.fully_qualified(), "/dept3r");
        assert_eq!(l.topics.image, "/image");
        assert_eq!(l.topics.image_compressed, "/image/compressed");
        assert_eq!(l.topics.camera_info, "/camera_info");
        assert_eq!(l.topics.points, "/dept3r/points");
        assert_eq!(l.topics.tracks, "/dept3r/tracks");
        assert_eq!(l.topics.window, "/dept3r/window");
        assert_eq!(l.topics.tf, "/tf");
        assert_eq!(l.topics.diagnostics, "/diagnostics");
    }

    #[test]
    fn remaps_name_and_namespace() {
        let l = launch(&[
            "--ros-args",
            "-r",
            "__node:=recon",
            "-r",
            "__ns:=/cam0",
            "-r",
            "image:=/camera/image_raw",
            "-r",
            "~/points:=cloud",
            "-p",
            "window_size:=4",
        ])
        .unwrap();
        assert_eq!(l.id.fully_qualified(), "/cam0/recon");
        assert_eq!(l.topics.image, "/camera/image_raw");
        assert_eq!(l.topics.image_compressed, "/camera/image_raw/compressed");
        assert_eq!(l.topics.camera_info, "/cam0/camera_info");
        assert_eq!(l.topics.points, "/cam0/cloud");
        assert_eq!(l.topics.depth, "/cam0/recon/depth");
        assert_eq!(l.settings.window_size, 4);
        assert!(launch(&["--ros-args", "-p", "window_size:=0"]).is_err());
    }

    #[test]
    fn queue_drops_the_oldest() {
        let q = Queue::new(2);
        let w = |sec| Work {
            header: Header {
                stamp: Time { sec, nanosec: 0 },
                frame_id: String::new(),
            },
            rgb: RgbFrame {
                width: 1,
                height: 1,
                data: vec![0; 3],
            },
            info: Box::default(),
            decode: Duration::ZERO,
        };
        assert_eq!(q.push(w(1)), 0);
        assert_eq!(q.push(w(2)), 0);
        assert_eq!(q.push(w(3)), 1);
        assert_eq!(q.pop().unwrap().header.stamp.sec, 2);
        assert_eq!(q.pop().unwrap().header.stamp.sec, 3);
        q.close();
        assert!(q.pop().is_none());
    }

    #[test]
    fn diagnostics_report_causes_and_levels() {
        let mut st = Stats {
            images: 10,
            ..Default::default()
        };
        st.bad("empty image", "0x0");
        st.bad("empty image", "0x0");
        st.inference_ms.push(3.0);
        let d = diagnostics_message("/dept3r", &st, (30.0, 3.0), 0);
        let s = &d.status[0];
        assert_eq!(s.level, DiagnosticStatus::WARN);
        assert_eq!(s.message, "camera_info missing");
        let get = |k: &str| {
            s.values
                .iter()
                .find(|v| v.key == k)
                .map(|v| v.value.clone())
        };
        assert_eq!(get("bad input: empty image").as_deref(), Some("2"));
        assert_eq!(get("input rate (Hz)").as_deref(), Some("30.00"));
        assert_eq!(get("inference latency p95 (ms)").as_deref(), Some("3.00"));
        assert_eq!(get("end-to-end latency p50 (ms)").as_deref(), Some("n/a"));
    }

    #[test]
    fn type_names_split_the_package() {
        let t = type_name::<PointCloud2>();
        assert_eq!(t.dds_msg_type(), "sensor_msgs::msg::dds_::PointCloud2_");
        assert_eq!(
            type_name::<WindowState>().dds_msg_type(),
            "dept3r_msgs::msg::dds_::WindowState_"
        );
    }
}
