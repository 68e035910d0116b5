//! Fused CPU linear layers of the transformer blocks' inference path (f32).
//!
//! candle runs `x W^T`, the bias and the GELU as separate ops, each a full pass over a
//! [tokens, width] buffer with its own allocation (for a VGGT-1B frame, the MLP hidden state
//! alone is 1374 x 4096), and its erf GELU calls libm's scalar `erff`. Here [`linear`] writes
//! the bias into the output first and lets the GEMM accumulate onto it, with an optional
//! vectorised exact-GELU epilogue (the MLP's first layer). Inputs of a few rows (the camera
//! trunk runs one token per frame) take a dot-product path instead, because the GEMM would pack
//! the whole weight matrix for every call. Small ops stay on the calling thread
//! ([`threaded`](super::threading::threaded)).
//!
//! The training path keeps candle's ops (they have a backward pass).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::f32_contiguous;
use super::math::{gelu_in_place, gelu_par};
use super::threading::{chunks_for_each, gemm_parallelism, map_collect};

/// Inputs with at most this many rows use the dot-product path.
const SKINNY_ROWS: usize = 8;

/// `out[r][j] = x_r . w_j` for `R` input rows and the rows `w_j` of `w` (each `k` long): each
/// weight row is read once for all input rows, with independent SIMD-width accumulators.
#[inline(always)]
fn dot_rows<const R: usize>(xs: [&[f32]; R], w: &[f32], k: usize, out: &mut [[f32; R]]) {
    const LANES: usize = 16;
    let body = k / LANES * LANES;
    for (o, row) in out.iter_mut().zip(w.chunks_exact(k)) {
        let mut acc = [[0f32; LANES]; R];
        for c in (0..body).step_by(LANES) {
            let wc = &row[c..c + LANES];
            for r in 0..R {
                let xc = &xs[r][c..c + LANES];
                for l in 0..LANES {
                    acc[r][l] += xc[l] * wc[l];
                }
            }
        }
        for r in 0..R {
            let tail: f32 = (body..k).map(|i| xs[r][i] * row[i]).sum();
            o[r] = acc[r].iter().sum::<f32>() + tail;
        }
    }
}

/// [`dot_rows`] compiled for AVX-512.
///
/// # Safety
/// The CPU must support AVX2, FMA and AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f")]
unsafe fn dot_rows_avx512<const R: usize>(
    xs: [&[f32]; R],
    w: &[f32],
    k: usize,
    out: &mut [[f32; R]],
) {
    dot_rows(xs, w, k, out)
}

/// [`dot_rows`] with the AVX-512 build where the CPU has it; the results go to `dst[r][j]`.
fn dot_rows_dispatch<const R: usize>(xs: [&[f32]; R], w: &[f32], k: usize, dst: &mut [Vec<f32>]) {
    let n = w.len() / k;
    let mut out = vec![[0f32; R]; n];
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
        {
            // SAFETY: dot_rows_avx512 needs AVX2, FMA and AVX-512F, just detected.
            unsafe { dot_rows_avx512(xs, w, k, &mut out) };
        } else {
            dot_rows(xs, w, k, &mut out);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    dot_rows(xs, w, k, &mut out);
    for (j, o) in out.iter().enumerate() {
        for r in 0..R {
            dst[r][j] = o[r];
        }
    }
}

/// Rows `x` [m, k] (m <= SKINNY_ROWS) times W^T, by feature blocks in parallel: [m, n].
fn skinny_matmul(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
    const BLOCK: usize = 64;
    let blocks: Vec<Vec<Vec<f32>>> = map_collect(n.div_ceil(BLOCK), m * n * k, |blk| {
        let (j0, cols) = (blk * BLOCK, BLOCK.min(n - blk * BLOCK));
        let wblk = &w[j0 * k..(j0 + cols) * k];
        let mut dst = vec![vec![0f32; cols]; m];
        let row = |r: usize| &x[r * k..(r + 1) * k];
        let mut r = 0;
        while r < m {
            let left = m - r;
            if left >= 4 {
                dot_rows_dispatch(
                    [row(r), row(r + 1), row(r + 2), row(r + 3)],
                    wblk,
                    k,
                    &mut dst[r..],
                );
                r += 4;
            } else if left >= 2 {
                dot_rows_dispatch([row(r), row(r + 1)], wblk, k, &mut dst[r..]);
                r += 2;
            } else {
                dot_rows_dispatch([row(r)], wblk, k, &mut dst[r..]);
                r += 1;
            }
        }
        dst
    });
    let mut out = vec![0f32; m * n];
    for (blk, rows) in blocks.iter().enumerate() {
        for (r, part) in rows.iter().enumerate() {
            out[r * n + blk * BLOCK..r * n + blk * BLOCK + part.len()].copy_from_slice(part);
        }
    }
    out
}

/// `x W^T (+ b)`, then optionally GELU; x [.., K], W [N, K], b [N].
struct FusedLinear {
    gelu: bool,
}

impl FusedLinear {
    fn run(
        &self,
        x: &[f32],
        xl: &Layout,
        w: &[f32],
        wl: &Layout,
        b: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, k) = wl.shape().dims2()?;
        let dims = xl.shape().dims();
        let Some((&kx, lead)) = dims.split_last() else {
            candle_core::bail!("linear: input is a scalar");
        };
        if kx != k || b.is_some_and(|b| b.len() != n) {
            candle_core::bail!(
                "linear: input {:?} does not fit weight {:?} (bias {:?})",
                xl.shape(),
                wl.shape(),
                b.map(|b| b.len())
            );
        }
        let m: usize = lead.iter().product();
        let mut out;
        if m <= SKINNY_ROWS {
            out = skinny_matmul(x, w, m, n, k);
            if let Some(b) = b {
                for row in out.chunks_mut(n) {
                    for (o, bi) in row.iter_mut().zip(b) {
                        *o += bi;
                    }
                }
            }
            if self.gelu {
                gelu_in_place(&mut out);
            }
        } else {
            // Not zeroed first: a calloc of reused heap memory is a memset on this one thread
            // while the others wait (tens of MB for the MLPs of two frames). Every element is
            // written below, by the bias rows or by the product itself.
            out = Vec::with_capacity(m * n);
            let dst = &mut out.spare_capacity_mut()[..m * n];
            if let Some(b) = b {
                chunks_for_each(dst, n, m * n, |_, row| {
                    for (o, &bi) in row.iter_mut().zip(b) {
                        o.write(bi);
                    }
                });
            }
            // SAFETY: dst is m x n row-major, lhs m x k row-major, rhs (k x n) is W^T: element
            // (kk, j) = w[j * k + kk]. All are live buffers of exactly these sizes. gemm reads
            // dst only when it holds the bias (read_dst), and writes all of it, so the length
            // can be set afterwards.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    dst.as_mut_ptr().cast::<f32>(),
                    1,
                    n as isize,
                    b.is_some(),
                    x.as_ptr(),
                    1,
                    k as isize,
                    w.as_ptr(),
                    k as isize,
                    1,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm_parallelism(m * n * k),
                );
                out.set_len(m * n);
            }
            if self.gelu {
                gelu_par(&mut out);
            }
        }
        let mut shape = lead.to_vec();
        shape.push(n);
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }
}

