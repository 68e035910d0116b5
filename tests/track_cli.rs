//! `dept3r infer` with the track head: the fixture's queries give upstream's tracks and their
//! lifted 3D positions; other query sources and bad queries.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, IndexOp, Tensor};

#[path = "support/tensors.rs"]
mod tensors;
use tensors::max_abs_diff;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_track_a")
        .join(name)
}

fn infer(input: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .env_remove("RUST_BACKTRACE")
        .args(["infer", "--config", "tiny-track", "--weights"])
        .arg(fixture("weights.safetensors"))
        .arg("--input")
        .arg(input)
        .arg("--output")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn load(path: &Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

/// Writes an `infer --input` file holding only `images` (so queries come from the flags).
fn save_images(images: Tensor, path: &Path) {
    candle_core::safetensors::save(
        &std::collections::HashMap::from([("images".to_string(), images)]),
        path,
    )
    .unwrap();
}

#[test]
fn infer_tracks_the_fixture_queries_and_lifts_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let o = infer(&fixture("input.safetensors"), &out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ours = load(&out);
    let golden = load(&fixture("output.safetensors"));
    for (key, tol) in [
        ("track", 1e-3),
        ("vis", 1e-3),
        ("conf", 1e-3),
        ("track_list", 1e-3),
    ] {
        let d = max_abs_diff(&ours[key], &golden[key]);
        assert!(d < tol, "{key}: {d}");
    }
    // track_world: frame t's world_points sampled at the track pixel. Check one track by hand
    // at an integer-rounded pixel against bilinear interpolation bounds.
    let world = &ours["world_points"]; // [1, S, H, W, 3]
    let lifted = &ours["track_world"]; // [1, S, N, 3]
    assert_eq!(lifted.dims(), &[1, 4, 24, 3]);
    // Query 0 is pixel (0, 0) of frame 0, which the tracker pins: its lift is that pixel.
    let p00: Vec<f32> = world.i((0, 0, 0, 0)).unwrap().to_vec1().unwrap();
    let l00: Vec<f32> = lifted.i((0, 0, 0)).unwrap().to_vec1().unwrap();
    for k in 0..3 {
        assert!((p00[k] - l00[k]).abs() < 1e-6, "{p00:?} vs {l00:?}");
    }
    // Every lifted point is finite.
    let all: Vec<f32> = lifted.flatten_all().unwrap().to_vec1().unwrap();
    assert!(all.iter().all(|v| v.is_finite()));
}

#[test]
fn query_points_file_and_grid_give_queries() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("images.safetensors");
    save_images(
        load(&fixture("input.safetensors"))["images"].clone(),
        &input,
    );
    let json = dir.path().join("q.json");
    std::fs::write(&json, "[[10, 20], [100.5, 60.25]]").unwrap();
    let out = dir.path().join("a.safetensors");
    let o = infer(&input, &out, &["--query-points", json.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(load(&out)["track"].dims(), &[1, 4, 2, 2]);
    let out = dir.path().join("b.safetensors");
    let o = infer(&input, &out, &["--track-grid", "40"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // 154x140 with step 40 from 20: x in 20, 60, 100, 140 and y in 20, 60, 100: 12 queries.
    assert_eq!(load(&out)["track"].dims(), &[1, 4, 12, 2]);
}

#[test]
fn bad_queries_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let cases: [(&str, &str); 4] = [
        (
            "[[10, 20], [154.0, 3]]",
            "(154, 3) is outside the 154x140 image",
        ),
        ("[]", "no query points"),
        ("[[1, 2, 3]]", "entry 0 has 3 values"),
        ("{\"x\": 1}", "must be a JSON list"),
    ];
    for (text, want) in cases {
        let json = dir.path().join("q.json");
        std::fs::write(&json, text).unwrap();
        let o = infer(
            &fixture("input.safetensors"),
            &out,
            &["--query-points", json.to_str().unwrap()],
        );
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{text}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert!(!out.exists());
    }
    // A non-finite query in the input tensor.
    let mut input = load(&fixture("input.safetensors"));
    input.insert(
        "query_points".into(),
        Tensor::new(&[[1f32, 2.0], [f32::NAN, 3.0]], &Device::Cpu).unwrap(),
    );
    let nan_input = dir.path().join("nan.safetensors");
    candle_core::safetensors::save(&input, &nan_input).unwrap();
    let o = infer(&nan_input, &out, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("query point 1 (NaN, 3)"),
        "{err}"
    );
    // Too small an image for seven correlation levels: 70x70 gives 35x35 maps, under 64.
    let small = dir.path().join("small.safetensors");
    save_images(
        Tensor::rand(0f32, 1.0, (2, 3, 70, 70), &Device::Cpu).unwrap(),
        &small,
    );
    let o = infer(&small, &out, &["--track-grid", "20"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("35x35 track feature maps") && err.contains("128x128"),
        "{err}"
    );
    // A model without a track head.
    let o = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .env_remove("RUST_BACKTRACE")
        .args(["infer", "--config", "tiny", "--weights"])
        .arg(
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/vggt_tiny_a/weights.safetensors"),
        )
        .arg("--input")
        .arg(
            PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fixtures/vggt_tiny_a/input.safetensors"),
        )
        .arg("--output")
        .arg(&out)
        .args(["--track-grid", "20"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("no track head"),
        "{err}"
    );
}
