//! The path a CUDA device runs, checked on the CPU: with `use_portable_ops` the model takes
//! candle's own ops (layer norm, softmax, RoPE, conv2d, matmuls, the matrix resizes, the
//! query-chunked attention) instead of the crate's CPU kernels, exactly as it does on a
//! non-CPU device. A machine without a GPU thus checks that path's numerics against upstream
//! PyTorch: every tiny_a output within 1e-4 in f32, and bf16/f16 (the CUDA default is bf16)
//! close to the reference. Its own test binary: the switch holds for the whole process.

#[path = "support/tensors.rs"]
mod tensors;
#[path = "support/tiny_a.rs"]
mod tiny_a;

use dept3r::model::kernels::{host_kernels, use_portable_ops};
use dept3r::model::MatmulPrecision;
use tiny_a::{assert_low_precision_close, compare, load_model, run};

fn portable() {
    use_portable_ops();
    assert!(!host_kernels(&candle_core::Device::Cpu));
}

#[test]
fn tiny_a_matches_pytorch_on_the_portable_path() {
    portable();
    let model = load_model();
    let out = run(&model);
    compare(&model, &out, "portable");
}

#[test]
fn tiny_a_low_precision_on_the_portable_path() {
    portable();
    assert_low_precision_close(MatmulPrecision::Bf16, 2e-2);
    assert_low_precision_close(MatmulPrecision::F16, 3e-3);
}
