//! `dept3r train`: the paper's two-phase training on synthetic scenes.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use dept3r::model::ModelConfig;
use dept3r::ranges;
use dept3r::train::{
    plot::plot_losses, EvalRecord, LossRecord, Phase, Phases, Progress, RunEnd, Start,
    TrainOptions, Trainer,
};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::signals::Signals;

/// Phase-2 steps the end-of-run motion summary averages over (one clip's loss is noisy).
const MOTION_SUMMARY_STEPS: usize = 200;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model config: a preset (dept3r-tiny, tiny, dept3r-1b, ...) or a JSON file. Optional
    /// with --resume (the checkpoint carries it).
    #[arg(long)]
    pub config: Option<String>,
    /// 1, 2 or both.
    #[arg(long, default_value = "both")]
    pub phase: Phases,
    /// Total training steps (one sequence per step), over all phases of the run, 1..=1000000.
    /// Every other count and rate is checked too (`TrainOptions::validate`).
    #[arg(long, value_parser = |s: &str| ranges::TRAIN_STEPS.parse_usize(s))]
    pub steps: usize,
    /// Training data: synth[:seed] (procedural scenes; seeds below 1,000,000, the evaluation's
    /// held-out seeds start there).
    #[arg(long, default_value = "synth")]
    pub data: String,
    /// Final weights (safetensors, config in the metadata; what --weights loads).
    #[arg(long)]
    pub out: PathBuf,
    /// Start from a VGGT or DePT3R checkpoint (a VGGT one: motion head from the point head).
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Continue a run from its training checkpoint (OUT with the extension .ckpt.safetensors).
    /// The run continues as it was: flags left out take the checkpoint's values, and a flag
    /// or --config that differs from them is an error naming the difference (only --steps may
    /// grow).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// With --phase both: fraction of the steps in phase 1.
    #[arg(long, default_value_t = 0.5)]
    pub phase1_fraction: f64,
    /// Phase-1 base learning rate (the intrinsic embedding gets --fast-factor times it).
    #[arg(long, default_value_t = 3e-4)]
    pub lr1: f64,
    /// Phase-2 base learning rate (motion head and query embedding get --fast-factor times it).
    #[arg(long, default_value_t = 1e-4)]
    pub lr2: f64,
    #[arg(long, default_value_t = 10.0)]
    pub fast_factor: f64,
    #[arg(long, default_value_t = 50)]
    pub warmup: usize,
    /// Motion loss weight (camera 5, depth 1, point 1 as in VGGT).
    #[arg(long, default_value_t = 1.0)]
    pub motion_weight: f64,
    /// Weigh the motion loss's moving and static pixels half each instead of every pixel
    /// alike (an experiment: on mostly static clips the plain mean makes zero motion the
    /// minimiser wherever the head is unsure a pixel moves; docs/training.md).
    #[arg(long)]
    pub motion_balanced: bool,
    /// Frames per training clip: MIN-MAX (the paper: 2-10).
    #[arg(long, default_value = "2-10")]
    pub frames: String,
    /// Fraction of the clips drawn from the `busy` preset (6 to 8 faster objects, more
    /// occlusion), 0..=1; the rest are `default` scenes.
    #[arg(long, default_value_t = dept3r::train::SampleConfig::default().busy_fraction, value_parser = |s: &str| ranges::FRACTION.parse(s))]
    pub busy_fraction: f64,
    /// Largest frame stride (the paper: 1 to 4), 1..=64.
    #[arg(long, default_value_t = 4, value_parser = |s: &str| ranges::CLIP_STRIDE.parse_usize(s))]
    pub max_stride: usize,
    /// Training render size WxH (before the augmentation's crop).
    #[arg(long, default_value = "224x168", value_parser = crate::synth::parse_size)]
    pub size: (usize, usize),
    /// Evaluate on held-out synthetic sequences every N steps (0: at the end only).
    #[arg(long, default_value_t = 0)]
    pub eval_every: usize,
    /// Held-out sequences per evaluation, 0..=1000 (0: none).
    #[arg(long, default_value_t = 4, value_parser = |s: &str| ranges::EVAL_SEQUENCES.parse_usize(s))]
    pub eval_sequences: usize,
    /// Frames of the periodic evaluation's sequences (the final `dept3r eval` uses 8), 1..=64.
    #[arg(long, default_value_t = 8, value_parser = |s: &str| ranges::FORWARD_FRAMES.parse_usize(s))]
    pub eval_frames: usize,
    /// Write the resumable checkpoint every N steps (and at the end).
    #[arg(long, default_value_t = 100)]
    pub checkpoint_every: usize,
    /// Weight-initialisation seed of a from-scratch run.
    #[arg(long, default_value_t = 0)]
    pub init_seed: u64,
}

