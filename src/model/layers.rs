//! Building blocks shared by the ViT, the aggregator and the camera head: LayerNorm, the MLP,
//! attention (optionally with qk-norm and 2D RoPE) and the pre-norm transformer block with
//! LayerScale.
//!
//! Every op has two paths. The inference path uses candle's fused kernels
//! (`layer_norm`, `softmax_last_dim`, `rope`), which have no backward pass in candle 0.11, and
//! on the CPU this crate's kernels ([`crate::kernels`]). The differentiable path spells the same
//! maths out with basic ops. Each module stores the [`Backend`] its model was built with and
//! takes that path: a model built from a `VarMap` trains, a model built from a checkpoint runs
//! fast.

use std::sync::Arc;

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

use super::rope::RopeTables;
use crate::kernels::{self, Backend, HeadKernel, PackedLinear, QkNormHost};

/// Upper bound on the elements of one attention score block (heads x queries x keys). Above it
/// the queries are processed in chunks, so memory stays linear in the number of tokens for long
/// windows (global attention over S frames would otherwise need an (S*P)^2 matrix per head).
const MAX_SCORE_ELEMS: usize = 1 << 25; // 128 MiB of f32

/// A linear layer `y = x W^T + b` loaded with PyTorch's layout `[out, in]`.
pub fn linear(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear> {
    let w = vb.get((out_dim, in_dim), "weight")?;
    let b = if bias {
        Some(vb.get(out_dim, "bias")?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// LayerNorm over the last axis with the biased variance and `eps` inside the square root, as
/// `torch.nn.LayerNorm`. `affine = false` gives the parameter-free variant (camera head adaLN).
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Option<Tensor>,
    bias: Option<Tensor>,
    eps: f64,
    /// The composed form (a backward pass) instead of candle's fused op.
    differentiable: bool,
    /// Training on the CPU kernels: the one-op form with its backward pass.
    cpu_kernels: bool,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64, backend: Backend) -> Result<Self> {
        Ok(Self {
            weight: Some(vb.get(dim, "weight")?),
            bias: Some(vb.get(dim, "bias")?),
            eps,
            differentiable: backend.is_differentiable(),
            cpu_kernels: backend.cpu_kernels(),
        })
    }

    /// Without parameters. Candle's fused op has no backward pass, so a differentiable
    /// backend takes the composed form, as the affine norms do.
    pub fn no_affine(eps: f64, backend: Backend) -> Self {
        Self {
            weight: None,
            bias: None,
            eps,
            differentiable: backend.is_differentiable(),
            cpu_kernels: backend.cpu_kernels(),
        }
    }

    /// Weight and bias as host f32 vectors (ones and zeros without affine parameters).
    pub fn host_params(&self, dim: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let host = |t: &Option<Tensor>, fill: f32| match t {
            Some(t) => t.to_dtype(DType::F32)?.to_vec1::<f32>(),
            None => Ok(vec![fill; dim]),
        };
        Ok((host(&self.weight, 1.0)?, host(&self.bias, 0.0)?))
    }

    /// The spelled-out form: differentiable, and the reference the fused kernel is tested against.
    pub fn forward_composed(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let mut y = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        if let Some(w) = &self.weight {
            y = y.broadcast_mul(w)?;
        }
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        Ok(y)
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.differentiable && self.cpu_kernels && x.dtype() == DType::F32 {
            // One op with its backward pass instead of eight nodes (crate::kernels::norm).
            let dim = x.dim(D::Minus1)?;
            let ones;
            let zeros;
            let w = match &self.weight {
                Some(w) => w,
                None => {
                    ones = Tensor::ones(dim, x.dtype(), x.device())?;
                    &ones
                }
            };
            let b = match &self.bias {
                Some(b) => b,
                None => {
                    zeros = Tensor::zeros(dim, x.dtype(), x.device())?;
                    &zeros
                }
            };
            if w.dtype() == DType::F32 && b.dtype() == DType::F32 {
                return crate::kernels::layer_norm_differentiable(x, w, b, self.eps);
            }
        }
        if self.differentiable || x.dtype() != DType::F32 {
            return self.forward_composed(x);
        }
        let dim = x.dim(D::Minus1)?;
        let x = x.contiguous()?;
        match (&self.weight, &self.bias) {
            (Some(w), Some(b)) => candle_nn::ops::layer_norm(&x, w, b, self.eps as f32),
            _ => {
                let ones = Tensor::ones(dim, x.dtype(), x.device())?;
                let zeros = Tensor::zeros(dim, x.dtype(), x.device())?;
                candle_nn::ops::layer_norm(&x, &ones, &zeros, self.eps as f32)
            }
        }
    }
}

/// Softmax over the last axis: fused for inference; for training one op with its backward
/// pass on the CPU kernels (f32), composed (max-subtracted) elsewhere.
pub fn softmax_last_dim(x: &Tensor, backend: Backend) -> Result<Tensor> {
    let differentiable = backend.is_differentiable();
    if differentiable && backend.cpu_kernels() && x.dtype() == DType::F32 {
        return crate::kernels::softmax_last_dim_differentiable(x);
    }
    if differentiable {
        let max = x.max_keepdim(D::Minus1)?;
        let e = x.broadcast_sub(&max)?.exp()?;
        let s = e.sum_keepdim(D::Minus1)?;
        e.broadcast_div(&s)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// The precision of the transformer blocks' matrix products (qkv, attention, projection, MLP),
/// as upstream runs them under `torch.autocast`: the residual stream, LayerNorms, RoPE, softmax
/// and the heads stay f32. `F32` everywhere is the CPU default (the parity reference); bf16 is the
/// GPU default. On a CPU with AMX, bf16 runs the projections, MLPs and attention products on AMX
/// tiles (much faster than f32). Candle's CPU bf16/f16 matmuls are slower than f32, so on the
/// host backend without AMX a bf16 or f16 request runs its products in f32
/// ([`MatmulPrecision::products_on`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MatmulPrecision {
    #[default]
    F32,
    Bf16,
    F16,
}

impl MatmulPrecision {
    pub fn dtype(self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::Bf16 => DType::BF16,
            Self::F16 => DType::F16,
        }
    }

    /// The precision the products of this request run in on `backend`: f32 on the host
    /// backend without AMX (candle's CPU bf16/f16 matmuls are slower than f32 there, and no
    /// host kernel takes f16), the request itself elsewhere (the portable backend, which CUDA
    /// runs, honours bf16 and f16).
    pub fn products_on(self, backend: Backend) -> Self {
        match backend.host() {
            Some(h) if !h.amx => Self::F32,
            _ => self,
        }
    }

    /// The default for a device: bf16 on CUDA (upstream's autocast), f32 elsewhere.
    pub fn default_for(device: &candle_core::Device) -> Self {
        if device.is_cuda() {
            Self::Bf16
        } else {
            Self::F32
        }
    }
}

impl std::str::FromStr for MatmulPrecision {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f32" | "fp32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "f16" | "fp16" => Ok(Self::F16),
            other => Err(format!(
                "unknown matmul precision {other:?} (f32, bf16 or f16)"
            )),
        }
    }
}

