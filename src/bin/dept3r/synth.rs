//! `dept3r synth`: render a synthetic sequence with exact ground truth into a folder.

use anyhow::Context;
use dept3r::ranges;
use dept3r::synth::{write_sequence, Preset, Sequence, SynthConfig, WriteOptions};
use std::path::PathBuf;

/// Parses `WxH`, e.g. `224x168`.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got {s:?}"))?;
    let w: usize = w
        .trim()
        .parse()
        .map_err(|e| format!("bad width {w:?}: {e}"))?;
    let h: usize = h
        .trim()
        .parse()
        .map_err(|e| format!("bad height {h:?}: {e}"))?;
    if w < 2 || h < 2 {
        return Err(format!("size {w}x{h} is too small"));
    }
    ranges::RENDER_SIDE.check_usize(w).map_err(|e| e.0)?;
    ranges::RENDER_SIDE.check_usize(h).map_err(|e| e.0)?;
    Ok((w, h))
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (created): rgb/NNNNN.png, gt.safetensors, cameras.json.
    #[arg(long, required_unless_present = "bag")]
    pub out: Option<PathBuf>,
    /// Also (or instead) write the sequence as a ROS 2 MCAP bag: /camera/image_raw,
    /// /camera/camera_info, /ground_truth/depth and /ground_truth/tf.
    #[arg(long)]
    pub bag: Option<PathBuf>,
    /// Frame rate of the bag's stamps (finite, 0.001..=1000).
    #[arg(long, default_value_t = 10.0, value_parser = |s: &str| ranges::FPS.parse(s))]
    pub fps: f64,
    /// Scene seed: the same seed gives bit-identical output.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of frames, 1..=1000 (a sequence is rendered and held in memory whole).
    #[arg(long, default_value_t = 8, value_parser = |s: &str| ranges::SYNTH_FRAMES.parse_usize(s))]
    pub frames: usize,
    /// Image size WxH, each side 2..=2048 (the model wants multiples of 14).
    #[arg(long, default_value = "224x168", value_parser = parse_size)]
    pub size: (usize, usize),
    /// Scene family.
    #[arg(long, value_enum, default_value_t = Preset::Default)]
    pub preset: Preset,
    /// Query frame of the motion maps and visibility (default: the last frame).
    #[arg(long)]
    pub query: Option<usize>,
    /// Spacing of the frame-0 pixel grid the sparse tracks start from, 1..=1036.
    #[arg(long, default_value_t = 8, value_parser = |s: &str| ranges::TRACK_STEP.parse_usize(s))]
    pub track_stride: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = SynthConfig {
        seed: args.seed,
        frames: args.frames,
        width: args.size.0,
        height: args.size.1,
        preset: args.preset,
        ..Default::default()
    };
    let start = std::time::Instant::now();
    let seq = Sequence::render(&cfg).context("rendering the scene")?;
    let rendered = start.elapsed();
    let opts = WriteOptions {
        query: args.query.unwrap_or(cfg.frames.saturating_sub(1)),
        track_stride: args.track_stride,
    };
    if let Some(out) = &args.out {
        write_sequence(&seq, out, &opts)
            .with_context(|| format!("writing the sequence to {}", out.display()))?;
    }
    if let Some(bag) = &args.bag {
        let bag_opts = dept3r::bag::synth_bag::SynthBagOptions {
            fps: args.fps,
            ..Default::default()
        };
        let n = dept3r::bag::synth_bag::write_synthetic_bag(&seq, bag, &bag_opts)
            .with_context(|| format!("writing the bag {}", bag.display()))?;
        println!("wrote {} ({n} messages)", bag.display());
    }
    tracing::info!(
        "rendered {} frames of {}x{} ({} objects) in {:.1} ms, wrote the output in {:.1} ms",
        cfg.frames,
        cfg.width,
        cfg.height,
        seq.scene.objects.len(),
        rendered.as_secs_f64() * 1e3,
        (start.elapsed() - rendered).as_secs_f64() * 1e3
    );
    Ok(())
}
