//! `dept3r replay IN --out OUT`: run the pipeline over a ROS 2 bag (an `.mcap` or `.db3`
//! file, or a rosbag2 directory) and write its outputs to a new bag (`OUT.mcap`, or the rosbag2
//! directory `OUT`). Argument parsing only; the work is `dept3r::bag::replay`.
//!
//! A flag that sets what a `dept3r_node` parameter sets is that parameter's name in kebab case
//! (dots and underscores become `-`: `model.input_width` is `--model-input-width`), in the
//! same unit, with the same default (both come from the pipeline's `Default` impls).

use anyhow::Context;
#[cfg(feature = "ipc")]
use dept3r::bag::replay::IpcTarget;
use dept3r::bag::{replay, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::pipeline::engine::DEFAULT_DEVICE;
use dept3r::pipeline::model::NetworkModel;
use dept3r::pipeline::topics::default_node_fqn;
use dept3r::pipeline::world::WorldConfig;
use dept3r::pipeline::{
    EngineConfig, MotionSource, RectifyMode, SyncConfig, TrackMode, TrackSource, WindowModel,
};
use dept3r::ranges;

use std::path::{Path, PathBuf};

use crate::signals::Signals;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input bag: a rosbag2 directory (metadata.yaml with .mcap or sqlite3 .db3 storage, split
    /// into several files or not), or a single .mcap or .db3 file.
    pub input: PathBuf,
    /// Output: a path ending in .mcap is that single file; any other path is a rosbag2
    /// directory (OUT/OUT_0.mcap + OUT/metadata.yaml), which must be new or empty. Either is
    /// built under a temporary name and renamed when complete.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the input images the model used (as read, on their own topic) and the
    /// CameraInfo each was paired with, so Foxglove or RViz show inputs beside outputs.
    #[arg(long)]
    pub with_inputs: bool,
    /// Image topic (sensor_msgs/Image or CompressedImage); default: the first in the bag.
    #[arg(long)]
    pub image_topic: Option<String>,
    /// CameraInfo topic; default: the one beside the image topic, else the first.
    #[arg(long)]
    pub info_topic: Option<String>,
    /// Depth topic (sensor_msgs/Image 16UC1 in mm or 32FC1 in m, registered to the image, of
    /// its size or an integer multiple): each run is scaled to metres by the median ratio of
    /// measured to predicted depth, and WindowState says SCALE_METRIC.
    #[arg(long)]
    pub depth_topic: Option<String>,
    /// Window size N (frames per forward pass), 2..=64.
    #[arg(long, default_value_t = EngineConfig::default().window,
          value_parser = |s: &str| ranges::WINDOW.parse_usize(s))]
    pub window_size: usize,
    /// Run the model every K frames, 1..=64.
    #[arg(long, default_value_t = EngineConfig::default().stride,
          value_parser = |s: &str| ranges::STRIDE.parse_usize(s))]
    pub stride: usize,
    /// Model weights (safetensors). `--weights`, as in `dept3r infer`, is accepted too.
    #[arg(long, alias = "weights")]
    pub model_weights: Option<PathBuf>,
    /// Model config: a preset (vggt-1b, dept3r-1b, tiny) or a JSON file; optional for
    /// checkpoints that carry their config. `--config` is accepted too.
    #[arg(long, alias = "config")]
    pub model_config: Option<String>,
    /// Model input width in pixels, a multiple of 14 in 14..=1036 (twice VGGT's training
    /// size); default: the config's img_size. `--input-width` is accepted too.
    #[arg(long, alias = "input-width", value_parser = |s: &str| ranges::INPUT_WIDTH.parse_usize(s))]
    pub model_input_width: Option<usize>,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = DEFAULT_DEVICE)]
    pub device: String,
    /// Precision of the transformer blocks' matrix products: f32, bf16 or f16. Default: bf16 on
    /// CUDA (upstream's autocast), f32 on the CPU. On a CPU with AMX (Sapphire Rapids and
    /// later) bf16 runs them on AMX tiles, ~1.8x faster for VGGT-1B, with outputs that move by
    /// a few 1e-3 relative; without AMX bf16 and f16 run them in f32, the faster path there.
    /// `--precision` is accepted too.
    #[arg(long, alias = "precision")]
    pub model_precision: Option<dept3r::model::MatmulPrecision>,
    /// Start this many seconds after the bag's first message (finite, 0..=1e9).
    #[arg(long, value_parser = |s: &str| ranges::BAG_OFFSET_S.parse(s))]
    pub start: Option<f64>,
    /// End this many seconds after the bag's first message (finite, 0..=1e9).
    #[arg(long, value_parser = |s: &str| ranges::BAG_OFFSET_S.parse(s))]
    pub end: Option<f64>,
    /// Process at most this many images (at least 1).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub max_frames: Option<usize>,
    /// Which pixels are confident; the rest are NaN in the clouds, motion and depth and start
    /// no track: an absolute confidence (`1.5`; finite, 0..=1e6) or `qQ`, a per-frame quantile
    /// (`q0.5` drops each frame's least confident half; Q in 0..=1). `--conf-threshold` is
    /// accepted too.
    #[arg(long, alias = "conf-threshold", default_value_t = EngineConfig::default().conf_threshold)]
    pub confidence_threshold: dept3r::pipeline::ConfidenceFilter,
    /// Source frame of the motion field.
    #[arg(long, value_enum, default_value_t = EngineConfig::default().motion_source)]
    pub motion_source: MotionSource,
    /// `over_window` runs the model once per window time for full tracks (about N times slower).
    #[arg(long, value_enum, default_value_t = EngineConfig::default().track_mode)]
    pub track_mode: TrackMode,
    /// Where tracks come from: `tracker` (the track head, models with VGGT's track_head.*:
    /// positions at every window time with visibility), `motion` (the motion head) or `auto`
    /// (the motion head when there is one, else the track head).
    #[arg(long, value_enum, default_value_t = EngineConfig::default().track_source)]
    pub track_source: TrackSource,
    /// Queries per track-head run. The tracker's space attention mixes the tracks of one run,
    /// so a chunk smaller than the grid changes the tracks (upstream's exactly when the whole
    /// grid fits in one). Default: as many as fit a 4 GiB activation budget.
    #[arg(long, value_parser = |s: &str| ranges::TRACK_CHUNK.parse_usize(s))]
    pub track_chunk: Option<usize>,
    /// Grid spacing of the tracks in model-input pixels, 1..=1036.
    #[arg(long, default_value_t = EngineConfig::default().track_step,
          value_parser = |s: &str| ranges::TRACK_STEP.parse_usize(s))]
    pub track_step: usize,
    /// Largest stamp difference, in seconds, for pairing an image with a CameraInfo of another
    /// stamp (finite, 0..=10).
    #[arg(long, default_value_t = SyncConfig::default().slop_ns as f64 / 1e9,
          value_parser = |s: &str| ranges::SYNC_SLOP_S.parse(s))]
    pub sync_slop: f64,
    /// Largest stamp difference, in seconds, between an image and the latest camera_info it
    /// falls back to when none is within the slop; further, the image is dropped as stale
    /// (finite, 0..=86400).
    #[arg(long, default_value_t = SyncConfig::default().info_max_age_ns as f64 / 1e9,
          value_parser = |s: &str| ranges::INFO_MAX_AGE_S.parse(s))]
    pub info_max_age: f64,
    /// Undistort each image by its camera_info (D, R, P) before preprocessing: `auto` when D
    /// has a non-zero coefficient, `on` always, `off` for images that are already rectified.
    #[arg(long, value_enum, default_value_t = RectifyMode::default())]
    pub rectify: RectifyMode,
    /// Frame of /dept3r/window_state's per-run world (the window's oldest camera).
    #[arg(long, default_value_t = EngineConfig::default().world_frame)]
    pub world_frame: String,
    /// Persistent odometry frame of /dept3r/odom, /dept3r/path, /dept3r/map; /tf holds
    /// <image frame> -> it.
    #[arg(long, default_value_t = WorldConfig::default().odom_frame)]
    pub odom_frame: String,
    /// Poses /dept3r/path keeps, 1..=1000000.
    #[arg(long, default_value_t = WorldConfig::default().path_max_poses,
          value_parser = |s: &str| ranges::PATH_POSES.parse_usize(s))]
    pub path_max_poses: usize,
    /// Voxel edge of /dept3r/map in odometry units.
    #[arg(long, default_value_t = WorldConfig::default().map_voxel_size,
          value_parser = |s: &str| ranges::MAP_VOXEL.parse(s))]
    pub map_voxel_size: f64,
    /// Points /dept3r/map keeps, 1..=10000000.
    #[arg(long, default_value_t = WorldConfig::default().map_max_points,
          value_parser = |s: &str| ranges::MAP_POINTS.parse_usize(s))]
    pub map_max_points: usize,
    /// Largest /dept3r/map rate, Hz of image stamps.
    #[arg(long, default_value_t = WorldConfig::default().map_rate,
          value_parser = |s: &str| ranges::MAP_RATE.parse(s))]
    pub map_rate: f64,
    /// Node name the output topics are resolved under, as `dept3r_node` would publish them
    /// (`<namespace>/points`, ...).
    #[arg(long, default_value_t = default_node_fqn())]
    pub namespace: String,
    /// Largest input MCAP record in MiB (protects against corrupt length fields), 1..=4096.
    #[arg(long, default_value_t = DEFAULT_RECORD_LENGTH_LIMIT >> 20,
          value_parser = |s: &str| ranges::RECORD_LIMIT_MIB.parse_usize(s))]
    pub record_limit_mib: usize,
    /// Fail (exit non-zero, no output) on any integrity problem of the input: a chunk whose
    /// CRC or compression is bad, a broken record length, a bad data-section CRC, or a file cut
    /// short. Without it such chunks are skipped with a warning and listed in the summary.
    #[arg(long)]
    pub strict: bool,
    #[cfg(feature = "ipc")]
    /// Also publish the outputs zero-copy over iceoryx2 as `<ipc-prefix>/NODE/{points,motion,
    /// depth,tracks}` (see `dept3r listen`).
    #[arg(long, value_name = "NODE", num_args = 0..=1, default_missing_value = "dept3r")]
    pub ipc: Option<String>,
    #[cfg(feature = "ipc")]
    /// First component of the iceoryx2 service names.
    #[arg(long, default_value = dept3r::ipc::DEFAULT_PREFIX)]
    pub ipc_prefix: String,
    #[cfg(feature = "ipc")]
    /// Keep the iceoryx2 publisher up this many milliseconds after the last output, so running
    /// consumers collect the last samples, 0..=60000.
    #[arg(long, default_value_t = 1000, value_parser = |s: &str| ranges::LINGER_MS.parse(s))]
    pub ipc_linger_ms: u64,
}

