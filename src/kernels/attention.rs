//! Blocked exact attention for CPU inference.
//!
//! `softmax(q k^T / sqrt(d)) v` computed per (batch, head, block of 128 queries) with a scratch
//! row block that stays in cache: the [N, N] score matrix is never materialised, so memory is
//! linear in the number of tokens (global attention over S frames of 1374 tokens would
//! otherwise allocate 16·(1374·S)² floats per block) and no large buffer is faulted in and
//! freed per layer. Each block sees every key, so the softmax is exact (no online rescaling).
//! Inference only: the training path keeps the composed ops, which have a backward pass.
//!
//! The model's blocks use [`fused_self_attention`], which also takes over the head split,
//! the qk-norm and RoPE; [`blocked_attention`] is the same kernel for separate q, k, v. Each
//! head's two products run as the [`HeadKernel`] says: f32 (the flash-style AVX-512 kernel of
//! `attention_avx512.rs` for heads of width 64 where the CPU has it, gemm otherwise), f32 on
//! gemm only, or bf16 on AMX tiles.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::amx;
#[cfg(target_arch = "x86_64")]
use super::attention_avx512;
use super::f32_contiguous;
use super::math::exp_nonpositive;
use super::threading::{chunks_for_each, map_collect, threaded};

/// Queries per block: 128 x 1374 scores (one VGGT-1B frame) stay within L2; larger blocks
/// amortise the packing of k and v better (64 -> 128 was ~4% faster per attention call).
const QUERY_BLOCK: usize = 128;

/// How the two products of an attention head run on the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeadKernel {
    /// f32: the flash-style AVX-512 kernel for heads of width 64 where the CPU has it, gemm
    /// for the others.
    F32,
    /// f32 on gemm for every head (benchmarks compare it with [`HeadKernel::F32`]).
    F32Gemm,
    /// bf16 products on AMX tiles with an f32 softmax (upstream's autocast attention); needs
    /// AMX (checked when the op runs).
    Bf16Amx,
}

/// The rotate-half 2D RoPE tables as host vectors: `[tokens, quarter]` cos/sin of the y half
/// and of the x half of each head (the fused attention applies them to q and k rows).
#[derive(Clone, Debug)]
pub struct RopeHost {
    pub tokens: usize,
    pub quarter: usize,
    pub cos_y: Vec<f32>,
    pub sin_y: Vec<f32>,
    pub cos_x: Vec<f32>,
    pub sin_x: Vec<f32>,
}

impl RopeHost {
    /// Rotates one head row of token `t` in place: channels `[0, 2q)` by the y angles,
    /// `[2q, 4q)` by the x angles, each as rotate-half pairs `(j, j + q)`.
    fn rotate(&self, t: usize, row: &mut [f32]) {
        let q = self.quarter;
        let tabs = [
            (
                &self.cos_y[t * q..(t + 1) * q],
                &self.sin_y[t * q..(t + 1) * q],
            ),
            (
                &self.cos_x[t * q..(t + 1) * q],
                &self.sin_x[t * q..(t + 1) * q],
            ),
        ];
        for (half, (cos, sin)) in row.chunks_exact_mut(2 * q).zip(tabs) {
            let (lo, hi) = half.split_at_mut(q);
            for j in 0..q {
                let (a, b) = (lo[j], hi[j]);
                lo[j] = a * cos[j] - b * sin[j];
                hi[j] = b * cos[j] + a * sin[j];
            }
        }
    }
}

struct BlockedAttention {
    scale: f32,
    kernel: HeadKernel,
}

impl CustomOp3 for BlockedAttention {
    fn name(&self) -> &'static str {
        "blocked-attention"
    }

    fn cpu_fwd(
        &self,
        qs: &CpuStorage,
        ql: &Layout,
        ks: &CpuStorage,
        kl: &Layout,
        vs: &CpuStorage,
        vl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let q = f32_contiguous(qs, ql, "blocked attention: q")?;
        let k = f32_contiguous(ks, kl, "blocked attention: k")?;
        let v = f32_contiguous(vs, vl, "blocked attention: v")?;
        let (b, h, n, d) = ql.shape().dims4()?;
        let (_, _, nk, dk) = kl.shape().dims4()?;
        let dv = vl.shape().dims4()?.3;
        if dk != d || kl.shape().dims4()? != (b, h, nk, d) || vl.shape().dims4()?.2 != nk {
            candle_core::bail!(
                "blocked attention: shapes q {:?} k {:?} v {:?} do not fit",
                ql.shape(),
                kl.shape(),
                vl.shape()
            );
        }
        let mut out = vec![0f32; b * h * n * dv];
        // One task per (batch, head); each owns its rows of `out`.
        let head_out: Vec<&mut [f32]> = out.chunks_mut(n * dv).collect();
        let work = b * h * n * nk * (d + dv);
        let task = |(bh, head): (usize, &mut [f32])| {
            attend_head(
                &q[bh * n * d..(bh + 1) * n * d],
                &k[bh * nk * d..(bh + 1) * nk * d],
                &v[bh * nk * dv..(bh + 1) * nk * dv],
                HeadDims { n, nk, d, dv },
                self.scale,
                self.kernel,
                head,
            );
        };
        if threaded(work) {
            head_out.into_par_iter().enumerate().for_each(task);
        } else {
            head_out.into_iter().enumerate().for_each(task);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, h, n, dv))))
    }
}

