//! AVX-512 microkernels of the blocked attention for head width 64 (VGGT's 1024 / 16 and the
//! fixtures' 128 / 2).
//!
//! With gemm, each block of queries repacked the whole of k and v (their packing is not kept
//! between calls), and the `q k^T` product, whose depth is only 64, paid gemm's per-tile
//! overheads on every 64 multiply-adds. Here k is transposed once per head, so a block of
//! 8 queries x 48 keys accumulates in 24 zmm registers from 3 contiguous loads of k^T and 8
//! broadcasts of q per step; and `p v` keeps 4 queries x 64 outputs in 16 registers while it
//! runs over a chunk of keys whose rows of v stay in L1.

/// Head width the kernels take.
pub(super) const HEAD_DIM: usize = 64;
/// Queries per `q k^T` microkernel call, and the padding of the query rows.
pub(super) const QK_ROWS: usize = 8;
/// Keys per `q k^T` microkernel call, and the padding of the key count.
pub(super) const QK_KEYS: usize = 48;
/// Queries per `p v` microkernel call.
pub(super) const PV_ROWS: usize = 4;

/// Whether this CPU can take the kernels for heads of width `d`.
pub(super) fn available(d: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        d == HEAD_DIM && std::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = d;
        false
    }
}

/// `dst[r][c] = scale * sum_d q[r][d] kt[d][c]` for 8 query rows (`q`, row stride 64) and 48
/// key columns of `kt` (row stride `ldk`); `dst` has row stride `ldd`.
pub(super) fn qk_block(q: &[f32], kt: &[f32], ldk: usize, scale: f32, dst: &mut [f32], ldd: usize) {
    assert!(q.len() >= QK_ROWS * HEAD_DIM);
    assert!(kt.len() >= (HEAD_DIM - 1) * ldk + QK_KEYS);
    assert!(dst.len() >= (QK_ROWS - 1) * ldd + QK_KEYS);
    #[cfg(target_arch = "x86_64")]
    {
        assert!(std::is_x86_feature_detected!("avx512f"));
        // SAFETY: avx512f is present and the asserts bound every access.
        unsafe { qk_8x48(q.as_ptr(), kt.as_ptr(), ldk, scale, dst.as_mut_ptr(), ldd) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("qk_block needs AVX-512 (see `available`)");
}

/// `out[r][:] (+)= sum_j p[r][j] v[j][:]` for 4 query rows of `p` (row stride `ldp`) over
/// `keys` rows of `v` (row stride 64): `out` (4 rows of 64) starts from zero when `first`,
/// else from what it holds; when `inv` is given, each row is then scaled by its factor (the
/// softmax normalisation, applied once the last chunk of keys is in).
pub(super) fn pv_block(
    p: &[f32],
    ldp: usize,
    v: &[f32],
    keys: usize,
    first: bool,
    inv: Option<&[f32]>,
    out: &mut [f32],
) {
    assert!(keys == 0 || p.len() >= (PV_ROWS - 1) * ldp + keys);
    assert!(v.len() >= keys * HEAD_DIM && out.len() >= PV_ROWS * HEAD_DIM);
    assert!(inv.is_none_or(|s| s.len() >= PV_ROWS));
    #[cfg(target_arch = "x86_64")]
    {
        assert!(std::is_x86_feature_detected!("avx512f"));
        let inv = inv.map(|s| [s[0], s[1], s[2], s[3]]);
        // SAFETY: avx512f is present and the asserts bound every access.
        unsafe {
            pv_4x64(
                p.as_ptr(),
                ldp,
                v.as_ptr(),
                keys,
                first,
                inv,
                out.as_mut_ptr(),
            )
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("pv_block needs AVX-512 (see `available`)");
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn qk_8x48(
    q: *const f32,
    kt: *const f32,
    ldk: usize,
    scale: f32,
    dst: *mut f32,
    ldd: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 3 * QK_ROWS];
    for d in 0..HEAD_DIM {
        let k = kt.add(d * ldk);
        let k0 = _mm512_loadu_ps(k);
        let k1 = _mm512_loadu_ps(k.add(16));
        let k2 = _mm512_loadu_ps(k.add(32));
        for r in 0..QK_ROWS {
            let a = _mm512_set1_ps(*q.add(r * HEAD_DIM + d));
            acc[3 * r] = _mm512_fmadd_ps(a, k0, acc[3 * r]);
            acc[3 * r + 1] = _mm512_fmadd_ps(a, k1, acc[3 * r + 1]);
            acc[3 * r + 2] = _mm512_fmadd_ps(a, k2, acc[3 * r + 2]);
        }
    }
    let s = _mm512_set1_ps(scale);
    for r in 0..QK_ROWS {
        for c in 0..3 {
            _mm512_storeu_ps(dst.add(r * ldd + 16 * c), _mm512_mul_ps(acc[3 * r + c], s));
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pv_4x64(
    p: *const f32,
    ldp: usize,
    v: *const f32,
    keys: usize,
    first: bool,
    inv: Option<[f32; PV_ROWS]>,
    out: *mut f32,
) {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 4 * PV_ROWS];
    if !first {
        for (i, a) in acc.iter_mut().enumerate() {
            *a = _mm512_loadu_ps(out.add(16 * i));
        }
    }
    for j in 0..keys {
        let vr = v.add(j * HEAD_DIM);
        let v0 = _mm512_loadu_ps(vr);
        let v1 = _mm512_loadu_ps(vr.add(16));
        let v2 = _mm512_loadu_ps(vr.add(32));
        let v3 = _mm512_loadu_ps(vr.add(48));
        for r in 0..PV_ROWS {
            let a = _mm512_set1_ps(*p.add(r * ldp + j));
            acc[4 * r] = _mm512_fmadd_ps(a, v0, acc[4 * r]);
            acc[4 * r + 1] = _mm512_fmadd_ps(a, v1, acc[4 * r + 1]);
            acc[4 * r + 2] = _mm512_fmadd_ps(a, v2, acc[4 * r + 2]);
            acc[4 * r + 3] = _mm512_fmadd_ps(a, v3, acc[4 * r + 3]);
        }
    }
    if let Some(inv) = inv {
        for r in 0..PV_ROWS {
            let s = _mm512_set1_ps(inv[r]);
            for c in 0..4 {
                acc[4 * r + c] = _mm512_mul_ps(acc[4 * r + c], s);
            }
        }
    }
    for (i, a) in acc.iter().enumerate() {
        _mm512_storeu_ps(out.add(16 * i), *a);
    }
}