/// Loads the DePT3R/VGGT model behind the pipeline's `WindowModel` trait.
pub(crate) fn load_model(
    weights: Option<&Path>,
    config: Option<&str>,
    input_width: Option<usize>,
    device: &str,
    precision: Option<dept3r::model::MatmulPrecision>,
    track_chunk: Option<usize>,
) -> anyhow::Result<Box<dyn WindowModel>> {
    let device = dept3r::model::device_from_name(device)?;
    let mut model = dept3r::model::load_for_cli(weights, config, &device)?;
    model.set_matmul_precision(
        precision.unwrap_or_else(|| dept3r::model::MatmulPrecision::default_for(&device)),
    )?;
    let mut net = NetworkModel::new(model, input_width)?;
    net.set_track_chunk(track_chunk);
    Ok(Box::new(net))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut model = load_model(
        args.model_weights.as_deref(),
        args.model_config.as_deref(),
        args.model_input_width,
        &args.device,
        args.model_precision,
        args.track_chunk,
    )?;
    let opts = ReplayOptions {
        image_topic: args.image_topic,
        info_topic: args.info_topic,
        depth_topic: args.depth_topic,
        start: args.start,
        end: args.end,
        max_frames: args.max_frames,
        record_length_limit: args.record_limit_mib << 20,
        progress: true,
        namespace: args.namespace,
        engine: EngineConfig {
            window: args.window_size,
            stride: args.stride,
            conf_threshold: args.confidence_threshold,
            motion_source: args.motion_source,
            track_mode: args.track_mode,
            track_source: args.track_source,
            world_frame: args.world_frame,
            world: WorldConfig {
                odom_frame: args.odom_frame,
                path_max_poses: args.path_max_poses,
                map_voxel_size: args.map_voxel_size,
                map_max_points: args.map_max_points,
                map_rate: args.map_rate,
                ..WorldConfig::default()
            },
            track_step: args.track_step,
            ..EngineConfig::default()
        },
        sync: SyncConfig {
            slop_ns: (args.sync_slop * 1e9).round() as i64,
            info_max_age_ns: (args.info_max_age * 1e9).round() as i64,
            ..SyncConfig::default()
        },
        rectify: args.rectify,
        #[cfg(feature = "ipc")]
        ipc: args.ipc.map(|node| IpcTarget {
            prefix: args.ipc_prefix,
            node,
            linger: std::time::Duration::from_millis(args.ipc_linger_ms),
        }),
        ..ReplayOptions::default()
    };
    // Installed after the model loads: a signal before that simply ends the process, as
    // nothing is written yet.
    // The first signal stops after the current message with the output bag completed; a
    // second one leaves it as a partial file for `dept3r bag recover`.
    let signals = Signals::install()?;
    let opts = ReplayOptions {
        strict: args.strict,
        with_inputs: args.with_inputs,
        interrupt: Some(signals.any.clone()),
        ..opts
    };
    let summary = replay(&args.input, &args.out, model.as_mut(), &opts)
        .with_context(|| format!("replay of {} failed", args.input.display()))?;
    eprint!("{summary}");
    if summary.interrupted {
        let (name, code) = signals.received();
        eprintln!(
            "replay interrupted by {name}; {} is complete up to there",
            summary.output.display()
        );
        std::process::exit(code);
    }
    eprint!("{}", summary.viewing_guide());
    Ok(())
}

