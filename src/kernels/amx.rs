//! bf16 matrix products on Intel AMX tiles (Sapphire Rapids and later), for the `bf16` matmul
//! precision on the CPU.
//!
//! An AMX `tdpbf16ps` multiplies a 16 x 32 bf16 tile by a 32 x 16 one into 16 x 16 f32
//! accumulators: 8192 multiply-adds per instruction, about 8x the f32 rate of two AVX-512 FMA
//! units. The weights are rounded to bf16 and packed once into the tile layout
//! ([`PackedLinear`]); each call rounds the activations to bf16 (round to nearest even, as
//! PyTorch's autocast cast does), accumulates in f32 and writes f32, with the bias and the
//! optional exact GELU applied in the store. That is upstream's autocast numerics for a linear
//! layer, except that the output is not rounded to bf16 again.
//!
//! Linux hands out the tile state only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM)`); without
//! it the first tile instruction faults. [`supported`] asks once and is false where the CPU, the
//! kernel or the build does not support AMX, so callers fall back to other kernels.

use rayon::prelude::*;
use std::sync::OnceLock;

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

use super::f32_contiguous;
use super::math::gelu_in_place;
use super::threading::threaded;

/// Rows of one A tile and of one C tile.
const TILE_ROWS: usize = 16;
/// bf16 values along k in one tile row (64 bytes).
const TILE_K: usize = 32;
/// f32 columns of one C tile (64 bytes).
const TILE_N: usize = 16;
/// Each microkernel call computes a 2 x 2 block of C tiles: 32 rows x 32 columns.
const BLOCK: usize = 32;
/// u16 elements of one packed B tile.
const B_TILE: usize = TILE_K * TILE_N;
/// Columns per work unit: its B panel (k x 256 bf16, 512 KiB for k = 1024) stays in L2 while the
/// unit's row blocks run over it.
const UNIT_COLS: usize = 256;
/// Rows per work unit.
const UNIT_ROWS: usize = 128;

/// Whether AMX bf16 products can run in this process: the CPU has AMX-BF16 and AMX-TILE and
/// the OS granted the tile state (checked and requested once). Whether the model uses them is
/// [`Backend::select`](super::Backend::select)'s decision.
pub fn supported() -> bool {
    static SUPPORTED: OnceLock<bool> = OnceLock::new();
    *SUPPORTED.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    // CPUID.(EAX=7, ECX=0):EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE.
    #[allow(unused_unsafe)]
    // SAFETY: CPUID leaf 7 exists on every x86-64 CPU that can run this binary.
    let leaf = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
    if leaf.edx & (1 << 22) == 0 || leaf.edx & (1 << 24) == 0 {
        return false;
    }
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: a plain syscall with integer arguments; it fails cleanly on kernels without AMX.
    unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) == 0
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// f32 -> bf16 bits, round to nearest even; NaN stays a (quiet) NaN. Written branch-free so
/// that the conversion loops vectorise.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16;
    let nan = (bits & 0x7fff_ffff) > 0x7f80_0000;
    if nan {
        ((bits >> 16) | 0x40) as u16
    } else {
        rounded as u16
    }
}