impl std::fmt::Display for MatmulPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::F16 => "f16",
        })
    }
}

/// A linear layer whose product may run in a lower precision than its input: the input is cast
/// to the weights' dtype and the result back to the input's. On a CPU with AMX, bf16 instead
/// packs the weights into AMX tiles once ([`PackedLinear`], the f32 copy is dropped) and
/// runs the products there, with f32 inputs, outputs, bias and GELU.
#[derive(Clone, Debug)]
pub struct CastLinear {
    inner: LinearWeights,
    backend: Backend,
}

#[derive(Clone, Debug)]
enum LinearWeights {
    Candle(Linear),
    Amx(Arc<PackedLinear>),
}

impl CastLinear {
    pub fn new(inner: Linear, backend: Backend) -> Self {
        Self {
            inner: LinearWeights::Candle(inner),
            backend,
        }
    }

    /// The output width (the weight's rows).
    pub fn out_dim(&self) -> Result<usize> {
        match &self.inner {
            LinearWeights::Candle(inner) => inner.weight().dim(0),
            LinearWeights::Amx(packed) => Ok(packed.out_dim()),
        }
    }

    /// Re-stores the weights in `dtype` (inference only: the copies are not training variables).
    pub fn set_dtype(&mut self, dtype: DType) -> Result<()> {
        let LinearWeights::Candle(inner) = &self.inner else {
            if dtype == DType::BF16 {
                return Ok(());
            }
            candle_core::bail!("a linear layer packed for AMX bf16 cannot change to {dtype:?}");
        };
        let w = inner.weight();
        if self.backend.is_differentiable() {
            candle_core::bail!("a matmul precision other than f32 is for inference, not training");
        }
        if dtype == DType::BF16 && self.backend.host().is_some_and(|h| h.amx) {
            let (n, k) = w.dims2()?;
            let host = w.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            let bias = match inner.bias() {
                Some(b) => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
                None => None,
            };
            self.inner = LinearWeights::Amx(Arc::new(PackedLinear::new(&host, n, k, bias)));
            return Ok(());
        }
        if w.dtype() == dtype {
            return Ok(());
        }
        let b = inner.bias().map(|b| b.to_dtype(dtype)).transpose()?;
        self.inner = LinearWeights::Candle(Linear::new(w.to_dtype(dtype)?, b));
        Ok(())
    }

