//! `dept3r eval` end to end on held-out synthetic sequences.

use std::process::Command;

fn eval(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .arg("eval")
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap()
}

#[test]
fn eval_synth_4_prints_both_tables_with_the_static_baseline() {
    let out = eval(&["--predictor", "oracle", "--data", "synth:4"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("3D tracking") && text.contains("3D reconstruction"),
        "{text}"
    );
    assert!(text.contains("static (motion = 0)"), "{text}");

    let out = eval(&[
        "--predictor",
        "oracle",
        "--data",
        "synth:4",
        "--json",
        "--oracle-scale",
        "0.3",
    ]);
    assert!(out.status.success());
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["sequences"], 4);
    let apd = |p: &str| j.pointer(p).and_then(|v| v.as_f64()).unwrap();
    assert!(apd("/tracking/model/apd") > 99.99);
    assert!(apd("/tracking/model/epe") < 1e-3);
    assert!(apd("/reconstruction/model/apd") > 99.99);
    // The default preset really moves: the static baseline is clearly below 100.
    let st = apd("/tracking/static/apd");
    assert!(st < 95.0, "static APD {st}");
    assert!(apd("/tracking/static/epe") > 0.05);
}

#[test]
fn eval_without_motion_and_eval_errors() {
    let out = eval(&[
        "--predictor",
        "oracle-no-motion",
        "--data",
        "synth:1",
        "--frames",
        "3",
        "--json",
    ]);
    assert!(out.status.success());
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(j["tracking"].get("model").is_none());
    assert!(j["tracking"]["static"]["apd"].is_number());
    assert!(j["reconstruction"]["model"]["apd"].is_number());

    let out = eval(&["--weights", "w.safetensors", "--data", "synth:1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("w.safetensors"));

    let out = eval(&["--predictor", "oracle", "--data", "tum:/nonexistent/seq"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/seq") && !err.contains("panicked"),
        "{err}"
    );

    let out = eval(&["--predictor", "oracle", "--data", "kitti:x"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown dataset kind"));

    // The network's device is parsed before anything loads.
    let out = eval(&["--data", "synth:1", "--device", "tpu"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown device \"tpu\"") && !err.contains("panicked"),
        "{err}"
    );
}

/// The real network (the tiny fixture checkpoint: VGGT layout, no motion head) end to end:
/// reconstruction rows from the model, the static tracking baseline, no model tracking row.
#[test]
fn eval_synth_4_with_a_checkpoint() {
    let weights = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/vggt_tiny_a/weights.safetensors"
    );
    let out = eval(&[
        "--weights",
        weights,
        "--config",
        "tiny",
        "--data",
        "synth:4",
        "--frames",
        "3",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["sequences"], 4);
    assert!(j["tracking"].get("model").is_none(), "{j}");
    let st = j["tracking"]["static"]["apd"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&st), "{j}");
    let rec = j["reconstruction"]["model"]["apd"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&rec), "{j}");
    assert!(
        j["reconstruction"]["model"]["epe"].as_f64().unwrap() > 0.0,
        "{j}"
    );
}