/// The f32 value of bf16 bits.
#[cfg(test)]
fn bf16_value(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// A linear layer `y = x W^T + b` with W rounded to bf16 in AMX tile order: for each 16-column
/// group of W^T and each 32-deep k step, one 16 x 64-byte tile whose row r holds, per column c,
/// the pair (W[c][2r], W[c][2r+1]) (the "VNNI" pairing `tdpbf16ps` reads). Columns are padded to
/// a multiple of 32 and k to a multiple of 32 with zeros.
#[derive(Debug)]
pub struct PackedLinear {
    n: usize,
    k: usize,
    k_tiles: usize,
    /// `[n_pad / 16][k_tiles][16][16][2]` bf16 bits.
    tiles: Vec<u16>,
    bias: Option<Vec<f32>>,
}

impl PackedLinear {
    /// Packs `w` ([n, k] row-major, PyTorch's layout) and the optional bias `b` ([n]).
    pub fn new(w: &[f32], n: usize, k: usize, bias: Option<Vec<f32>>) -> Self {
        assert_eq!(w.len(), n * k, "weight size");
        assert!(bias.as_ref().is_none_or(|b| b.len() == n), "bias size");
        let k_tiles = k.div_ceil(TILE_K);
        let n_groups = n.div_ceil(BLOCK) * (BLOCK / TILE_N);
        let mut tiles = vec![0u16; n_groups * k_tiles * B_TILE];
        let pack = |(g, group): (usize, &mut [u16])| {
            for c in 0..TILE_N {
                let col = g * TILE_N + c;
                if col >= n {
                    break;
                }
                let row = &w[col * k..(col + 1) * k];
                for (kk, &v) in row.iter().enumerate() {
                    let (kt, within) = (kk / TILE_K, kk % TILE_K);
                    let (r, e) = (within / 2, within % 2);
                    group[kt * B_TILE + r * 2 * TILE_N + c * 2 + e] = bf16_bits(v);
                }
            }
        };
        // Small matrices (an attention head's keys, packed inside a per-head task) stay on
        // the calling thread.
        if threaded(n * k) {
            tiles
                .par_chunks_mut(k_tiles * B_TILE)
                .enumerate()
                .for_each(pack);
        } else {
            tiles
                .chunks_mut(k_tiles * B_TILE)
                .enumerate()
                .for_each(pack);
        }
        Self {
            n,
            k,
            k_tiles,
            tiles,
            bias,
        }
    }

    pub fn out_dim(&self) -> usize {
        self.n
    }

    pub fn in_dim(&self) -> usize {
        self.k
    }

    /// `x W^T + b` (then the exact GELU with `gelu`) for `x` [m, k] row-major; returns [m, n].
    /// Needs [`supported`].
    pub fn forward(&self, x: &[f32], m: usize, gelu: bool) -> Vec<f32> {
        self.product(x, m, gelu, threaded(m * self.n * self.k / 16))
    }

    /// [`forward`](Self::forward) on the calling thread only (for callers that already run
    /// one task per core, such as attention heads).
    pub fn forward_serial(&self, x: &[f32], m: usize, gelu: bool) -> Vec<f32> {
        self.product(x, m, gelu, false)
    }

    fn product(&self, x: &[f32], m: usize, gelu: bool, parallel: bool) -> Vec<f32> {
        assert!(supported(), "AMX is not available");
        assert_eq!(x.len(), m * self.k, "input size");
        let (n, k) = (self.n, self.k);
        let a = pack_rows(x, m, k, self.k_tiles, parallel);
        let mut out = Vec::<f32>::with_capacity(m * n);
        let out_ptr = OutPtr(out.as_mut_ptr());
        let row_units = m.div_ceil(UNIT_ROWS);
        let col_units = n.div_ceil(UNIT_COLS);
        let unit = |u: usize| {
            let (ru, cu) = (u / col_units, u % col_units);
            let rows = ru * UNIT_ROWS..((ru + 1) * UNIT_ROWS).min(m);
            let cols = cu * UNIT_COLS..((cu + 1) * UNIT_COLS).min(n);
            // SAFETY: AMX is available (asserted above), `out` has room for m x n floats, and
            // the units cover disjoint (rows, cols) rectangles of it, so none writes another's.
            unsafe { self.run_unit(&a, rows, cols, m, gelu, out_ptr) };
        };
        let units = row_units * col_units;
        if parallel {
            (0..units).into_par_iter().for_each(unit);
        } else {
            (0..units).for_each(unit);
        }
        // SAFETY: the units tile [0, m) x [0, n) completely and each wrote its rectangle.
        unsafe { out.set_len(m * n) };
        out
    }

    /// One rectangle of the output, block by block: columns outer, so that a 32-column slice
    /// of B is read from cache by every row block. Each 32 x 32 block runs the whole k range
    /// (splitting k into L2-sized slices, with the partial sums kept between slices, was slower
    /// at k = 4096) and is stored straight into `out` (through a small buffer at the edges).
    ///
    /// # Safety
    /// `out` points to an [m, n] buffer and no other thread writes this rectangle.
    unsafe fn run_unit(
        &self,
        a: &[u16],
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
        m: usize,
        gelu: bool,
        out: OutPtr,
    ) {
        let n = self.n;
        let group_len = self.k_tiles * B_TILE;
        let row_end = rows.end.min(m);
        // The accumulators start from the bias: one row, read by every tile row (stride 0).
        let mut init = [0f32; BLOCK];
        let mut edge = [0f32; BLOCK * BLOCK];
        tile_config();
        for j0 in cols.clone().step_by(BLOCK) {
            let col_end = (j0 + BLOCK).min(cols.end);
            let width = col_end - j0;
            if let Some(b) = &self.bias {
                init[..width].copy_from_slice(&b[j0..col_end]);
            }
            let b0 = self.tiles.as_ptr().add((j0 / TILE_N) * group_len);
            for i0 in rows.clone().step_by(BLOCK) {
                let a0 = a.as_ptr().add((i0 / TILE_ROWS) * group_len);
                let block_rows = (i0 + BLOCK).min(row_end) - i0;
                let direct = block_rows == BLOCK && width == BLOCK;
                let (dst, stride) = if direct {
                    (out.0.add(i0 * n + j0), n)
                } else {
                    (edge.as_mut_ptr(), BLOCK)
                };
                block_kernel(a0, b0, group_len, self.k_tiles, init.as_ptr(), dst, stride);
                for i in 0..block_rows {
                    let row = std::slice::from_raw_parts_mut(out.0.add((i0 + i) * n + j0), width);
                    if !direct {
                        row.copy_from_slice(&edge[i * BLOCK..i * BLOCK + width]);
                    }
                    if gelu {
                        gelu_in_place(row);
                    }
                }
            }
        }
        tile_release();
    }
}

/// `x` [m, k] f32 as bf16 A tiles: `[m_pad / 16][k_tiles][16][32]`, so that every tile load is
/// 1 KiB of contiguous memory (row-major bf16 with k = 4096 would put a tile's 16 rows 8 KiB
/// apart, all in one L1 set). Rows are padded to whole 32-row blocks and k to whole tiles with
/// zeros.
fn pack_rows(x: &[f32], m: usize, k: usize, k_tiles: usize, parallel: bool) -> Vec<u16> {
    let groups = m.div_ceil(BLOCK) * (BLOCK / TILE_ROWS);
    let group_len = k_tiles * TILE_ROWS * TILE_K;
    let mut a = Vec::<u16>::with_capacity(groups * group_len);
    // SAFETY: `fill` writes every element of every group (zeros for the padding) before the
    // vector is read; u16 has no invalid bit patterns.
    #[allow(clippy::uninit_vec)]
    unsafe {
        a.set_len(groups * group_len)
    };
    let fill = |(g, dst): (usize, &mut [u16])| {
        for r in 0..TILE_ROWS {
            let i = g * TILE_ROWS + r;
            let src = if i < m {
                &x[i * k..(i + 1) * k]
            } else {
                &[][..]
            };
            for kt in 0..k_tiles {
                let part = src.get(kt * TILE_K..).unwrap_or(&[]);
                let part = &part[..part.len().min(TILE_K)];
                let tile_row = &mut dst[kt * TILE_ROWS * TILE_K + r * TILE_K..][..TILE_K];
                convert_row(part, tile_row);
            }
        }
    };
    if parallel && threaded(m * k) {
        a.par_chunks_mut(group_len).enumerate().for_each(fill);
    } else {
        a.chunks_mut(group_len).enumerate().for_each(fill);
    }
    a
}

/// One 32-value tile row: `dst[..src.len()]` = bf16(src), the rest zeros.
#[inline(always)]
fn convert_row(src: &[f32], dst: &mut [u16]) {
    #[cfg(target_arch = "x86_64")]
    if src.len() == TILE_K
        && dst.len() >= TILE_K
        && std::is_x86_feature_detected!("avx512f")
        && std::is_x86_feature_detected!("avx512bf16")
    {
        // SAFETY: AVX-512F and AVX512-BF16 were just detected; both slices hold 32 values.
        return unsafe { convert_row_avx512(src, dst) };
    }
    for (d, s) in dst
        .iter_mut()
        .zip(src.iter().copied().chain(std::iter::repeat(0.0)))
    {
        *d = bf16_bits(s);
    }
}

/// 32 f32 -> 32 bf16 with `vcvtne2ps2bf16` (round to nearest even; NaN stays NaN; unlike
/// [`bf16_bits`] it flushes denormals to zero, which moves a product by less than 1e-38).
///
/// # Safety
/// The CPU must support AVX-512F and AVX512-BF16, `src` must hold at least 32 values and `dst`
/// room for 32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn convert_row_avx512(src: &[f32], dst: &mut [u16]) {
    use std::arch::x86_64::*;
    let lo = _mm512_loadu_ps(src.as_ptr());
    let hi = _mm512_loadu_ps(src.as_ptr().add(16));
    // The second operand fills the low half of the result.
    let packed = _mm512_cvtne2ps_pbh(hi, lo);
    _mm512_storeu_si512(
        dst.as_mut_ptr() as *mut __m512i,
        std::mem::transmute::<__m512bh, __m512i>(packed),
    );
}

