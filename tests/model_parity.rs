//! Parity with upstream PyTorch VGGT on the `tiny_a` golden fixture (weights, input and every
//! output of the unmodified upstream code): each output within 1e-4 absolute, on the inference
//! path (fused kernels) and on the differentiable path that training uses.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use dept3r::model::{Dept3r, ForwardOptions, LoadOptions, ModelConfig, Predictions};

#[path = "support/tensors.rs"]
mod tensors;
use tensors::{max_abs, max_abs_diff};

const TOL: f32 = 1e-4;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a")
        .join(name)
}

fn load_all(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap()
}

fn run(model: &Dept3r) -> Predictions {
    let images = &load_all("input.safetensors")["images"];
    model
        .forward_with(
            images,
            None,
            &ForwardOptions {
                query: 0,
                keep_all_levels: true,
                keep_vit_tokens: true,
                dpt_frames_chunk: None,
            },
        )
        .unwrap()
}

fn compare(model: &Dept3r, out: &Predictions, label: &str) {
    let golden = load_all("output.safetensors");
    let mut checks: Vec<(String, Tensor)> = vec![
        ("pose_enc".into(), out.pose_enc.clone()),
        (
            "pose_enc_list".into(),
            Tensor::stack(&out.pose_enc_list, 0).unwrap(),
        ),
        ("depth".into(), out.depth.clone()),
        ("depth_conf".into(), out.depth_conf.clone()),
        ("world_points".into(), out.world_points.clone()),
        ("world_points_conf".into(), out.world_points_conf.clone()),
        (
            "debug.patch_embed.x_norm_patchtokens".into(),
            out.vit_tokens.clone().unwrap(),
        ),
        (
            "debug.patch_embed.interpolated_pos_embed".into(),
            model.vit_pos_embed(4, 5).unwrap(),
        ),
    ];
    for (i, level) in out.aggregated_tokens.iter().enumerate() {
        checks.push((
            format!("aggregated_tokens_list.{i}"),
            level.clone().unwrap(),
        ));
    }
    let mut report = Vec::new();
    for (name, ours) in &checks {
        let reference = golden
            .get(name)
            .unwrap_or_else(|| panic!("fixture lacks {name}"));
        let d = max_abs_diff(ours, reference);
        report.push(format!("{name}: {d:.2e}"));
        assert!(
            d < TOL,
            "[{label}] {name} differs from PyTorch by {d} (> {TOL})\n{}",
            report.join("\n")
        );
    }
    eprintln!("[{label}] max abs diffs:\n  {}", report.join("\n  "));
}

#[test]
fn tiny_a_matches_pytorch_inference_path() {
    let model = Dept3r::load(
        &fixture("weights.safetensors"),
        Some(ModelConfig::tiny()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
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
    use dept3r::model::MatmulPrecision;
    let golden = load_all("output.safetensors");
    let rel = |ours: &Tensor, name: &str| {
        let r = &golden[name];
        max_abs_diff(ours, r) / max_abs(r).max(1e-6)
    };
    for (p, tol) in [
        (MatmulPrecision::Bf16, 2e-2f32),
        (MatmulPrecision::F16, 3e-3),
    ] {
        let mut model = Dept3r::load(
            &fixture("weights.safetensors"),
            Some(ModelConfig::tiny()),
            &LoadOptions::default(),
            &Device::Cpu,
        )
        .unwrap();
        model.set_matmul_precision(p).unwrap();
        assert_eq!(model.matmul_precision(), p);
        let out = run(&model);
        let checks = [
            ("pose_enc", out.pose_enc.clone()),
            ("depth", out.depth.clone()),
            ("world_points", out.world_points.clone()),
            (
                "aggregated_tokens_list.1",
                out.aggregated_tokens[1].clone().unwrap(),
            ),
        ];
        let mut worst = 0f32;
        for (name, t) in &checks {
            let e = rel(t, name);
            eprintln!("[{p}] {name}: relative max error {e:.2e}");
            assert!(e < tol, "[{p}] {name}: relative max error {e} > {tol}");
            worst = worst.max(e);
        }
        assert!(
            worst > 1e-6,
            "[{p}] outputs equal f32's: the precision was not applied"
        );
    }
}
