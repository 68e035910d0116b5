//! `dept3r infer`: one forward pass over a set of images, outputs in upstream's names.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use dept3r::model::input::{list_images, load_and_preprocess_images, ImageTransform};
use dept3r::model::{device_from_name, Dept3r, LoadOptions, ModelConfig};
use nalgebra::Matrix3;

/// Run the network once on a set of frames and write its predictions to a safetensors file.
///
/// The output holds upstream VGGT's names and shapes: pose_enc [1,S,9], depth [1,S,H,W,1],
/// depth_conf [1,S,H,W], world_points [1,S,H,W,3], world_points_conf [1,S,H,W], plus
/// extrinsic [1,S,3,4] (camera-from-world, OpenCV, world = frame 0's camera), intrinsic
/// [1,S,3,3] and, for models with a motion head, motion [1,S,H,W,3] (M_{t->query}) and
/// motion_conf [1,S,H,W].
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights: .safetensors (memory-mapped) or PyTorch .pt/.pth, upstream tensor names.
    #[arg(long)]
    weights: PathBuf,
    /// Model config: a preset (vggt-1b, dept3r-1b, tiny) or a JSON file. Optional for
    /// checkpoints saved by dept3r (they carry their config) and for VGGT-1B.
    #[arg(long)]
    config: Option<String>,
    /// A safetensors file with `images` [S,3,H,W] in [0,1] (H, W multiples of 14), or a folder
    /// of PNG/JPEG files (resized like upstream's load_and_preprocess_images, crop mode, 518 wide).
    #[arg(long)]
    input: PathBuf,
    /// Output safetensors file (written atomically).
    #[arg(long)]
    output: PathBuf,
    /// Query frame index (motion maps point to this frame's time).
    #[arg(long, default_value_t = 0)]
    query: usize,
    /// Camera intrinsics JSON: one 3x3 matrix for all frames or a list of S matrices, for the
    /// input as given (for a folder: the original image files; they are adjusted to the resize).
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Precision of the transformer blocks' matrix products: f32, bf16 or f16 (upstream's
    /// autocast; norms, softmax and heads stay f32). Default: bf16 on CUDA, f32 on the CPU.
    /// On a CPU with AMX (Sapphire Rapids and later) bf16 runs the projections, MLPs and
    /// attention products on AMX tiles, ~1.8x faster than f32 for VGGT-1B (outputs move by a few 1e-3 relative); without
    /// AMX (or with DEPT3R_NO_AMX) bf16 and f16 run the products in f32 on the CPU, the faster path there.
    #[arg(long)]
    precision: Option<dept3r::model::MatmulPrecision>,
    /// For a VGGT checkpoint with a DePT3R config: initialise the additions (motion head
    /// copied from the point head) instead of running reconstruction only.
    #[arg(long)]
    dept3r_init: bool,
}