/// The output of [`PackedLinear::product`], shared by its work units.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the work units write disjoint rectangles, and the buffer outlives them.
unsafe impl Send for OutPtr {}
// SAFETY: as for Send: no element is written by two units or read while they run.
unsafe impl Sync for OutPtr {}

/// Loads the tile configuration on this thread: tmm0-3 are 16 x 16 f32 accumulators, tmm4-5
/// 16 x 32 bf16 rows of A, tmm6-7 16 pair-rows x 16 columns of B (all 16 rows x 64 bytes).
#[cfg(target_arch = "x86_64")]
fn tile_config() {
    let mut cfg = [0u8; 64];
    cfg[0] = 1; // palette 1
    for t in 0..8 {
        cfg[16 + 2 * t..18 + 2 * t].copy_from_slice(&64u16.to_le_bytes());
        cfg[48 + t] = TILE_ROWS as u8;
    }
    // SAFETY: only called after `supported` granted the tile state; the config is valid.
    unsafe {
        std::arch::asm!("ldtilecfg [{}]", in(reg) cfg.as_ptr(), options(nostack, readonly));
    }
}

#[cfg(target_arch = "x86_64")]
fn tile_release() {
    // SAFETY: releases this thread's tile state; valid whether or not tiles are configured.
    unsafe { std::arch::asm!("tilerelease", options(nostack, nomem)) };
}

