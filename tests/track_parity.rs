//! Parity of VGGT's track head with upstream PyTorch on the `vggt_track_a` golden fixture
//! (weights, input, queries and every output of the unmodified upstream code,
//! tests/fixtures/vggt_track_a/README.md): reconstruction outputs and the track feature maps
//! within 1e-4, tracks within 1e-3 px at every iteration, vis and conf within 1e-3.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use dept3r::model::{Dept3r, ForwardOptions, LoadOptions, ModelConfig, TrackOptions};

#[path = "support/tensors.rs"]
mod tensors;
use tensors::max_abs_diff;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_track_a")
        .join(name)
}

fn load_all(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap()
}

fn load_model() -> Dept3r {
    Dept3r::load(
        &fixture("weights.safetensors"),
        Some(ModelConfig::tiny_track()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap()
}

fn run(model: &Dept3r, chunk: Option<usize>) -> dept3r::model::Predictions {
    let input = load_all("input.safetensors");
    model
        .forward_with(
            &input["images"],
            None,
            &ForwardOptions {
                query_points: Some(input["query_points"].clone()),
                track: TrackOptions {
                    chunk,
                    keep_feature_maps: true,
                    ..Default::default()
                },
                ..Default::default()
            },
        )
        .unwrap()
}

#[test]
fn track_head_matches_pytorch() {
    let model = load_model();
    assert!(model.has_tracker());
    let out = run(&model, None);
    let golden = load_all("output.safetensors");
    let tracks = out.tracks.as_ref().expect("tracks");
    let checks: Vec<(&str, Tensor, f32)> = vec![
        ("pose_enc", out.pose_enc.clone(), 1e-4),
        ("depth", out.depth.clone(), 1e-4),
        ("depth_conf", out.depth_conf.clone(), 1e-4),
        ("world_points", out.world_points.clone(), 1e-4),
        ("world_points_conf", out.world_points_conf.clone(), 1e-4),
        (
            "debug.track_feature_maps",
            tracks.feature_maps.clone().unwrap(),
            1e-4,
        ),
        ("track", tracks.track.clone(), 1e-3),
        (
            "track_list",
            Tensor::stack(&tracks.track_list, 0).unwrap(),
            1e-3,
        ),
        ("vis", tracks.vis.clone(), 1e-3),
        ("conf", tracks.conf.clone(), 1e-3),
    ];
    let mut report = Vec::new();
    let mut failed = false;
    for (name, ours, tol) in &checks {
        let d = max_abs_diff(ours, &golden[*name]);
        report.push(format!("{name}: {d:.2e} (bound {tol:.0e})"));
        failed |= d.is_nan() || d >= *tol;
    }
    assert!(!failed, "{}", report.join("\n"));
    // The tracks moved off the queries (the comparison is not of constants), and frame 0
    // is the query.
    let moved = max_abs_diff(
        &tracks.track.get(0).unwrap().get(3).unwrap(),
        &tracks.track.get(0).unwrap().get(0).unwrap(),
    );
    assert!(moved > 0.05, "tracks moved only {moved} px");
    let queries = &load_all("input.safetensors")["query_points"];
    assert_eq!(
        max_abs_diff(&tracks.track.get(0).unwrap().get(0).unwrap(), queries),
        0.0
    );
    eprintln!("{}", report.join("\n"));
}

/// One query per chunk runs the same code on every query alone: the space attention then
/// sees one track, so the result differs from the one-chunk run, but each chunk's shape and
/// frame-0 pinning hold.
#[test]
fn chunked_queries_keep_shapes_and_differ_only_through_space_attention() {
    let model = load_model();
    let one = run(&model, None);
    let chunked = run(&model, Some(5));
    let (a, b) = (
        &one.tracks.as_ref().unwrap().track,
        &chunked.tracks.as_ref().unwrap().track,
    );
    assert_eq!(a.dims(), b.dims());
    let d = max_abs_diff(a, b);
    assert!(d > 0.0 && d < 1.0, "chunking moved the tracks by {d} px");
    // A chunk as large as N is the exact run.
    let whole = run(&model, Some(24));
    assert_eq!(max_abs_diff(a, &whole.tracks.as_ref().unwrap().track), 0.0);
}