impl CustomOp2 for FusedLinear {
    fn name(&self) -> &'static str {
        "fused-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "linear: input")?;
        let w = f32_contiguous(ws, wl, "linear: weight")?;
        self.run(x, xl, w, wl, None)
    }
}

impl CustomOp3 for FusedLinear {
    fn name(&self) -> &'static str {
        "fused-linear-bias"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "linear: input")?;
        let w = f32_contiguous(ws, wl, "linear: weight")?;
        let b = f32_contiguous(bs, bl, "linear: bias")?;
        self.run(x, xl, w, wl, Some(b))
    }
}

/// `x W^T + b` (and the exact GELU of it with `gelu`) for f32 CPU tensors, x [.., K],
/// W [N, K], b [N]. Inference only (no backward pass).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>, gelu: bool) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let op = FusedLinear { gelu };
    match b {
        Some(b) => x.apply_op3_no_bwd(&w, &b.contiguous()?, &op),
        None => x.apply_op2_no_bwd(&w, &op),
    }
}

/// Exact GELU of an f32 CPU tensor (the fused kernel's epilogue on its own).
struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let mut v = f32_contiguous(s, l, "gelu: input")?.to_vec();
        gelu_par(&mut v);
        Ok((CpuStorage::F32(v), l.shape().clone()))
    }
}

/// Exact (erf) GELU for f32 CPU tensors; inference only.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&Gelu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{all_finite, max_abs_diff, poison_heap};
    use candle_core::{Device, Module};

    /// The products write every element of their uninitialised outputs, with and without bias
    /// and GELU, on the skinny and the gemm paths.
    #[test]
    fn linear_writes_every_output_element() {
        let dev = Device::Cpu;
        for (m, k, n) in [(3usize, 40usize, 24usize), (300, 64, 136)] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 0.2, (n, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            for bias in [true, false] {
                for gelu in [false, true] {
                    poison_heap(m * n);
                    let y = linear(&x, &w, bias.then_some(&b), gelu).unwrap();
                    assert!(all_finite(&y), "{m}x{k} -> {n}, bias {bias}, gelu {gelu}");
                }
            }
        }
    }

    #[test]
    fn gelu_matches_candle() {
        let x = Tensor::randn(0f32, 3.0, (7, 333), &Device::Cpu).unwrap();
        let d = max_abs_diff(&gelu_erf(&x).unwrap(), &x.gelu_erf().unwrap());
        assert!(d < 2e-6, "{d}");
    }

    #[test]
    fn linear_matches_candle_for_every_path() {
        let dev = Device::Cpu;
        // (leading dims, K, N): skinny rows, a partial feature block, and the GEMM path.
        for (lead, k, n) in [
            (vec![1usize, 2], 48usize, 200usize),
            (vec![5], 33, 64),
            (vec![2, 3, 7], 40, 70),
            (vec![130], 96, 17),
        ] {
            let mut shape = lead.clone();
            shape.push(k);
            let x = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
            let w = Tensor::randn(0f32, 0.2, (n, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            for bias in [true, false] {
                let lin = candle_nn::Linear::new(w.clone(), bias.then(|| b.clone()));
                let want = lin.forward(&x).unwrap();
                let got = linear(&x, &w, bias.then_some(&b), false).unwrap();
                assert_eq!(got.dims(), want.dims());
                let d = max_abs_diff(&got, &want);
                assert!(d < 1e-4, "{lead:?} {k} {n} bias {bias}: {d}");
                let got = linear(&x, &w, bias.then_some(&b), true).unwrap();
                let d = max_abs_diff(&got, &want.gelu_erf().unwrap());
                assert!(d < 1e-4, "{lead:?} {k} {n} bias {bias} gelu: {d}");
            }
        }
    }

    #[test]
    fn linear_rejects_mismatched_shapes() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((3, 5), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::zeros((4, 6), candle_core::DType::F32, &dev).unwrap();
        let err = linear(&x, &w, None, false).unwrap_err().to_string();
        assert!(err.contains("does not fit"), "{err}");
    }
}