struct Bar {
    bar: ProgressBar,
    last_log: std::time::Instant,
}

impl Progress for Bar {
    fn step(&mut self, r: &LossRecord, total: usize) {
        self.bar.set_length(total as u64);
        self.bar.set_position(r.step as u64 + 1);
        let zero = if r.phase == Phase::Motion {
            format!(" (zero motion {:.4})", r.motion_zero)
        } else {
            String::new()
        };
        let msg = format!(
            "phase {} loss {:.4} (camera {:.4} depth {:.4} point {:.4} motion {:.4}{zero}) lr {:.2e}",
            r.phase, r.total, r.camera, r.depth, r.point, r.motion, r.lr
        );
        self.bar.set_message(msg.clone());
        if self.bar.is_hidden() && self.last_log.elapsed().as_secs() >= 30 {
            tracing::info!("step {}/{}: {msg}", r.step + 1, total);
            self.last_log = std::time::Instant::now();
        }
    }

    fn eval(&mut self, e: &EvalRecord) {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        let f3 = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let line = format!(
            "eval at step {}: tracking APD {} (static {}), reconstruction APD {} EPE {}, motion EPE {} (zero motion {})",
            e.step,
            f(e.tracking_apd),
            f(e.tracking_static_apd),
            f(e.reconstruction_apd),
            f3(e.reconstruction_epe),
            f3(e.motion_epe),
            f3(e.motion_zero_epe),
        );
        if self.bar.is_hidden() {
            tracing::info!("{line}");
        } else {
            self.bar.println(line);
        }
    }
}

fn parse_data(spec: &str) -> anyhow::Result<u64> {
    match spec.split_once(':') {
        None if spec == "synth" => Ok(0),
        Some(("synth", seed)) => seed
            .parse()
            .with_context(|| format!("--data {spec:?}: the seed must be an integer")),
        _ => anyhow::bail!("--data must be synth or synth:SEED, got {spec:?}"),
    }
}

fn parse_frames(spec: &str) -> anyhow::Result<(usize, usize)> {
    let (min_frames, max_frames) = match spec.split_once('-') {
        Some((a, b)) => (a.parse::<usize>()?, b.parse::<usize>()?),
        None => {
            let n = spec.parse::<usize>()?;
            (n, n)
        }
    };
    anyhow::ensure!(
        (1..=max_frames).contains(&min_frames),
        "--frames MIN-MAX needs 1 <= MIN <= MAX"
    );
    Ok((min_frames, max_frames))
}

/// The run's options: `base` with the flags `given` reports set on the command line.
fn options(
    args: &Args,
    base: TrainOptions,
    given: &dyn Fn(&str) -> bool,
) -> anyhow::Result<TrainOptions> {
    let mut o = base;
    o.steps = args.steps;
    if given("phase") {
        o.phases = args.phase;
    }
    if given("data") {
        o.data_seed = parse_data(&args.data)?;
    }
    if given("frames") {
        (o.sample.min_frames, o.sample.max_frames) = parse_frames(&args.frames)?;
    }
    if given("size") {
        (o.sample.width, o.sample.height) = args.size;
    }
    let set = |o: &mut f64, id: &str, v: f64| {
        if given(id) {
            *o = v;
        }
    };
    set(
        &mut o.phase1_fraction,
        "phase1_fraction",
        args.phase1_fraction,
    );
    set(&mut o.lr1, "lr1", args.lr1);
    set(&mut o.lr2, "lr2", args.lr2);
    set(&mut o.fast_factor, "fast_factor", args.fast_factor);
    set(
        &mut o.sample.busy_fraction,
        "busy_fraction",
        args.busy_fraction,
    );
    set(&mut o.weights.motion, "motion_weight", args.motion_weight);
    if given("motion_balanced") {
        o.weights.motion_balanced = args.motion_balanced;
    }
    let set = |o: &mut usize, id: &str, v: usize| {
        if given(id) {
            *o = v;
        }
    };
    set(&mut o.warmup, "warmup", args.warmup);
    set(&mut o.sample.max_stride, "max_stride", args.max_stride);
    set(&mut o.eval_every, "eval_every", args.eval_every);
    set(&mut o.eval_sequences, "eval_sequences", args.eval_sequences);
    set(&mut o.eval_frames, "eval_frames", args.eval_frames);
    set(
        &mut o.checkpoint_every,
        "checkpoint_every",
        args.checkpoint_every,
    );
    if given("init_seed") {
        o.init_seed = args.init_seed;
    }
    Ok(o)
}

