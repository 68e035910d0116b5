//! The `dept3r_node` runtime: DDS reading and the node's services on the calling thread, the
//! model on a worker thread, a bounded latest-wins queue between them, `/diagnostics` at 1 Hz,
//! and a clean shutdown when the `shutdown` flag is raised.
//!
//! Threads:
//! - **reader** (the caller of [`run`], [`io`]): waits on the input subscriptions with mio,
//!   decodes images, pairs them with CameraInfo and queues the pairs. It never waits on
//!   inference: when the queue is full the oldest pair is dropped and counted. It also
//!   publishes diagnostics ([`diagnostics`]).
//! - **worker** ([`worker`]): owns the model and the [`Engine`](crate::pipeline::engine::Engine);
//!   preprocesses, runs the model, publishes.
//! - **spinner**: ros2-client's graph events and discovery info.
//!
//! The reader thread also answers the node's services ([`services`]: `~/reset`, the
//! lifecycle ones; [`param_services`]: `ros2 param`) and follows `/clock` with `use_sim_time`. Without `lifecycle` the node
//! configures and activates itself at start; with it, it waits unconfigured for
//! `ros2 lifecycle set`.

mod control;
mod diagnostics;
mod io;
mod launch;
pub mod lifecycle;
mod param_services;
mod services;
mod worker;

pub use diagnostics::{diagnostics_message, Recent, Stats};
pub use io::{large_qos, output_qos, reliable_qos, sensor_qos, type_name};
pub use launch::{Launch, Topics, DEFAULT_NAME, DEFAULT_NAMESPACE};

use super::dds::DdsEnv;
use super::params::{self, Change};
use crate::pipeline::WindowModel;
use anyhow::anyhow;
use ros2_client::{Context, Node, NodeName, NodeOptions};
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;
use worker::Live;

/// Loads the model; `configure` calls it (once at start without lifecycle).
pub type ModelLoader = Box<dyn FnMut() -> anyhow::Result<Box<dyn WindowModel>> + Send>;

type Shared<T> = Arc<Mutex<T>>;

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Whether the node's time is `/clock` (`use_sim_time`); one node per process.
static SIM_TIME: AtomicBool = AtomicBool::new(false);
/// The latest `/clock`, nanoseconds (0 until one arrives, as rclcpp's sim time).
static SIM_NOW_NS: AtomicI64 = AtomicI64::new(0);