    /// f32 inference on the host backend runs the fused kernel [`kernels::linear`] (no
    /// backward pass).
    fn fused_cpu_path(&self, inner: &Linear, x: &Tensor) -> bool {
        let w = inner.weight();
        let fused =
            self.backend.host().is_some() && w.dtype() == DType::F32 && x.dtype() == DType::F32;
        debug_assert!(
            !fused || !(w.track_op() || x.track_op()),
            "an inference backend got a linear layer that needs a gradient"
        );
        fused
    }

    fn run(&self, x: &Tensor, gelu: bool) -> Result<Tensor> {
        match &self.inner {
            LinearWeights::Amx(packed) => kernels::amx_linear(x, packed, gelu),
            LinearWeights::Candle(inner) if self.fused_cpu_path(inner, x) => {
                kernels::linear(x, inner.weight(), inner.bias(), gelu)
            }
            LinearWeights::Candle(inner) => {
                let dtype = inner.weight().dtype();
                // cuBLAS takes only row- or column-major operands: a broadcast or narrowed
                // input (the camera head's pose token, expanded over the frames) must be
                // copied first; candle's CPU matmul accepts any strides, so only CUDA fails.
                let y = if x.dtype() == dtype {
                    inner.forward(&x.contiguous()?)?
                } else {
                    inner.forward(&x.to_dtype(dtype)?)?.to_dtype(x.dtype())?
                };
                if gelu {
                    y.gelu_erf()
                } else {
                    Ok(y)
                }
            }
        }
    }

    /// `gelu(x W^T + b)` (the MLP's first layer), fused on the CPU inference paths.
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, true)
    }
}

impl Module for CastLinear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.run(x, false)
    }
}

/// fc1 -> exact (erf) GELU -> fc2. (candle's `gelu()` is the tanh approximation, which moves
/// VGGT's outputs by ~1e-3.)
#[derive(Clone, Debug)]
pub struct Mlp {
    fc1: CastLinear,
    fc2: CastLinear,
}

impl Mlp {
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        hidden: usize,
        out: usize,
        backend: Backend,
    ) -> Result<Self> {
        Ok(Self {
            fc1: CastLinear::new(linear(vb.pp("fc1"), dim, hidden, true)?, backend),
            fc2: CastLinear::new(linear(vb.pp("fc2"), hidden, out, true)?, backend),
        })
    }

    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<()> {
        self.fc1.set_dtype(p.dtype())?;
        self.fc2.set_dtype(p.dtype())
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward_gelu(x)?)
    }
}

