//! Blocked exact attention for CPU inference.
//!
//! `softmax(q k^T / sqrt(d)) v` computed per (batch, head, block of 64 queries) with a scratch
//! row block that stays in cache: the [N, N] score matrix is never materialised, so memory is
//! linear in the number of tokens (global attention over S frames of 1374 tokens would
//! otherwise allocate 16·(1374·S)² floats per block) and no large buffer is faulted in and
//! freed per layer. Each block sees every key, so the softmax is exact (no online rescaling).
//! Inference only: the training path keeps the composed ops, which have a backward pass.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

const QUERY_BLOCK: usize = 64;

struct BlockedAttention {
    scale: f32,
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d,
        _ => candle_core::bail!("blocked attention: {what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("blocked attention: {what} must be contiguous"),
    }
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
        let q = contiguous(qs, ql, "q")?;
        let k = contiguous(ks, kl, "k")?;
        let v = contiguous(vs, vl, "v")?;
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
        let blocks_per_head = n.div_ceil(QUERY_BLOCK);
        // One task per (batch, head); each owns its rows of `out` and one scratch block.
        let head_out: Vec<&mut [f32]> = out.chunks_mut(n * dv).collect();
        head_out.into_par_iter().enumerate().for_each(|(bh, head)| {
            let qh = &q[bh * n * d..(bh + 1) * n * d];
            let kh = &k[bh * nk * d..(bh + 1) * nk * d];
            let vh = &v[bh * nk * dv..(bh + 1) * nk * dv];
            let mut scores = vec![0f32; QUERY_BLOCK * nk];
            let mut inv_sums = [0f32; QUERY_BLOCK];
            for blk in 0..blocks_per_head {
                let r0 = blk * QUERY_BLOCK;
                let rows = QUERY_BLOCK.min(n - r0);
                // scores[rows, nk] = q[r0.., :] k^T
                // SAFETY: all pointers index live slices of the sizes the dimensions give.
                unsafe {
                    gemm::gemm(
                        rows,
                        nk,
                        d,
                        scores.as_mut_ptr(),
                        1,
                        nk as isize,
                        false,
                        qh.as_ptr().add(r0 * d),
                        1,
                        d as isize,
                        kh.as_ptr(),
                        d as isize,
                        1,
                        0.0,
                        self.scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                for (row, inv) in scores[..rows * nk].chunks_mut(nk).zip(&mut inv_sums) {
                    *inv = softmax_in_place(row);
                }
                let dst = &mut head[r0 * dv..(r0 + rows) * dv];
                // SAFETY: as above.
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
                        vh.as_ptr(),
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
        });
        Ok((CpuStorage::F32(out), Shape::from((b, h, n, dv))))
    }
}

/// e^x for x <= 0 (the softmax argument after subtracting the row maximum): x = n ln2 + r
/// with the Cody-Waite two-part ln2 (so r is exact to f32 rounding), e^r by its degree-6
/// Taylor polynomial on |r| <= ln2/2 (truncation ~1e-7), and 2^n built in the exponent bits.
/// Branch-free so the loops below vectorise; libm's scalar expf was ~6% of a VGGT-1B forward.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Below -87 the result underflows f32's normal range; 0 is what softmax needs there.
    let keep = if x < -87.0 { 0.0 } else { 1.0 };
    let x = x.max(-87.0);
    // Round to nearest with the 1.5 * 2^23 trick (exact for |t| < 2^22).
    let n = (x * LOG2E + 12_582_912.0) - 12_582_912.0;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let bits = ((n as i32 + 127) << 23) as u32;
    f32::from_bits(bits) * p * keep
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f")]
unsafe fn softmax_row_avx512(row: &mut [f32]) -> f32 {
    softmax_row(row)
}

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
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was just detected.
            return unsafe { softmax_row_avx512(row) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the features were just detected.
            return unsafe { softmax_row_avx2(row) };
        }
    }
    softmax_row(row)
}

/// Exact attention for q, k, v [B, heads, N, d] (f32, CPU), without the [N, N] score matrix.
pub fn blocked_attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let d = q.dim(3)?;
    let op = BlockedAttention {
        scale: 1.0 / (d as f32).sqrt(),
    };
    q.contiguous()?
        .apply_op3_no_bwd(&k.contiguous()?, &v.contiguous()?, &op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0f32;
        let mut x = -86.9f32;
        while x <= 0.0 {
            let e = x.exp();
            let ours = exp_nonpositive(x);
            let rel = if e > 1e-37 {
                ((ours - e) / e).abs()
            } else {
                (ours - e).abs()
            };
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-1e4), 0.0);
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
    }

    #[test]
    fn matches_naive_attention() {
        let dev = Device::Cpu;
        for (b, h, n, nk, d) in [(1, 2, 5, 5, 8), (2, 3, 130, 130, 16), (1, 1, 64, 200, 4)] {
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
            let ours = blocked_attention(&q, &k, &v).unwrap();
            let diff = crate::model::max_abs_diff(&ours, &naive);
            assert!(diff < 1e-5, "{b} {h} {n} {nk} {d}: {diff}");
        }
    }
}
