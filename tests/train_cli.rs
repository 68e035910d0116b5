//! `dept3r train` end to end on the tiny fixture, and the bundled default model.
#![cfg(feature = "train")]

use std::process::Command;

#[path = "support/tensors.rs"]
mod tensors;
use tensors::max_abs_diff;

/// The tests' clips: tiny, two frames, no periodic evaluation.
const TINY_CLIPS: [&str; 10] = [
    "--data",
    "synth:3",
    "--frames",
    "2-2",
    "--size",
    "56x42",
    "--eval-sequences",
    "0",
    "--warmup",
    "1",
];

fn dept3r(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap()
}

#[test]
fn train_writes_weights_checkpoint_and_plot_then_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("tiny_dept3r.json");
    let mut c = dept3r::model::ModelConfig::tiny();
    c.motion_head = true;
    c.intrinsic_embed = true;
    c.query_embed = true;
    std::fs::write(&cfg, c.to_json()).unwrap();
    let out = dir.path().join("m.safetensors");
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/vggt_tiny_a/weights.safetensors"
    );
    let common = [
        "--config",
        cfg.to_str().unwrap(),
        "--phase",
        "both",
        "--out",
        out.to_str().unwrap(),
    ];
    let mut args = vec!["train", "--steps", "2", "--init", fixture];
    args.extend(common);
    args.extend(TINY_CLIPS);
    let o = dept3r(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.exists());
    assert!(dir.path().join("m.loss.png").exists());
    let ckpt = dir.path().join("m.ckpt.safetensors");
    assert!(ckpt.exists());
    // The weights load as a model with a motion head.
    let m = dept3r::model::load_for_cli(Some(&out), None, &candle_core::Device::Cpu).unwrap();
    assert!(m.has_motion());
    // Resume to 3 steps.
    let mut args = vec!["train", "--steps", "3", "--resume", ckpt.to_str().unwrap()];
    args.extend(common);
    args.extend(TINY_CLIPS);
    let o = dept3r(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(text.contains("from step 2"), "{text}");
    // Steps 1 and 2 are phase 2: the run ends by comparing the motion loss with zero motion's.
    assert!(
        text.contains("motion loss over the last 2 phase-2 steps"),
        "{text}"
    );
    // Resuming with the flags left out continues the same run.
    let o = dept3r(&[
        "train",
        "--steps",
        "3",
        "--resume",
        ckpt.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Another data spec or model config is refused before any step, naming what differs.
    let mut other = c.clone();
    other.query_embed = false;
    let other_cfg = dir.path().join("other.json");
    std::fs::write(&other_cfg, other.to_json()).unwrap();
    for (extra, wants) in [
        (
            vec!["--data", "synth:4"],
            vec!["data_seed: 3 in the checkpoint, 4 asked"],
        ),
        (
            vec!["--frames", "2-3", "--size", "70x42"],
            vec![
                "sample.max_frames: 2 in the checkpoint, 3 asked",
                "sample.width: 56 in the checkpoint, 70 asked",
            ],
        ),
        (
            vec!["--lr2", "0.5"],
            vec!["lr2: 0.0001 in the checkpoint, 0.5 asked"],
        ),
        (
            vec!["--config", other_cfg.to_str().unwrap()],
            vec![
                "model config differs",
                "query_embed: true in the checkpoint, false asked",
            ],
        ),
    ] {
        let mut args = vec![
            "train",
            "--steps",
            "5",
            "--resume",
            ckpt.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(&extra);
        let o = dept3r(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{extra:?} resumed: {err}");
        for w in wants {
            assert!(err.contains(w), "{extra:?}: {w:?} not in {err}");
        }
        assert!(!err.contains("from step"), "{extra:?} trained: {err}");
    }
    // Bad arguments are named.
    let o = dept3r(&[
        "train",
        "--steps",
        "1",
        "--out",
        "x.safetensors",
        "--data",
        "imagenet",
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--data"));
}

#[test]
fn bundled_default_model_loads_without_weights() {
    let m = dept3r::model::load_for_cli(None, None, &candle_core::Device::Cpu).unwrap();
    assert!(m.has_motion());
    assert_eq!(m.config(), &dept3r::model::ModelConfig::dept3r_tiny());
    let cfg = dept3r::model::bundled::bundled_config().unwrap();
    assert!(cfg.motion_head && cfg.intrinsic_embed && cfg.query_embed);
    // Strict: a truncated copy is refused.
    let bytes = dept3r::model::bundled::BUNDLED_WEIGHTS;
    assert!(dept3r::model::bundled::load_from_bytes(
        &bytes[..bytes.len() / 2],
        &candle_core::Device::Cpu
    )
    .is_err());
}

/// Starts `dept3r train ARGS` and sends it SIGINT a few seconds after its log says `started`
/// (a step of the tests' clips takes a fraction of a second); returns the exit code and the log.
fn train_then_sigint(args: &[&str], started: &str) -> (Option<i32>, String) {
    use std::io::{BufRead, BufReader, Read};
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .arg("train")
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .env("RUST_LOG", "dept3r=info")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut log = String::new();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    loop {
        let mut line = String::new();
        if stderr.read_line(&mut line).unwrap() == 0 || std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("the run never logged {started:?}: {log}");
        }
        log.push_str(&line);
        if line.contains(started) {
            break;
        }
    }
    std::thread::sleep(std::time::Duration::from_secs(3));
    // SAFETY: `kill` with a child's pid and a valid signal number has no memory effects.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    stderr.read_to_string(&mut log).unwrap();
    (child.wait().unwrap().code(), log)
}

/// The step a training checkpoint holds.
fn checkpoint_step(ckpt: &std::path::Path) -> u64 {
    let opened = dept3r::model::Checkpoint::open(ckpt).unwrap();
    let history: serde_json::Value =
        serde_json::from_str(&opened.metadata()[dept3r::train::trainer::META_HISTORY]).unwrap();
    history["step"].as_u64().unwrap()
}

/// SIGINT stops a run after the step in progress with its outputs written for the step
/// reached (exit 130, as a shell reports it), and `--resume` continues from there; a smaller
/// `--steps` on resume is refused rather than ignored.
#[test]
fn sigint_stops_after_a_step_with_the_outputs_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let ckpt = dir.path().join("m.ckpt.safetensors");
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/vggt_tiny_a/weights.safetensors"
    );
    let cfg = dir.path().join("tiny_dept3r.json");
    let config = dept3r::model::ModelConfig::tiny().with_dept3r_additions();
    std::fs::write(&cfg, config.to_json()).unwrap();
    let (cfg, out_s, ckpt_s) = (
        cfg.to_str().unwrap(),
        out.to_str().unwrap(),
        ckpt.to_str().unwrap(),
    );
    // No periodic checkpoints: the one on disk afterwards is the stop's.
    let mut args = vec![
        "--steps",
        "100000",
        "--init",
        fixture,
        "--config",
        cfg,
        "--phase",
        "2",
        "--checkpoint-every",
        "0",
        "--out",
        out_s,
    ];
    args.extend(TINY_CLIPS);
    let (code, log) = train_then_sigint(&args, "training 100000 steps");
    assert_eq!(code, Some(130), "{log}");
    assert!(log.contains("stopped by SIGINT at step"), "{log}");
    assert!(
        out.exists() && dir.path().join("m.loss.png").exists(),
        "{log}"
    );
    let reached = checkpoint_step(&ckpt);
    assert!((1..100_000).contains(&reached), "{reached}");
    // The weights written are those of the checkpoint's step.
    let a = dept3r::model::Checkpoint::open(&out).unwrap();
    let b = dept3r::model::Checkpoint::open(&ckpt).unwrap();
    let name = "motion_head.scratch.output_conv2.2.weight";
    let dev = candle_core::Device::Cpu;
    let d = max_abs_diff(
        &a.tensor(name, &dev).unwrap(),
        &b.tensor(name, &dev).unwrap(),
    );
    assert_eq!(d, 0.0);

    let o = dept3r(&["train", "--steps", "10", "--resume", ckpt_s, "--out", out_s]);
    assert_eq!(o.status.code(), Some(1));
    let text = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        text.contains("--steps 10 is below the run's total of 100000 steps"),
        "{text}"
    );

    let (code, log) = train_then_sigint(
        &["--steps", "100000", "--resume", ckpt_s, "--out", out_s],
        &format!("from step {reached}"),
    );
    assert_eq!(code, Some(130), "{log}");
    assert!(checkpoint_step(&ckpt) > reached, "{log}");
}
