//! `dept3r bench`: wall time and peak RSS of one forward pass, for docs/performance.md.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use dept3r::model::{device_from_name, Dept3r, LoadOptions, ModelConfig};
use dept3r::ranges::{self, Count};

/// Timed runs: at least one, so there is a median.
const TIMED_RUNS: Count = Count {
    min: 1,
    ..ranges::BENCH_RUNS
};

/// Time the forward pass: the tiny fixture model on its input, or a config with random
/// weights on S frames of HxW. Prints the median of the timed runs and the process's peak
/// resident memory (VmHWM: model, activations and everything else, like PyTorch's ru_maxrss).
/// Run one case per process so the peak belongs to that case.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model config (preset or JSON). With --weights the checkpoint is loaded; without, random
    /// weights are used.
    #[arg(long, default_value = "vggt-1b")]
    config: String,
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Input: a safetensors file with `images` [S,3,H,W]; otherwise random images of --frames
    /// x --height x --width.
    #[arg(long)]
    input: Option<PathBuf>,
    /// Frames of the random input, 1..=64.
    #[arg(long, default_value_t = 1, value_parser = |s: &str| ranges::FORWARD_FRAMES.parse_usize(s))]
    frames: usize,
    /// Height of the random input, a multiple of 14 in 14..=1036.
    #[arg(long, default_value_t = 518, value_parser = |s: &str| ranges::INPUT_HEIGHT.parse_usize(s))]
    height: usize,
    /// Width of the random input, a multiple of 14 in 14..=1036.
    #[arg(long, default_value_t = 518, value_parser = |s: &str| ranges::INPUT_WIDTH.parse_usize(s))]
    width: usize,
    /// Untimed warm-up runs, 0..=1000.
    #[arg(long, default_value_t = 1, value_parser = |s: &str| ranges::BENCH_RUNS.parse_usize(s))]
    warmup: usize,
    /// Timed runs (the median is reported), 1..=1000.
    #[arg(long, default_value_t = 3, value_parser = |s: &str| TIMED_RUNS.parse_usize(s))]
    runs: usize,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Precision of the transformer blocks' matrix products: f32, bf16 or f16 (upstream's
    /// autocast; norms, softmax and heads stay f32). Default: bf16 on CUDA, f32 on the CPU.
    /// On a CPU with AMX (Sapphire Rapids and later) bf16 runs the projections, MLPs and
    /// attention products on AMX tiles, ~1.8x faster than f32 for VGGT-1B (outputs move by a few 1e-3 relative); without
    /// AMX (or with DEPT3R_NO_AMX) bf16 and f16 run the products in f32 on the CPU, the faster path there.
    #[arg(long)]
    precision: Option<dept3r::model::MatmulPrecision>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Peak and current resident set size in MiB, from /proc/self/status.
pub fn rss_mib() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .map(|kb| kb / 1024.0)
            .unwrap_or(f64::NAN)
    };
    (field("VmHWM:"), field("VmRSS:"))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let device: Device = device_from_name(&args.device)?;
    let config = ModelConfig::from_name_or_path(&args.config)?;
    let t0 = Instant::now();
    let mut model = match &args.weights {
        Some(w) => Dept3r::load(w, Some(config.clone()), &LoadOptions::default(), &device)?,
        None => Dept3r::random(&config, &device)?,
    };
    let precision = args
        .precision
        .unwrap_or_else(|| dept3r::model::MatmulPrecision::default_for(&device));
    model.set_matmul_precision(precision)?;
    let build_s = t0.elapsed().as_secs_f64();
    let images = match &args.input {
        Some(p) => candle_core::safetensors::load(p, &device)
            .with_context(|| format!("cannot read {}", p.display()))?
            .remove("images")
            .with_context(|| format!("{} has no `images` tensor", p.display()))?,
        None => Tensor::rand(
            0f32,
            1.0,
            (args.frames, 3, args.height, args.width),
            &device,
        )?,
    };
    let dims = images.dims().to_vec();
    for _ in 0..args.warmup {
        model.forward(&images, None, 0)?;
    }
    let mut times = Vec::with_capacity(args.runs);
    for _ in 0..args.runs.max(1) {
        let t = Instant::now();
        let out = model.forward(&images, None, 0)?;
        // Make sure the work is done (a no-op on CPU, a sync on GPU).
        out.world_points
            .sum_all()?
            .to_dtype(DType::F32)?
            .to_scalar::<f32>()?;
        times.push(t.elapsed().as_secs_f64());
    }
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let (peak, now) = rss_mib();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all cores".into());
    if args.json {
        println!(
            "{}",
            serde_json::json!({"config": args.config, "input": dims, "median_s": median,
                "runs_s": times, "build_s": build_s, "peak_rss_mib": peak, "rss_mib": now,
                "threads": threads, "precision": precision.to_string()})
        );
    } else {
        println!(
            "{} on {:?}: median {:.4} s over {} run(s) {:?}; model build {:.1} s; peak RSS {:.0} MiB (now {:.0} MiB); threads {}; block matmuls {}",
            args.config,
            dims,
            median,
            times.len(),
            times.iter().map(|t| format!("{t:.4}")).collect::<Vec<_>>(),
            build_s,
            peak,
            now,
            threads,
            precision
        );
    }
    Ok(())
}
