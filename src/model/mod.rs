//! The DePT3R network in candle: VGGT (DINOv2 patch embed, alternating-attention aggregator,
//! camera head, DPT depth and point heads) plus DePT3R's motion head, query embedding and
//! intrinsic embedding.
//!
//! ```no_run
//! use dept3r::model::{Dept3r, LoadOptions};
//! let model = Dept3r::load("model.safetensors".as_ref(), None, &LoadOptions::default(),
//!                          &candle_core::Device::Cpu)?;
//! let images = candle_core::Tensor::zeros((1, 2, 3, 294, 518), candle_core::DType::F32,
//!                                         &candle_core::Device::Cpu)?;
//! let out = model.forward(&images, None, 1)?;
//! println!("{:?}", out.world_points.dims());
//! # anyhow::Ok(())
//! ```

pub mod aggregator;
pub mod bundled;
pub mod camera_head;
pub mod config;
pub mod conv;
pub mod dense;
pub mod dino;
pub mod dpt;
pub mod embeddings;
pub mod input;
pub mod layers;
pub mod loading;
pub mod resize;
pub mod rope;
pub mod track_head;

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::kernels::Backend;
/// Process set-up the binaries run once at start-up (see [`crate::kernels`]).
pub use crate::kernels::{pin_thread_count, shorten_candle_spin_for_training, tune_allocator};
pub use config::{ModelConfig, TrackHeadConfig};
pub use layers::MatmulPrecision;
pub use loading::{save_checkpoint, Checkpoint, LoadError};

use aggregator::Aggregator;
use camera_head::CameraHead;
use dpt::{Activation, DptHead};
use loading::{is_addition, MissingAdditions};
use track_head::TrackHead;
pub use track_head::{TrackOptions, TrackPredictions};

/// How a checkpoint is turned into a model.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// For a plain VGGT checkpoint and a config with the DePT3R additions: build them with the
    /// paper's training initialisation (motion head copied from the point head, query and
    /// intrinsic embeddings zero) instead of falling back to reconstruction-only mode.
    pub dept3r_init_from_vggt: bool,
    /// Model dtype (f32 unless a GPU build asks for less).
    pub dtype: Option<DType>,
}

/// Per-call settings of [`Dept3r::forward_with`].
#[derive(Clone, Debug, Default)]
pub struct ForwardOptions {
    /// Index of the query frame q (motion maps are M_{t->q}); 0 when absent.
    pub query: usize,
    /// Keep every aggregator level in the output (parity tests); by default only the levels
    /// the heads read are kept.
    pub keep_all_levels: bool,
    /// Keep the ViT's normalised patch tokens in the output.
    pub keep_vit_tokens: bool,
    /// Frames per DPT-head chunk (memory bound); derived from the image size when `None`.
    pub dpt_frames_chunk: Option<usize>,
    /// Query pixels (x, y) of frame 0, [B, N, 2] or [N, 2], for the track head; no tracking
    /// when `None` (or when the model has no track head, which is an error if queries are
    /// given).
    pub query_points: Option<Tensor>,
    /// How the track head runs.
    pub track: TrackOptions,
}

/// Everything one forward pass predicts. B = batch, S = frames.
pub struct Predictions {
    /// [B, S, 9] pose encoding of the last camera-head iteration.
    pub pose_enc: Tensor,
    /// One [B, S, 9] per camera-head iteration.
    pub pose_enc_list: Vec<Tensor>,
    /// [B, S, 3, 4] camera-from-world, OpenCV axes, world = frame 0's camera.
    pub extrinsics: Tensor,
    /// [B, S, 3, 3] for the model-input image size.
    pub intrinsics: Tensor,
    /// [B, S, H, W, 1]
    pub depth: Tensor,
    /// [B, S, H, W]
    pub depth_conf: Tensor,
    /// [B, S, H, W, 3] in frame 0's camera coordinates.
    pub world_points: Tensor,
    /// [B, S, H, W]
    pub world_points_conf: Tensor,
    /// [B, S, H, W, 3]: M_{t->q}, when the model has a motion head.
    pub motion: Option<Tensor>,
    /// [B, S, H, W]
    pub motion_conf: Option<Tensor>,
    /// Aggregator levels [B, S, P, 2E] (only the kept ones are `Some`).
    pub aggregated_tokens: Vec<Option<Tensor>>,
    /// ViT patch tokens [B*S, Np, E] when asked for.
    pub vit_tokens: Option<Tensor>,
    /// The track head's 2D tracks of [`ForwardOptions::query_points`].
    pub tracks: Option<TrackPredictions>,
}

