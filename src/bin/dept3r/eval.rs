//! `dept3r eval`: the paper's tables (3D tracking, reconstruction) with the static baseline.

use dept3r::eval::{
    evaluate_sequence_with, DataSpec, EvalReport, LoadOptions, OraclePredictor, Predictor,
};
use dept3r::pipeline::ConfidenceFilter;
use dept3r::ranges::{self, Real};
use dept3r::synth::{Preset, SynthConfig};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

/// The oracle's knobs: a positive scale, a noise of at most a kilometre.
const ORACLE_SCALE: Real = Real {
    what: "oracle scale",
    min: 1e-6,
    max: 1e6,
    why: "a positive global scale",
};
const ORACLE_NOISE: Real = Real {
    what: "oracle noise (m)",
    min: 0.0,
    max: 1e3,
    why: "metres per coordinate",
};

/// What produces the predictions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PredictorKind {
    /// The network loaded from --weights.
    Model,
    /// Ground truth (optionally scaled and noisy): checks the protocol, scores APD ~ 100.
    Oracle,
    /// Ground-truth point maps without a motion head, like a plain VGGT checkpoint.
    OracleNoMotion,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (safetensors) for --predictor model; the bundled default model when absent.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Model config: a preset (vggt-1b, dept3r-1b, tiny) or a JSON file; optional for
    /// checkpoints that carry their config.
    #[arg(long)]
    pub config: Option<String>,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    /// The products stay f32 on every device: the tables are the model's own accuracy.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// synth:N[:seed] | synthdir:DIR | tapvid3d:DIR | tum:DIR | pointodyssey:DIR
    #[arg(long)]
    pub data: DataSpec,
    #[arg(long, value_enum, default_value_t = PredictorKind::Model)]
    pub predictor: PredictorKind,
    /// Frames per sequence, 1..=64 (one window of the model, which runs once per frame for
    /// tracking).
    #[arg(long, default_value_t = 8, value_parser = |s: &str| ranges::FORWARD_FRAMES.parse_usize(s))]
    pub frames: usize,
    /// Take every n-th frame of real datasets, 1..=64.
    #[arg(long, default_value_t = 1, value_parser = |s: &str| ranges::STRIDE.parse_usize(s))]
    pub stride: usize,
    /// Model-input width for real datasets, a multiple of 14 in 14..=1036 (height: same
    /// aspect, multiple of 14).
    #[arg(long, default_value_t = 224, value_parser = |s: &str| ranges::INPUT_WIDTH.parse_usize(s))]
    pub width: usize,
    /// Size of synthetic sequences, WxH, each side 2..=2048 (multiples of 14).
    #[arg(long, default_value = "224x168", value_parser = crate::synth::parse_size)]
    pub size: (usize, usize),
    /// Scene family of synthetic sequences.
    #[arg(long, value_enum, default_value_t = Preset::Default)]
    pub preset: Preset,
    /// Global scale the oracle multiplies its output by (the metrics must not care).
    #[arg(long, default_value_t = 1.0, value_parser = |s: &str| ORACLE_SCALE.parse_f32(s))]
    pub oracle_scale: f32,
    /// Uniform noise (+- metres per coordinate) the oracle adds to its point maps.
    #[arg(long, default_value_t = 0.0, value_parser = |s: &str| ORACLE_NOISE.parse_f32(s))]
    pub oracle_noise: f32,
    /// The confident reconstruction row's filter, the rule `dept3r replay` and the node mask
    /// their outputs with: an absolute confidence (`1.5`) or `qQ`, a per-frame quantile
    /// (`q0.5` keeps each frame's more confident half). `--conf-threshold` is accepted too.
    #[arg(long, alias = "conf-threshold", default_value_t = ConfidenceFilter::DEFAULT)]
    pub confidence_threshold: ConfidenceFilter,
    /// Print the tables as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Loads the network as a [`Predictor`] (the bundled default model without `weights`).
fn load_predictor(
    weights: Option<&Path>,
    config: Option<&str>,
    device: &str,
) -> anyhow::Result<Box<dyn Predictor>> {
    let device = dept3r::model::device_from_name(device)?;
    let model = dept3r::model::load_for_cli(weights, config, &device)?;
    Ok(Box::new(model))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.frames >= 1, "--frames must be at least 1");
    anyhow::ensure!(args.width >= 14, "--width must be at least 14");
    if !args.width.is_multiple_of(14)
        || !args.size.0.is_multiple_of(14)
        || !args.size.1.is_multiple_of(14)
    {
        tracing::warn!("the model expects image sizes that are multiples of 14 (its patch size)");
    }
    let model = match args.predictor {
        PredictorKind::Model => Some(load_predictor(
            args.weights.as_deref(),
            args.config.as_deref(),
            &args.device,
        )?),
        _ => None,
    };
    let opts = LoadOptions {
        frames: args.frames,
        stride: args.stride,
        width: args.width,
        synth: SynthConfig {
            width: args.size.0,
            height: args.size.1,
            preset: args.preset,
            ..Default::default()
        },
    };
    let list = args.data.list()?;
    let bar = ProgressBar::new(list.len() as u64);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} sequences, {elapsed} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut reports = Vec::with_capacity(list.len());
    for (i, r) in list.iter().enumerate() {
        let seq = r.load(&opts)?;
        bar.set_message(seq.name.clone());
        let report = match &model {
            Some(m) => evaluate_sequence_with(m.as_ref(), &seq, args.confidence_threshold)?,
            None => {
                let o = OraclePredictor::new(&seq, args.oracle_scale, args.oracle_noise, i as u64);
                let o = if args.predictor == PredictorKind::OracleNoMotion {
                    o.without_motion()
                } else {
                    o
                };
                evaluate_sequence_with(&o, &seq, args.confidence_threshold)?
            }
        };
        reports.push(report);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let report = EvalReport::from_sequences(reports).with_confidence(args.confidence_threshold);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report.to_json())?);
    } else {
        print!("{}", report.to_table());
    }
    Ok(())
}
