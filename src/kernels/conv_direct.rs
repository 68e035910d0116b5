//! The register-blocked microkernels of the 3x3 convolution's forward pass, for AVX-512 and
//! AVX2 (with FMA).
//!
//! Per tap, the shifted-GEMM formulation in `conv.rs` hands gemm a `[Cout, Cin] x [Cin, cols]`
//! product, and gemm packs both operands again for each of the 9 taps of every column tile:
//! the DPT heads' convolutions ran at 110-230 GFLOP/s against ~300 for large GEMMs. Here the
//! weights are packed once per call as `[Cout/8][Cin][9 taps][8]`, and each microkernel call
//! keeps an 8-channel x 48-column block of outputs in registers while it runs over the 9 taps
//! of a block of 64 input channels, reading the input straight from the padded planes (one
//! unaligned load per vector of columns; the 3 taps of a kernel row read the same cache lines).
//! No packing of the input; each output is loaded and stored once per channel block.
//! - AVX-512: the whole 8 x 48 block in 24 zmm accumulators.
//! - AVX2: 16 ymm registers hold a quarter of it (4 channels x 24 columns, 12 accumulators, 3
//!   input vectors and the broadcast weight), so the block runs as four quarters, each over all
//!   the taps. With 16-32 input channels (the DPT heads), gemm's per-tap products are short
//!   and pass their accumulators through memory 9 times; here they stay in registers.

use super::threading::chunks_for_each;

/// Output channels per microkernel call (registers: 8 x 3 accumulators).
pub(super) const CO_BLOCK: usize = 8;
/// Wide-grid columns per microkernel call (3 vectors of 16 lanes).
pub(super) const COLS: usize = 48;

/// Whether this CPU and shape can take a microkernel.
pub(super) fn available(cout: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        cout > 0
            && cout.is_multiple_of(CO_BLOCK)
            && (std::is_x86_feature_detected!("avx512f") || avx2_fma())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = cout;
        false
    }
}

/// `[Cout][Cin][3x3]` kernel -> `[Cout / 8][Cin][9][8]`: for one block of 8 output channels,
/// the 8 weights of each (input channel, tap) side by side, in the microkernel's read order.
pub(super) fn pack_weights(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let mut packed = vec![0f32; cout * cin * 9];
    // In write order, one output block per job: 8 read streams that each advance by 9 floats.
    chunks_for_each(
        &mut packed,
        cin * 9 * CO_BLOCK,
        cout * cin * 9,
        |blk, dst| {
            for ci in 0..cin {
                for t in 0..9 {
                    for lane in 0..CO_BLOCK {
                        dst[(ci * 9 + t) * CO_BLOCK + lane] =
                            w[((blk * CO_BLOCK + lane) * cin + ci) * 9 + t];
                    }
                }
            }
        },
    );
    packed
}

/// Where one tile of the wide output grid reads its input: the padded planes `x`, whose input
/// channel `ci`, tap `t`, column `j` sits at `ci * plane + offsets[t] + j`.
pub(super) struct TapInput<'a> {
    pub x: &'a [f32],
    pub offsets: [usize; 9],
    pub plane: usize,
    pub cin: usize,
}

/// Input channels per pass over a tile: one output block's weights for them (8 x 64 x 9
/// floats, 18 KiB) stay in L1 while the microkernel sweeps the tile's columns, and the
/// tile's input rows for them stay in L2 while it sweeps the output blocks.
pub(super) const CI_BLOCK: usize = 64;

