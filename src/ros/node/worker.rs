//! The worker thread: owns the model and the [`Engine`], takes paired frames from a bounded
//! latest-wins [`Queue`], runs the model and publishes. Live parameter changes reach it through
//! [`Live`] and apply from the next window.

use super::diagnostics::Stats;
use super::io::Outputs;
use super::{lock, now_ns, Shared};
use crate::msgs::sensor::CameraInfo;
use crate::msgs::Header;
use crate::pipeline::depth_scale::DepthImage;
use crate::pipeline::engine::{Engine, Rejected, Step};
use crate::pipeline::image::RgbFrame;
use crate::pipeline::world::static_tf::StaticTree;
use crate::pipeline::world::{BaseChain, World};
use crate::pipeline::WindowModel;
use crate::ros::params::{self, Settings};
use ros2_client::ParameterValue;
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// One paired frame for the worker.
pub(super) struct Work {
    pub(super) header: Header,
    pub(super) rgb: RgbFrame,
    pub(super) info: Box<CameraInfo>,
    /// Reader-side cost (decode, pairing), counted into the window overhead.
    pub(super) decode: Duration,
}

/// A bounded queue that drops its oldest entry when full, with the depth images that came
/// in beside the frames (taken by the worker before each frame).
pub(super) struct Queue {
    items: Mutex<(VecDeque<Work>, bool)>,
    depth: Mutex<VecDeque<DepthImage>>,
    ready: Condvar,
    cap: usize,
}

/// Depth images waiting for the worker; beyond, the oldest is dropped.
const DEPTH_WAITING: usize = 16;

/// Drop reason of a depth image the worker did not get to.
pub(super) const DEPTH_QUEUE_FULL: &str = "depth queue full";

impl Queue {
    pub(super) fn new(cap: usize) -> Self {
        Queue {
            items: Mutex::new((VecDeque::new(), false)),
            depth: Mutex::new(VecDeque::new()),
            ready: Condvar::new(),
            cap: cap.max(1),
        }
    }