/// The node's time, in nanoseconds since the epoch: `/clock` with `use_sim_time`, else the
/// system clock. Every time the node reports (diagnostics and log stamps, end-to-end latency,
/// transition events) is read here.
pub(crate) fn now_ns() -> i64 {
    if SIM_TIME.load(Ordering::Relaxed) {
        return SIM_NOW_NS.load(Ordering::Relaxed);
    }
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

fn set_sim_time(ns: i64) {
    SIM_NOW_NS.store(ns, Ordering::Relaxed);
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Summary {
    pub fqn: String,
    pub stats: Stats,
}

/// Creates the ROS node with the declared parameters and the validation that `ros2 param set`
/// goes through; accepted values are stored in `live` for the worker.
fn create_node(context: &Context, launch: &Launch, live: Arc<Live>) -> anyhow::Result<Node> {
    let mut opts = NodeOptions::new()
        // /rosout is written by crate::ros::rosout, the parameter services by
        // param_services (with descriptors), both on the node's own terms.
        .enable_rosout(false)
        .start_parameter_services(false);
    for (name, v) in &launch.values {
        opts = opts.declare_parameter(name, v.clone());
    }
    // ros2-client runs the validator on the declared values at node creation too; start-up
    // parameters are refused only after that.
    let started = Arc::new(AtomicBool::new(false));
    let started_v = started.clone();
    let started_a = started.clone();
    let opts = opts
        .parameter_validator(Box::new(move |name, value| {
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
            lock(&live.values).insert(name.to_string(), v);
            live.generation.fetch_add(1, Ordering::SeqCst);
            if started_a.load(Ordering::SeqCst) {
                tracing::info!("parameter {name} set to {value:?}");
            }
            Ok(())
        }));
    let node_name = NodeName::new(&launch.id.namespace, &launch.id.name)
        .map_err(|e| anyhow!("node name {}: {e:?}", launch.id.fully_qualified()))?;
    let node = context
        .new_node(node_name, opts)
        .map_err(|e| anyhow!("cannot create node {}: {e:?}", launch.id.fully_qualified()))?;
    started.store(true, Ordering::SeqCst);
    Ok(node)
}

/// Runs the node until `shutdown` is set with `model` (which a lifecycle `cleanup` unloads
/// for good: a second `configure` fails). [`run_with_loader`] reloads instead.
pub fn run(
    launch: &Launch,
    env: &DdsEnv,
    model: Box<dyn WindowModel>,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<Summary> {
    let mut model = Some(model);
    let loader: ModelLoader = Box::new(move || {
        model.take().ok_or_else(|| {
            anyhow!("the model given to this node was unloaded by cleanup; restart the node")
        })
    });
    run_with_loader(launch, env, loader, shutdown)
}

/// Runs the node until `shutdown` is set; `load` gives the model at each `configure`.
pub fn run_with_loader(
    launch: &Launch,
    env: &DdsEnv,
    load: ModelLoader,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<Summary> {
    for w in &env.warnings {
        tracing::warn!("{w}");
    }
    for i in &launch.ros.ignored {
        tracing::warn!("--ros-args {i} is not supported and is ignored");
    }
    let s = launch.settings.clone();
    SIM_TIME.store(s.use_sim_time, Ordering::Relaxed);
    let fqn = launch.id.fully_qualified();
    let ipc_node = s.ipc_enable.then(|| fqn.clone());
    let t = &launch.topics;
    let context = env.context()?;
    let live = Arc::new(Live::new(launch.values.clone()));
    let mut node = create_node(&context, launch, live.clone())?;
    super::rosout::attach(&mut node, &context)?;

    let diagnostics = io::diagnostics_publisher(&mut node, t)?;
    // The model's limits replace these at configure, before any image is decoded.
    let mut reader = io::Reader::new(
        &mut node,
        t,
        &s,
        Default::default(),
        live.static_tree.clone(),
    )?;
    let mut services = services::Services::new(&mut node, &fqn, &t.reset, s.lifecycle)?;
    let mut param_services = param_services::ParamServices::new(&mut node, &fqn)?;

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
    let mut control = control::Control::new(load, t.clone(), stats.clone(), live, ipc_node);

    tracing::info!(
        "node {} on domain {}: image {} ({} transport) camera_info {} -> {}, {}, {}, {}, {}, \
         {}, {}; services {}{}{}",
        fqn,
        env.domain_id,
        match s.image_transport {
            params::ImageTransport::Raw => &t.image,
            params::ImageTransport::Compressed => &t.image_compressed,
        },
        s.image_transport.name(),
        t.camera_info,
        t.points,
        t.motion,
        t.tracks,
        t.track_markers,
        t.depth,
        t.window_state,
        t.tf,
        t.reset,
        if s.lifecycle {
            format!(", {fqn}/change_state, ... (lifecycle: unconfigured)")
        } else {
            String::new()
        },
        if s.use_sim_time {
            "; time from /clock"
        } else {
            ""
        },
    );
    let result = if s.lifecycle {
        Ok(())
    } else {
        // An unmanaged node is configured and active from the start, as before lifecycle
        // support; a model that does not load is a start-up error.
        control
            .configure(&mut node)
            .and_then(|()| control.activate())
            .map(|()| control.set_state(lifecycle::state::ACTIVE))
    };
    let result = result.and_then(|()| {
        read_until_shutdown(
            &mut reader,
            &mut services,
            &mut param_services,
            &mut control,
            &mut node,
            &diagnostics,
            t,
            &fqn,
            &stats,
            &shutdown,
        )
    });

    tracing::info!("shutting down: finishing the window in flight, abandoning queued frames");
    drop(control);
    node.stop_spinner();
    let _ = spin_thread.join();
    let stats = lock(&stats).clone();
    super::rosout::detach();
    drop(services);
    drop(param_services);
    drop(reader);
    drop(diagnostics);
    drop(node);
    drop(context);
    result?;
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
    Ok(Summary { fqn, stats })
}

/// Reads input and answers services until `shutdown` is set, publishing `/diagnostics` at
/// 1 Hz. Never waits on the worker.
#[allow(clippy::too_many_arguments)]
fn read_until_shutdown(
    reader: &mut io::Reader,
    services: &mut services::Services,
    param_services: &mut param_services::ParamServices,
    control: &mut control::Control,
    node: &mut Node,
    diagnostics: &ros2_client::Publisher<crate::msgs::diagnostic::DiagnosticArray>,
    t: &Topics,
    fqn: &str,
    stats: &Shared<Stats>,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    use anyhow::Context as _;
    use ros2_client::dds::rustdds::mio1;
    let mut poll = mio1::Poll::new()?;
    let mut events = mio1::Events::with_capacity(32);
    io::register(&poll, reader)?;
    services.register(&poll)?;
    param_services.register(&poll)?;
    let mut clock = diagnostics::DiagnosticsClock::new();
    while !shutdown.load(Ordering::SeqCst) {
        if let Err(e) = poll.poll(&mut events, Some(clock.wait())) {
            if e.kind() != std::io::ErrorKind::Interrupted {
                return Err(e).context("waiting on the input subscriptions");
            }
        }
        reader.follow_clock();
        reader.follow_tf_static(stats);
        services.serve(control, node);
        param_services.serve(node);
        if let Some(l) = control.take_limits() {
            reader.set_limits(l);
        }
        reader.drain(t, stats, control.queue());
        let msg = clock.due(fqn, &lock(stats));
        if let Some(msg) = msg {
            if diagnostics.publish(msg).is_err() {
                lock(stats).publish_errors += 1;
            }
        }
    }
    Ok(())
}
