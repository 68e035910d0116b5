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
    /// Also track this many random query points with the track head (the config's, e.g.
    /// vggt-1b), and report the share of the forward pass the track head takes (the same
    /// forward without queries is timed alternately).
    #[arg(long, value_parser = |s: &str| ranges::TRACK_QUERIES.parse_usize(s))]
    queries: Option<usize>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    #[command(subcommand)]
    part: Option<Part>,
}

#[derive(clap::Subcommand, Debug)]
enum Part {
    /// Time the track head's tracker alone (random weights, random feature maps) on N
    /// queries over S frames of an HxW input: the correlation lookup and the iterative
    /// update-former, as `benches/tracker_vs_pytorch.sh` compares with upstream PyTorch.
    Tracker(TrackerArgs),
}

#[derive(clap::Args, Debug)]
struct TrackerArgs {
    /// Model config whose track head is timed (preset or JSON).
    #[arg(long, default_value = "vggt-1b")]
    config: String,
    #[arg(long, default_value_t = 4, value_parser = |s: &str| ranges::FORWARD_FRAMES.parse_usize(s))]
    frames: usize,
    /// Query points, uniform over the image.
    #[arg(long, default_value_t = 1024, value_parser = |s: &str| ranges::TRACK_QUERIES.parse_usize(s))]
    queries: usize,
    #[arg(long, default_value_t = 518, value_parser = |s: &str| ranges::INPUT_HEIGHT.parse_usize(s))]
    height: usize,
    #[arg(long, default_value_t = 518, value_parser = |s: &str| ranges::INPUT_WIDTH.parse_usize(s))]
    width: usize,
    /// Queries per tracker run (default: the 4 GiB budget's); results are upstream's only
    /// when all queries fit in one chunk.
    #[arg(long, value_parser = |s: &str| ranges::TRACK_CHUNK.parse_usize(s))]
    track_chunk: Option<usize>,
    #[arg(long, default_value_t = 0, value_parser = |s: &str| ranges::BENCH_RUNS.parse_usize(s))]
    warmup: usize,
    #[arg(long, default_value_t = 1, value_parser = |s: &str| TIMED_RUNS.parse_usize(s))]
    runs: usize,
    #[arg(long)]
    json: bool,
}

/// User plus system CPU time of this process so far, in seconds: on a loaded machine it
/// says what a run cost where wall time cannot.
fn process_cpu_s() -> f64 {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes a complete rusage into the pointer it is given.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr()) };
    if rc != 0 {
        return f64::NAN;
    }
    // SAFETY: rc == 0, so the struct was written.
    let u = unsafe { usage.assume_init() };
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    secs(u.ru_utime) + secs(u.ru_stime)
}

fn median(times: &[f64]) -> f64 {
    let mut sorted = times.to_vec();
    sorted.sort_by(f64::total_cmp);
    sorted[sorted.len() / 2]
}

fn run_tracker(args: TrackerArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let config = ModelConfig::from_name_or_path(&args.config)?;
    let head = dept3r::model::track_head::TrackHead::random(&config, &device)?;
    head.check_image_size(args.height, args.width, config.patch_size)?;
    let tc = head.config();
    let (fh, fw) = (
        tc.feature_side(args.height, config.patch_size),
        tc.feature_side(args.width, config.patch_size),
    );
    let maps = Tensor::randn(0f32, 1.0, (1, args.frames, tc.features, fh, fw), &device)?;
    let queries =
        Tensor::rand(0f32, 1.0, (1, args.queries, 2), &device)?.broadcast_mul(&Tensor::new(
            &[(args.width - 1) as f32, (args.height - 1) as f32],
            &device,
        )?)?;
    let opts = dept3r::model::TrackOptions {
        chunk: args.track_chunk,
        ..Default::default()
    };
    let chunk = args.track_chunk.unwrap_or_else(|| {
        head.chunk_for_budget(args.frames, dept3r::model::track_head::DEFAULT_CHUNK_BUDGET)
    });
    let mut times = Vec::new();
    let mut cpu_s = 0.0;
    for i in 0..args.warmup + args.runs {
        let cpu0 = process_cpu_s();
        let t = Instant::now();
        let out = head.track_maps(maps.clone(), (args.height, args.width), &queries, &opts)?;
        drop(out);
        if i >= args.warmup {
            times.push(t.elapsed().as_secs_f64());
            cpu_s += process_cpu_s() - cpu0;
        }
    }
    let (peak, _) = rss_mib();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all cores".into());
    if args.json {
        println!(
            "{}",
            serde_json::json!({"impl": "dept3r", "frames": args.frames, "queries": args.queries,
                "wall_s": median(&times), "runs": times.len(), "runs_s": times,
                "cpu_s": cpu_s / times.len() as f64,
                "peak_rss_mib": peak, "status": "ok", "chunk": chunk, "threads": threads,
                "feature_map": [fh, fw]})
        );
    } else {
        println!(
            "tracker of {} on {} queries x {} frames ({fw}x{fh} maps, chunk {chunk}): median {:.3} s over {} run(s); peak RSS {:.0} MiB; threads {threads}",
            args.config,
            args.queries,
            args.frames,
            median(&times),
            times.len(),
            peak
        );
    }
    Ok(())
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
    if let Some(Part::Tracker(t)) = args.part {
        return run_tracker(t);
    }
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
    let (h, w) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    let queries = match args.queries {
        Some(n) => Some(
            Tensor::rand(0f32, 1.0, (n, 2), &device)?
                .broadcast_mul(&Tensor::new(&[(w - 1) as f32, (h - 1) as f32], &device)?)?,
        ),
        None => None,
    };
    let forward = |q: Option<&Tensor>| -> anyhow::Result<f64> {
        let t = Instant::now();
        let out = model.forward_with(
            &images,
            None,
            &dept3r::model::ForwardOptions {
                query_points: q.cloned(),
                ..Default::default()
            },
        )?;
        // Make sure the work is done (a no-op on CPU, a sync on GPU).
        out.world_points
            .sum_all()?
            .to_dtype(DType::F32)?
            .to_scalar::<f32>()?;
        Ok(t.elapsed().as_secs_f64())
    };
    for _ in 0..args.warmup {
        forward(queries.as_ref())?;
    }
    let mut times = Vec::with_capacity(args.runs);
    let mut untracked = Vec::new();
    for _ in 0..args.runs.max(1) {
        times.push(forward(queries.as_ref())?);
        if queries.is_some() {
            untracked.push(forward(None)?);
        }
    }
    let median_s = median(&times);
    let untracked_s = (!untracked.is_empty()).then(|| median(&untracked));
    let track_share = untracked_s.map(|u| 1.0 - u / median_s);
    let median = median_s;
    let (peak, now) = rss_mib();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all cores".into());
    if args.json {
        println!(
            "{}",
            serde_json::json!({"config": args.config, "input": dims, "median_s": median,
                "runs_s": times, "build_s": build_s, "peak_rss_mib": peak, "rss_mib": now,
                "threads": threads, "precision": precision.to_string(),
                "queries": args.queries, "untracked_runs_s": untracked,
                "track_head_share": track_share})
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
        if let (Some(n), Some(u), Some(share)) = (args.queries, untracked_s, track_share) {
            println!(
                "with {n} tracked queries; the same forward without them: median {u:.4} s, so the track head takes {:.1}% of the tracked forward",
                100.0 * share
            );
        }
    }
    Ok(())
}
