//! Tensor comparisons shared by the model tests.
#![allow(dead_code)]

use candle_core::Tensor;

/// Largest absolute element of `t`.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .and_then(|a| a.flatten_all())
        .and_then(|a| a.max(0))
        .and_then(|a| a.to_scalar::<f32>())
        .expect("max |t| of an f32 tensor")
}

/// Largest absolute elementwise difference of two same-shaped tensors.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    max_abs(&(a - b).expect("difference of two tensors"))
}
