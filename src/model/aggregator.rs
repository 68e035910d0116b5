//! VGGT's alternating-attention aggregator, with DePT3R's intrinsic and query embeddings.
//!
//! Per frame: `[camera, reg x R, patches]` (patch_start_idx = 1 + R). Frame 0 takes slot 0 of
//! `camera_token` / `register_token`, every other frame slot 1: that is the only thing that
//! tells the network which frame is the reference. Level i runs frame block i (attention within
//! each frame) and then global block i (attention over all frames' tokens, frame-major), and
//! outputs `cat(frame_out_i, global_out_i)` on the channel axis: [B, S, P, 2E].

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::config::ModelConfig;
use super::dino::DinoVit;
use super::embeddings::{IntrinsicEmbed, QueryEmbed};
use super::layers::{Block, BlockSpec, MatmulPrecision};
use super::rope::{frame_positions, RopeTables};
use crate::kernels::Backend;

/// ImageNet statistics (upstream's non-persistent `_resnet_mean` / `_resnet_std` buffers: in no
/// checkpoint, so they are constants here).
pub const RESNET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const RESNET_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Clone, Debug)]
pub struct Aggregator {
    pub(crate) patch_embed: DinoVit,
    camera_token: Tensor,   // [1, 2, 1, E]
    register_token: Tensor, // [1, 2, R, E]
    frame_blocks: Vec<Block>,
    global_blocks: Vec<Block>,
    intrinsic_embed: Option<IntrinsicEmbed>,
    query_embed: Option<QueryEmbed>,
    embed_dim: usize,
    num_registers: usize,
    patch: usize,
    head_dim: usize,
    rope_freq: f64,
}

/// What the aggregator returns: the levels the caller asked to keep (others are `None`, which
/// keeps memory bounded: at 518² one level is 11 MB per frame) and the ViT tokens if asked.
pub struct AggregatorOutput {
    pub levels: Vec<Option<Tensor>>,
    pub patch_start_idx: usize,
    pub vit_tokens: Option<Tensor>,
}

