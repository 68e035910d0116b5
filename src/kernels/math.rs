//! Elementwise maths shared by the kernels: a branch-free e^x for the softmax, erf and the
//! exact GELU, scalar and in AVX-512 / AVX2 builds chosen at run time.

use super::threading::chunks_for_each;

/// e^x for x <= 0 (the softmax argument after subtracting the row maximum): x = n ln2 + r
/// with the Cody-Waite two-part ln2 (so r is exact to f32 rounding), e^r by its degree-6
/// Taylor polynomial on |r| <= ln2/2 (truncation ~1e-7), and 2^n built in the exponent bits.
/// Branch-free so the loops below vectorise; libm's scalar expf was ~6% of a VGGT-1B forward.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Below -87 the result underflows f32's normal range; 0 is what softmax needs there.
    let keep = if x < -87.0 { 0.0 } else { 1.0 };
    let x = x.max(-87.0);
    // Round to nearest with the 1.5 * 2^23 trick (exact for |t| < 2^22): the sum's low
    // mantissa bits then hold n itself, so 2^n is built with integer ops on those bits. (A
    // float-to-int `as` cast would not vectorise: Rust's saturating NaN-safe conversion is
    // lowered to scalar code: the attention kernel took 68 ms instead of 46 ms per VGGT-1B block.)
    const MAGIC: f32 = 12_582_912.0;
    let shifted = x * LOG2E + MAGIC;
    let n = shifted - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67
                    + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let bits = (shifted
        .to_bits()
        .wrapping_sub(MAGIC.to_bits())
        .wrapping_add(127))
        << 23;
    f32::from_bits(bits) * p * keep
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
            // SAFETY: gelu_avx512 needs AVX-512F, just detected.
            return unsafe { gelu_avx512(v) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: gelu_avx2 needs AVX2 and FMA, just detected.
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
/// [`exp_nonpositive`], with FMAs and `vscalefps` for the 2^n (which underflows to 0 by
/// itself, so no mask: inputs below -104 are clamped there, where 2^n is already 0).
///
/// # Safety
/// The CPU must support AVX-512F.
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
///
/// # Safety
/// The CPU must support AVX-512F.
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

/// [`gelu_x16`] over `v`, the tail through masked loads and stores.
///
/// # Safety
/// The CPU must support AVX-512F.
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

/// [`gelu_slice`] compiled for AVX2 and FMA.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(v: &mut [f32]) {
    gelu_slice(v)
}

/// Applies the exact GELU to every element, in parallel chunks.
pub(crate) fn gelu_par(v: &mut [f32]) {
    let len = v.len();
    chunks_for_each(v, 1 << 14, len, |_, c| gelu_in_place(c));
}

/// `n` draws of N(0, std^2) from `rng` (Box-Muller): the trainer's weight initialisation and
/// the seeded inputs of the kernels' tests, so that a seed gives the same draws in both.
pub fn normal_draws(rng: &mut impl rand::Rng, n: usize, std: f64) -> Vec<f32> {
    (0..n)
        .map(|_| {
            let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
            let u2: f64 = rng.gen();
            (std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