/// C[32, 32] = init + A[32, k] B[k, 32], with A as two 16-row groups of packed tiles at `a0`
/// and B as two 16-column groups at `b0`, each group `group_len` apart and `k_tiles` tiles long;
/// the accumulators start from the 32 floats at `init` (the bias) in every row, and C is
/// written to `dst` with a row stride of `stride` floats.
///
/// # Safety
/// The tile configuration of [`tile_config`] is loaded and the pointers cover the sizes.
#[cfg(target_arch = "x86_64")]
unsafe fn block_kernel(
    a0: *const u16,
    b0: *const u16,
    group_len: usize,
    k_tiles: usize,
    init: *const f32,
    dst: *mut f32,
    stride: usize,
) {
    use std::arch::asm;
    // A row stride of 0 loads the same 16 (then the next 16) bias values into every row.
    asm!(
        "tileloadd tmm0, [{i0} + {s} * 1]",
        "tileloadd tmm1, [{i1} + {s} * 1]",
        "tileloadd tmm2, [{i0} + {s} * 1]",
        "tileloadd tmm3, [{i1} + {s} * 1]",
        i0 = in(reg) init,
        i1 = in(reg) init.add(TILE_N),
        s = in(reg) 0usize,
        options(nostack, readonly)
    );
    let (a1, b1) = (a0.add(group_len), b0.add(group_len));
    for kt in 0..k_tiles {
        let off = kt * B_TILE;
        asm!(
            "tileloadd tmm4, [{a0} + {s} * 1]",
            "tileloadd tmm5, [{a1} + {s} * 1]",
            "tileloadd tmm6, [{b0} + {s} * 1]",
            "tileloadd tmm7, [{b1} + {s} * 1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            a0 = in(reg) a0.add(off),
            a1 = in(reg) a1.add(off),
            b0 = in(reg) b0.add(off),
            b1 = in(reg) b1.add(off),
            s = in(reg) 64usize,
            options(nostack, readonly)
        );
    }
    asm!(
        "tilestored [{c0} + {s} * 1], tmm0",
        "tilestored [{c1} + {s} * 1], tmm1",
        "tilestored [{c2} + {s} * 1], tmm2",
        "tilestored [{c3} + {s} * 1], tmm3",
        c0 = in(reg) dst,
        c1 = in(reg) dst.add(TILE_N),
        c2 = in(reg) dst.add(TILE_ROWS * stride),
        c3 = in(reg) dst.add(TILE_ROWS * stride + TILE_N),
        s = in(reg) stride * 4,
        options(nostack)
    );
}

