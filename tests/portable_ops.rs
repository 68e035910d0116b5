//! The path a CUDA device runs, checked on the CPU: with `use_portable_ops` the model takes
//! candle's own ops (layer norm, softmax, RoPE, conv2d, matmuls, the matrix resizes, the
//! query-chunked attention) instead of the crate's CPU kernels, exactly as it does on a
//! non-CPU device. A machine without a GPU thus checks that path's numerics against upstream
//! PyTorch (every tiny_a output within 1e-4 in f32, and bf16/f16, the CUDA default being bf16,
//! close to the reference) and against the CPU kernels (the bundled DePT3R model, whose three
//! additions tiny_a lacks). Its own test binary: the switch holds for the whole process.

#[path = "support/tensors.rs"]
mod tensors;
#[path = "support/tiny_a.rs"]
mod tiny_a;

use dept3r::kernels::{host_kernels, use_portable_ops};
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

/// The bundled DePT3R model (motion head, intrinsic and query embeddings) with intrinsics and a
/// query frame other than 0: the portable path in this process against the CPU kernels of
/// `dept3r infer` in a child process, output by output.
#[test]
fn bundled_dept3r_model_matches_the_cpu_kernels() {
    use candle_core::{Device, Tensor};
    use dept3r::model::{bundled, ForwardOptions};
    portable();
    let dev = Device::Cpu;
    let (s, h, w) = (2, 56, 70);
    let pixels: Vec<f32> = (0..s * 3 * h * w)
        .map(|i| ((i * 7919) % 251) as f32 / 250.0)
        .collect();
    let images = Tensor::from_vec(pixels, (s, 3, h, w), &dev).unwrap();
    let k = [[60.0f32, 0.0, 34.5], [0.0, 60.0, 27.5], [0.0, 0.0, 1.0]];

    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.safetensors");
    candle_core::safetensors::save(
        &std::collections::HashMap::from([("images".to_string(), images.clone())]),
        &input,
    )
    .unwrap();
    let k_json = dir.path().join("k.json");
    std::fs::write(&k_json, serde_json::to_string(&k).unwrap()).unwrap();
    let output = dir.path().join("out.safetensors");
    let weights =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/dept3r-tiny.safetensors");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .arg("infer")
        .arg("--weights")
        .arg(&weights)
        .arg("--input")
        .arg(&input)
        .arg("--intrinsics")
        .arg(&k_json)
        .args(["--query", "1", "--output"])
        .arg(&output)
        .env_remove("DEPT3R_PORTABLE_OPS")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let kernels = candle_core::safetensors::load(&output, &dev).unwrap();

    let model = bundled::load_bundled(&dev).unwrap();
    let flat: Vec<f32> = (0..s).flat_map(|_| k.iter().flatten().copied()).collect();
    let intrinsics = Tensor::from_vec(flat, (1, s, 3, 3), &dev).unwrap();
    let out = model
        .forward_with(
            &images.unsqueeze(0).unwrap(),
            Some(&intrinsics),
            &ForwardOptions {
                query: 1,
                ..Default::default()
            },
        )
        .unwrap();
    let checks = [
        ("pose_enc", &out.pose_enc),
        ("depth", &out.depth),
        ("depth_conf", &out.depth_conf),
        ("world_points", &out.world_points),
        ("world_points_conf", &out.world_points_conf),
        (
            "motion",
            out.motion
                .as_ref()
                .expect("the bundled model has a motion head"),
        ),
        ("motion_conf", out.motion_conf.as_ref().unwrap()),
    ];
    for (name, ours) in checks {
        let theirs = &kernels[name];
        // Relative to the output's range: confidences (1 + exp) reach the hundreds.
        let d = tensors::max_abs_diff(ours, theirs) / tensors::max_abs(theirs).max(1.0);
        eprintln!("{name}: worst |diff| / max(1, max |x|) = {d:.2e}");
        assert!(
            d < 1e-4,
            "{name}: portable path differs from the CPU kernels by {d}"
        );
    }
}
