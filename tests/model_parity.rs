//! Parity with upstream PyTorch VGGT on the `tiny_a` golden fixture (weights, input and every
//! output of the unmodified upstream code): each output within 1e-4 absolute, on the inference
//! path (fused kernels) and on the differentiable path that training uses.

use std::path::PathBuf;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use dept3r::model::{Dept3r, LoadOptions, MatmulPrecision, ModelConfig};

#[path = "support/tensors.rs"]
mod tensors;
#[path = "support/tiny_a.rs"]
mod tiny_a;
use tiny_a::{assert_low_precision_close, compare, fixture, load_model, run};

#[test]
fn tiny_a_matches_pytorch_inference_path() {
    let model = load_model();
    let out = run(&model);
    compare(&model, &out, "inference");
    // The extrinsics follow the pose encoding (one conversion, in geometry).
    assert_eq!(out.extrinsics.dims(), &[1, 3, 3, 4]);
    assert_eq!(out.intrinsics.dims(), &[1, 3, 3, 3]);
    assert!(out.motion.is_none());
}

#[test]
fn tiny_a_matches_pytorch_training_path() {
    // A VarMap-backed model uses the differentiable LayerNorm / softmax / RoPE forms.
    let mut varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = Dept3r::new(vb, &ModelConfig::tiny()).unwrap();
    varmap.load(fixture("weights.safetensors")).unwrap();
    let out = run(&model);
    compare(&model, &out, "training");
    // And it really is differentiable end to end.
    let loss = (out.world_points.sum_all().unwrap() + out.pose_enc.sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.all_vars();
    let with_grad = vars
        .iter()
        .filter(|v| grads.get(v.as_tensor()).is_some())
        .count();
    assert!(
        with_grad > vars.len() / 2,
        "only {with_grad} of {} vars got a gradient",
        vars.len()
    );
}

#[test]
fn fixture_config_json_loads() {
    let text = r#"{"img_size": 70, "patch_size": 14, "embed_dim": 128, "num_register_tokens": 4,
     "patch_embed": {"depth": 2, "num_heads": 2, "mlp_ratio": 4.0},
     "aggregator": {"depth": 2, "num_heads": 2, "mlp_ratio": 4.0, "rope_freq": 100.0},
     "camera_head": {"trunk_depth": 2, "num_heads": 2, "mlp_ratio": 4.0, "iterations": 4},
     "dpt": {"features": 32, "out_channels": [16, 32, 64, 64], "intermediate_layer_idx": [0, 0, 1, 1]},
     "motion_head": false, "intrinsic_embed": false, "query_embed": false}"#;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.json");
    std::fs::write(&p, text).unwrap();
    let c = ModelConfig::from_name_or_path(p.to_str().unwrap()).unwrap();
    assert_eq!(c, ModelConfig::tiny());
}

/// The same weights written as a PyTorch zip checkpoint (plain and with a `state_dict` wrapper)
/// load through the pickle reader and give the same outputs.
#[test]
fn tiny_a_from_pytorch_pt_file() {
    let dir = tempfile::tempdir().unwrap();
    for wrap in [None, Some("state_dict")] {
        let pt = dir.path().join("model.pt");
        let script =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/safetensors_to_pt.py");
        let mut cmd = std::process::Command::new("python3");
        cmd.arg(&script)
            .arg(fixture("weights.safetensors"))
            .arg(&pt);
        if let Some(w) = wrap {
            cmd.args(["--wrap", w]);
        }
        let status = cmd.status().expect("python3 is needed for this test");
        assert!(status.success(), "converter failed");
        let model = Dept3r::load(
            &pt,
            Some(ModelConfig::tiny()),
            &LoadOptions::default(),
            &Device::Cpu,
        )
        .unwrap();
        let out = run(&model);
        compare(&model, &out, "pt");
    }
}

/// Upstream's autocast precision (bf16/f16 products in the transformer blocks, everything else
/// f32) stays close to the f32 reference, and really changes the products.
#[test]
fn tiny_a_low_precision_matmuls_stay_close() {
    assert_low_precision_close(MatmulPrecision::Bf16, 2e-2);
    assert_low_precision_close(MatmulPrecision::F16, 3e-3);
}
