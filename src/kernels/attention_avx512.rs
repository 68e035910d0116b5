//! The register-blocked AVX-512 kernel of the f32 attention of one head of width 64 (every
//! attention of VGGT-1B and of the tiny fixture model).
//!
//! The gemm path (`attend_head_gemm` in `attention.rs`) hands gemm a `[128, N] = q k^T` product
//! and a `[128, 64] = p v` product per block of queries: gemm packs the keys and the values
//! again for every block, and the 128 x N score block is written, re-read by the softmax and
//! read again by the second product (1.4 MB for two frames, most of a core's L2). That
//! attention ran at ~170-190 GFLOP/s against ~300 for the linear layers; this kernel's is
//! ~20% faster on VGGT-1B's shapes (docs/performance.md#kernels).
//! Here, flash-attention style, the keys are packed once per head as transposed panels of
//! 32 keys, and each block of 96 queries runs over blocks of 128 keys: a 12 x 32 microkernel
//! writes the scaled scores of a 96 x 128 tile (48 KiB, in L1/L2), an online softmax turns them
//! into probabilities (rescaling the running output when a row's maximum grows), and a 6 x 64
//! microkernel accumulates `p v` into the block's output, read straight from the row-major
//! values. The result is the exact softmax up to f32 rounding (the online maximum changes
//! only the order of the rescalings).

use super::math::{exp_nonpositive, exp_nonpositive_x16};

/// Width of the heads this kernel takes.
pub(super) const HEAD_DIM: usize = 64;
/// Keys per packed panel and per score microkernel call (2 vectors of 16).
const KEY_PANEL: usize = 32;
/// Query rows per score microkernel call (12 x 2 accumulators).
const QK_ROWS: usize = 12;
/// Query rows per output microkernel call (6 x 4 accumulators).
const PV_ROWS: usize = 6;
/// Queries per block: the block's scaled queries and running outputs are 24 KiB each.
const QUERY_BLOCK: usize = 96;
/// Keys per block: a 96 x 128 score tile is 48 KiB.
const KEY_BLOCK: usize = 128;

/// Keys per sweep of the output microkernel over a block's rows: their values (16 KiB) stay
/// in L1 while the 6-row groups pass.
const VALUE_CHUNK: usize = 64;

/// Whether this CPU and head shape can take the kernel.
pub(super) fn available(d: usize, dv: usize) -> bool {
    d == HEAD_DIM && dv == HEAD_DIM && std::is_x86_feature_detected!("avx512f")
}

/// `[nk, 64]` keys -> `[nk_pad / 32][64][32]`: each panel of 32 keys transposed, so that the
/// score microkernel loads 32 keys' values of one channel as two vectors. Keys past `nk` are 0.
fn pack_keys(k: &[f32], nk: usize) -> Vec<f32> {
    let panels = nk.div_ceil(KEY_PANEL);
    let mut packed = vec![0f32; panels * KEY_PANEL * HEAD_DIM];
    for (j, row) in k.chunks_exact(HEAD_DIM).take(nk).enumerate() {
        let panel = &mut packed[(j / KEY_PANEL) * KEY_PANEL * HEAD_DIM..];
        for (c, &x) in row.iter().enumerate() {
            panel[c * KEY_PANEL + j % KEY_PANEL] = x;
        }
    }
    packed
}

/// The scratch of one block of queries: its scaled queries, the score tile of one key block,
/// and the online softmax's running maxima, sums (16 lanes a row) and unnormalised outputs.
struct QueryBlock {
    queries: Vec<f32>,
    scores: Vec<f32>,
    max: Vec<f32>,
    sums: Vec<f32>,
    acc: Vec<f32>,
    /// Rows in use, rounded up to whole microkernel calls (the spare rows are zero queries
    /// whose discarded outputs stay finite).
    rows_pad: usize,
}

impl QueryBlock {
    fn new() -> Self {
        Self {
            queries: vec![0.0; QUERY_BLOCK * HEAD_DIM],
            scores: vec![0.0; QUERY_BLOCK * KEY_BLOCK],
            max: vec![0.0; QUERY_BLOCK],
            sums: vec![0.0; 16 * QUERY_BLOCK],
            acc: vec![0.0; QUERY_BLOCK * HEAD_DIM],
            rows_pad: 0,
        }
    }

    /// Starts a block on `rows <= QUERY_BLOCK` query rows, scaled by `scale`.
    fn start(&mut self, q: &[f32], rows: usize, scale: f32) {
        self.rows_pad = rows.div_ceil(QK_ROWS) * QK_ROWS;
        for (dst, &x) in self.queries.iter_mut().zip(&q[..rows * HEAD_DIM]) {
            *dst = x * scale;
        }
        self.queries[rows * HEAD_DIM..self.rows_pad * HEAD_DIM].fill(0.0);
        self.acc.fill(0.0);
        self.max.fill(f32::NEG_INFINITY);
        self.sums.fill(0.0);
    }