impl Aggregator {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, backend: Backend) -> Result<Self> {
        let e = cfg.embed_dim;
        let r = cfg.num_register_tokens;
        let spec = BlockSpec {
            dim: e,
            num_heads: cfg.aggregator.num_heads,
            mlp_ratio: cfg.aggregator.mlp_ratio,
            norm_eps: 1e-5,
            qk_norm: true,
        };
        let blocks = |name: &str| {
            (0..cfg.aggregator.depth)
                .map(|i| Block::new(vb.pp(format!("{name}.{i}")), spec, backend))
                .collect::<Result<Vec<_>>>()
        };
        Ok(Self {
            patch_embed: DinoVit::new(vb.pp("patch_embed"), cfg, backend)?,
            camera_token: vb.get((1, 2, 1, e), "camera_token")?,
            register_token: vb.get((1, 2, r, e), "register_token")?,
            frame_blocks: blocks("frame_blocks")?,
            global_blocks: blocks("global_blocks")?,
            intrinsic_embed: if cfg.intrinsic_embed {
                Some(IntrinsicEmbed::new(vb.pp("intrinsic_embed"), e)?)
            } else {
                None
            },
            query_embed: if cfg.query_embed {
                Some(QueryEmbed::new(vb.clone(), e)?)
            } else {
                None
            },
            embed_dim: e,
            num_registers: r,
            patch: cfg.patch_size,
            head_dim: e / cfg.aggregator.num_heads,
            rope_freq: cfg.aggregator.rope_freq,
        })
    }

    /// Slot 0 for frame 0, slot 1 for the others: [1, 2, n, E] -> [B, S, n, E].
    fn per_frame_special(token: &Tensor, b: usize, s: usize) -> Result<Tensor> {
        let (_, _, n, e) = token.dims4()?;
        let first = token.narrow(1, 0, 1)?;
        let t = if s > 1 {
            let rest = token.narrow(1, 1, 1)?.broadcast_as((1, s - 1, n, e))?;
            Tensor::cat(&[&first, &rest], 1)?
        } else {
            first
        };
        t.broadcast_as((b, s, n, e))?.contiguous()
    }

    /// `images` [B, S, 3, H, W] in [0, 1]; `intrinsics` [B, S, 3, 3] of the same images;
    /// `keep[i]` says whether level i is returned.
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<()> {
        self.patch_embed.set_matmul_precision(p)?;
        self.frame_blocks
            .iter_mut()
            .chain(self.global_blocks.iter_mut())
            .try_for_each(|b| b.set_matmul_precision(p))
    }

    pub fn forward(
        &self,
        images: &Tensor,
        intrinsics: Option<&Tensor>,
        query: Option<usize>,
        keep: &[bool],
        keep_vit_tokens: bool,
    ) -> Result<AggregatorOutput> {
        let (b, s, c, h, w) = images.dims5()?;
        let dev = images.device();
        let (hp, wp) = (h / self.patch, w / self.patch);
        let e = self.embed_dim;
        let mean = Tensor::new(&RESNET_MEAN, dev)?.reshape((1, 1, 3, 1, 1))?;
        let std = Tensor::new(&RESNET_STD, dev)?.reshape((1, 1, 3, 1, 1))?;
        let normed = images.broadcast_sub(&mean)?.broadcast_div(&std)?;
        let t0 = std::time::Instant::now();
        let vit = self
            .patch_embed
            .forward(&normed.reshape((b * s, c, h, w))?)?; // [B*S, Np, E]
        tracing::debug!("ViT patch embed: {:.3?}", t0.elapsed());
        let mut patches = vit.reshape((b, s, hp * wp, e))?;
        if let (Some(embed), Some(k)) = (&self.intrinsic_embed, intrinsics) {
            let add = embed.forward(k, h, w)?.unsqueeze(2)?; // [B, S, 1, E]
            patches = patches.broadcast_add(&add)?;
        }
        let cam = Self::per_frame_special(&self.camera_token, b, s)?;
        let reg = Self::per_frame_special(&self.register_token, b, s)?;
        let mut tokens = Tensor::cat(&[&cam, &reg, &patches], 2)?; // [B, S, P, E]
        if let (Some(embed), Some(q)) = (&self.query_embed, query) {
            tokens = embed.apply(&tokens, q)?;
        }
        let special = 1 + self.num_registers;
        let p = special + hp * wp;
        let positions = frame_positions(special, hp, wp);
        let frame_rope = RopeTables::new(&positions, self.head_dim, self.rope_freq, dev)?;
        let global_rope = frame_rope.repeat_frames(s)?;

        let mut tokens = tokens.reshape((b * s, p, e))?;
        let mut levels = Vec::with_capacity(self.frame_blocks.len());
        for (i, (fb, gb)) in self
            .frame_blocks
            .iter()
            .zip(&self.global_blocks)
            .enumerate()
        {
            let t = std::time::Instant::now();
            tokens = fb.forward(&tokens, Some(&frame_rope))?;
            let frame_out = tokens.reshape((b, s, p, e))?;
            let t_frame = t.elapsed();
            tokens = gb.forward(&tokens.reshape((b, s * p, e))?, Some(&global_rope))?;
            let global_out = tokens.reshape((b, s, p, e))?;
            tracing::trace!(
                "aggregator level {i}: frame block {t_frame:.2?}, global block {:.2?}",
                t.elapsed() - t_frame
            );
            tokens = tokens.reshape((b * s, p, e))?;
            levels.push(if keep.get(i).copied().unwrap_or(false) {
                Some(Tensor::cat(&[&frame_out, &global_out], 3)?)
            } else {
                None
            });
        }
        Ok(AggregatorOutput {
            levels,
            patch_start_idx: special,
            vit_tokens: keep_vit_tokens.then_some(vit),
        })
    }
}