pub struct Dept3r {
    config: ModelConfig,
    aggregator: Aggregator,
    camera_head: CameraHead,
    point_head: DptHead,
    depth_head: DptHead,
    motion_head: Option<DptHead>,
    track_head: Option<TrackHead>,
    device: Device,
    matmul_precision: MatmulPrecision,
    products_precision: MatmulPrecision,
    backend: Backend,
}

impl Dept3r {
    /// Builds the network from any var builder: a trainable model (every op with a backward
    /// pass) when its tensors are training variables (a `VarMap`), an inference model
    /// otherwise. [`Dept3r::new_with`] and [`Dept3r::trainable`] say which instead.
    pub fn new(vb: VarBuilder, config: &ModelConfig) -> anyhow::Result<Self> {
        config.validate()?;
        let trainable = builds_variables(&vb, config)?;
        let backend = Backend::select(vb.device(), trainable);
        Self::new_with(vb, config, backend)
    }

    /// A trainable model: every op keeps its backward pass (the var builder should hand out
    /// training variables, e.g. from a `VarMap`).
    pub fn trainable(vb: VarBuilder, config: &ModelConfig) -> anyhow::Result<Self> {
        let backend = Backend::select(vb.device(), true);
        Self::new_with(vb, config, backend)
    }

    /// Builds the network with the ops of `backend` in every module.
    pub fn new_with(
        vb: VarBuilder,
        config: &ModelConfig,
        backend: Backend,
    ) -> anyhow::Result<Self> {
        config.validate()?;
        let device = vb.device().clone();
        let aggregator = Aggregator::new(vb.pp("aggregator"), config, backend)?;
        let camera_head = CameraHead::new(vb.pp("camera_head"), config, backend)?;
        let point_head = DptHead::new(vb.pp("point_head"), config, 4, Activation::InvLog, backend)?;
        let depth_head = DptHead::new(vb.pp("depth_head"), config, 2, Activation::Exp, backend)?;
        let motion_head = if config.motion_head {
            Some(DptHead::new(
                vb.pp("motion_head"),
                config,
                4,
                Activation::InvLog,
                backend,
            )?)
        } else {
            None
        };
        let track_head = match &config.track_head {
            Some(_) => Some(TrackHead::new(vb.pp("track_head"), config, backend)?),
            None => None,
        };
        Ok(Self {
            config: config.clone(),
            aggregator,
            camera_head,
            point_head,
            depth_head,
            motion_head,
            track_head,
            device,
            matmul_precision: MatmulPrecision::F32,
            products_precision: MatmulPrecision::F32,
            backend,
        })
    }

    /// Loads a checkpoint by its upstream tensor names (`.safetensors`, `.pt`, `.pth`).
    ///
    /// The config comes from `config`, else from the checkpoint's metadata, else (for a file
    /// whose shapes are VGGT-1B's) the `vggt-1b` preset. A plain VGGT checkpoint with a DePT3R
    /// config runs in reconstruction-only mode unless `opts.dept3r_init_from_vggt` is set.
    pub fn load(
        path: &Path,
        config: Option<ModelConfig>,
        opts: &LoadOptions,
        device: &Device,
    ) -> Result<Self, LoadError> {
        Self::from_checkpoint(Arc::new(Checkpoint::open(path)?), config, opts, device)
    }