/// Multi-head self-attention. The qkv projection is ordered `[q (all heads), k, v]` with heads
/// as contiguous blocks of `head_dim`. In the aggregator, q and k get a per-head LayerNorm and
/// then 2D RoPE; the ViT and the camera trunk use neither.
#[derive(Clone, Debug)]
pub struct Attention {
    qkv: CastLinear,
    proj: CastLinear,
    num_heads: usize,
    head_dim: usize,
    q_norm: Option<LayerNorm>,
    k_norm: Option<LayerNorm>,
    backend: Backend,
    /// dtype of q, k, v inside the attention products.
    attention_dtype: DType,
    /// The qk-norm parameters on the host, for the fused CPU inference path.
    qk_norm_host: Option<QkNormHost>,
    /// How the fused kernel runs each head's two products (host backend only).
    head_kernel: HeadKernel,
}

impl Attention {
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        num_heads: usize,
        qk_norm: bool,
        backend: Backend,
    ) -> Result<Self> {
        if num_heads == 0 || !dim.is_multiple_of(num_heads) {
            candle_core::bail!("attention width {dim} is not divisible by {num_heads} heads");
        }
        let head_dim = dim / num_heads;
        let qkv = linear(vb.pp("qkv"), dim, 3 * dim, true)?;
        let (q_norm, k_norm) = if qk_norm {
            (
                Some(LayerNorm::new(vb.pp("q_norm"), head_dim, 1e-5, backend)?),
                Some(LayerNorm::new(vb.pp("k_norm"), head_dim, 1e-5, backend)?),
            )
        } else {
            (None, None)
        };
        let qk_norm_host = match (&q_norm, &k_norm) {
            (Some(qn), Some(kn)) if backend.host().is_some() => {
                let (q_weight, q_bias) = qn.host_params(head_dim)?;
                let (k_weight, k_bias) = kn.host_params(head_dim)?;
                Some(QkNormHost {
                    q_weight,
                    q_bias,
                    k_weight,
                    k_bias,
                    eps: qn.eps as f32,
                })
            }
            _ => None,
        };
        let head_kernel = backend
            .host()
            .map_or(HeadKernel::F32, |h| h.head_kernel(false));
        Ok(Self {
            qkv: CastLinear::new(qkv, backend),
            proj: CastLinear::new(linear(vb.pp("proj"), dim, dim, true)?, backend),
            num_heads,
            head_dim,
            q_norm,
            k_norm,
            backend,
            attention_dtype: DType::F32,
            qk_norm_host,
            head_kernel,
        })
    }

    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<()> {
        self.qkv.set_dtype(p.dtype())?;
        self.proj.set_dtype(p.dtype())?;
        // On an AMX CPU the projections run in bf16 on tiles, and so do the attention products
        // inside the fused kernel (whose f32 input and output keep qk-norm, RoPE and the
        // softmax in f32); candle's CPU bf16 matmul would be slower than f32.
        let bf16 = p == MatmulPrecision::Bf16;
        let amx_cpu = bf16 && self.backend.host().is_some_and(|h| h.amx);
        self.attention_dtype = if amx_cpu { DType::F32 } else { p.dtype() };
        if let Some(h) = self.backend.host() {
            self.head_kernel = h.head_kernel(amx_cpu);
        }
        Ok(())
    }

    /// Inference in f32 on the host backend runs the fused attention kernel.
    fn fused_cpu_path(&self, x: &Tensor) -> bool {
        let fused = self.backend.host().is_some()
            && x.dtype() == DType::F32
            && self.attention_dtype == DType::F32
            && (self.q_norm.is_none() || self.qk_norm_host.is_some());
        debug_assert!(
            !fused || !x.track_op(),
            "an inference backend got an attention input that needs a gradient"
        );
        fused
    }

    /// `x`: [B, N, C]; `rope`: per-token tables for the N tokens (same for every batch item).
    pub fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        if self.fused_cpu_path(x) {
            let qkv = self.qkv.forward(x)?;
            let out = kernels::fused_self_attention(
                &qkv,
                self.num_heads,
                self.qk_norm_host.as_ref(),
                rope.map(|r| r.host()),
                self.head_kernel,
            )?;
            return self.proj.forward(&out);
        }
        let differentiable = self.backend.is_differentiable();
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.num_heads, self.head_dim))?
            .permute((2, 0, 3, 1, 4))?; // [3, B, heads, N, hd]
        let mut q = qkv.get(0)?.contiguous()?;
        let mut k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        if let Some(rope) = rope {
            q = rope.apply(&q, differentiable)?;
            k = rope.apply(&k, differentiable)?;
        }
        let out = if self.attention_dtype == q.dtype() {
            scaled_dot_product_attention(&q, &k, &v, self.backend)?
        } else {
            let lowp = |t: &Tensor| t.to_dtype(self.attention_dtype);
            scaled_dot_product_attention(&lowp(&q)?, &lowp(&k)?, &lowp(&v)?, self.backend)?
                .to_dtype(q.dtype())?
        }; // [B, heads, N, hd]
        let out = out.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward(&out)
    }
}