fn read_intrinsics(path: &Path, frames: usize) -> anyhow::Result<Vec<Matrix3<f64>>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read intrinsics file {}", path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("intrinsics file {} is not JSON", path.display()))?;
    let value = value.get("intrinsics").cloned().unwrap_or(value);
    let as_matrix = |v: &serde_json::Value| -> Option<Matrix3<f64>> {
        let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).ok()?;
        if rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
            return None;
        }
        Some(Matrix3::from_fn(|r, c| rows[r][c]))
    };
    if let Some(m) = as_matrix(&value) {
        return Ok(vec![m; frames]);
    }
    let list: Vec<serde_json::Value> = serde_json::from_value(value).with_context(|| {
        format!(
            "{}: expected a 3x3 matrix or a list of them",
            path.display()
        )
    })?;
    let mats: Vec<Matrix3<f64>> = list
        .iter()
        .enumerate()
        .map(|(i, v)| {
            as_matrix(v)
                .with_context(|| format!("{}: entry {i} is not a 3x3 matrix", path.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    if mats.len() != frames {
        bail!(
            "{} holds {} matrices but the input has {frames} frame(s)",
            path.display(),
            mats.len()
        );
    }
    Ok(mats)
}

fn load_input(path: &Path, dev: &Device) -> anyhow::Result<(Tensor, Option<Vec<ImageTransform>>)> {
    if path.is_dir() {
        let files = list_images(path)?;
        tracing::info!("{} image(s) from {}", files.len(), path.display());
        let (t, tr) = load_and_preprocess_images(&files, dev)?;
        return Ok((t, Some(tr)));
    }
    if !path.exists() {
        bail!("input {} does not exist", path.display());
    }
    let tensors = candle_core::safetensors::load(path, dev)
        .with_context(|| format!("cannot read input safetensors {}", path.display()))?;
    let images = tensors
        .get("images")
        .with_context(|| format!("{} has no tensor named `images`", path.display()))?;
    Ok((images.clone(), None))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // Before the model loads: a FIFO or directory as output is refused before any work.
    dept3r::output_file::check_target(&args.output)?;
    let device = device_from_name(&args.device)?;
    let config = args
        .config
        .as_deref()
        .map(ModelConfig::from_name_or_path)
        .transpose()?;
    let t0 = Instant::now();
    let mut model = Dept3r::load(
        &args.weights,
        config,
        &LoadOptions {
            dept3r_init_from_vggt: args.dept3r_init,
            ..Default::default()
        },
        &device,
    )?;
    let precision = args
        .precision
        .unwrap_or_else(|| dept3r::model::MatmulPrecision::default_for(&device));
    model.set_matmul_precision(precision)?;
    tracing::info!(
        "model loaded from {} in {:.2?} (block matmuls in {precision})",
        args.weights.display(),
        t0.elapsed()
    );
    let (images, transforms) = load_input(&args.input, &device)?;
    let images = match images.rank() {
        4 => images,
        5 if images.dim(0)? == 1 => images.squeeze(0)?,
        _ => bail!("`images` must be [S, 3, H, W], got {:?}", images.dims()),
    };
    let (s, _, h, w) = images.dims4()?;
    // The input's own size decides the forward pass's cost, so it is held to the same bounds
    // as the flags that set it elsewhere.
    let what = || format!("input {}", args.input.display());
    dept3r::ranges::FORWARD_FRAMES
        .check_usize(s)
        .with_context(what)?;
    dept3r::ranges::INPUT_WIDTH
        .check_usize(w)
        .with_context(what)?;
    dept3r::ranges::INPUT_HEIGHT
        .check_usize(h)
        .with_context(what)?;
    let intrinsics = match &args.intrinsics {
        None => None,
        Some(p) => {
            let mut ks = read_intrinsics(p, s)?;
            if let Some(tr) = &transforms {
                for (k, t) in ks.iter_mut().zip(tr) {
                    *k = t.apply_to_intrinsics(k);
                }
            }
            let flat: Vec<f32> = ks
                .iter()
                .flat_map(|k| (0..9).map(move |i| k[(i / 3, i % 3)] as f32))
                .collect();
            Some(Tensor::from_vec(flat, (1, s, 3, 3), &device)?)
        }
    };
    tracing::info!("{s} frame(s) of {w}x{h}, query frame {}", args.query);
    let t1 = Instant::now();
    let out = model.forward(&images, intrinsics.as_ref(), args.query)?;
    tracing::info!("forward pass in {:.2?}", t1.elapsed());
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    tensors.insert("pose_enc".into(), out.pose_enc);
    tensors.insert("depth".into(), out.depth);
    tensors.insert("depth_conf".into(), out.depth_conf);
    tensors.insert("world_points".into(), out.world_points);
    tensors.insert("world_points_conf".into(), out.world_points_conf);
    tensors.insert("extrinsic".into(), out.extrinsics);
    tensors.insert("intrinsic".into(), out.intrinsics);
    tensors.insert("images".into(), images.unsqueeze(0)?);
    if let (Some(m), Some(c)) = (out.motion, out.motion_conf) {
        tensors.insert("motion".into(), m);
        tensors.insert("motion_conf".into(), c);
    }
    let tensors: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| Ok((k, v.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<anyhow::Result<_>>()?;
    dept3r::output_file::write_atomically(&args.output, |tmp| {
        candle_core::safetensors::save(&tensors, tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))
    })?;
    println!(
        "wrote {} ({} tensors)",
        args.output.display(),
        tensors.len()
    );
    Ok(())
}