    /// [`Dept3r::load`] for an opened checkpoint (a file or bytes embedded in the binary).
    pub fn from_checkpoint(
        ckpt: Arc<Checkpoint>,
        config: Option<ModelConfig>,
        opts: &LoadOptions,
        device: &Device,
    ) -> Result<Self, LoadError> {
        let path = ckpt.path().to_path_buf();
        let path = path.as_path();
        let mut config = match config {
            Some(c) => c,
            None => match ckpt.stored_config()? {
                Some(c) => c,
                None => {
                    guess_config(&ckpt).map_err(|_| LoadError::NoConfig { path: path.into() })?
                }
            },
        };
        config.validate().map_err(|source| LoadError::BadConfig {
            what: format!("model config for {}", path.display()),
            source,
        })?;
        if ckpt.is_training_checkpoint() {
            tracing::info!(
                "{}: a training checkpoint; loading its weights, not its optimiser state",
                path.display()
            );
        }
        let wants_additions = config.motion_head || config.query_embed || config.intrinsic_embed;
        let has_additions = ckpt.shapes().keys().any(|n| is_addition(n));
        let mut init = false;
        if wants_additions && !has_additions {
            if opts.dept3r_init_from_vggt {
                tracing::info!(
                    "{}: VGGT checkpoint; initialising the DePT3R additions (motion head from the point head, embeddings zero)",
                    path.display()
                );
                init = true;
            } else {
                tracing::info!(
                    "{}: plain VGGT checkpoint (no motion head, query or intrinsic embedding): reconstruction-only mode",
                    path.display()
                );
                config.motion_head = false;
                config.query_embed = false;
                config.intrinsic_embed = false;
            }
        }
        if config.track_head.is_some()
            && !ckpt.shapes().keys().any(|n| n.starts_with("track_head."))
        {
            tracing::info!(
                "{}: no track_head.* tensors; loading without the track head (no tracker tracks)",
                path.display()
            );
            config.track_head = None;
        }
        let missing = if init {
            MissingAdditions::InitFromVggt
        } else {
            MissingAdditions::Refuse
        };
        let dtype = opts.dtype.unwrap_or(DType::F32);
        let (vb, log) = loading::strict_var_builder(ckpt.clone(), missing, dtype, device);
        let model =
            Self::new_with(vb, &config, Backend::select(device, false)).map_err(|source| {
                log.take_error().unwrap_or_else(|| LoadError::Build {
                    path: path.into(),
                    source,
                })
            })?;
        loading::check_unexpected(&ckpt, &log)?;
        Ok(model)
    }

