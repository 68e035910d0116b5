//! Fused CPU kernels of the transformer blocks' inference path (f32).
//!
//! candle runs `x W^T`, the bias and the GELU as separate ops, each a full pass over a
//! [tokens, width] buffer with its own allocation (for a VGGT-1B frame, the MLP hidden state
//! alone is 1374 x 4096), and its erf GELU calls libm's scalar `erff`. Here [`linear`] writes
//! the bias into the output first and lets the GEMM accumulate onto it, with an optional
//! vectorised exact-GELU epilogue (the MLP's first layer). Inputs of a few rows (the camera
//! trunk runs one token per frame) take a dot-product path instead, because the GEMM would pack
//! the whole weight matrix for every call. Small ops stay on the calling thread ([`threaded`]).
//!
//! The training path keeps candle's ops (they have a backward pass).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

use super::attention::exp_nonpositive;

/// Set by [`use_portable_ops`]; `DEPT3R_PORTABLE_OPS=1` sets it at the first query.
static PORTABLE_OPS: AtomicBool = AtomicBool::new(false);
static PORTABLE_FROM_ENV: OnceLock<()> = OnceLock::new();

/// From now on, in this process, the model takes the path of a non-CPU device on the CPU too:
/// candle's own ops (its layer norm, softmax, RoPE, conv2d and matmuls, the interpolation-matrix
/// resizes and the query-chunked attention) instead of this crate's CPU kernels (fused linear
/// layers, flash-style attention, the direct 3x3 convolution, the two-tap resize, AMX). That is
/// the path `--device cuda` runs, so a machine without a GPU can check its numerics; it is much
/// slower. Applies to models built or re-precisioned after the call.
pub fn use_portable_ops() {
    PORTABLE_OPS.store(true, Ordering::Relaxed);
}

/// Whether this crate's CPU kernels may run on `device`: never on a non-CPU device, and not on
/// the CPU after [`use_portable_ops`] (or with `DEPT3R_PORTABLE_OPS=1` in the environment).
pub fn host_kernels(device: &candle_core::Device) -> bool {
    PORTABLE_FROM_ENV.get_or_init(|| {
        let on = std::env::var("DEPT3R_PORTABLE_OPS").is_ok_and(|v| !v.is_empty() && v != "0");
        if on {
            tracing::info!(
                "DEPT3R_PORTABLE_OPS: running candle's portable ops, not the CPU kernels"
            );
            use_portable_ops();
        }
    });
    device.is_cpu() && !PORTABLE_OPS.load(Ordering::Relaxed)
}

/// Inputs with at most this many rows use the dot-product path.
const SKINNY_ROWS: usize = 8;

/// Work (elements or multiply-adds) below which a kernel stays on the calling thread: handing
/// a job to rayon's pool costs a wake-up and a context switch each way, which is more than a
/// small op takes (the tiny model's forward spent ~30% in the scheduler when every kernel went
/// through the pool).
const PAR_MIN_WORK: usize = 1 << 18;

/// Whether `work` is worth rayon's pool.
pub(crate) fn threaded(work: usize) -> bool {
    work >= PAR_MIN_WORK && rayon::current_num_threads() > 1
}

