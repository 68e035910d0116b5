//! The tiny_a golden fixture (weights, input and every output of upstream PyTorch VGGT) and
//! the comparisons the parity tests make against it. Needs `mod tensors` beside it.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use dept3r::model::{
    Dept3r, ForwardOptions, LoadOptions, MatmulPrecision, ModelConfig, Predictions,
};

use super::tensors::{max_abs, max_abs_diff};

pub const TOL: f32 = 1e-4;

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a")
        .join(name)
}

pub fn load_all(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap()
}

pub fn run(model: &Dept3r) -> Predictions {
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
                ..Default::default()
            },
        )
        .unwrap()
}

pub fn compare(model: &Dept3r, out: &Predictions, label: &str) {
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

/// The fixture's weights as a model on the CPU.
pub fn load_model() -> Dept3r {
    Dept3r::load(
        &fixture("weights.safetensors"),
        Some(ModelConfig::tiny()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap()
}

/// With the transformer blocks' products in `p` (upstream's autocast: everything else f32),
/// the outputs stay within `tol` of the f32 reference, relative to each output's range, and
/// really change (the precision was applied).
pub fn assert_low_precision_close(p: MatmulPrecision, tol: f32) {
    let golden = load_all("output.safetensors");
    let rel = |ours: &Tensor, name: &str| {
        let r = &golden[name];
        max_abs_diff(ours, r) / max_abs(r).max(1e-6)
    };
    let mut model = load_model();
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
    if model.products_precision() != MatmulPrecision::F32 {
        assert!(
            worst > 1e-6,
            "[{p}] outputs equal f32's: the precision was not applied"
        );
    } else {
        // The host backend without AMX runs a bf16/f16 request in f32, its faster path: then
        // the outputs are exactly those of an f32 model.
        let f32_out = run(&load_model());
        for (name, a, b) in [
            ("depth", &out.depth, &f32_out.depth),
            ("world_points", &out.world_points, &f32_out.world_points),
            ("pose_enc", &out.pose_enc, &f32_out.pose_enc),
        ] {
            let d = max_abs_diff(a, b);
            assert_eq!(
                d, 0.0,
                "[{p}] {name} differs from f32 by {d} with f32 products"
            );
        }
    }
}
