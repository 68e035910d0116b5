//! The `dept3r_node` runtime: DDS reading on the calling thread, the model on a worker thread,
//! a bounded latest-wins queue between them, `/diagnostics` at 1 Hz, parameter services on a
//! spinner thread, and a clean shutdown when the `shutdown` flag is raised.
//!
//! Threads:
//! - **reader** (the caller of [`run`], [`io`]): waits on the input subscriptions with mio,
//!   decodes images, pairs them with CameraInfo and queues the pairs. It never waits on
//!   inference: when the queue is full the oldest pair is dropped and counted. It also
//!   publishes diagnostics ([`diagnostics`]).
//! - **worker** ([`worker`]): owns the model and the [`Engine`](crate::pipeline::engine::Engine);
//!   preprocesses, runs the model, publishes.
//! - **spinner**: ros2-client's parameter services (`ros2 param`) and graph events.

mod diagnostics;
mod io;
mod launch;
mod worker;

pub use diagnostics::{diagnostics_message, Recent, Stats};
pub use io::{large_qos, output_qos, reliable_qos, sensor_qos, type_name};
pub use launch::{Launch, Topics, DEFAULT_NAME, DEFAULT_NAMESPACE};

use super::dds::DdsEnv;
use super::params::{self, Change};
use crate::pipeline::WindowModel;
use anyhow::anyhow;
use ros2_client::{Context, Node, NodeName, NodeOptions};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;
use worker::{Live, Queue};

type Shared<T> = Arc<Mutex<T>>;

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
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
        .enable_rosout(true)
        .start_parameter_services(true);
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
    let fqn = launch.id.fully_qualified();
    let ipc_node = s.ipc_enable.then(|| fqn.clone());
    let t = &launch.topics;
    let context = env.context()?;
    let live = Arc::new(Live {
        values: Mutex::new(launch.values.clone()),
        generation: AtomicU64::new(0),
    });
    let mut node = create_node(&context, launch, live.clone())?;

    let outputs = io::Outputs::new(&mut node, t, &s)?;
    let diagnostics = io::diagnostics_publisher(&mut node, t)?;
    let limits =
        crate::pipeline::ImageLimits::for_model(model.input_width(), s.engine().max_height);
    let mut reader = io::Reader::new(&mut node, t, &s, limits)?;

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
    let worker = worker::spawn(
        model,
        s.clone(),
        outputs,
        queue.clone(),
        stats.clone(),
        live,
        ipc_node,
    )?;

    tracing::info!(
        "node {} on domain {}: image {} camera_info {}{} -> {}, {}, {}, {}, {}, {}, {}",
        fqn,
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
        t.track_markers,
        t.depth,
        t.window_state,
        t.tf
    );

    io::read_until_shutdown(
        &mut reader,
        &diagnostics,
        t,
        &fqn,
        &stats,
        &queue,
        &shutdown,
    )?;

    tracing::info!("shutting down: finishing the window in flight, abandoning queued frames");
    queue.close();
    if worker.join().is_err() {
        tracing::error!("worker thread panicked");
    }
    node.stop_spinner();
    let _ = spin_thread.join();
    let stats = lock(&stats).clone();
    drop(reader);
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
    Ok(Summary { fqn, stats })
}