/// Runs `f` on one of rayon's pool threads (at once when already on one, or when the pool has
/// one thread). A forward called from outside the pool hands each parallel op to the pool and
/// sleeps until it is done, so every op pays a wake-up of the caller, and with as many pool
/// threads as cores the woken caller competes with the still-spinning workers. Called from a
/// worker, the op's first half runs on the caller itself.
pub(crate) fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() || rayon::current_num_threads() <= 1 {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

/// The threads that share a parallel op: rayon's pool size. (candle's `get_num_threads` reads
/// /proc/cpuinfo on every call unless RAYON_NUM_THREADS is set, ~30 us each, which the tiny
/// model's forward paid ~70 times.)
pub(crate) fn num_threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// gemm's parallelism for a product of `madds` multiply-adds.
pub(crate) fn gemm_parallelism(madds: usize) -> gemm::Parallelism {
    if threaded(madds >> 4) {
        gemm::Parallelism::Rayon(num_threads())
    } else {
        gemm::Parallelism::None
    }
}

/// `f(index, chunk)` over the `chunk`-sized pieces of `data`, on rayon's pool only when `work`
/// is large enough.
pub(crate) fn chunks_for_each<T: Send>(
    data: &mut [T],
    chunk: usize,
    work: usize,
    f: impl Fn(usize, &mut [T]) + Sync + Send,
) {
    if threaded(work) {
        data.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    } else {
        data.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    }
}

/// `f(i)` for `i` in `0..count`, on rayon's pool only when `work` is large enough.
pub(crate) fn for_each_index(count: usize, work: usize, f: impl Fn(usize) + Sync + Send) {
    if threaded(work) {
        (0..count).into_par_iter().for_each(f);
    } else {
        (0..count).for_each(f);
    }
}

/// `(0..count).map(f).collect()`, on rayon's pool only when `work` is large enough.
pub(crate) fn map_collect<R: Send>(
    count: usize,
    work: usize,
    f: impl Fn(usize) -> R + Sync + Send,
) -> Vec<R> {
    if threaded(work) {
        (0..count).into_par_iter().map(f).collect()
    } else {
        (0..count).map(f).collect()
    }
}

/// The f32 elements of a contiguous CPU operand of a custom op; `what` names the op and the
/// operand in the error (e.g. "conv3x3: kernel").
pub(crate) fn f32_contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d,
        _ => candle_core::bail!("{what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

/// Abramowitz & Stegun 7.1.26: erf(x) = 1 - t (A0 + t (A1 + ...)) e^(-x²), t = 1 / (1 + P x).
const ERF_P: f32 = 0.327_591_1;
const ERF_A: [f32; 5] = [
    0.254_829_6,
    -0.284_496_74,
    1.421_413_8,
    -1.453_152_1,
    1.061_405_4,
];

/// erf(x) by Abramowitz & Stegun 7.1.26 (absolute error 1.5e-7 in exact arithmetic, ~5e-7 in
/// f32; the test bounds it by 1e-6), branch-free so that loops over it vectorise; libm's scalar
/// `erff` made candle's `gelu_erf` cost ~4 ns a value.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + ERF_P * a);
    let poly = t * (ERF_A[0] + t * (ERF_A[1] + t * (ERF_A[2] + t * (ERF_A[3] + t * ERF_A[4]))));
    let y = 1.0 - poly * exp_nonpositive(-a * a);
    y.copysign(x)
}

/// Exact (erf) GELU: `x/2 (1 + erf(x / sqrt 2))`.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

pub(crate) fn gelu_in_place(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was just detected.
            return unsafe { gelu_avx512(v) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the features were just detected.
            return unsafe { gelu_avx2(v) };
        }
    }
    gelu_slice(v)
}

#[inline(always)]
fn gelu_slice(v: &mut [f32]) {
    for x in v {
        *x = gelu(*x);
    }
}

/// e^x for x <= 0, 16 lanes: the same range reduction and degree-6 Taylor polynomial as
/// [`exp_nonpositive`](super::attention::exp_nonpositive), with FMAs and `vscalefps` for the 2^n (which underflows to 0 by
/// itself, so no mask: inputs below -104 are clamped there, where 2^n is already 0).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn exp_nonpositive_x16(
    x: std::arch::x86_64::__m512,
) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = _mm512_max_ps(x, _mm512_set1_ps(-104.0));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_HI), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(LN2_LO), r);
    let mut p = _mm512_set1_ps(0.001_388_889);
    for c in [0.008_333_334, 0.041_666_668, 0.166_666_67, 0.5, 1.0, 1.0] {
        p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
    }
    _mm512_scalef_ps(p, n)
}

