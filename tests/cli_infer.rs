//! `dept3r infer` end to end: the fixture input through the binary gives PyTorch's outputs.

use std::path::PathBuf;
use std::process::Command;

use candle_core::Device;

#[path = "support/tensors.rs"]
mod tensors;
use tensors::max_abs_diff;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a")
        .join(name)
}

fn dept3r() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dept3r"))
}

#[test]
fn infer_on_fixture_matches_golden_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let status = dept3r()
        .args(["infer", "--config", "tiny", "--weights"])
        .arg(fixture("weights.safetensors"))
        .arg("--input")
        .arg(fixture("input.safetensors"))
        .arg("--output")
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let ours = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    let golden =
        candle_core::safetensors::load(fixture("output.safetensors"), &Device::Cpu).unwrap();
    for key in [
        "pose_enc",
        "depth",
        "depth_conf",
        "world_points",
        "world_points_conf",
    ] {
        let d = max_abs_diff(&ours[key], &golden[key]);
        assert!(d < 1e-4, "{key}: {d}");
    }
    assert_eq!(ours["extrinsic"].dims(), &[1, 3, 3, 4]);
    assert_eq!(ours["intrinsic"].dims(), &[1, 3, 3, 3]);
    assert!(!ours.contains_key("motion"));
}

#[test]
fn infer_on_image_folder_with_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for i in 0..2u8 {
        let img = image::RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 4) as u8, (y * 5) as u8, i * 100])
        });
        img.save(frames.join(format!("{i:03}.png"))).unwrap();
    }
    let k = dir.path().join("k.json");
    std::fs::write(&k, "[[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]]").unwrap();
    let out = dir.path().join("out.safetensors");
    let o = dept3r()
        .args(["infer", "--config", "tiny", "--weights"])
        .arg(fixture("weights.safetensors"))
        .arg("--input")
        .arg(&frames)
        .arg("--intrinsics")
        .arg(&k)
        .arg("--query")
        .arg("1")
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    // 64x48 -> 518 x round(388.5/14)*14 = 518 x 392.
    assert_eq!(t["depth"].dims(), &[1, 2, 392, 518, 1]);
}

#[test]
fn infer_reports_bad_input_without_panicking() {
    let dir = tempfile::tempdir().unwrap();
    let o = dept3r()
        .args(["infer", "--config", "tiny", "--weights"])
        .arg(fixture("weights.safetensors"))
        .arg("--input")
        .arg(fixture("input.safetensors"))
        .args(["--query", "7", "--output"])
        .arg(dir.path().join("o.safetensors"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("query frame 7 is out of range for 3"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let o = dept3r()
        .args(["infer", "--weights"])
        .arg(fixture("weights.safetensors"))
        .arg("--input")
        .arg(fixture("input.safetensors"))
        .arg("--output")
        .arg(dir.path().join("o.safetensors"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--config"), "{err}");
}

#[test]
fn infer_with_half_precision_matmuls() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.safetensors");
    let run = |precision: &str| {
        dept3r()
            .args([
                "infer",
                "--config",
                "tiny",
                "--precision",
                precision,
                "--weights",
            ])
            .arg(fixture("weights.safetensors"))
            .arg("--input")
            .arg(fixture("input.safetensors"))
            .arg("--output")
            .arg(&out)
            .output()
            .unwrap()
    };
    assert!(run("f16").status.success());
    let ours = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    let golden =
        candle_core::safetensors::load(fixture("output.safetensors"), &Device::Cpu).unwrap();
    let d = max_abs_diff(&ours["depth"], &golden["depth"]);
    assert!(
        d > 0.0 && d < 1e-2,
        "f16 depth differs from f32 PyTorch by {d}"
    );
    let bad = run("x16");
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("x16") && err.contains("bf16"), "{err}");
}