#[cfg(not(target_arch = "x86_64"))]
fn tile_config() {}

#[cfg(not(target_arch = "x86_64"))]
fn tile_release() {}

/// The AMX block kernel does not exist off x86-64.
///
/// # Safety
/// Never called: [`supported`] is false there.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn block_kernel(
    _: *const u16,
    _: *const u16,
    _: usize,
    _: usize,
    _: *const f32,
    _: *mut f32,
    _: usize,
) {
    unreachable!("AMX is x86-64 only; `supported` is false elsewhere")
}

/// The AMX product as a candle op on an f32 CPU tensor `[.., k]` (inference only).
struct AmxLinearOp<'a> {
    packed: &'a PackedLinear,
    gelu: bool,
}

impl CustomOp1 for AmxLinearOp<'_> {
    fn name(&self) -> &'static str {
        "amx-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(s, l, "AMX linear: input")?;
        let dims = l.shape().dims();
        let (k, n) = (self.packed.in_dim(), self.packed.out_dim());
        if dims.last() != Some(&k) {
            candle_core::bail!("AMX linear: input {:?} does not end in {k}", l.shape());
        }
        let m = x.len() / k;
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("checked above") = n;
        let y = self.packed.forward(x, m, self.gelu);
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }
}

/// `x W^T + b` (then the exact GELU with `gelu`) of the packed layer for a CPU tensor `x`
/// `[.., k]` of any float dtype: the product runs on f32 rows and the result comes back in
/// `x`'s dtype. Inference only; needs [`supported`] (an error otherwise).
pub fn amx_linear(x: &Tensor, packed: &PackedLinear, gelu: bool) -> candle_core::Result<Tensor> {
    if !supported() {
        candle_core::bail!("AMX linear layer run on a CPU without AMX");
    }
    let x32 = x.to_dtype(candle_core::DType::F32)?.contiguous()?;
    x32.apply_op1_no_bwd(&AmxLinearOp { packed, gelu })?
        .to_dtype(x.dtype())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(len: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(bf16_bits(1.0 + 1.0 / 256.0), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6: rounds up to even.
        assert_eq!(bf16_bits(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(bf16_bits(-2.5), 0xc020);
        assert_eq!(bf16_bits(f32::INFINITY), 0x7f80);
        assert!(bf16_value(bf16_bits(f32::NAN)).is_nan());
        let x = 0.123_456_79f32;
        assert!((bf16_value(bf16_bits(x)) - x).abs() <= x * (1.0 / 256.0));
    }

    /// The AMX product against a scalar f64 reference on the same bf16-rounded operands: sizes
    /// that are not multiples of the tiles or the work units, with bias and GELU.
    #[test]
    fn amx_linear_matches_reference_on_rounded_operands() {
        if !supported() {
            eprintln!("skipped: no AMX on this machine");
            return;
        }
        for &(m, n, k, gelu) in &[
            (37, 50, 70, false),
            (300, 290, 100, true),
            (5, 16, 32, false),
            (70, 40, 1100, true),
        ] {
            let x = random(m * k, 1);
            let w = random(n * k, 2);
            let b = random(n, 3);
            let lin = PackedLinear::new(&w, n, k, Some(b.clone()));
            let y = lin.forward(&x, m, gelu);
            let round = |v: f32| bf16_value(bf16_bits(v)) as f64;
            let mut worst = 0f64;
            for i in 0..m {
                for j in 0..n {
                    let mut acc = b[j] as f64;
                    for kk in 0..k {
                        acc += round(x[i * k + kk]) * round(w[j * k + kk]);
                    }
                    let expect = if gelu {
                        super::super::math::gelu(acc as f32) as f64
                    } else {
                        acc
                    };
                    worst = worst.max((y[i * n + j] as f64 - expect).abs());
                }
            }
            assert!(
                worst < 1e-4,
                "{m}x{n}x{k}: AMX differs from the reference by {worst}"
            );
        }
    }
}