    /// Returns how many entries were dropped to make room.
    pub(super) fn push(&self, w: Work) -> u64 {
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

    /// Queues a depth image; returns the one dropped to make room.
    pub(super) fn push_depth(&self, d: DepthImage) -> Option<Rejected> {
        let mut g = lock(&self.depth);
        g.push_back(d);
        (g.len() > DEPTH_WAITING)
            .then(|| g.pop_front())
            .flatten()
            .map(|old| Rejected {
                reason: DEPTH_QUEUE_FULL,
                detail: format!("depth stamped {:?} not taken in time", old.stamp),
            })
    }

    /// The queued depth images, oldest first.
    pub(super) fn take_depth(&self) -> Vec<DepthImage> {
        lock(&self.depth).drain(..).collect()
    }

    /// The next entry; `None` once closed (queued work is abandoned).
    pub(super) fn pop(&self) -> Option<Work> {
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

    /// Drops every queued entry; returns how many.
    pub(super) fn clear(&self) -> usize {
        let mut g = lock(&self.items);
        let n = g.0.len();
        g.0.clear();
        n
    }

    pub(super) fn close(&self) {
        lock(&self.items).1 = true;
        self.ready.notify_all();
    }
}

/// The live-changeable parameters, as last set, and the requests of the services.
pub(super) struct Live {
    pub(super) values: Mutex<BTreeMap<String, ParameterValue>>,
    pub(super) generation: AtomicU64,
    /// Outputs are published only while set (the lifecycle's active state).
    pub(super) active: AtomicBool,
    /// Set by `~/reset`: the worker empties the window before its next frame.
    pub(super) reset: AtomicBool,
    /// What `/tf_static` said (with a `base_frame`), filled by the reader.
    pub(super) static_tree: Shared<StaticTree>,
}

impl Live {
    pub(super) fn new(values: BTreeMap<String, ParameterValue>) -> Self {
        Live {
            values: Mutex::new(values),
            generation: AtomicU64::new(0),
            active: AtomicBool::new(false),
            reset: AtomicBool::new(false),
            static_tree: Default::default(),
        }
    }
}

/// Starts [`worker`] on its own thread. A panic in the pipeline does not take the node down
/// silently: it is logged, reported in `/diagnostics`, and the queue keeps being drained.
pub(super) fn spawn(
    model: Box<dyn WindowModel>,
    s: Settings,
    outputs: Outputs,
    queue: Arc<Queue>,
    stats: Shared<Stats>,
    live: Arc<Live>,
    ipc_node: Option<String>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("dept3r-worker".into())
        .spawn(move || {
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
        })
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
    // The odometry frame, path and map outlive engines rebuilt for new settings.
    let mut world: Option<World> = None;
    loop {
        let cfg = s.engine();
        let mut engine = match Engine::new(model.as_mut(), cfg.clone()) {
            Ok(mut e) => {
                if let Some(w) = world.take() {
                    e.set_world(w);
                }
                e
            }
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
            if live.reset.swap(false, Ordering::SeqCst) {
                engine.reset();
                carried = Duration::ZERO;
                tracing::info!("reset: window emptied, a new segment starts");
            }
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
            follow_base_chain(&mut engine, &w.header.frame_id, &live, &stats);
            for d in queue.take_depth() {
                for r in engine.push_depth(d) {
                    lock(&stats).bad(r.reason, &r.detail);
                }
            }
            let t0 = Instant::now();
            let resets_before = engine.resets();
            let step = engine.push(w.header, &w.rgb, &w.info);
            let fill = engine.window_len();
            let resets = engine.resets() - resets_before;
            match step {
                Ok(Step::Rejected(r) | Step::RunDropped(r)) => {
                    lock(&stats).bad(r.reason, &r.detail)
                }
                Ok(Step::Buffered) => {
                    let pre = t0.elapsed();
                    carried += w.decode + pre;
                    lock(&stats).preprocess_ms.push(pre.as_secs_f64() * 1e3);
                }
                Ok(Step::Ran(o)) => {
                    let forward = o.latency;
                    let link = o.link.clone();
                    let stamp = o.stamp;
                    let mut ipc_errors = 0;
                    let active = live.active.load(Ordering::SeqCst);
                    if let Some(p) = ipc.as_mut().filter(|_| active) {
                        if let Err(e) = p.publish(&o) {
                            tracing::warn!("iceoryx2 publish failed: {e:#}");
                            ipc_errors = 1;
                        }
                    }
                    // A window in flight when the node was deactivated is not published.
                    let errors = if active {
                        publish(&out, *o, s.publish) + ipc_errors
                    } else {
                        0
                    };
                    let total = carried + w.decode + t0.elapsed();
                    carried = Duration::ZERO;
                    let e2e = (now_ns() - stamp.to_nanos()) as f64 / 1e6;
                    let mut st = lock(&stats);
                    st.windows += u64::from(active);
                    if link.new_segment {
                        st.segments += 1;
                        st.last_segment_reason = link.reason;
                    }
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
        world = Some(engine.into_world());
    }
}

/// With a `base_frame`: hands the engine the static chain from it to `image_frame` as
/// `/tf_static` has it, or none while it is missing (warned once per distinct reason).
fn follow_base_chain(engine: &mut Engine, image_frame: &str, live: &Live, stats: &Shared<Stats>) {
    use super::diagnostics::BaseChainState;
    let base = engine.config().world.base_frame.clone();
    if base.is_empty() || image_frame.is_empty() {
        return;
    }
    let chain = lock(&live.static_tree).chain(&base, image_frame);
    let state = match chain {
        Ok(iso) => {
            engine.world_mut().set_base(Some(BaseChain {
                image_frame: image_frame.to_string(),
                base_from_camera: iso,
            }));
            BaseChainState::Known(format!("{base} -> {image_frame}"))
        }
        Err(e) => {
            engine.world_mut().set_base(None);
            BaseChainState::Waiting(e.to_string())
        }
    };
    let mut st = lock(stats);
    if st.base_chain.as_ref() != Some(&state) {
        match &state {
            BaseChainState::Waiting(why) => tracing::warn!(
                "{why}: odom -> {base} is not published until /tf_static gives the chain"
            ),
            BaseChainState::Known(c) => tracing::info!("static chain {c} read off /tf_static"),
        }
        st.base_chain = Some(state);
    }
}

/// The messages the engine builds: those whose topic is on, and the tracks the iceoryx2
/// `tracks` service sends.
fn output_set(on: params::Publish, ipc: bool) -> crate::pipeline::OutputSet {
    crate::pipeline::OutputSet {
        points: on.points,
        motion: on.motion,
        markers: on.track_markers,
        tracks: on.tracks || ipc,
        depth: on.depth,
        tf: on.tf,
        state: on.window_state,
        odom: on.odom,
        path: on.path,
        map: on.map,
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
    if let (true, Some(m)) = (on.tracks, o.tracks) {
        count(out.tracks.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.track_markers, o.markers) {
        count(out.track_markers.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.depth, o.depth) {
        count(out.depth.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.window_state, o.state) {
        count(out.window_state.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.tf, o.tf) {
        count(out.tf.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.odom, o.odom) {
        count(out.odom.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.path, o.path) {
        count(out.path.publish(m).is_ok());
    }
    if let (true, Some(m)) = (on.map, o.map) {
        count(out.map.publish(m).is_ok());
    }
    if errors > 0 {
        tracing::debug!("{errors} publishes failed");
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::Time;

    /// A live change of the window settings rebuilds the engine (as the worker loop does, from
    /// the settings' `engine()`); the new engine's tracks never take an id the old one gave.
    #[test]
    fn a_parameter_change_does_not_reuse_track_ids() {
        use crate::pipeline::test_model::PlaneModel;
        let ids = |model: &mut PlaneModel, s: &Settings| {
            let mut engine = Engine::new(model, s.engine()).unwrap();
            let mut ids = std::collections::BTreeSet::new();
            for sec in 0..4 {
                let header = Header {
                    stamp: Time { sec, nanosec: 0 },
                    frame_id: "cam".into(),
                };
                let rgb = RgbFrame {
                    width: 28,
                    height: 28,
                    data: vec![128; 28 * 28 * 3],
                };
                let info = CameraInfo::centred(Default::default(), 28, 28, 20.0);
                if let Ok(Step::Ran(o)) = engine.push(header, &rgb, &info) {
                    ids.extend(o.tracks.unwrap().tracks.iter().map(|t| t.id));
                }
            }
            ids
        };
        let mut model = PlaneModel::new(28);
        let before = Settings {
            window_size: 2,
            track_step: 7,
            ..Settings::default()
        };
        let a = ids(&mut model, &before);
        let after = Settings {
            window_size: 3,
            ..before.clone()
        };
        assert_ne!(after.engine(), before.engine(), "a change that rebuilds");
        let b = ids(&mut model, &after);
        assert!(!a.is_empty() && !b.is_empty());
        assert!(a.is_disjoint(&b), "ids reused: {:?}", a.intersection(&b));
        // The same settings again (a second rebuild) still give new ids.
        assert!(ids(&mut model, &before).is_disjoint(&a));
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
}