    /// Random weights for a config (benchmarks, smoke tests).
    pub fn random(config: &ModelConfig, device: &Device) -> anyhow::Result<Self> {
        let vb = VarBuilder::from_backend(
            Box::new(loading::RandomBackend { seed: 0 }),
            DType::F32,
            device.clone(),
        );
        Self::new_with(vb, config, Backend::select(device, false))
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Runs the transformer blocks' matrix products (ViT, aggregator, camera trunk) in `p`,
    /// keeping the residual stream, the norms and the heads in f32 (upstream's autocast). The
    /// weights of those products are re-stored in `p`, so this is for inference models only.
    /// On the host backend without AMX a bf16 or f16 request runs in f32, the faster path
    /// there ([`MatmulPrecision::products_on`]); that is logged once per process.
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> anyhow::Result<()> {
        let products = p.products_on(self.backend);
        if products != p {
            warn_products_in_f32(p);
        }
        self.aggregator.set_matmul_precision(products)?;
        self.camera_head.set_matmul_precision(products)?;
        self.matmul_precision = p;
        self.products_precision = products;
        Ok(())
    }

    /// The precision asked for with [`Dept3r::set_matmul_precision`].
    pub fn matmul_precision(&self) -> MatmulPrecision {
        self.matmul_precision
    }

    /// The precision the blocks' products run in: the request, or f32 where that is faster.
    pub fn products_precision(&self) -> MatmulPrecision {
        self.products_precision
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The ops this model runs, chosen when it was built.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn has_motion(&self) -> bool {
        self.motion_head.is_some()
    }

    /// Whether the model has VGGT's track head (2D tracks of query points).
    pub fn has_tracker(&self) -> bool {
        self.track_head.is_some()
    }

    /// Queries per tracker run by default at `frames` frames (`None` without a track head).
    pub fn default_track_chunk(&self, frames: usize) -> Option<usize> {
        self.track_head
            .as_ref()
            .map(|t| t.chunk_for_budget(frames, track_head::DEFAULT_CHUNK_BUDGET))
    }

    /// `images` [B, S, 3, H, W] or [S, 3, H, W] in [0, 1]; `intrinsics` [B, S, 3, 3] (or
    /// [S, 3, 3]) of the model-input images, used by the intrinsic embedding; `query` the query
    /// frame index.
    pub fn forward(
        &self,
        images: &Tensor,
        intrinsics: Option<&Tensor>,
        query: usize,
    ) -> anyhow::Result<Predictions> {
        self.forward_with(
            images,
            intrinsics,
            &ForwardOptions {
                query,
                ..Default::default()
            },
        )
    }

    pub fn forward_with(
        &self,
        images: &Tensor,
        intrinsics: Option<&Tensor>,
        opts: &ForwardOptions,
    ) -> anyhow::Result<Predictions> {
        // The CPU kernels split their work over rayon's pool; the forward runs on a pool thread
        // so that each op does not wake the caller ([`crate::kernels`]' `on_pool`). CUDA stays
        // on the caller's thread (its context is bound there).
        if self.device.is_cpu() {
            crate::kernels::on_pool(|| self.forward_here(images, intrinsics, opts))
        } else {
            self.forward_here(images, intrinsics, opts)
        }
    }

    fn forward_here(
        &self,
        images: &Tensor,
        intrinsics: Option<&Tensor>,
        opts: &ForwardOptions,
    ) -> anyhow::Result<Predictions> {
        let images = self.check_images(images)?;
        let (b, s, _c, h, w) = images.dims5()?;
        if opts.query >= s {
            bail!(
                "query frame {} is out of range for {s} frame(s)",
                opts.query
            );
        }
        let intrinsics = match intrinsics {
            Some(k) => Some(self.check_intrinsics(k, b, s)?),
            None => None,
        };
        if intrinsics.is_some() && !self.config.intrinsic_embed {
            tracing::debug!("intrinsics given but the model has no intrinsic embedding: ignored");
        }
        if let (Some(_), Some(head)) = (&opts.query_points, &self.track_head) {
            // Before the aggregator's work: an input too small for the pyramid fails at once.
            head.check_image_size(h, w, self.config.patch_size)?;
        }
        let depth = self.config.aggregator.depth;
        let needed = self.config.needed_layers();
        let keep: Vec<bool> = (0..depth)
            .map(|i| opts.keep_all_levels || needed.contains(&i))
            .collect();
        let t_start = std::time::Instant::now();
        let agg = self.aggregator.forward(
            &images,
            intrinsics.as_ref(),
            Some(opts.query),
            &keep,
            opts.keep_vit_tokens,
        )?;
        let t_agg = t_start.elapsed();
        let last = agg.levels[depth - 1]
            .as_ref()
            .context("last aggregator level missing")?;
        let pose_enc_list = self.camera_head.forward(last)?;
        let pose_enc = pose_enc_list
            .last()
            .context("camera head ran no iteration")?
            .clone();
        let (extrinsics, intrinsics_pred) = pose_tensors(&pose_enc, h, w)?;
        let chunk = opts
            .dpt_frames_chunk
            .unwrap_or_else(|| ((2 * 518 * 518) / (h * w)).clamp(1, 8));
        let ps = agg.patch_start_idx;
        let t_cam = t_start.elapsed();
        let depth_out = self.depth_head.forward(&agg.levels, ps, (h, w), s, chunk)?;
        let t_depth = t_start.elapsed();
        let point_out = self.point_head.forward(&agg.levels, ps, (h, w), s, chunk)?;
        let t_point = t_start.elapsed();
        let (motion, motion_conf) = match &self.motion_head {
            Some(head) => {
                let m = head.forward(&agg.levels, ps, (h, w), s, chunk)?;
                (Some(m.values), Some(m.conf))
            }
            None => (None, None),
        };
        let t_motion = t_start.elapsed();
        let tracks = match (&opts.query_points, &self.track_head) {
            (None, _) => None,
            (Some(_), None) => bail!("query points given but the model has no track head"),
            (Some(q), Some(head)) => {
                let q = match q.rank() {
                    2 => q.unsqueeze(0)?.broadcast_as((b, q.dim(0)?, q.dim(1)?))?,
                    3 => q.clone(),
                    r => bail!("query points must be [N, 2] or [B, N, 2], got rank {r}"),
                };
                Some(head.forward(
                    &agg.levels,
                    ps,
                    (h, w),
                    self.config.patch_size,
                    s,
                    chunk,
                    &q,
                    &opts.track,
                )?)
            }
        };
        tracing::debug!(
            "forward {b}x{s} frames {w}x{h}: aggregator {:.3?}, camera head {:.3?}, depth head {:.3?}, point head {:.3?}, motion head {:.3?}, track head {:.3?}",
            t_agg,
            t_cam - t_agg,
            t_depth - t_cam,
            t_point - t_depth,
            t_motion - t_point,
            t_start.elapsed() - t_motion
        );
        Ok(Predictions {
            pose_enc,
            pose_enc_list,
            extrinsics,
            intrinsics: intrinsics_pred,
            depth: depth_out.values,
            depth_conf: depth_out.conf,
            world_points: point_out.values,
            world_points_conf: point_out.conf,
            motion,
            motion_conf,
            aggregated_tokens: agg.levels,
            vit_tokens: agg.vit_tokens,
            tracks,
        })
    }

    /// Validates the image tensor and brings it to [B, S, 3, H, W] f32 on the model device.
    fn check_images(&self, images: &Tensor) -> anyhow::Result<Tensor> {
        let images = match images.rank() {
            4 => images.unsqueeze(0)?,
            5 => images.clone(),
            r => bail!(
                "images must be [S, 3, H, W] or [B, S, 3, H, W], got rank {r} {:?}",
                images.dims()
            ),
        };
        let (b, s, c, h, w) = images.dims5()?;
        if b == 0 || s == 0 {
            bail!("images hold no frames (shape {:?})", images.dims());
        }
        if c != 3 {
            bail!(
                "images must have 3 (RGB) channels, got {c} (shape {:?})",
                images.dims()
            );
        }
        let p = self.config.patch_size;
        if h == 0 || w == 0 || h % p != 0 || w % p != 0 {
            bail!("image size {w}x{h} (WxH) must be a positive multiple of the patch size {p} on both sides");
        }
        let images = images.to_dtype(DType::F32)?.to_device(&self.device)?;
        let total = images.sum_all()?.to_scalar::<f32>()?;
        if !total.is_finite() {
            bail!("images contain NaN or infinite values");
        }
        Ok(images)
    }

    fn check_intrinsics(&self, k: &Tensor, b: usize, s: usize) -> anyhow::Result<Tensor> {
        let k = match k.rank() {
            3 => k.unsqueeze(0)?,
            4 => k.clone(),
            r => bail!("intrinsics must be [S, 3, 3] or [B, S, 3, 3], got rank {r}"),
        };
        if k.dims() != [b, s, 3, 3] {
            bail!(
                "intrinsics shape {:?} does not match the images: expected [{b}, {s}, 3, 3]",
                k.dims()
            );
        }
        let k = k.to_dtype(DType::F32)?.to_device(&self.device)?;
        let values = k.flatten_all()?.to_vec1::<f32>()?;
        for (i, m) in values.chunks(9).enumerate() {
            if m.iter().any(|v| !v.is_finite()) {
                bail!("intrinsics of frame {i} contain NaN or infinite values: {m:?}");
            }
            if m[0] <= 0.0 || m[4] <= 0.0 {
                bail!(
                    "intrinsics of frame {i} have non-positive focal lengths fx={} fy={}",
                    m[0],
                    m[4]
                );
            }
        }
        Ok(k)
    }
}

/// Extrinsics [B, S, 3, 4] and intrinsics [B, S, 3, 3] of a pose encoding [B, S, 9], through
/// the one implementation in `geometry::pose_encoding`.
pub fn pose_tensors(pose_enc: &Tensor, h: usize, w: usize) -> anyhow::Result<(Tensor, Tensor)> {
    let (b, s, _) = pose_enc.dims3()?;
    let flat = pose_enc
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let mut ext = Vec::with_capacity(b * s * 12);
    let mut intr = Vec::with_capacity(b * s * 9);
    for e in flat.chunks(9) {
        let enc: [f64; 9] = std::array::from_fn(|i| e[i] as f64);
        let (pose, k) = crate::geometry::pose_encoding_to_extri_intri(&enc, h, w);
        let x = crate::geometry::isometry_to_matrix(&pose);
        for r in 0..3 {
            for c in 0..4 {
                ext.push(x[(r, c)] as f32);
            }
            for c in 0..3 {
                intr.push(k[(r, c)] as f32);
            }
        }
    }
    let dev = pose_enc.device();
    Ok((
        Tensor::from_vec(ext, (b, s, 3, 4), dev)?,
        Tensor::from_vec(intr, (b, s, 3, 3), dev)?,
    ))
}

/// Whether `vb` hands out training variables: asks for the aggregator's camera token (with the
/// shape and initialisation the aggregator asks for, so a `VarMap` creates the same variable
/// the model then receives).
fn builds_variables(vb: &VarBuilder, config: &ModelConfig) -> anyhow::Result<bool> {
    let probe = vb
        .pp("aggregator")
        .get((1, 2, 1, config.embed_dim), "camera_token")?;
    Ok(probe.is_variable())
}

/// Recognises VGGT-1B by its shapes when a checkpoint carries no config.
fn guess_config(ckpt: &Checkpoint) -> anyhow::Result<ModelConfig> {
    let pos = ckpt.shapes().get("aggregator.patch_embed.pos_embed");
    let has_24 = ckpt
        .shapes()
        .contains_key("aggregator.frame_blocks.23.attn.qkv.weight")
        && !ckpt
            .shapes()
            .contains_key("aggregator.frame_blocks.24.attn.qkv.weight");
    if pos.map(|p| p.as_slice()) == Some(&[1, 1370, 1024]) && has_24 {
        tracing::info!(
            "{}: shapes match VGGT-1B; using the vggt-1b config",
            ckpt.path().display()
        );
        return Ok(ModelConfig::vggt_1b());
    }
    bail!("its shapes match no preset")
}

impl Dept3r {
    /// The ViT position embedding for an `hp` x `wp` patch grid, [1, 1 + hp*wp, E] (exposed for
    /// parity tests of the bicubic resize).
    pub fn vit_pos_embed(&self, hp: usize, wp: usize) -> anyhow::Result<Tensor> {
        Ok(self.aggregator.patch_embed.interpolated_pos_embed(hp, wp)?)
    }
}

/// The compute device by name: `cpu`, `cuda` or `cuda:N` (needs the `cuda` cargo feature).
pub fn device_from_name(name: &str) -> anyhow::Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        n if n == "cuda" || n.starts_with("cuda:") => {
            let ordinal: usize = match n.strip_prefix("cuda:") {
                Some(i) => i
                    .parse()
                    .with_context(|| format!("bad CUDA device index in {n:?}"))?,
                None => 0,
            };
            if !cfg!(feature = "cuda") {
                bail!("device {n:?} needs a build with `--features cuda`; this binary is CPU-only");
            }
            Device::new_cuda(ordinal).with_context(|| format!("device {n:?} is not available"))
        }
        other => bail!("unknown device {other:?}: use cpu, cuda or cuda:N"),
    }
}