/// softmax(q k^T / sqrt(hd)) v for q, k, v of shape [B, heads, N, hd], computed in query chunks
/// when the full score matrix would exceed `MAX_SCORE_ELEMS` (exact: every chunk still sees all
/// keys, so no online rescaling is needed); on the host backend in f32, the blocked CPU
/// kernel.
pub fn scaled_dot_product_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    backend: Backend,
) -> Result<Tensor> {
    if let Some(host) = backend.host() {
        if q.dtype() == DType::F32 {
            return kernels::blocked_attention(q, k, v, host.head_kernel(false));
        }
    }
    let (b, h, n, hd) = q.dims4()?;
    let nk = k.dim(2)?;
    let scale = 1.0 / (hd as f64).sqrt();
    let kt = k.t()?;
    // Low-precision products keep the softmax in f32 (as fused attention kernels do).
    let softmax = |scores: &Tensor| -> Result<Tensor> {
        if scores.dtype() == DType::F32 {
            softmax_last_dim(scores, backend)
        } else {
            softmax_last_dim(&scores.to_dtype(DType::F32)?, backend)?.to_dtype(scores.dtype())
        }
    };
    let rows_per_chunk = (MAX_SCORE_ELEMS / (b * h * nk).max(1)).max(1);
    if rows_per_chunk >= n {
        let scores = (q.matmul(&kt)? * scale)?;
        return softmax(&scores)?.matmul(v);
    }
    let mut chunks = Vec::with_capacity(n.div_ceil(rows_per_chunk));
    let mut start = 0;
    while start < n {
        let len = rows_per_chunk.min(n - start);
        let qc = q.narrow(2, start, len)?;
        let scores = (qc.matmul(&kt)? * scale)?;
        chunks.push(softmax(&scores)?.matmul(v)?);
        start += len;
    }
    let _ = (hd, b, h);
    Tensor::cat(&chunks, 2)
}

/// `x * gamma` (DINOv2/VGGT LayerScale).
#[derive(Clone, Debug)]
pub struct LayerScale {
    gamma: Tensor,
}

impl LayerScale {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        Ok(Self {
            gamma: vb.get(dim, "gamma")?,
        })
    }
}

impl Module for LayerScale {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.broadcast_mul(&self.gamma)
    }
}

/// Pre-norm transformer block: `x += ls1(attn(norm1 x)); x += ls2(mlp(norm2 x))`.
#[derive(Clone, Debug)]
pub struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: LayerScale,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: LayerScale,
}

/// The knobs that differ between the ViT, aggregator and camera-trunk blocks.
#[derive(Clone, Copy, Debug)]
pub struct BlockSpec {
    pub dim: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub norm_eps: f64,
    pub qk_norm: bool,
}