/// The flags checked against the node's parameter declarations, so a build without the node
/// has nothing to compare with.
#[cfg(all(test, feature = "ros"))]
mod tests {
    use super::Args;
    use clap::{CommandFactory, Parser};
    use dept3r::ros::params::declarations;
    use ros2_client::ParameterValue as P;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: Args,
    }

    /// The node parameters that `dept3r replay` takes as flags too.
    const SHARED: [&str; 21] = [
        "model.weights",
        "model.config",
        "model.input_width",
        "model.precision",
        "device",
        "window_size",
        "stride",
        "track_mode",
        "track_source",
        "track_step",
        "motion_source",
        "confidence_threshold",
        "world_frame",
        "odom_frame",
        "path.max_poses",
        "map.voxel_size",
        "map.max_points",
        "map.rate",
        "sync_slop",
        "info_max_age",
        "rectify",
    ];

    #[test]
    fn shared_flags_are_the_parameters_in_kebab_case_with_their_defaults() {
        let cmd = Cli::command();
        for d in declarations()
            .into_iter()
            .filter(|d| SHARED.contains(&d.name))
        {
            let flag = d.name.replace(['.', '_'], "-");
            let arg = cmd
                .get_arguments()
                .find(|a| a.get_long() == Some(flag.as_str()))
                .unwrap_or_else(|| panic!("no --{flag} for parameter {}", d.name));
            let default: Vec<String> = arg
                .get_default_values()
                .iter()
                .map(|v| v.to_string_lossy().into_owned())
                .collect();
            match &d.default {
                // Empty and 0 mean "unset" for the node; the flag is then simply absent.
                P::String(s) if s.is_empty() => assert!(default.is_empty(), "--{flag}"),
                P::Integer(0) if d.name == "model.input_width" => {
                    assert!(default.is_empty(), "--{flag}")
                }
                P::String(s) => assert_eq!(default, std::slice::from_ref(s), "--{flag}"),
                P::Integer(i) => assert_eq!(default, [i.to_string()], "--{flag}"),
                P::Double(x) => {
                    assert_eq!(default.len(), 1, "--{flag}");
                    assert_eq!(default[0].parse::<f64>().unwrap(), *x, "--{flag}");
                }
                other => panic!("{}: unexpected default {other:?}", d.name),
            }
        }
    }

    #[test]
    fn values_parse_in_the_node_spelling_and_units() {
        let cli = Cli::try_parse_from([
            "replay",
            "in.mcap",
            "--out",
            "out.mcap",
            "--track-mode",
            "over_window",
            "--sync-slop",
            "0.005",
        ])
        .unwrap();
        assert_eq!(cli.args.track_mode, dept3r::pipeline::TrackMode::OverWindow);
        assert_eq!(cli.args.sync_slop, 0.005);
        assert_eq!(
            cli.args.window_size,
            dept3r::pipeline::EngineConfig::default().window
        );
        assert!(
            Cli::try_parse_from(["replay", "in.mcap", "--out", "o", "--slop-ms", "5"]).is_err()
        );
    }
}