/// Says, once per process, that a `requested` bf16/f16 precision runs its products in f32.
fn warn_products_in_f32(requested: MatmulPrecision) {
    static WARNED: std::sync::Once = std::sync::Once::new();
    WARNED.call_once(|| {
        tracing::warn!(
            "matmul precision {requested}: the products run in f32, because this CPU has no AMX \
             (or DEPT3R_NO_AMX is set) and candle's CPU {requested} matmuls are slower than f32"
        );
    });
}

/// The model a command runs: `weights` with an optional `config` (preset name or JSON path),
/// or, without weights, the default model embedded in the binary (when this build has one).
pub fn load_for_cli(
    weights: Option<&Path>,
    config: Option<&str>,
    device: &Device,
) -> Result<Dept3r, LoadError> {
    let config = config
        .map(|spec| {
            ModelConfig::from_name_or_path(spec).map_err(|source| LoadError::BadConfig {
                what: format!("model config {spec:?}"),
                source,
            })
        })
        .transpose()?;
    match weights {
        Some(w) => Dept3r::load(w, config, &LoadOptions::default(), device),
        None => {
            if config.is_some() {
                tracing::warn!(
                    "--config is ignored without --weights: the bundled model carries its own"
                );
            }
            bundled::load_bundled(device)
        }
    }
}