impl Block {
    pub fn new(vb: VarBuilder, spec: BlockSpec, backend: Backend) -> Result<Self> {
        let hidden = (spec.dim as f64 * spec.mlp_ratio) as usize;
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), spec.dim, spec.norm_eps, backend)?,
            attn: Attention::new(
                vb.pp("attn"),
                spec.dim,
                spec.num_heads,
                spec.qk_norm,
                backend,
            )?,
            ls1: LayerScale::new(vb.pp("ls1"), spec.dim)?,
            norm2: LayerNorm::new(vb.pp("norm2"), spec.dim, spec.norm_eps, backend)?,
            mlp: Mlp::new(vb.pp("mlp"), spec.dim, hidden, spec.dim, backend)?,
            ls2: LayerScale::new(vb.pp("ls2"), spec.dim)?,
        })
    }

    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<()> {
        self.attn.set_matmul_precision(p)?;
        self.mlp.set_matmul_precision(p)
    }

    pub fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let a = self.attn.forward(&self.norm1.forward(x)?, rope)?;
        let x = (x + self.ls1.forward(&a)?)?;
        let m = self.mlp.forward(&self.norm2.forward(&x)?)?;
        x + self.ls2.forward(&m)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
        crate::model::max_abs_diff(a, b)
    }

    #[test]
    fn fused_and_composed_layer_norm_agree() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 3.0, (4, 7, 32), &dev).unwrap();
        let w = Tensor::randn(1f32, 0.2, 32, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.2, 32, &dev).unwrap();
        let ln = LayerNorm {
            weight: Some(w),
            bias: Some(b),
            eps: 1e-5,
            differentiable: false,
            cpu_kernels: true,
        };
        let d = max_abs(&ln.forward(&x).unwrap(), &ln.forward_composed(&x).unwrap());
        assert!(d < 1e-5, "fused vs composed layer norm differ by {d}");
    }

    /// A wrong eps (1e-5 vs 1e-6) is a silent porting trap; it must be visible on data with a
    /// small variance, which is what the LayerNorm eps acts on.
    #[test]
    fn layer_norm_eps_matters_on_low_variance_input() {
        let dev = Device::Cpu;
        let x = (Tensor::randn(0f32, 1.0, (2, 64), &dev).unwrap() * 1e-3).unwrap();
        let a = LayerNorm::no_affine(1e-6, Backend::select(&dev, false))
            .forward(&x)
            .unwrap();
        let b = LayerNorm::no_affine(1e-5, Backend::select(&dev, false))
            .forward(&x)
            .unwrap();
        assert!(max_abs(&a, &b) > 1e-3);
        // And the value itself is torch's: (x - mean) / sqrt(var + eps).
        let v: Vec<f32> = Tensor::new(&[1f32, 2.0, 3.0, 4.0], &dev)
            .unwrap()
            .reshape((1, 4))
            .unwrap()
            .apply(&LayerNorm::no_affine(1e-6, Backend::select(&dev, false)))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let expect = -1.5 / (1.25f32 + 1e-6).sqrt();
        assert!((v[0] - expect).abs() < 1e-6, "{} vs {expect}", v[0]);
    }

    /// The camera head's adaLN norm on a trainable model: the gradient through it reaches the
    /// input and matches a central finite difference of the same loss (computed in f64).
    #[test]
    fn no_affine_layer_norm_has_a_backward_pass_when_trainable() {
        let dev = Device::Cpu;
        let ln = LayerNorm::no_affine(1e-6, Backend::select(&dev, true));
        let x0 = Tensor::randn(0f32, 2.0, (3, 16), &dev).unwrap();
        let c = Tensor::randn(0f32, 1.0, (3, 16), &dev).unwrap();
        // A weighted sum, so the gradient is not the zero that sum(layer_norm(x)) would give.
        let loss =
            |x: &Tensor, c: &Tensor| ln.forward(x).unwrap().mul(c).unwrap().sum_all().unwrap();
        let x = candle_core::Var::from_tensor(&x0).unwrap();
        let grads = loss(x.as_tensor(), &c).backward().unwrap();
        let g: Vec<f32> = grads
            .get(&x)
            .expect("no gradient reached the input")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(g.iter().any(|v| v.abs() > 1e-3), "gradient is zero: {g:?}");
        let (x64, c64) = (
            x0.to_dtype(DType::F64).unwrap(),
            c.to_dtype(DType::F64).unwrap(),
        );
        let h = 1e-5;
        for i in [0usize, 7, 21, 47] {
            let bump = |sign: f64| {
                let mut v: Vec<f64> = x64.flatten_all().unwrap().to_vec1().unwrap();
                v[i] += sign * h;
                let xi = Tensor::from_vec(v, (3, 16), &dev).unwrap();
                loss(&xi, &c64).to_scalar::<f64>().unwrap()
            };
            let fd = (bump(1.0) - bump(-1.0)) / (2.0 * h);
            assert!(
                (fd - g[i] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
                "element {i}: backward {} vs finite difference {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn gelu_is_exact_erf_not_tanh() {
        // GELU(1) = 0.5 * (1 + erf(1/sqrt 2)) = 0.8413447; the tanh form gives 0.8411920.
        let x = Tensor::new(&[1f32, -2.0], &Device::Cpu).unwrap();
        let y: Vec<f32> = x.gelu_erf().unwrap().to_vec1().unwrap();
        assert!((y[0] - 0.841_344_7).abs() < 1e-6);
        assert!((y[1] - (-0.045_500_26)).abs() < 1e-6);
        let tanh: Vec<f32> = x.gelu().unwrap().to_vec1().unwrap();
        assert!(
            (tanh[0] - y[0]).abs() > 1e-4,
            "the approximation must differ"
        );
    }

    /// The fused CPU attention (inference) against the composed ops (training path) with the
    /// same weights: qk-norm with non-trivial affine parameters, RoPE, several batch items and
    /// more tokens than one query block.
    #[test]
    fn fused_attention_matches_the_composed_path() {
        use super::super::rope::{frame_positions, RopeTables};
        let dev = Device::Cpu;
        let (dim, heads) = (32, 2);
        let varmap = candle_nn::VarMap::new();
        let trainable = Attention::new(
            VarBuilder::from_varmap(&varmap, DType::F32, &dev),
            dim,
            heads,
            true,
            Backend::select(&dev, true),
        )
        .unwrap();
        let mut plain = std::collections::HashMap::new();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            let r = Tensor::randn(0f32, 0.3, var.shape(), &dev).unwrap();
            var.set(&r).unwrap();
            plain.insert(name.clone(), r);
        }
        let inference = Attention::new(
            VarBuilder::from_tensors(plain, DType::F32, &dev),
            dim,
            heads,
            true,
            Backend::select(&dev, false),
        )
        .unwrap();
        assert!(trainable.backend.is_differentiable() && !inference.backend.is_differentiable());
        let positions = frame_positions(5, 11, 14); // 159 tokens: two query blocks
        let rope = RopeTables::new(&positions, dim / heads, 100.0, &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, positions.len(), dim), &dev).unwrap();
        assert!(inference.fused_cpu_path(&x));
        let fused = inference.forward(&x, Some(&rope)).unwrap();
        let composed = trainable.forward(&x, Some(&rope)).unwrap();
        let d = max_abs(&fused, &composed);
        assert!(d < 1e-5, "fused vs composed attention differ by {d}");
    }

    #[test]
    fn chunked_attention_equals_single_shot() {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (1, 2, 300, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (1, 2, 300, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (1, 2, 300, 8), &dev).unwrap();
        let full = {
            let s = (q.matmul(&k.t().unwrap()).unwrap() * (1.0 / 8f64.sqrt())).unwrap();
            candle_nn::ops::softmax_last_dim(&s)
                .unwrap()
                .matmul(&v)
                .unwrap()
        };
        // Force chunking by calling the chunk loop with a tiny budget through the public fn on
        // a long sequence: 300 rows * 600 keys * 2 heads fits, so emulate with many keys.
        let k_long = Tensor::cat(&vec![k.clone(); 200], 2).unwrap(); // 60000 keys
        let v_long = Tensor::cat(&vec![v.clone(); 200], 2).unwrap();
        let (inference, training) = (Backend::select(&dev, false), Backend::select(&dev, true));
        let chunked = scaled_dot_product_attention(&q, &k_long, &v_long, inference).unwrap();
        // Repeating every key 200 times leaves the softmax-weighted average unchanged.
        let d = max_abs(&full, &chunked);
        assert!(d < 1e-4, "chunked attention differs by {d}");
        // The differentiable path chunks the queries on the same long case.
        let chunked_d = scaled_dot_product_attention(&q, &k_long, &v_long, training).unwrap();
        assert!(max_abs(&full, &chunked_d) < 1e-4);
        let composed = scaled_dot_product_attention(&q, &k, &v, training).unwrap();
        assert!(max_abs(&full, &composed) < 1e-5);
    }
}