/// [`gelu`] of 16 lanes: the same erf formula with FMAs, a Newton-refined reciprocal (rel.
/// error ~1e-8 against ~1.5e-7 of the formula itself) instead of a division, and
/// [`exp_nonpositive_x16`]: the auto-vectorised [`gelu`] keeps a vector division and unfused
/// multiply-adds (Rust does not contract them). 1374x4096 took 5.6 ms before, 4.3-4.7 after.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn gelu_x16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let one = _mm512_set1_ps(1.0);
    let z = _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
    let sign = _mm512_set1_epi32(i32::MIN);
    // |z| capped at 10, where erf is 1 in f32: the Newton step below would turn an infinite
    // |z| into NaN (0 x inf). A NaN z still gives NaN, through the final product with x.
    let a = _mm512_min_ps(
        _mm512_castsi512_ps(_mm512_andnot_si512(sign, _mm512_castps_si512(z))),
        _mm512_set1_ps(10.0),
    );
    let d = _mm512_fmadd_ps(_mm512_set1_ps(ERF_P), a, one);
    let r = _mm512_rcp14_ps(d);
    let t = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)));
    let mut poly = _mm512_set1_ps(ERF_A[4]);
    for c in [ERF_A[3], ERF_A[2], ERF_A[1], ERF_A[0]] {
        poly = _mm512_fmadd_ps(poly, t, _mm512_set1_ps(c));
    }
    poly = _mm512_mul_ps(poly, t);
    let e = exp_nonpositive_x16(_mm512_sub_ps(_mm512_setzero_ps(), _mm512_mul_ps(a, a)));
    // erf(|z|) >= 0, so its sign is z's.
    let erf_abs = _mm512_fnmadd_ps(poly, e, one);
    let erf = _mm512_castsi512_ps(_mm512_or_si512(
        _mm512_castps_si512(erf_abs),
        _mm512_and_si512(sign, _mm512_castps_si512(z)),
    ));
    _mm512_mul_ps(
        _mm512_mul_ps(_mm512_set1_ps(0.5), x),
        _mm512_add_ps(one, erf),
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gelu_avx512(v: &mut [f32]) {
    use std::arch::x86_64::*;
    let mut chunks = v.chunks_exact_mut(16);
    for c in &mut chunks {
        let p = c.as_mut_ptr();
        _mm512_storeu_ps(p, gelu_x16(_mm512_loadu_ps(p)));
    }
    let tail = chunks.into_remainder();
    if !tail.is_empty() {
        let mask: __mmask16 = ((1u32 << tail.len()) - 1) as __mmask16;
        let p = tail.as_mut_ptr();
        _mm512_mask_storeu_ps(p, mask, gelu_x16(_mm512_maskz_loadu_ps(mask, p)));
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(v: &mut [f32]) {
    gelu_slice(v)
}

/// Applies the exact GELU to every element, in parallel chunks.
fn gelu_par(v: &mut [f32]) {
    let len = v.len();
    chunks_for_each(v, 1 << 14, len, |_, c| gelu_in_place(c));
}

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
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was just detected.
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

/// Frees a NaN-filled buffer of `len` floats, so that the next allocation of that size (which
/// glibc's single arena hands back from its free lists) starts out as NaN: a kernel that leaves
/// part of an uninitialised output unwritten then shows NaN. Tests only.
#[cfg(test)]
pub(crate) fn poison_heap(len: usize) {
    std::hint::black_box(vec![f32::NAN; len]);
}

/// Whether every element of a tensor is finite (a NaN left by [`poison_heap`] fails it).
#[cfg(test)]
pub(crate) fn all_finite(t: &Tensor) -> bool {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .is_ok_and(|v| v.iter().all(|x| x.is_finite()))
}

#[cfg(test)]
mod tests {
    use super::*;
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
    fn erf_matches_libm() {
        let mut worst = 0f64;
        let mut x = -6.0f32;
        while x <= 6.0 {
            let e = libm::erf(x as f64);
            worst = worst.max((erf(x) as f64 - e).abs());
            x += 0.00173;
        }
        assert!(worst < 1e-6, "worst absolute error {worst}");
        assert!(erf(0.0).abs() < 1e-7);
        assert_eq!(erf(f32::INFINITY), 1.0);
        assert_eq!(erf(f32::NEG_INFINITY), -1.0);
    }

    /// The vector GELU at the edges, against the scalar one: infinities, NaN, and values far
    /// out in the tails (15 of them, so they go through the masked tail too).
    #[test]
    fn gelu_edge_values() {
        let xs = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            50.0,
            -50.0,
            9.0,
            -9.0,
            1e-30,
            -1e-30,
            0.0,
            3.0e38,
            -3.0e38,
            14.5,
            -14.5,
            1.0,
        ];
        let mut v = xs.to_vec();
        gelu_in_place(&mut v);
        for (&x, &y) in xs.iter().zip(&v) {
            let want = gelu(x);
            let same = y == want
                || (want.is_nan() && y.is_nan())
                || (y - want).abs() <= 1e-6 * want.abs().max(1.0);
            assert!(same, "gelu({x}) = {y}, scalar {want}");
        }
        assert_eq!(v[0], f32::INFINITY);
        assert!(v[2].is_nan());
    }

    #[test]
    fn gelu_matches_candle() {
        let x = Tensor::randn(0f32, 3.0, (7, 333), &Device::Cpu).unwrap();
        let d = crate::model::max_abs_diff(&gelu_erf(&x).unwrap(), &x.gelu_erf().unwrap());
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
                let d = crate::model::max_abs_diff(&got, &want);
                assert!(d < 1e-4, "{lead:?} {k} {n} bias {bias}: {d}");
                let got = linear(&x, &w, bias.then_some(&b), true).unwrap();
                let d = crate::model::max_abs_diff(&got, &want.gelu_erf().unwrap());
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
