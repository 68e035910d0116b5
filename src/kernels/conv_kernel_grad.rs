//! The 3x3 convolution's kernel gradient on AVX2 with FMA: for each tap `t`, output channel
//! `co` and input channel `ci`, `dW[t][co][ci] = sum_j g[co][j] * x[ci][offset_t + j]` over the
//! columns `j` of the wide grid (`conv.rs` explains the grid).
//!
//! The generic path hands gemm one `[Cout, cols] x [cols, Cin]` product per tap. With the DPT
//! heads' 16-32 channels that is a product with a tiny result and a very long inner dimension:
//! gemm packs both operands for each of the 9 taps and passes its small accumulator block
//! through memory for every slice of the inner dimension. Here a microkernel keeps 4 output
//! channels x 3 taps (one kernel row) of one input channel in 12 ymm accumulators while it runs
//! along the columns, reading the gradient rows and the padded input in place. The columns go
//! in chunks, so the 4 gradient rows of a chunk stay in L1 while every input channel and kernel
//! row pass over them.
//!
//! Only hosts without AVX-512 take it: it was measured against gemm on an AVX2 host, and on an
//! AVX-512 host gemm's wider kernels may be the faster path.

/// Output channels per microkernel call.
const CO_BLOCK: usize = 4;
/// Columns per chunk: 4 gradient rows of it take 16 KiB, half of a 32 KiB L1.
const CHUNK: usize = 1024;

/// Whether this CPU and shape take the microkernel.
pub(super) fn available(cout: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        cout > 0
            && cout.is_multiple_of(CO_BLOCK)
            && !std::is_x86_feature_detected!("avx512f")
            && super::conv_direct::avx2_fma()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = cout;
        false
    }
}

/// One image's gradient rows and padded input, as the kernel gradient reads them.
pub(super) struct KernelGradInput<'a> {
    /// `cout` rows of `ld` floats: the output gradient on the wide grid.
    pub g: &'a [f32],
    pub ld: usize,
    /// `cin` padded planes of `plane` floats; tap `t` of column `j` of channel `ci` reads
    /// `x[ci * plane + offsets[t] + j]`.
    pub x: &'a [f32],
    pub plane: usize,
    pub offsets: [usize; 9],
    pub cout: usize,
    pub cin: usize,
}

/// Adds the sums over columns `[j0, j0 + len)` into `taps` (`[9][cout][cin]`).
///
/// Panics when a read would leave `g` or `x`, or when `taps` has the wrong length (checked once
/// here, so the microkernel's unchecked reads stay inside them); needs [`available`].
pub(super) fn accumulate(input: &KernelGradInput, j0: usize, len: usize, taps: &mut [f32]) {
    let (cout, cin) = (input.cout, input.cin);
    assert!(
        available(cout),
        "the kernel-gradient microkernel needs AVX2, FMA and cout % 4 == 0"
    );
    assert_eq!(taps.len(), 9 * cout * cin);
    if len == 0 || cin == 0 {
        return;
    }
    let max_offset = input.offsets.iter().copied().max().unwrap_or(0);
    assert!(j0 + len <= input.ld && (cout - 1) * input.ld + j0 + len <= input.g.len());
    assert!((cin - 1) * input.plane + max_offset + j0 + len <= input.x.len());
    #[cfg(target_arch = "x86_64")]
    for c0 in (j0..j0 + len).step_by(CHUNK) {
        let n = CHUNK.min(j0 + len - c0);
        for co0 in (0..cout).step_by(CO_BLOCK) {
            for ci in 0..cin {
                for row in 0..3 {
                    let offs = [
                        input.offsets[3 * row],
                        input.offsets[3 * row + 1],
                        input.offsets[3 * row + 2],
                    ];
                    let mut sums = [0f32; 3 * CO_BLOCK];
                    // SAFETY: AVX2 and FMA are present (asserted through `available`). The
                    // reads are g[(co0 + c) * ld + c0 + j] and x[ci * plane + offs[k] + c0 + j]
                    // for c < 4, k < 3, j < n, all inside the slices by the asserts above
                    // (co0 + 3 < cout, c0 + n <= j0 + len).
                    unsafe {
                        micro_4x3(
                            input.g.as_ptr().add(co0 * input.ld + c0),
                            input.ld,
                            input.x.as_ptr().add(ci * input.plane + c0),
                            offs,
                            n,
                            &mut sums,
                        );
                    }
                    for c in 0..CO_BLOCK {
                        for k in 0..3 {
                            taps[((3 * row + k) * cout + co0 + c) * cin + ci] += sums[3 * c + k];
                        }
                    }
                }
            }
        }
    }
}