    /// Scores of the block's rows against the `kc <= KEY_BLOCK` keys from key `k0` (a multiple
    /// of 32) into the score tile.
    fn score(&mut self, keys: &[f32], k0: usize, kc: usize) {
        let panels = kc.div_ceil(KEY_PANEL);
        assert!(k0.is_multiple_of(KEY_PANEL) && kc <= KEY_BLOCK);
        assert!(keys.len() >= (k0 / KEY_PANEL + panels) * KEY_PANEL * HEAD_DIM);
        for p in 0..panels {
            let panel = &keys[(k0 / KEY_PANEL + p) * KEY_PANEL * HEAD_DIM..];
            for g in (0..self.rows_pad).step_by(QK_ROWS) {
                // SAFETY: avx512f is present (`attend_head` asserts it). The panel holds
                // 32 x 64 floats (asserted above), the 12 query rows lie in `queries` (g + 12
                // <= rows_pad <= QUERY_BLOCK), and the 12 x 32 scores written lie in rows g..g +
                // 12 of the tile, at columns p * 32 + 32 <= KEY_BLOCK.
                unsafe {
                    scores_12x32(
                        self.queries.as_ptr().add(g * HEAD_DIM),
                        panel.as_ptr(),
                        self.scores.as_mut_ptr().add(g * KEY_BLOCK + p * KEY_PANEL),
                        KEY_BLOCK,
                    );
                }
            }
        }
    }

    /// The online softmax over the `kc` scores of each row of the tile.
    fn softmax(&mut self, kc: usize) {
        assert!(kc <= KEY_BLOCK);
        for r in 0..self.rows_pad {
            // SAFETY: avx512f is present; row r < rows_pad of the tile holds kc scores, of
            // `sums` 16 lanes, of `acc` 64 outputs.
            unsafe {
                online_softmax_step(
                    self.scores.as_mut_ptr().add(r * KEY_BLOCK),
                    kc,
                    &mut self.max[r],
                    self.sums.as_mut_ptr().add(16 * r),
                    self.acc.as_mut_ptr().add(r * HEAD_DIM),
                );
            }
        }
    }

    /// Adds the tile's probabilities times the `kc` value rows `v` (row-major, 64 wide) to the
    /// running outputs.
    fn accumulate(&mut self, v: &[f32], kc: usize) {
        assert!(kc <= KEY_BLOCK && v.len() >= kc * HEAD_DIM);
        for c0 in (0..kc).step_by(VALUE_CHUNK) {
            let cc = VALUE_CHUNK.min(kc - c0);
            for g in (0..self.rows_pad).step_by(PV_ROWS) {
                // SAFETY: avx512f is present; probability rows g..g + 6 < rows_pad (a multiple
                // of 12) at columns c0..c0 + cc <= kc lie in the tile, value rows c0..c0 + cc
                // in `v` (asserted), output rows g..g + 6 in `acc`.
                unsafe {
                    accumulate_6x64(
                        self.scores.as_ptr().add(g * KEY_BLOCK + c0),
                        KEY_BLOCK,
                        v.as_ptr().add(c0 * HEAD_DIM),
                        cc,
                        self.acc.as_mut_ptr().add(g * HEAD_DIM),
                    );
                }
            }
        }
    }

    /// The block's first `rows` outputs, normalised, into `out`.
    fn finish(&self, out: &mut [f32], rows: usize) {
        for ((dst_row, acc_row), lanes) in out[..rows * HEAD_DIM]
            .chunks_exact_mut(HEAD_DIM)
            .zip(self.acc.chunks_exact(HEAD_DIM))
            .zip(self.sums.chunks_exact(16))
        {
            let inv = 1.0 / lanes.iter().sum::<f32>();
            for (o, &a) in dst_row.iter_mut().zip(acc_row) {
                *o = a * inv;
            }
        }
    }
}