/// Output columns `[j0, j0 + cols)` of all `cout` channels into `dst` (`cout` rows of stride
/// `ld`, column 0 = `j0`), plus `bias`, then `max(0, .)` if `relu`. `cols` is rounded up to a
/// multiple of [`COLS`]: the spare columns hold garbage, so `dst` rows and the input reads
/// must have room for them (checked; a shortfall is a panic, not a wild read).
#[allow(clippy::too_many_arguments)]
pub(super) fn conv_tile(
    input: &TapInput,
    packed: &[f32],
    bias: Option<&[f32]>,
    relu: bool,
    cout: usize,
    j0: usize,
    cols: usize,
    dst: &mut [f32],
    ld: usize,
) {
    let cols = cols.div_ceil(COLS) * COLS;
    let cin = input.cin;
    let max_offset = input.offsets.iter().copied().max().unwrap_or(0);
    assert!(cout.is_multiple_of(CO_BLOCK) && packed.len() == cout * cin * 9);
    assert!(bias.is_none_or(|b| b.len() == cout));
    assert!(cols <= ld && dst.len() >= (cout - 1) * ld + cols);
    assert!(cin == 0 || (cin - 1) * input.plane + max_offset + j0 + cols <= input.x.len());
    #[cfg(target_arch = "x86_64")]
    {
        let avx512 = std::is_x86_feature_detected!("avx512f");
        assert!(avx512 || avx2_fma());
        let zero = [0f32; CO_BLOCK];
        for ci0 in (0..cin.max(1)).step_by(CI_BLOCK) {
            let kc = CI_BLOCK.min(cin - ci0);
            let (first, last) = (ci0 == 0, ci0 + kc >= cin);
            for blk in 0..cout / CO_BLOCK {
                let w = &packed[(blk * cin + ci0) * 9 * CO_BLOCK..][..kc * 9 * CO_BLOCK];
                let init = match (first, bias) {
                    (false, _) => Init::Load,
                    (true, Some(b)) => {
                        Init::Bias(b[blk * CO_BLOCK..][..CO_BLOCK].try_into().unwrap())
                    }
                    (true, None) => Init::Bias(&zero),
                };
                for c0 in (0..cols).step_by(COLS) {
                    let out = &mut dst[blk * CO_BLOCK * ld + c0..];
                    let x = &input.x[ci0 * input.plane + j0 + c0..];
                    // SAFETY: avx512f, or avx2 and fma, are present (asserted). The asserts
                    // above bound every access: input reads reach at most (cin-1)*plane +
                    // max_offset + j0 + cols - 1; the accesses to `out` are CO_BLOCK rows of
                    // stride ld, COLS floats each, which the dst length check covers.
                    unsafe {
                        let o = out.as_mut_ptr();
                        match (avx512, relu && last) {
                            (true, true) => micro_8x48::<true>(x, input, kc, w, init, o, ld),
                            (true, false) => micro_8x48::<false>(x, input, kc, w, init, o, ld),
                            (false, true) => micro_8x48_avx2::<true>(x, input, kc, w, init, o, ld),
                            (false, false) => {
                                micro_8x48_avx2::<false>(x, input, kc, w, init, o, ld)
                            }
                        }
                    }
                }
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (packed, bias, relu, j0, dst, ld);
        unreachable!("conv_tile needs AVX-512 (see `available`)");
    }
}

/// What the accumulators start from: the bias (first block of input channels), or the
/// partial sums already in the output (the later blocks).
#[derive(Clone, Copy)]
enum Init<'a> {
    Bias(&'a [f32; CO_BLOCK]),
    Load,
}

/// One 8 x 48 output block over `kc` input channels, from `x` (the first channel's plane,
/// shifted to the block's first column).
///
/// # Safety
/// The CPU must support AVX-512F; for every channel `ci < kc` and tap `t`, `x` must hold 48
/// floats from `ci * input.plane + input.offsets[t]`, `w` the block's `kc * 9 * 8` weights, and
/// `out` must point to 8 rows of 48 writable floats `ld` apart (read too with [`Init::Load`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn micro_8x48<const RELU: bool>(
    x: &[f32],
    input: &TapInput,
    kc: usize,
    w: &[f32],
    init: Init,
    out: *mut f32,
    ld: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 3 * CO_BLOCK];
    for r in 0..CO_BLOCK {
        for v in 0..3 {
            acc[3 * r + v] = match init {
                Init::Bias(b) => _mm512_set1_ps(b[r]),
                Init::Load => _mm512_loadu_ps(out.add(r * ld + 16 * v)),
            };
        }
    }
    let (xp, wp) = (x.as_ptr(), w.as_ptr());
    for ci in 0..kc {
        let xc = xp.add(ci * input.plane);
        let wc = wp.add(ci * 9 * CO_BLOCK);
        for t in 0..9 {
            let p = xc.add(input.offsets[t]);
            let x0 = _mm512_loadu_ps(p);
            let x1 = _mm512_loadu_ps(p.add(16));
            let x2 = _mm512_loadu_ps(p.add(32));
            let wt = wc.add(t * CO_BLOCK);
            for r in 0..CO_BLOCK {
                let a = _mm512_set1_ps(*wt.add(r));
                acc[3 * r] = _mm512_fmadd_ps(a, x0, acc[3 * r]);
                acc[3 * r + 1] = _mm512_fmadd_ps(a, x1, acc[3 * r + 1]);
                acc[3 * r + 2] = _mm512_fmadd_ps(a, x2, acc[3 * r + 2]);
            }
        }
    }
    let zero = _mm512_setzero_ps();
    for r in 0..CO_BLOCK {
        let row = out.add(r * ld);
        for v in 0..3 {
            let y = if RELU {
                _mm512_max_ps(acc[3 * r + v], zero)
            } else {
                acc[3 * r + v]
            };
            _mm512_storeu_ps(row.add(16 * v), y);
        }
    }
}