/// `sums[3c + k] = sum_{j < n} g[c * ld + j] * x[offs[k] + j]` for 4 gradient rows `c` and 3
/// taps `k`: 12 ymm accumulators over the columns in steps of 8, then a scalar tail.
///
/// # Safety
/// The CPU must support AVX2 and FMA; `g` must hold 4 rows of `n` floats `ld` apart, and `x`
/// `n` floats from each `offs[k]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn micro_4x3(
    g: *const f32,
    ld: usize,
    x: *const f32,
    offs: [usize; 3],
    n: usize,
    sums: &mut [f32; 3 * CO_BLOCK],
) {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_setzero_ps(); 3 * CO_BLOCK];
    let (x0p, x1p, x2p) = (x.add(offs[0]), x.add(offs[1]), x.add(offs[2]));
    let vec_end = n / 8 * 8;
    let mut j = 0;
    while j < vec_end {
        let x0 = _mm256_loadu_ps(x0p.add(j));
        let x1 = _mm256_loadu_ps(x1p.add(j));
        let x2 = _mm256_loadu_ps(x2p.add(j));
        for c in 0..CO_BLOCK {
            let gv = _mm256_loadu_ps(g.add(c * ld + j));
            acc[3 * c] = _mm256_fmadd_ps(gv, x0, acc[3 * c]);
            acc[3 * c + 1] = _mm256_fmadd_ps(gv, x1, acc[3 * c + 1]);
            acc[3 * c + 2] = _mm256_fmadd_ps(gv, x2, acc[3 * c + 2]);
        }
        j += 8;
    }
    for (s, v) in sums.iter_mut().zip(acc) {
        let half = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let pair = _mm_add_ps(half, _mm_movehl_ps(half, half));
        *s = _mm_cvtss_f32(_mm_add_ss(pair, _mm_shuffle_ps(pair, pair, 1)));
    }
    for j in vec_end..n {
        for c in 0..CO_BLOCK {
            let gv = *g.add(c * ld + j);
            sums[3 * c] += gv * *x0p.add(j);
            sums[3 * c + 1] += gv * *x1p.add(j);
            sums[3 * c + 2] += gv * *x2p.add(j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The microkernel against an f64 scalar loop: two output-channel blocks, three chunks (the
    /// last partial) and a column count that is not a multiple of 8, from a column other than 0.
    #[test]
    fn sums_match_a_scalar_reference() {
        if !available(8) {
            eprintln!("AVX-512 present, or no AVX2 with FMA: the microkernel is not used here");
            return;
        }
        let (cout, cin, ld, plane, pw) = (8usize, 5usize, 2600usize, 2700usize, 40usize);
        let offsets = [0, 1, 2, pw, pw + 1, pw + 2, 2 * pw, 2 * pw + 1, 2 * pw + 2];
        let (j0, len) = (7usize, 2 * CHUNK + 301);
        let g: Vec<f32> = (0..cout * ld)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0)
            .collect();
        let x: Vec<f32> = (0..cin * plane)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 40.0)
            .collect();
        let input = KernelGradInput {
            g: &g,
            ld,
            x: &x,
            plane,
            offsets,
            cout,
            cin,
        };
        // Starting from non-zero taps: the sums are added, not stored.
        let mut taps = vec![0.5f32; 9 * cout * cin];
        accumulate(&input, j0, len, &mut taps);
        for (t, off) in offsets.iter().enumerate() {
            for co in 0..cout {
                for ci in 0..cin {
                    let want: f64 = 0.5
                        + (j0..j0 + len)
                            .map(|j| g[co * ld + j] as f64 * x[ci * plane + off + j] as f64)
                            .sum::<f64>();
                    let got = taps[(t * cout + co) * cin + ci] as f64;
                    assert!(
                        (got - want).abs() < 1e-3 * (1.0 + want.abs()),
                        "tap {t} co {co} ci {ci}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_read_past_the_planes_is_refused() {
        if !available(4) {
            return;
        }
        let (g, x) = (vec![0f32; 4 * 100], vec![0f32; 120]);
        let input = KernelGradInput {
            g: &g,
            ld: 100,
            x: &x,
            plane: 120,
            offsets: [0, 1, 2, 10, 11, 12, 20, 21, 22],
            cout: 4,
            cin: 1,
        };
        let mut taps = vec![0f32; 9 * 4];
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            accumulate(&input, 0, 100, &mut taps)
        }));
        assert!(
            r.is_err(),
            "offset 22 + 100 columns passes the 120-float plane"
        );
    }
}