/// `out = softmax(scale * q k^T) v` for one head: q [n, 64], k and v [nk, 64], out [n, 64],
/// all contiguous. Needs [`available`] (asserted).
pub(super) fn attend_head(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    n: usize,
    nk: usize,
    scale: f32,
    out: &mut [f32],
) {
    assert!(
        available(HEAD_DIM, HEAD_DIM),
        "attention kernel needs AVX-512"
    );
    assert!(q.len() >= n * HEAD_DIM && out.len() >= n * HEAD_DIM);
    assert!(k.len() >= nk * HEAD_DIM && v.len() >= nk * HEAD_DIM);
    if nk == 0 {
        // A softmax over no keys: PyTorch gives NaN rows.
        out[..n * HEAD_DIM].fill(f32::NAN);
        return;
    }
    let keys = pack_keys(k, nk);
    let mut block = QueryBlock::new();
    for r0 in (0..n).step_by(QUERY_BLOCK) {
        let rows = QUERY_BLOCK.min(n - r0);
        block.start(&q[r0 * HEAD_DIM..], rows, scale);
        for k0 in (0..nk).step_by(KEY_BLOCK) {
            let kc = KEY_BLOCK.min(nk - k0);
            block.score(&keys, k0, kc);
            block.softmax(kc);
            block.accumulate(&v[k0 * HEAD_DIM..], kc);
        }
        block.finish(&mut out[r0 * HEAD_DIM..], rows);
    }
}

/// One key block of the online softmax for one query row: the row's `kc` scores at `row`
/// become `exp(score - max)` with the running maximum raised to the block's, and the running
/// sum (16 lanes, reduced only at the end) and output row (64 floats) are rescaled by
/// `exp(old max - new max)` when the maximum grew.
///
/// # Safety
/// The CPU must support AVX-512F; `row` must point to `kc` writable floats (the last partial
/// vector is read and written through a mask), `sum` to 16 and `out_row` to 64.
#[target_feature(enable = "avx512f")]
unsafe fn online_softmax_step(
    row: *mut f32,
    kc: usize,
    max: &mut f32,
    sum: *mut f32,
    out_row: *mut f32,
) {
    use std::arch::x86_64::*;
    let full = kc / 16;
    let tail: __mmask16 = ((1u32 << (kc % 16)) - 1) as __mmask16;
    let neg_inf = _mm512_set1_ps(f32::NEG_INFINITY);
    let mut m = neg_inf;
    for i in 0..full {
        m = _mm512_max_ps(m, _mm512_loadu_ps(row.add(16 * i)));
    }
    m = _mm512_max_ps(m, _mm512_mask_loadu_ps(neg_inf, tail, row.add(16 * full)));
    let block_max = _mm512_reduce_max_ps(m);
    if block_max > *max {
        // exp(-inf) = 0 on the first block: the empty running sum and output stay 0.
        let alpha = _mm512_set1_ps(exp_nonpositive(*max - block_max));
        _mm512_storeu_ps(sum, _mm512_mul_ps(alpha, _mm512_loadu_ps(sum)));
        for c in 0..HEAD_DIM / 16 {
            let o = out_row.add(16 * c);
            _mm512_storeu_ps(o, _mm512_mul_ps(alpha, _mm512_loadu_ps(o)));
        }
        *max = block_max;
    }
    let m = _mm512_set1_ps(*max);
    let mut acc = _mm512_loadu_ps(sum);
    for i in 0..full {
        let p = row.add(16 * i);
        let e = exp_nonpositive_x16(_mm512_sub_ps(_mm512_loadu_ps(p), m));
        _mm512_storeu_ps(p, e);
        acc = _mm512_add_ps(acc, e);
    }
    if tail != 0 {
        let p = row.add(16 * full);
        let e = exp_nonpositive_x16(_mm512_sub_ps(_mm512_maskz_loadu_ps(tail, p), m));
        _mm512_mask_storeu_ps(p, tail, e);
        acc = _mm512_mask_add_ps(acc, tail, acc, e);
    }
    _mm512_storeu_ps(sum, acc);
}

/// Scores of 12 query rows (stride 64 at `q`) against one packed panel of 32 keys, stored as
/// 12 rows of 32 floats at `out` (row stride `ld`).
///
/// # Safety
/// The CPU must support AVX-512F; `q` must point to 12 rows of 64 floats, `panel` to 64 x 32
/// floats and `out` to 12 rows of at least 32 floats `ld` apart.
#[target_feature(enable = "avx512f")]
unsafe fn scores_12x32(q: *const f32, panel: *const f32, out: *mut f32, ld: usize) {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 2 * QK_ROWS];
    for c in 0..HEAD_DIM {
        let k0 = _mm512_loadu_ps(panel.add(c * KEY_PANEL));
        let k1 = _mm512_loadu_ps(panel.add(c * KEY_PANEL + 16));
        for r in 0..QK_ROWS {
            let a = _mm512_set1_ps(*q.add(r * HEAD_DIM + c));
            acc[2 * r] = _mm512_fmadd_ps(a, k0, acc[2 * r]);
            acc[2 * r + 1] = _mm512_fmadd_ps(a, k1, acc[2 * r + 1]);
        }
    }
    for r in 0..QK_ROWS {
        _mm512_storeu_ps(out.add(r * ld), acc[2 * r]);
        _mm512_storeu_ps(out.add(r * ld + 16), acc[2 * r + 1]);
    }
}