#[cfg(test)]
pub(crate) use crate::kernels::test_util::max_abs_diff;

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// Device names: the CPU, and errors that quote what was given.
    #[test]
    fn device_names_parse_or_say_what_is_wrong() {
        assert!(device_from_name("cpu").unwrap().is_cpu());
        let err = format!("{:#}", device_from_name("tpu").unwrap_err());
        assert!(err.contains("\"tpu\"") && err.contains("cuda:N"), "{err}");
        let err = format!("{:#}", device_from_name("cuda:x").unwrap_err());
        assert!(err.contains("bad CUDA device index"), "{err}");
        #[cfg(not(feature = "cuda"))]
        {
            let err = format!("{:#}", device_from_name("cuda:1").unwrap_err());
            assert!(err.contains("--features cuda"), "{err}");
        }
    }

    /// On the host backend without AMX a bf16 or f16 request runs the f32 products (the faster
    /// path there): the outputs are f32's, bit for bit. With AMX, and on the portable backend
    /// (CUDA's), the request stands.
    #[test]
    fn half_precision_without_amx_runs_the_f32_products() {
        use crate::kernels::HostKernels;
        let dev = Device::Cpu;
        let no_amx = Backend::Host(HostKernels {
            amx: false,
            gemm_attention: false,
        });
        let amx = Backend::Host(HostKernels {
            amx: true,
            gemm_attention: false,
        });
        for p in [MatmulPrecision::Bf16, MatmulPrecision::F16] {
            assert_eq!(p.products_on(no_amx), MatmulPrecision::F32);
            assert_eq!(p.products_on(Backend::Portable), p);
        }
        assert_eq!(
            MatmulPrecision::Bf16.products_on(amx),
            MatmulPrecision::Bf16
        );
        let vb = VarBuilder::from_backend(
            Box::new(loading::RandomBackend { seed: 0 }),
            DType::F32,
            dev.clone(),
        );
        let mut model = Dept3r::new_with(vb, &ModelConfig::tiny(), no_amx).unwrap();
        let images = Tensor::rand(0f32, 1.0, (1, 2, 3, 28, 42), &dev).unwrap();
        let f32_out = model.forward(&images, None, 0).unwrap();
        for p in [MatmulPrecision::Bf16, MatmulPrecision::F16] {
            model.set_matmul_precision(p).unwrap();
            assert_eq!(model.matmul_precision(), p);
            assert_eq!(model.products_precision(), MatmulPrecision::F32);
            let out = model.forward(&images, None, 0).unwrap();
            for (name, a, b) in [
                ("depth", &out.depth, &f32_out.depth),
                ("world_points", &out.world_points, &f32_out.world_points),
                (
                    "pose_enc",
                    out.pose_enc_list.last().unwrap(),
                    f32_out.pose_enc_list.last().unwrap(),
                ),
            ] {
                assert_eq!(a.dtype(), DType::F32);
                let d = max_abs_diff(a, b);
                assert!(d == 0.0, "[{p}] {name} differs from f32 by {d}");
            }
        }
    }

    /// The fused inference kernels have no backward pass, so a model built from a `VarMap`
    /// must not take them: every weight of the heads and of the aggregator gets a gradient.
    #[test]
    fn a_trainable_model_gets_gradients_everywhere() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = ModelConfig::tiny();
        let model = Dept3r::new(vb, &cfg).unwrap();
        // A VarMap starts at zero, where most gradients vanish: random weights instead, from a
        // seeded generator in name order: candle's CPU generator cannot be seeded, and one
        // run with unseeded draws found no gradient anywhere in the depth head.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut uniform = |shape: &candle_core::Shape, lo: f32, hi: f32| {
            let v: Vec<f32> = (0..shape.elem_count())
                .map(|_| rng.gen_range(lo..hi))
                .collect();
            Tensor::from_vec(v, shape.clone(), &dev).unwrap()
        };
        {
            let data = varmap.data().lock().unwrap();
            let mut names: Vec<&String> = data.keys().collect();
            names.sort();
            for name in names {
                let var = &data[name];
                // Uniform in ±0.35: standard deviation 0.2.
                var.set(&uniform(var.shape(), -0.35, 0.35)).unwrap();
            }
        }
        let images = uniform(&candle_core::Shape::from((1, 2, 3, 28, 42)), 0.0, 1.0);
        let out = model.forward(&images, None, 0).unwrap();
        let loss = (out.depth.sum_all().unwrap()
            + out.world_points.sum_all().unwrap()
            + out.pose_enc_list.last().unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let data = varmap.data().lock().unwrap();
        let mut missing: Vec<&str> = data
            .iter()
            .filter(|(name, _)| {
                ["aggregator.", "depth_head.", "point_head.", "camera_head."]
                    .iter()
                    .any(|p| name.starts_with(p))
            })
            // DINOv2's mask token is for masked pre-training; upstream VGGT never uses it.
            .filter(|(name, _)| name.as_str() != "aggregator.patch_embed.mask_token")
            .filter(|(_, var)| {
                grads.get(var.as_tensor()).is_none_or(|g| {
                    g.abs()
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                        == 0.0
                })
            })
            .map(|(name, _)| name.as_str())
            .collect();
        missing.sort();
        assert!(missing.is_empty(), "no gradient for {missing:?}");
    }
}
