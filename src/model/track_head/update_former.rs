//! The tracker's `EfficientUpdateFormer` (after CoTracker): attention along time per track,
//! then across tracks through a small set of learned virtual tracks, per frame.
//!
//! Both block kinds normalise their input and add the attention output to the *normalised*
//! input (upstream's `x = norm1(x); x = x + attn(x)`), unlike a pre-norm block. The attention
//! layers are `nn.MultiheadAttention`: one `in_proj_weight` [3H, H] holding q, k and v.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use crate::kernels::{self, Backend, HeadKernel};
use crate::model::config::TrackHeadConfig;
use crate::model::layers::{linear, scaled_dot_product_attention, CastLinear, LayerNorm, Mlp};

/// `nn.MultiheadAttention(batch_first=True)` without masks or dropout.
#[derive(Clone, Debug)]
struct MultiheadAttention {
    /// q, k, v together (self-attention) ...
    qkv: CastLinear,
    /// ... and apart (cross-attention).
    q: CastLinear,
    kv: CastLinear,
    out: CastLinear,
    heads: usize,
    backend: Backend,
    head_kernel: HeadKernel,
}

impl MultiheadAttention {
    fn new(vb: VarBuilder, dim: usize, heads: usize, backend: Backend) -> Result<Self> {
        let w = vb.get((3 * dim, dim), "in_proj_weight")?;
        let b = vb.get(3 * dim, "in_proj_bias")?;
        let part = |start: usize, len: usize| -> Result<CastLinear> {
            Ok(CastLinear::new(
                Linear::new(w.narrow(0, start, len)?, Some(b.narrow(0, start, len)?)),
                backend,
            ))
        };
        Ok(Self {
            qkv: CastLinear::new(Linear::new(w.clone(), Some(b.clone())), backend),
            q: part(0, dim)?,
            kv: part(dim, 2 * dim)?,
            out: CastLinear::new(linear(vb.pp("out_proj"), dim, dim, true)?, backend),
            heads,
            backend,
            head_kernel: backend
                .host()
                .map_or(HeadKernel::F32, |h| h.head_kernel(false)),
        })
    }

    /// `x` [B, L, H] attending to itself.
    fn self_attention(&self, x: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(x)?;
        if self.backend.host().is_some() && !self.backend.is_differentiable() {
            let out =
                kernels::fused_self_attention(&qkv, self.heads, None, None, self.head_kernel)?;
            return self.out.forward(&out);
        }
        let (b, l, h3) = qkv.dims3()?;
        let h = h3 / 3;
        let hd = h / self.heads;
        let qkv = qkv
            .reshape((b, l, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let out = scaled_dot_product_attention(&q, &k, &v, self.backend)?;
        self.out.forward(&out.transpose(1, 2)?.reshape((b, l, h))?)
    }

    /// `x` [B, L, H] attending to `context` [B, M, H].
    fn cross_attention(&self, x: &Tensor, context: &Tensor) -> Result<Tensor> {
        let (b, l, h) = x.dims3()?;
        let m = context.dim(1)?;
        let hd = h / self.heads;
        let q = self
            .q
            .forward(x)?
            .reshape((b, l, self.heads, hd))?
            .transpose(1, 2)?
            .contiguous()?;
        let kv = self
            .kv
            .forward(context)?
            .reshape((b, m, 2, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let k = kv.get(0)?.contiguous()?;
        let v = kv.get(1)?.contiguous()?;
        let out = scaled_dot_product_attention(&q, &k, &v, self.backend)?;
        self.out.forward(&out.transpose(1, 2)?.reshape((b, l, h))?)
    }
}

/// Upstream's `AttnBlock`.
#[derive(Clone, Debug)]
struct AttnBlock {
    norm1: LayerNorm,
    norm2: LayerNorm,
    attn: MultiheadAttention,
    mlp: Mlp,
}

impl AttnBlock {
    fn new(vb: VarBuilder, cfg: &TrackHeadConfig, backend: Backend) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), h, 1e-5, backend)?,
            norm2: LayerNorm::new(vb.pp("norm2"), h, 1e-5, backend)?,
            attn: MultiheadAttention::new(vb.pp("attn"), h, cfg.num_heads, backend)?,
            mlp: Mlp::new(vb.pp("mlp"), h, mlp_hidden(cfg), h, backend)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(x)?;
        let x = (&x + self.attn.self_attention(&x)?)?;
        &x + self.mlp.forward(&self.norm2.forward(&x)?)?
    }
}

/// Upstream's `CrossAttnBlock`.
#[derive(Clone, Debug)]
struct CrossAttnBlock {
    norm1: LayerNorm,
    norm_context: LayerNorm,
    norm2: LayerNorm,
    attn: MultiheadAttention,
    mlp: Mlp,
}

impl CrossAttnBlock {
    fn new(vb: VarBuilder, cfg: &TrackHeadConfig, backend: Backend) -> Result<Self> {
        let h = cfg.hidden_size;
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), h, 1e-5, backend)?,
            norm_context: LayerNorm::new(vb.pp("norm_context"), h, 1e-5, backend)?,
            norm2: LayerNorm::new(vb.pp("norm2"), h, 1e-5, backend)?,
            attn: MultiheadAttention::new(vb.pp("cross_attn"), h, cfg.num_heads, backend)?,
            mlp: Mlp::new(vb.pp("mlp"), h, mlp_hidden(cfg), h, backend)?,
        })
    }

    fn forward(&self, x: &Tensor, context: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(x)?;
        let context = self.norm_context.forward(context)?;
        let x = (&x + self.attn.cross_attention(&x, &context)?)?;
        &x + self.mlp.forward(&self.norm2.forward(&x)?)?
    }
}