/// `out[6][64] += p[6][kc] v[kc][64]`: probabilities of 6 rows (stride `ld`) times `kc` value
/// rows (stride 64), added to 6 output rows (stride 64).
///
/// # Safety
/// The CPU must support AVX-512F; `p` must point to 6 rows of `kc` floats `ld` apart, `v` to
/// `kc` rows of 64 floats and `out` to 6 rows of 64 floats.
#[target_feature(enable = "avx512f")]
unsafe fn accumulate_6x64(p: *const f32, ld: usize, v: *const f32, kc: usize, out: *mut f32) {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 4 * PV_ROWS];
    for r in 0..PV_ROWS {
        for c in 0..4 {
            acc[4 * r + c] = _mm512_loadu_ps(out.add(r * HEAD_DIM + 16 * c));
        }
    }
    for j in 0..kc {
        let vr = v.add(j * HEAD_DIM);
        let v0 = _mm512_loadu_ps(vr);
        let v1 = _mm512_loadu_ps(vr.add(16));
        let v2 = _mm512_loadu_ps(vr.add(32));
        let v3 = _mm512_loadu_ps(vr.add(48));
        for r in 0..PV_ROWS {
            let a = _mm512_set1_ps(*p.add(r * ld + j));
            acc[4 * r] = _mm512_fmadd_ps(a, v0, acc[4 * r]);
            acc[4 * r + 1] = _mm512_fmadd_ps(a, v1, acc[4 * r + 1]);
            acc[4 * r + 2] = _mm512_fmadd_ps(a, v2, acc[4 * r + 2]);
            acc[4 * r + 3] = _mm512_fmadd_ps(a, v3, acc[4 * r + 3]);
        }
    }
    for r in 0..PV_ROWS {
        for c in 0..4 {
            _mm512_storeu_ps(out.add(r * HEAD_DIM + 16 * c), acc[4 * r + c]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact softmax attention in f64 of one head.
    fn reference(q: &[f32], k: &[f32], v: &[f32], n: usize, nk: usize, scale: f32) -> Vec<f64> {
        let mut out = vec![0f64; n * HEAD_DIM];
        for i in 0..n {
            let s: Vec<f64> = (0..nk)
                .map(|j| {
                    (0..HEAD_DIM)
                        .map(|c| q[i * HEAD_DIM + c] as f64 * k[j * HEAD_DIM + c] as f64)
                        .sum::<f64>()
                        * scale as f64
                })
                .collect();
            let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for (j, w) in e.iter().enumerate() {
                for c in 0..HEAD_DIM {
                    out[i * HEAD_DIM + c] += w / z * v[j * HEAD_DIM + c] as f64;
                }
            }
        }
        out
    }

    /// Query and key counts that are not multiples of any block (partial query blocks, a
    /// partial key panel and key block), including single rows; scores spread wide enough that
    /// later key blocks raise the row maxima (the rescaling path).
    #[test]
    fn matches_exact_attention() {
        if !available(HEAD_DIM, HEAD_DIM) {
            eprintln!("no AVX-512 here: skipped");
            return;
        }
        for (n, nk) in [(1usize, 1usize), (7, 33), (100, 300), (211, 129), (13, 517)] {
            let gen = |len: usize, seed: usize, amp: f32| -> Vec<f32> {
                (0..len)
                    .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0) * amp)
                    .collect()
            };
            // Keys grow along the key axis, so the maximum moves to later blocks.
            let mut k = gen(nk * HEAD_DIM, 2, 1.0);
            for (j, row) in k.chunks_exact_mut(HEAD_DIM).enumerate() {
                for x in row {
                    *x *= 1.0 + 3.0 * j as f32 / nk as f32;
                }
            }
            let (q, v) = (gen(n * HEAD_DIM, 1, 2.0), gen(nk * HEAD_DIM, 3, 1.0));
            let scale = 1.0 / (HEAD_DIM as f32).sqrt();
            let mut out = vec![f32::NAN; n * HEAD_DIM];
            attend_head(&q, &k, &v, n, nk, scale, &mut out);
            let want = reference(&q, &k, &v, n, nk, scale);
            let worst = out
                .iter()
                .zip(&want)
                .map(|(&a, &b)| (a as f64 - b).abs())
                .fold(0f64, f64::max);
            assert!(worst < 1e-5, "n {n} nk {nk}: worst difference {worst}");
        }
    }
}
