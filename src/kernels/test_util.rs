//! Helpers of the unit tests of the kernels and of the model.

use candle_core::Tensor;

/// Largest absolute elementwise difference of two same-shaped tensors (unit tests of the
/// fast paths against their reference forms).
pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    (a - b)
        .and_then(|d| d.abs())
        .and_then(|d| d.flatten_all())
        .and_then(|d| d.max(0))
        .and_then(|d| d.to_scalar::<f32>())
        .expect("difference of two tensors")
}

/// Frees a NaN-filled buffer of `len` floats, so that the next allocation of that size (which
/// glibc's single arena hands back from its free lists) starts out as NaN: a kernel that leaves
/// part of an uninitialised output unwritten then shows NaN. Tests only.
pub(crate) fn poison_heap(len: usize) {
    std::hint::black_box(vec![f32::NAN; len]);
}

/// Whether every element of a tensor is finite (a NaN left by [`poison_heap`] fails it).
pub(crate) fn all_finite(t: &Tensor) -> bool {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .is_ok_and(|v| v.iter().all(|x| x.is_finite()))
}

/// A tensor of normal draws with standard deviation `std` from a fixed seed
/// ([`super::normal_draws`] on ChaCha8), for tests whose pass or fail must not depend on an
/// unseeded generator.
pub(crate) fn seeded_normal(
    shape: impl Into<candle_core::Shape>,
    std: f32,
    seed: u64,
    dev: &candle_core::Device,
) -> Tensor {
    use rand::SeedableRng;
    let shape = shape.into();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v = super::normal_draws(&mut rng, shape.elem_count(), std as f64);
    Tensor::from_vec(v, shape, dev).expect("a tensor of the shape's size")
}