/// Sizes of one head's attention: `n` queries and `nk` keys of width `d`, values of width `dv`.
#[derive(Clone, Copy)]
struct HeadDims {
    n: usize,
    nk: usize,
    d: usize,
    dv: usize,
}

/// `out = softmax(scale * q k^T) v` for one head: q [n, d], k [nk, d], v [nk, dv] and out
/// [n, dv], all contiguous, with the products `kernel` names.
fn attend_head(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    dims: HeadDims,
    scale: f32,
    kernel: HeadKernel,
    out: &mut [f32],
) {
    match kernel {
        HeadKernel::Bf16Amx => attend_head_amx(q, k, v, dims, scale, out),
        HeadKernel::F32 => {
            #[cfg(target_arch = "x86_64")]
            if attention_avx512::available(dims.d, dims.dv) {
                attention_avx512::attend_head(q, k, v, dims.n, dims.nk, scale, out);
                return;
            }
            attend_head_gemm(q, k, v, dims, scale, out)
        }
        HeadKernel::F32Gemm => attend_head_gemm(q, k, v, dims, scale, out),
    }
}

/// [`attend_head`] on gemm, in blocks of `QUERY_BLOCK` queries against every key: two
/// products per block, with the exact softmax of each full score row between them.
fn attend_head_gemm(q: &[f32], k: &[f32], v: &[f32], dims: HeadDims, scale: f32, out: &mut [f32]) {
    let HeadDims { n, nk, d, dv } = dims;
    let mut scores = vec![0f32; QUERY_BLOCK.min(n) * nk];
    let mut inv_sums = [0f32; QUERY_BLOCK];
    for r0 in (0..n).step_by(QUERY_BLOCK) {
        let rows = QUERY_BLOCK.min(n - r0);
        // scores[rows, nk] = scale * q[r0.., :] k^T
        // SAFETY: dst is `scores`, rows x nk row-major (rows <= QUERY_BLOCK.min(n), the size it
        // was allocated with); lhs is rows x d of q from row r0 (r0 + rows <= n, q is n x d);
        // rhs (d x nk) is k^T read from k, nk x d. All live slices of these sizes.
        unsafe {
            gemm::gemm(
                rows,
                nk,
                d,
                scores.as_mut_ptr(),
                1,
                nk as isize,
                false,
                q.as_ptr().add(r0 * d),
                1,
                d as isize,
                k.as_ptr(),
                d as isize,
                1,
                0.0,
                scale,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        for (row, inv) in scores[..rows * nk].chunks_mut(nk).zip(&mut inv_sums) {
            *inv = softmax_in_place(row);
        }
        let dst = &mut out[r0 * dv..(r0 + rows) * dv];
        // SAFETY: dst is rows x dv row-major (a slice of exactly that length); lhs is the
        // rows x nk probabilities in `scores`; rhs is v, nk x dv row-major. All live slices.
        unsafe {
            gemm::gemm(
                rows,
                dv,
                nk,
                dst.as_mut_ptr(),
                1,
                dv as isize,
                false,
                scores.as_ptr(),
                1,
                nk as isize,
                v.as_ptr(),
                1,
                dv as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        for (out_row, inv) in dst.chunks_mut(dv).zip(&inv_sums) {
            for v in out_row {
                *v *= inv;
            }
        }
    }
}

/// [`attend_head`] with bf16 products on AMX tiles (f32 accumulation, f32 softmax): the keys
/// (pre-scaled, so the scores come out scaled) and the transposed values are packed into tiles
/// once per head, each block's queries and unnormalised probabilities are rounded to bf16 as
/// they are packed. This is upstream's autocast attention (bf16 q, k, v and probabilities).
fn attend_head_amx(q: &[f32], k: &[f32], v: &[f32], dims: HeadDims, scale: f32, out: &mut [f32]) {
    let HeadDims { n, nk, d, dv } = dims;
    let scaled: Vec<f32> = k.iter().map(|x| x * scale).collect();
    let keys = amx::PackedLinear::new(&scaled, nk, d, None);
    let mut transposed = vec![0f32; dv * nk];
    for (j, row) in v.chunks_exact(dv).enumerate() {
        for (c, &x) in row.iter().enumerate() {
            transposed[c * nk + j] = x;
        }
    }
    let values = amx::PackedLinear::new(&transposed, dv, nk, None);
    for r0 in (0..n).step_by(QUERY_BLOCK) {
        let rows = QUERY_BLOCK.min(n - r0);
        let mut scores = keys.forward_serial(&q[r0 * d..(r0 + rows) * d], rows, false);
        let mut inv_sums = [0f32; QUERY_BLOCK];
        for (row, inv) in scores.chunks_mut(nk).zip(&mut inv_sums) {
            *inv = softmax_in_place(row);
        }
        let block = values.forward_serial(&scores, rows, false);
        let dst = &mut out[r0 * dv..(r0 + rows) * dv];
        for ((dst_row, src_row), inv) in dst.chunks_mut(dv).zip(block.chunks(dv)).zip(&inv_sums) {
            for (o, &x) in dst_row.iter_mut().zip(src_row) {
                *o = x * inv;
            }
        }
    }
}

/// VGGT's per-head LayerNorm of q and k, as host vectors of `head_dim` values.
#[derive(Clone, Debug)]
pub struct QkNormHost {
    pub q_weight: Vec<f32>,
    pub q_bias: Vec<f32>,
    pub k_weight: Vec<f32>,
    pub k_bias: Vec<f32>,
    pub eps: f32,
}

/// LayerNorm of one row in place (two-pass mean and variance, biased, as PyTorch).
fn layer_norm_row(row: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
    let inv_n = 1.0 / row.len() as f32;
    let mean = row.iter().sum::<f32>() * inv_n;
    let var = row.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() * inv_n;
    let inv_std = 1.0 / (var + eps).sqrt();
    for ((x, w), b) in row.iter_mut().zip(weight).zip(bias) {
        *x = (*x - mean) * inv_std * w + b;
    }
}

/// Self-attention straight from the qkv projection `[B, N, 3C]` (q, k, v blocks of C, heads as
/// contiguous `head_dim` runs): per (batch, head), q and k are gathered, LayerNormed and
/// rotated in one pass, attended in blocks, and written to `[B, N, C]` with the heads side by
/// side (what the output projection reads). This replaces the permute copies, the separate
/// qk-norm and RoPE ops and the transpose back of the composed path. Inference only.
struct FusedSelfAttention<'a> {
    heads: usize,
    qk_norm: Option<&'a QkNormHost>,
    rope: Option<&'a RopeHost>,
    kernel: HeadKernel,
}

impl CustomOp1 for FusedSelfAttention<'_> {
    fn name(&self) -> &'static str {
        "fused-self-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = f32_contiguous(s, l, "fused attention: qkv")?;
        let (b, n, c3) = l.shape().dims3()?;
        if c3 % (3 * self.heads) != 0 {
            candle_core::bail!(
                "fused attention: qkv width {c3} is not 3 x {} heads x head_dim",
                self.heads
            );
        }
        let c = c3 / 3;
        let hd = c / self.heads;
        if let Some(r) = self.rope {
            if r.tokens != n || 4 * r.quarter != hd {
                candle_core::bail!(
                    "fused attention: RoPE tables for {} tokens of head_dim {} do not fit {n} tokens of {hd}",
                    r.tokens,
                    4 * r.quarter
                );
            }
        }
        let scale = 1.0 / (hd as f32).sqrt();
        let dims = HeadDims {
            n,
            nk: n,
            d: hd,
            dv: hd,
        };
        let work = b * self.heads * n * n * 2 * hd;
        let heads: Vec<Vec<f32>> = map_collect(b * self.heads, work, |bh| {
            let (bi, h) = (bh / self.heads, bh % self.heads);
            let (mut qh, mut kh, mut vh) =
                (vec![0f32; n * hd], vec![0f32; n * hd], vec![0f32; n * hd]);
            for t in 0..n {
                let row = &qkv[(bi * n + t) * c3..(bi * n + t + 1) * c3];
                let (qr, kr, vr) = (
                    &mut qh[t * hd..(t + 1) * hd],
                    &mut kh[t * hd..(t + 1) * hd],
                    &mut vh[t * hd..(t + 1) * hd],
                );
                qr.copy_from_slice(&row[h * hd..(h + 1) * hd]);
                kr.copy_from_slice(&row[c + h * hd..c + (h + 1) * hd]);
                vr.copy_from_slice(&row[2 * c + h * hd..2 * c + (h + 1) * hd]);
                if let Some(nm) = self.qk_norm {
                    layer_norm_row(qr, &nm.q_weight, &nm.q_bias, nm.eps);
                    layer_norm_row(kr, &nm.k_weight, &nm.k_bias, nm.eps);
                }
                if let Some(r) = self.rope {
                    r.rotate(t, qr);
                    r.rotate(t, kr);
                }
            }
            let mut out = vec![0f32; n * hd];
            attend_head(&qh, &kh, &vh, dims, scale, self.kernel, &mut out);
            out
        });
        // Heads side by side; not zeroed first (every element is written).
        let mut out: Vec<f32> = Vec::with_capacity(b * n * c);
        let spare = &mut out.spare_capacity_mut()[..b * n * c];
        chunks_for_each(spare, c, b * n * c, |row, dst| {
            let (bi, t) = (row / n, row % n);
            for (h, part) in dst.chunks_exact_mut(hd).enumerate() {
                let src = &heads[bi * self.heads + h][t * hd..(t + 1) * hd];
                for (o, &v) in part.iter_mut().zip(src) {
                    o.write(v);
                }
            }
        });
        // SAFETY: each of the b * n rows holds `heads` chunks of hd = c / heads values, all
        // written above.
        unsafe { out.set_len(b * n * c) };
        Ok((CpuStorage::F32(out), Shape::from((b, n, c))))
    }
}

/// Multi-head self-attention of a qkv projection `[B, N, 3C]` (f32, CPU) with optional
/// per-head qk LayerNorm and 2D RoPE, returning `[B, N, C]` (see [`FusedSelfAttention`]), the
/// heads' products run by `kernel`. Inference only.
pub fn fused_self_attention(
    qkv: &Tensor,
    heads: usize,
    qk_norm: Option<&QkNormHost>,
    rope: Option<&RopeHost>,
    kernel: HeadKernel,
) -> Result<Tensor> {
    check_kernel(kernel)?;
    qkv.contiguous()?.apply_op1_no_bwd(&FusedSelfAttention {
        heads,
        qk_norm,
        rope,
        kernel,
    })
}

/// An error for AMX products on a CPU (or kernel, or build) without AMX.
fn check_kernel(kernel: HeadKernel) -> Result<()> {
    if kernel == HeadKernel::Bf16Amx && !amx::supported() {
        candle_core::bail!("AMX attention asked for on a CPU without AMX");
    }
    Ok(())
}

/// Lanes of the max and sum reductions: independent accumulators let the compiler use SIMD
/// registers (a single running f32 sum is a serial dependency chain it may not reorder).
const LANES: usize = 16;

/// Replaces `row` by `exp(row - max(row))` and returns `1 / sum`: the normalisation is left to
/// the caller, who applies it to the `d`-wide output row instead of the `N`-wide score row
/// (one pass over the scores fewer). The exponentials and their sum share one pass.
#[inline(always)]
fn softmax_row(row: &mut [f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (m, &v) in lanes.iter_mut().zip(c) {
            *m = if v > *m { v } else { *m };
        }
    }
    let mut max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &v in chunks.remainder() {
        max = max.max(v);
    }
    let mut sums = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (acc, v) in sums.iter_mut().zip(c.iter_mut()) {
            *v = exp_nonpositive(*v - max);
            *acc += *v;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for v in chunks.into_remainder() {
        *v = exp_nonpositive(*v - max);
        sum += *v;
    }
    1.0 / sum
}

/// [`softmax_row`] compiled for AVX-512.
///
/// # Safety
/// The CPU must support AVX2, FMA and AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f")]
unsafe fn softmax_row_avx512(row: &mut [f32]) -> f32 {
    softmax_row(row)
}

/// [`softmax_row`] compiled for AVX2.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_row_avx2(row: &mut [f32]) -> f32 {
    softmax_row(row)
}

/// Unnormalised row softmax (see [`softmax_row`]), with AVX-512 and AVX2 builds of the same
/// code where the CPU has them.
fn softmax_in_place(row: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
        if avx2 && std::is_x86_feature_detected!("avx512f") {
            // SAFETY: softmax_row_avx512 needs AVX2, FMA and AVX-512F, just detected.
            return unsafe { softmax_row_avx512(row) };
        }
        if avx2 {
            // SAFETY: softmax_row_avx2 needs AVX2 and FMA, just detected.
            return unsafe { softmax_row_avx2(row) };
        }
    }
    softmax_row(row)
}

