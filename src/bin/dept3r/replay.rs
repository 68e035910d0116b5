//! `dept3r replay IN.mcap --out OUT.mcap`: run the pipeline over a ROS 2 bag and write its
//! outputs to a new bag. Argument parsing only; the work is `dept3r::bag::replay`.

use anyhow::Context;
use dept3r::bag::replay::IpcTarget;
use dept3r::bag::{replay, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::pipeline::model::NetworkModel;
use dept3r::pipeline::{EngineConfig, MotionSource, SyncConfig, TrackMode, WindowModel};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input bag: a ROS 2 .mcap file or a rosbag2 directory holding one.
    pub input: PathBuf,
    /// Output .mcap (written to a temporary name and renamed when complete).
    #[arg(long)]
    pub out: PathBuf,
    /// Image topic (sensor_msgs/Image or CompressedImage); default: the first in the bag.
    #[arg(long)]
    pub image_topic: Option<String>,
    /// CameraInfo topic; default: the one beside the image topic, else the first.
    #[arg(long)]
    pub info_topic: Option<String>,
    /// Window size N (frames per forward pass).
    #[arg(long, default_value_t = 8)]
    pub window: usize,
    /// Run the model every K frames.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Model weights (safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Model config: a preset (vggt-1b, dept3r-1b, tiny) or a JSON file; optional for
    /// checkpoints that carry their config.
    #[arg(long)]
    pub config: Option<String>,
    /// Model input width in pixels (a multiple of 14); default: the config's img_size.
    #[arg(long)]
    pub input_width: Option<usize>,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Precision of the transformer blocks' matrix products: f32, bf16 or f16. Default: bf16 on
    /// CUDA (upstream's autocast), f32 on the CPU. On a CPU with AMX (Sapphire Rapids and
    /// later) bf16 runs them on AMX tiles, ~1.8x faster for VGGT-1B, with outputs that move by
    /// a few 1e-3 relative; without AMX bf16 and f16 run them in f32, the faster path there.
    #[arg(long)]
    pub precision: Option<dept3r::model::MatmulPrecision>,
    /// Start this many seconds after the bag's first message.
    #[arg(long)]
    pub start: Option<f64>,
    /// End this many seconds after the bag's first message.
    #[arg(long)]
    pub end: Option<f64>,
    /// Process at most this many images.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Confidence under which points are NaN and no track starts.
    #[arg(long, default_value_t = 1.5)]
    pub conf_threshold: f32,
    /// Source frame of the motion field.
    #[arg(long, value_enum, default_value_t = MotionSource::Oldest)]
    pub motion_source: MotionSource,
    /// `over-window` runs the model once per window time for full tracks (about N times slower).
    #[arg(long, value_enum, default_value_t = TrackMode::Query)]
    pub tracks: TrackMode,
    /// Grid spacing of the tracks in model-input pixels.
    #[arg(long, default_value_t = 16)]
    pub track_step: usize,
    /// Largest stamp difference (ms) for pairing an image with a CameraInfo of another stamp.
    #[arg(long, default_value_t = 20.0)]
    pub slop_ms: f64,
    /// World frame name announced on /tf.
    #[arg(long, default_value = "dept3r_world")]
    pub world_frame: String,
    /// Namespace of the output topics.
    #[arg(long, default_value = "/dept3r")]
    pub namespace: String,
    /// Largest input MCAP record in MiB (protects against corrupt length fields).
    #[arg(long, default_value_t = DEFAULT_RECORD_LENGTH_LIMIT >> 20)]
    pub record_limit_mib: usize,
    /// Also publish the outputs zero-copy over iceoryx2 as `<ipc-prefix>/NODE/{points,motion,
    /// depth,tracks}` (see `dept3r listen`).
    #[arg(long, value_name = "NODE", num_args = 0..=1, default_missing_value = "dept3r")]
    pub ipc: Option<String>,
    /// First component of the iceoryx2 service names.
    #[arg(long, default_value = dept3r::ipc::DEFAULT_PREFIX)]
    pub ipc_prefix: String,
    /// Keep the iceoryx2 publisher up this many milliseconds after the last output, so running
    /// consumers collect the last samples.
    #[arg(long, default_value_t = 1000)]
    pub ipc_linger_ms: u64,
}

/// Loads the DePT3R/VGGT model behind the pipeline's `WindowModel` trait.
fn load_model(
    weights: Option<&Path>,
    config: Option<&str>,
    input_width: Option<usize>,
    device: &str,
    precision: Option<dept3r::model::MatmulPrecision>,
) -> anyhow::Result<Box<dyn WindowModel>> {
    let device = dept3r::model::device_from_name(device)?;
    let mut model = dept3r::model::load_for_cli(weights, config, &device)?;
    model.set_matmul_precision(
        precision.unwrap_or_else(|| dept3r::model::MatmulPrecision::default_for(&device)),
    )?;
    Ok(Box::new(NetworkModel::new(model, input_width)?))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut model = load_model(
        args.weights.as_deref(),
        args.config.as_deref(),
        args.input_width,
        &args.device,
        args.precision,
    )?;
    let opts = ReplayOptions {
        image_topic: args.image_topic,
        info_topic: args.info_topic,
        start: args.start,
        end: args.end,
        max_frames: args.max_frames,
        record_length_limit: args.record_limit_mib.max(1) << 20,
        progress: true,
        namespace: args.namespace,
        engine: EngineConfig {
            window: args.window,
            stride: args.stride,
            conf_threshold: args.conf_threshold,
            motion_source: args.motion_source,
            track_mode: args.tracks,
            world_frame: args.world_frame,
            track_step: args.track_step,
            ..EngineConfig::default()
        },
        sync: SyncConfig {
            slop_ns: (args.slop_ms.max(0.0) * 1e6) as i64,
            ..SyncConfig::default()
        },
        ipc: args.ipc.map(|node| IpcTarget {
            prefix: args.ipc_prefix,
            node,
            linger: std::time::Duration::from_millis(args.ipc_linger_ms),
        }),
        ..ReplayOptions::default()
    };
    let summary = replay(&args.input, &args.out, model.as_mut(), &opts)
        .with_context(|| format!("replay of {} failed", args.input.display()))?;
    eprint!("{summary}");
    Ok(())
}