/// Whether the CPU has AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
pub(super) fn avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// [`micro_8x48`] for AVX2: the same 8 x 48 block and inputs, as four quarters of 4 channels x
/// 24 columns (12 ymm accumulators each), each over all `kc` channels and 9 taps.
///
/// # Safety
/// The CPU must support AVX2 and FMA; otherwise as [`micro_8x48`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn micro_8x48_avx2<const RELU: bool>(
    x: &[f32],
    input: &TapInput,
    kc: usize,
    w: &[f32],
    init: Init,
    out: *mut f32,
    ld: usize,
) {
    use std::arch::x86_64::*;
    const CH: usize = CO_BLOCK / 2;
    const QCOLS: usize = COLS / 2;
    for half in 0..2 {
        for part in 0..2 {
            let (c0, col0) = (half * CH, part * QCOLS);
            let mut acc = [_mm256_setzero_ps(); 3 * CH];
            for r in 0..CH {
                for v in 0..3 {
                    acc[3 * r + v] = match init {
                        Init::Bias(b) => _mm256_set1_ps(b[c0 + r]),
                        Init::Load => _mm256_loadu_ps(out.add((c0 + r) * ld + col0 + 8 * v)),
                    };
                }
            }
            let (xp, wp) = (x.as_ptr().add(col0), w.as_ptr().add(c0));
            for ci in 0..kc {
                let xc = xp.add(ci * input.plane);
                let wc = wp.add(ci * 9 * CO_BLOCK);
                for t in 0..9 {
                    let p = xc.add(input.offsets[t]);
                    let x0 = _mm256_loadu_ps(p);
                    let x1 = _mm256_loadu_ps(p.add(8));
                    let x2 = _mm256_loadu_ps(p.add(16));
                    let wt = wc.add(t * CO_BLOCK);
                    for r in 0..CH {
                        let a = _mm256_broadcast_ss(&*wt.add(r));
                        acc[3 * r] = _mm256_fmadd_ps(a, x0, acc[3 * r]);
                        acc[3 * r + 1] = _mm256_fmadd_ps(a, x1, acc[3 * r + 1]);
                        acc[3 * r + 2] = _mm256_fmadd_ps(a, x2, acc[3 * r + 2]);
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            for r in 0..CH {
                let row = out.add((c0 + r) * ld + col0);
                for v in 0..3 {
                    let y = if RELU {
                        _mm256_max_ps(acc[3 * r + v], zero)
                    } else {
                        acc[3 * r + v]
                    };
                    _mm256_storeu_ps(row.add(8 * v), y);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The microkernel against a scalar loop on one plane layout, with bias and ReLU, several
    /// output and input-channel blocks and a column count that is not a multiple of 48.
    #[test]
    fn tile_matches_scalar_reference() {
        if !available(16) {
            eprintln!("neither AVX-512 nor AVX2 with FMA here: skipped");
            return;
        }
        // 130 input channels: three channel blocks, the last one partial.
        let (cin, cout, plane, cols, j0) = (130usize, 16usize, 300usize, 70usize, 3usize);
        let offsets = [0, 1, 2, 20, 21, 22, 40, 41, 42];
        let x: Vec<f32> = (0..cin * plane + 200)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
            .collect();
        let w: Vec<f32> = (0..cout * cin * 9)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 40.0)
            .collect();
        let bias: Vec<f32> = (0..cout).map(|i| i as f32 * 0.1 - 0.5).collect();
        let packed = pack_weights(&w, cout, cin);
        let ld = 96;
        for relu in [false, true] {
            let mut dst = vec![f32::NAN; cout * ld];
            let input = TapInput {
                x: &x,
                offsets,
                plane,
                cin,
            };
            conv_tile(
                &input,
                &packed,
                Some(&bias),
                relu,
                cout,
                j0,
                cols,
                &mut dst,
                ld,
            );
            for co in 0..cout {
                for c in 0..cols {
                    let mut s = bias[co] as f64;
                    for ci in 0..cin {
                        for (t, off) in offsets.iter().enumerate() {
                            s += (w[(co * cin + ci) * 9 + t] * x[ci * plane + off + j0 + c]) as f64;
                        }
                    }
                    let want = if relu { s.max(0.0) } else { s };
                    let got = dst[co * ld + c] as f64;
                    assert!(
                        (got - want).abs() < 1e-4,
                        "co {co} col {c}: {got} vs {want}"
                    );
                }
            }
        }
    }
}
