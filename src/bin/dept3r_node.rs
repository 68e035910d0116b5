//! `dept3r_node`: the ROS 2 node. `ros2 run dept3r dept3r_node [--ros-args ...]`.
//!
//! Only ROS arguments are taken (`--ros-args -r from:=to -p name:=value --params-file F
//! --log-level L`); see `dept3r::ros`. SIGINT/SIGTERM stop it cleanly; a second one exits at
//! once.

#[cfg(feature = "ros")]
use dept3r::ros::{args, dds::DdsEnv, node};
#[cfg(feature = "ros")]
use std::sync::atomic::AtomicBool;
#[cfg(feature = "ros")]
use std::sync::Arc;

#[cfg(feature = "ros")]
const HELP: &str = "\
dept3r_node: dense 3D reconstruction and point tracking as a ROS 2 node

usage: dept3r_node [--ros-args [-r from:=to] [-p name:=value] [--params-file FILE]
                   [--log-level LEVEL] [--]]

Subscribes image (sensor_msgs/Image; or <image>/compressed with -p image_transport:=compressed)
and camera_info (sensor_msgs/CameraInfo, beside the image topic). Serves ~/reset
(std_srvs/Trigger); with -p lifecycle:=true a managed node (ros2 lifecycle). Environment: ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE,
ROS_LOCALHOST_ONLY.
";

#[cfg(feature = "ros")]
fn main() {
    dept3r::model::tune_allocator();
    dept3r::model::pin_thread_count();
    std::process::exit(match real_main() {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("dept3r_node: error: {e:#}");
            1
        }
    })
}

#[cfg(feature = "ros")]
fn real_main() -> anyhow::Result<()> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let (user, ros) = args::split(&argv)?;
    if user.iter().any(|a| a == "-h" || a == "--help") {
        print!("{HELP}");
        println!("\nPublishes:");
        for t in dept3r::pipeline::topics::OutputTopic::ALL {
            println!("  {:<24} {}", t.name(), t.type_name());
        }
        println!("\nParameters (ros2 param list /dept3r for all):");
        for d in dept3r::ros::params::declarations() {
            println!("  {:<24} {:?}  {}", d.name, d.default, d.description);
        }
        return Ok(());
    }
    if let Some(a) = user.first() {
        anyhow::bail!("unexpected argument {a:?}: dept3r_node takes only --ros-args (see --help)");
    }
    let filter = match &ros.log_level {
        Some(l) => tracing_subscriber::EnvFilter::new(l),
        None => tracing_subscriber::EnvFilter::try_from_default_env()
            .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
    };
    {
        use tracing_subscriber::prelude::*;
        // Every record goes to stderr and, once the node exists, to /rosout.
        tracing_subscriber::registry()
            .with(filter)
            .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr))
            .with(dept3r::ros::rosout::RosoutLayer)
            .init();
    }

    let env = DdsEnv::from_env()?;
    let launch = node::Launch::new(ros)?;
    let s = launch.settings.clone();
    // Called at configure: at once without lifecycle, on `ros2 lifecycle set ... configure`
    // with it (a cleanup unloads the model, the next configure loads it again).
    let load: node::ModelLoader = Box::new(move || {
        let device = dept3r::model::device_from_name(&s.device)?;
        let weights = s.model_weights.as_deref().map(std::path::Path::new);
        let mut net = dept3r::model::load_for_cli(weights, s.model_config.as_deref(), &device)?;
        let precision = s
            .model_precision
            .unwrap_or_else(|| dept3r::model::MatmulPrecision::default_for(&device));
        net.set_matmul_precision(precision)?;
        let mut model = dept3r::pipeline::model::NetworkModel::new(net, s.model_input_width)?;
        model.set_track_chunk(Some(s.track_chunk).filter(|c| *c > 0));
        Ok(Box::new(model) as Box<dyn dept3r::pipeline::WindowModel>)
    });

    let shutdown = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // A second signal while shutting down exits at once.
        signal_hook::flag::register_conditional_shutdown(sig, 130, shutdown.clone())?;
        signal_hook::flag::register(sig, shutdown.clone())?;
    }
    node::run_with_loader(&launch, &env, load, shutdown)?;
    Ok(())
}

/// A build without the `ros` feature has no node; saying so beats a missing binary that ROS
/// packaging (cargo-ament-build installs every binary of the manifest) would trip over.
#[cfg(not(feature = "ros"))]
fn main() {
    eprintln!(
        "dept3r_node: this build has no ROS 2 support; rebuild with the `ros` feature (on by \
         default)"
    );
    std::process::exit(2);
}
