//! `dept3r odometry BAG`: replay a bag with ground truth (`dept3r synth --bag`) and print the
//! chained trajectory's ATE (Sim(3)-aligned RMSE, also as a fraction of the path length).
//! Argument parsing only; the work is `dept3r::eval::odometry`.

use dept3r::eval::odometry::{evaluate_odometry, OracleWindowModel};
use dept3r::pipeline::{EngineConfig, WindowModel};
use dept3r::ranges;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Input bag with /camera/image_raw, /camera/camera_info and /ground_truth/tf (and, for
    /// --oracle, /ground_truth/depth).
    pub input: PathBuf,
    /// Where the replay's output bag goes (kept for inspection).
    #[arg(long, default_value = "/tmp/dept3r_odometry.mcap")]
    pub out: PathBuf,
    /// Run the ground-truth oracle (each window's true poses and depth at its own arbitrary
    /// scale) instead of a network: the error is then the chaining's own.
    #[arg(long)]
    pub oracle: bool,
    /// Safetensors weights; the bundled model when not given.
    #[arg(long)]
    pub model_weights: Option<PathBuf>,
    /// Model config name or JSON (inferred from the weights when not given).
    #[arg(long)]
    pub model_config: Option<String>,
    /// Model input width (a multiple of 14); the model's own when not given, the image width
    /// rounded down to a multiple of 14 for --oracle.
    #[arg(long, value_parser = |s: &str| ranges::INPUT_WIDTH.parse_usize(s))]
    pub model_input_width: Option<usize>,
    /// Frames per window, 2..=64.
    #[arg(long, default_value_t = 8, value_parser = |s: &str| ranges::WINDOW.parse_usize(s))]
    pub window_size: usize,
    /// Frames between runs, 1..=64.
    #[arg(long, default_value_t = 2, value_parser = |s: &str| ranges::STRIDE.parse_usize(s))]
    pub stride: usize,
    /// Which points take part in the chain's fit: an absolute confidence (`1.5`) or `qQ`, a
    /// per-frame quantile (`q0.5` drops each frame's least confident half), as in `replay`.
    #[arg(long, alias = "conf-threshold", default_value_t = EngineConfig::default().conf_threshold)]
    pub confidence_threshold: dept3r::pipeline::ConfidenceFilter,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut model: Box<dyn WindowModel> = if args.oracle {
        let width = match args.model_input_width {
            Some(w) => w,
            None => image_width(&args.input)? / 14 * 14,
        };
        Box::new(OracleWindowModel::from_bag(&args.input, width)?)
    } else {
        super::replay::load_model(
            args.model_weights.as_deref(),
            args.model_config.as_deref(),
            args.model_input_width,
            dept3r::pipeline::engine::DEFAULT_DEVICE,
            None,
            None,
        )?
    };
    let engine = EngineConfig {
        window: args.window_size,
        stride: args.stride,
        conf_threshold: args.confidence_threshold,
        ..EngineConfig::default()
    };
    let e = evaluate_odometry(&args.input, &args.out, model.as_mut(), engine)?;
    println!("{}: {e}", if args.oracle { "oracle" } else { "model" });
    Ok(())
}

/// Width of the bag's first image.
fn image_width(bag: &std::path::Path) -> anyhow::Result<usize> {
    let mut r = dept3r::bag::BagReader::open(bag, dept3r::bag::DEFAULT_RECORD_LENGTH_LIMIT)?;
    while let Some(m) = r.next_message()? {
        if m.channel.topic == "/camera/image_raw" {
            let img: dept3r::msgs::sensor::Image = dept3r::msgs::from_cdr(&m.data)?;
            return Ok(img.width as usize);
        }
    }
    anyhow::bail!("{} has no /camera/image_raw", bag.display())
}
