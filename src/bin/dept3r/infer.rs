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
///
/// With query points (an input `query_points` [N,2] tensor, --query-points or --track-grid)
/// and a model with VGGT's track head, it also holds the tracks: track [1,S,N,2] (pixels),
/// vis and conf [1,S,N], track_list [iters,1,S,N,2] (every refinement) and track_world
/// [1,S,N,3] (each track lifted through that frame's world_points, in the frame-0 world).
/// Query pixels are those of the model input: the `images` tensor of the output.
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
    /// Track these frame-0 pixels: a JSON file of [[x, y], ...] in model-input pixels.
    #[arg(long, conflicts_with = "track_grid")]
    query_points: Option<PathBuf>,
    /// Track a grid over frame 0: one query every STEP model-input pixels, from STEP/2.
    #[arg(long, value_parser = |s: &str| dept3r::ranges::TRACK_STEP.parse_usize(s))]
    track_grid: Option<usize>,
    /// Queries per tracker run. The tracker's space attention mixes the tracks of one run,
    /// so a smaller chunk changes the tracks: they are upstream's exactly when every query
    /// fits in one chunk. Default: as many as fit a 4 GiB activation budget (about 14k at
    /// 10 frames for VGGT-1B).
    #[arg(long, value_parser = |s: &str| dept3r::ranges::TRACK_CHUNK.parse_usize(s))]
    track_chunk: Option<usize>,
}

/// Reads a JSON list of [x, y] query points, naming the offending entry.
fn read_query_points(path: &Path) -> anyhow::Result<Vec<[f32; 2]>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read query points {}", path.display()))?;
    let rows: Vec<Vec<f64>> = serde_json::from_str(&text).with_context(|| {
        format!(
            "query points {} must be a JSON list of [x, y] pairs",
            path.display()
        )
    })?;
    rows.iter()
        .enumerate()
        .map(|(i, r)| match r.as_slice() {
            [x, y] => Ok([*x as f32, *y as f32]),
            _ => bail!(
                "query points {}: entry {i} has {} values, not 2 ([x, y])",
                path.display(),
                r.len()
            ),
        })
        .collect()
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

/// The input images, the resize of a folder's files, and the input's `query_points`.
type Input = (Tensor, Option<Vec<ImageTransform>>, Option<Tensor>);

fn load_input(path: &Path, dev: &Device) -> anyhow::Result<Input> {
    if path.is_dir() {
        let files = list_images(path)?;
        tracing::info!("{} image(s) from {}", files.len(), path.display());
        let (t, tr) = load_and_preprocess_images(&files, dev)?;
        return Ok((t, Some(tr), None));
    }
    if !path.exists() {
        bail!("input {} does not exist", path.display());
    }
    let tensors = candle_core::safetensors::load(path, dev)
        .with_context(|| format!("cannot read input safetensors {}", path.display()))?;
    let images = tensors
        .get("images")
        .with_context(|| format!("{} has no tensor named `images`", path.display()))?;
    Ok((images.clone(), None, tensors.get("query_points").cloned()))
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
    let (images, transforms, input_queries) = load_input(&args.input, &device)?;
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
    let queries: Option<Vec<[f32; 2]>> = match (&args.query_points, args.track_grid, &input_queries)
    {
        (Some(p), _, _) => Some(read_query_points(p)?),
        (None, Some(step), _) => Some(dept3r::pipeline::engine::track_grid(h, w, step)),
        (None, None, Some(t)) => {
            let t = t.to_dtype(candle_core::DType::F32)?;
            let (_, two) = t.dims2().with_context(|| {
                format!("{}: query_points must be [N, 2]", args.input.display())
            })?;
            anyhow::ensure!(
                two == 2,
                "{}: query_points must be [N, 2], got {:?}",
                args.input.display(),
                t.dims()
            );
            let v = t.flatten_all()?.to_vec1::<f32>()?;
            Some(v.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
        }
        (None, None, None) => None,
    };
    if let Some(q) = &queries {
        if !model.has_tracker() {
            bail!(
                "{} query point(s) given, but the model has no track head (VGGT's track_head.* weights)",
                q.len()
            );
        }
        dept3r::model::track_head::check_queries(q, h, w)?;
        tracing::info!("tracking {} query point(s)", q.len());
    }
    tracing::info!("{s} frame(s) of {w}x{h}, query frame {}", args.query);
    let t1 = Instant::now();
    let query_points = match &queries {
        Some(q) => Some(Tensor::from_vec(
            q.iter().flatten().copied().collect::<Vec<f32>>(),
            (q.len(), 2),
            &device,
        )?),
        None => None,
    };
    let out = model.forward_with(
        &images,
        intrinsics.as_ref(),
        &dept3r::model::ForwardOptions {
            query: args.query,
            query_points,
            track: dept3r::model::TrackOptions {
                chunk: args.track_chunk,
                ..Default::default()
            },
            ..Default::default()
        },
    )?;
    tracing::info!("forward pass in {:.2?}", t1.elapsed());
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    tensors.insert("pose_enc".into(), out.pose_enc);
    tensors.insert("depth".into(), out.depth);
    tensors.insert("depth_conf".into(), out.depth_conf);
    tensors.insert("world_points".into(), out.world_points.clone());
    tensors.insert("world_points_conf".into(), out.world_points_conf);
    tensors.insert("extrinsic".into(), out.extrinsics);
    tensors.insert("intrinsic".into(), out.intrinsics);
    tensors.insert("images".into(), images.unsqueeze(0)?);
    if let Some(t) = out.tracks {
        let n = t.track.dim(2)?;
        let positions: Vec<[f32; 2]> = t
            .track
            .flatten_all()?
            .to_vec1::<f32>()?
            .chunks_exact(2)
            .map(|c| [c[0], c[1]])
            .collect();
        let points = out.world_points.get(0)?.flatten_all()?.to_vec1::<f32>()?;
        let lifted = dept3r::geometry::lift_tracks(&points, (s, h, w), &positions);
        let flat: Vec<f32> = lifted.into_iter().flatten().collect();
        tensors.insert(
            "track_world".into(),
            Tensor::from_vec(flat, (1, s, n, 3), &device)?,
        );
        tensors.insert("track_list".into(), Tensor::stack(&t.track_list, 0)?);
        tensors.insert("track".into(), t.track);
        tensors.insert("vis".into(), t.vis);
        tensors.insert("conf".into(), t.conf);
    }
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