/// Exact attention for q, k, v [B, heads, N, d] (f32, CPU), without the [N, N] score matrix,
/// the heads' products run by `kernel`. Inference only.
pub fn blocked_attention(q: &Tensor, k: &Tensor, v: &Tensor, kernel: HeadKernel) -> Result<Tensor> {
    check_kernel(kernel)?;
    let d = q.dim(3)?;
    let op = BlockedAttention {
        scale: 1.0 / (d as f32).sqrt(),
        kernel,
    };
    q.contiguous()?
        .apply_op3_no_bwd(&k.contiguous()?, &v.contiguous()?, &op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The heads are merged into an uninitialised output; every element must be written.
    #[test]
    fn fused_attention_writes_every_output_element() {
        use crate::kernels::test_util::{all_finite, poison_heap};
        let (b, n, heads, hd) = (2usize, 37usize, 3usize, 64usize);
        let qkv = Tensor::randn(0f32, 1.0, (b, n, 3 * heads * hd), &Device::Cpu).unwrap();
        poison_heap(b * n * heads * hd);
        let y = fused_self_attention(&qkv, heads, None, None, HeadKernel::F32).unwrap();
        assert_eq!(y.dims3().unwrap(), (b, n, heads * hd));
        assert!(all_finite(&y));
    }

    #[test]
    fn matches_naive_attention() {
        let dev = Device::Cpu;
        // Width 64 takes the flash-style kernel on AVX-512 CPUs, the others the gemm path.
        for (b, h, n, nk, d) in [
            (1, 2, 5, 5, 8),
            (2, 3, 130, 130, 16),
            (1, 1, 64, 200, 4),
            (1, 2, 130, 200, 64),
        ] {
            let q = Tensor::randn(0f32, 1.0, (b, h, n, d), &dev).unwrap();
            let k = Tensor::randn(0f32, 1.0, (b, h, nk, d), &dev).unwrap();
            let v = Tensor::randn(0f32, 1.0, (b, h, nk, d), &dev).unwrap();
            let naive = {
                let s = (q.matmul(&k.t().unwrap()).unwrap() / (d as f64).sqrt()).unwrap();
                candle_nn::ops::softmax_last_dim(&s)
                    .unwrap()
                    .matmul(&v)
                    .unwrap()
            };
            for kernel in [HeadKernel::F32, HeadKernel::F32Gemm] {
                let ours = blocked_attention(&q, &k, &v, kernel).unwrap();
                let diff = crate::kernels::test_util::max_abs_diff(&ours, &naive);
                assert!(diff < 1e-5, "{kernel:?} {b} {h} {n} {nk} {d}: {diff}");
            }
        }
    }

    /// The AMX head against the f32 one: query blocks with a ragged end, key counts and widths
    /// that are not tile multiples, a non-power-of-two scale. bf16 operands (8 mantissa bits)
    /// put the outputs within ~4e-3 of f32 for unit-variance inputs (seen: 3.0-3.7e-3); a wrong
    /// tile layout or a lost block would be off by O(1).
    #[test]
    fn amx_head_is_close_to_f32() {
        if !amx::supported() {
            eprintln!("skipped: no AMX on this machine");
            return;
        }
        let dev = Device::Cpu;
        for (n, nk, d, dv) in [(5, 5, 8, 8), (130, 130, 64, 64), (300, 77, 40, 24)] {
            let rand = |r, c| {
                Tensor::randn(0f32, 1.0, (r, c), &dev)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                    .unwrap()
            };
            let (q, k, v) = (rand(n, d), rand(nk, d), rand(nk, dv));
            let dims = HeadDims { n, nk, d, dv };
            let scale = 1.0 / (d as f32).sqrt();
            let (mut reference, mut ours) = (vec![0f32; n * dv], vec![0f32; n * dv]);
            attend_head(&q, &k, &v, dims, scale, HeadKernel::F32, &mut reference);
            attend_head_amx(&q, &k, &v, dims, scale, &mut ours);
            let worst = reference
                .iter()
                .zip(&ours)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(
                worst < 1e-2,
                "{n} {nk} {d} {dv}: AMX differs from f32 by {worst}"
            );
            assert!(worst > 0.0, "{n} {nk} {d} {dv}: no bf16 rounding seen");
        }
    }
}
