//! DINOv2 ViT with register tokens (`aggregator.patch_embed`), as VGGT uses it: the whole ViT
//! runs per image and its normalised patch tokens are the aggregator's input.
//!
//! Token layout: `[cls, reg_0..reg_{R-1}, patches]`. The position embedding is added to
//! `[cls, patches]` before the registers are inserted (registers get none). LayerNorm eps is
//! 1e-6 everywhere in the ViT (the aggregator uses 1e-5).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::config::ModelConfig;
use super::layers::{Block, BlockSpec, LayerNorm, MatmulPrecision};
use super::resize::Resize2d;
use crate::kernels::Backend;

#[derive(Clone, Debug)]
pub struct DinoVit {
    proj_weight: Tensor, // [E, 3 * p * p] (conv kernel flattened)
    proj_bias: Tensor,
    cls_token: Tensor,       // [1, 1, E]
    register_tokens: Tensor, // [1, R, E]
    pos_embed: Tensor,       // [1, 1 + M*M, E]
    blocks: Vec<Block>,
    norm: LayerNorm,
    patch: usize,
    embed_dim: usize,
    grid: usize,
    num_registers: usize,
}

impl DinoVit {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, backend: Backend) -> Result<Self> {
        let e = cfg.embed_dim;
        let p = cfg.patch_size;
        let grid = cfg.img_size / p;
        let proj_weight = vb
            .pp("patch_embed.proj")
            .get((e, 3, p, p), "weight")?
            .reshape((e, 3 * p * p))?;
        let proj_bias = vb.pp("patch_embed.proj").get(e, "bias")?;
        // Present in every DINOv2 checkpoint but unused at inference (no masking).
        let _mask_token = vb.get((1, e), "mask_token")?;
        let spec = BlockSpec {
            dim: e,
            num_heads: cfg.patch_embed.num_heads,
            mlp_ratio: cfg.patch_embed.mlp_ratio,
            norm_eps: 1e-6,
            qk_norm: false,
        };
        let blocks = (0..cfg.patch_embed.depth)
            .map(|i| Block::new(vb.pp(format!("blocks.{i}")), spec, backend))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            proj_weight,
            proj_bias,
            cls_token: vb.get((1, 1, e), "cls_token")?,
            register_tokens: vb.get((1, cfg.num_register_tokens, e), "register_tokens")?,
            pos_embed: vb.get((1, 1 + grid * grid, e), "pos_embed")?,
            blocks,
            norm: LayerNorm::new(vb.pp("norm"), e, 1e-6, backend)?,
            patch: p,
            embed_dim: e,
            grid,
            num_registers: cfg.num_register_tokens,
        })
    }

    /// The position embedding added to `[cls, patches]` for an `hp` x `wp` patch grid:
    /// [1, 1 + hp*wp, E]. Upstream skips the resize only when the grid matches and the image
    /// is square; otherwise the M x M grid goes through the antialiased bicubic resize.
    pub fn interpolated_pos_embed(&self, hp: usize, wp: usize) -> Result<Tensor> {
        let m = self.grid;
        if hp * wp == m * m && hp == wp {
            return Ok(self.pos_embed.clone());
        }
        let cls = self.pos_embed.narrow(1, 0, 1)?;
        let grid = self
            .pos_embed
            .narrow(1, 1, m * m)?
            .reshape((m, m, self.embed_dim))?
            .permute((2, 0, 1))?; // [E, M, M]
        let resize = Resize2d::bicubic_antialias((m, m), (hp, wp), grid.device())?;
        let patches =
            resize
                .forward(&grid)?
                .permute((1, 2, 0))?
                .reshape((1, hp * wp, self.embed_dim))?;
        Tensor::cat(&[cls, patches], 1)
    }

    /// Conv2d(kernel = stride = patch) as patchify + matmul (exact, since windows don't overlap).
    fn embed_patches(&self, images: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = images.dims4()?;
        let p = self.patch;
        let (hp, wp) = (h / p, w / p);
        let cols = images
            .reshape((n, c, hp, p, wp, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n * hp * wp, c * p * p))?;
        cols.matmul(&self.proj_weight.t()?)?
            .broadcast_add(&self.proj_bias)?
            .reshape((n, hp * wp, self.embed_dim))
    }

    /// The precision of every block's matrix products (see [`MatmulPrecision`]).
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<()> {
        self.blocks
            .iter_mut()
            .try_for_each(|b| b.set_matmul_precision(p))
    }

    /// `images` [N, 3, H, W] (ImageNet-normalised) -> normalised patch tokens [N, Np, E].
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (n, _, h, w) = images.dims4()?;
        let (hp, wp) = (h / self.patch, w / self.patch);
        let patches = self.embed_patches(images)?;
        let cls = self.cls_token.broadcast_as((n, 1, self.embed_dim))?;
        let x = Tensor::cat(&[&cls, &patches], 1)?;
        let x = x.broadcast_add(&self.interpolated_pos_embed(hp, wp)?)?;
        let regs = self
            .register_tokens
            .broadcast_as((n, self.num_registers, self.embed_dim))?;
        let mut x = Tensor::cat(&[&x.narrow(1, 0, 1)?, &regs, &x.narrow(1, 1, hp * wp)?], 1)?;
        for (i, block) in self.blocks.iter().enumerate() {
            let t = std::time::Instant::now();
            x = block.forward(&x, None)?;
            tracing::trace!("ViT block {i}: {:.2?}", t.elapsed());
        }
        // The final norm is per token, so dropping cls and registers first is exact.
        self.norm
            .forward(&x.narrow(1, 1 + self.num_registers, hp * wp)?)
    }
}