/// `given`: whether a flag (by its field name) was on the command line.
pub fn run(args: Args, given: &dyn Fn(&str) -> bool) -> anyhow::Result<()> {
    anyhow::ensure!(args.steps >= 1, "--steps must be at least 1");
    // Installed first: a signal while the run is being set up stops it before its first step.
    let signals = Signals::install()?;
    // Malformed flags are named before anything is read, resumed or not.
    parse_data(&args.data)?;
    parse_frames(&args.frames)?;
    let device = candle_core::Device::Cpu;
    let ckpt_path = args.out.with_extension("ckpt.safetensors");
    let (config, start, opts) = match (&args.resume, &args.init) {
        (Some(r), _) => {
            let (stored, stored_config) = dept3r::train::stored_run(r)?;
            let c = match &args.config {
                Some(c) => ModelConfig::from_name_or_path(c)?,
                None => stored_config,
            };
            (c, Start::Resume(r.clone()), options(&args, stored, given)?)
        }
        (None, init) => {
            let c = ModelConfig::from_name_or_path(
                args.config
                    .as_deref()
                    .context("--config is required unless --resume is given")?,
            )?;
            let s = match init {
                Some(p) => Start::Init(p.clone()),
                None => Start::Scratch,
            };
            (c, s, options(&args, TrainOptions::default(), &|_| true)?)
        }
    };
    let mut trainer = Trainer::new(opts, &config, start, &device)?;
    let bar = ProgressBar::new(trainer.opts.steps as u64);
    if !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps {elapsed}/{duration} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(trainer.history.step as u64);
    tracing::info!(
        "training {} steps ({} in phase 1) from step {}; checkpoint {}",
        trainer.opts.steps,
        trainer.opts.phase1_steps(),
        trainer.history.step,
        ckpt_path.display()
    );
    let mut progress = Bar {
        bar: bar.clone(),
        last_log: std::time::Instant::now(),
    };
    let result = trainer.run_until(Some(&ckpt_path), &mut progress, &signals.any);
    bar.finish_and_clear();
    let png = args.out.with_extension("loss.png");
    if let Err(e) = plot_losses(&trainer.history.losses, &png, 800, 500) {
        tracing::warn!("loss plot not written: {e:#}");
    }
    let end = result?;
    trainer.save_weights(&args.out)?;
    let h = &trainer.history;
    let n = h.losses.len().max(1) as f64;
    tracing::info!(
        "wrote {} ({} steps, {:.0} s training, {:.3} sequences/s), loss plot {}",
        args.out.display(),
        h.step,
        h.seconds,
        n / h.seconds.max(1e-9),
        png.display()
    );
    if trainer.times.steps > 0 {
        tracing::info!("{}", trainer.times.summary());
    }
    if let Some((motion, zero, n)) = h.motion_against_zero(MOTION_SUMMARY_STEPS) {
        tracing::info!(
            "motion loss over the last {n} phase-2 steps: {motion:.4}, zero motion {zero:.4} (ratio {:.3}; under 1 beats predicting no motion)",
            motion / zero.max(1e-12)
        );
    }
    if end == RunEnd::Stopped {
        let (name, code) = signals.received();
        tracing::warn!(
            "stopped by {name} at step {} of {}: the weights, loss plot and checkpoint are those of that step; `dept3r train --resume {} --out {}` continues the run",
            h.step,
            trainer.opts.steps,
            ckpt_path.display(),
            args.out.display()
        );
        std::process::exit(code);
    }
    Ok(())
}