/// `int(hidden_size * mlp_ratio)`, as upstream truncates it.
fn mlp_hidden(cfg: &TrackHeadConfig) -> usize {
    (cfg.hidden_size as f64 * cfg.mlp_ratio) as usize
}

#[derive(Clone, Debug)]
pub struct UpdateFormer {
    input_norm: LayerNorm,
    input_transform: CastLinear,
    output_norm: LayerNorm,
    flow_head: CastLinear,
    /// [V, 1, H]
    virtual_tracks: Tensor,
    time_blocks: Vec<AttnBlock>,
    space_virtual_blocks: Vec<AttnBlock>,
    space_point2virtual_blocks: Vec<CrossAttnBlock>,
    space_virtual2point_blocks: Vec<CrossAttnBlock>,
}

impl UpdateFormer {
    pub fn new(vb: VarBuilder, cfg: &TrackHeadConfig, backend: Backend) -> Result<Self> {
        let d = cfg.transformer_dim();
        let h = cfg.hidden_size;
        let blocks = |name: &str| -> Result<Vec<AttnBlock>> {
            (0..cfg.depth)
                .map(|i| AttnBlock::new(vb.pp(format!("{name}.{i}")), cfg, backend))
                .collect()
        };
        let cross = |name: &str| -> Result<Vec<CrossAttnBlock>> {
            (0..cfg.depth)
                .map(|i| CrossAttnBlock::new(vb.pp(format!("{name}.{i}")), cfg, backend))
                .collect()
        };
        let v = cfg.num_virtual_tracks;
        Ok(Self {
            input_norm: LayerNorm::new(vb.pp("input_norm"), d, 1e-5, backend)?,
            input_transform: CastLinear::new(
                linear(vb.pp("input_transform"), d, h, true)?,
                backend,
            ),
            output_norm: LayerNorm::new(vb.pp("output_norm"), h, 1e-5, backend)?,
            flow_head: CastLinear::new(
                linear(vb.pp("flow_head"), h, cfg.features + 2, true)?,
                backend,
            ),
            virtual_tracks: vb.get((1, v, 1, h), "virual_tracks")?.reshape((v, 1, h))?,
            time_blocks: blocks("time_blocks")?,
            space_virtual_blocks: blocks("space_virtual_blocks")?,
            space_point2virtual_blocks: cross("space_point2virtual_blocks")?,
            space_virtual2point_blocks: cross("space_virtual2point_blocks")?,
        })
    }

    /// `x` [N, S, transformer_dim] (the N tracks of one batch item) -> [N, S, features + 2].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, s, _) = x.dims3()?;
        let init = self.input_transform.forward(&self.input_norm.forward(x)?)?;
        let h = init.dim(2)?;
        let v = self.virtual_tracks.dim(0)?;
        let virtual_tokens = self.virtual_tracks.broadcast_as((v, s, h))?;
        let mut tokens = Tensor::cat(&[&init, &virtual_tokens.contiguous()?], 0)?; // [N+V, S, H]
                                                                                   // Upstream runs a space step after time block i when i % (time/space depth) == 0; the
                                                                                   // depths are equal, so after every one.
        for (i, time) in self.time_blocks.iter().enumerate() {
            tokens = time.forward(&tokens)?;
            let space = tokens.transpose(0, 1)?.contiguous()?; // [S, N+V, H]
            let points = space.narrow(1, 0, n)?.contiguous()?;
            let virt = space.narrow(1, n, v)?.contiguous()?;
            let virt = self.space_virtual2point_blocks[i].forward(&virt, &points)?;
            let virt = self.space_virtual_blocks[i].forward(&virt)?;
            let points = self.space_point2virtual_blocks[i].forward(&points, &virt)?;
            tokens = Tensor::cat(&[points, virt], 1)?
                .transpose(0, 1)?
                .contiguous()?;
        }
        let tokens = (tokens.narrow(0, 0, n)? + init)?;
        self.flow_head.forward(&self.output_norm.forward(&tokens)?)
    }
}
