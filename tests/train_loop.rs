//! The training loop on tiny shapes: exact resume, the VGGT initialisation, phases and groups.
#![cfg(feature = "train")]

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use dept3r::model::ModelConfig;
use dept3r::train::{
    NoProgress, Phase, Phases, SampleConfig, Start, TrainOptions, Trainable, Trainer,
};

#[path = "support/tensors.rs"]
mod tensors;
use tensors::max_abs_diff;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vggt_tiny_a/weights.safetensors")
}

/// The fixture's size with the three DePT3R additions.
fn tiny_dept3r() -> ModelConfig {
    ModelConfig::tiny().with_dept3r_additions()
}

fn opts(steps: usize) -> TrainOptions {
    TrainOptions {
        phases: Phases::Both,
        steps,
        warmup: 1,
        sample: SampleConfig {
            width: 56,
            height: 42,
            min_frames: 2,
            max_frames: 3,
            ..Default::default()
        },
        eval_sequences: 0,
        checkpoint_every: 0,
        ..Default::default()
    }
}

fn max_diff(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|((na, ta), (nb, tb))| {
            assert_eq!(na, nb);
            max_abs_diff(ta, tb)
        })
        .fold(0.0, f32::max)
}

#[test]
fn resume_continues_exactly_across_the_phase_change() {
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_dept3r();
    // 4 steps in one go (2 in phase 1, 2 in phase 2) ...
    let mut full = Trainer::new(opts(4), &cfg, Start::Scratch, &dev).unwrap();
    full.run(None, &mut NoProgress).unwrap();
    // ... and 3 steps, a checkpoint, then a resumed run to 4.
    let ckpt = dir.path().join("run.ckpt.safetensors");
    let mut first = Trainer::new(opts(4), &cfg, Start::Scratch, &dev).unwrap();
    first.opts.steps = 3;
    first.run(Some(&ckpt), &mut NoProgress).unwrap();
    assert_eq!(first.history.step, 3);
    let mut resumed = Trainer::new(opts(4), &cfg, Start::Resume(ckpt), &dev).unwrap();
    assert_eq!(resumed.history.step, 3);
    resumed.run(None, &mut NoProgress).unwrap();
    let d = max_diff(
        &full.net.weights().unwrap(),
        &resumed.net.weights().unwrap(),
    );
    assert!(d < 1e-6, "resumed weights differ by {d}");
    let la: Vec<f64> = full.history.losses.iter().map(|r| r.total).collect();
    let lb: Vec<f64> = resumed.history.losses.iter().map(|r| r.total).collect();
    assert_eq!(la.len(), 4);
    for (a, b) in la.iter().zip(&lb) {
        assert!((a - b).abs() < 1e-5 * a.abs().max(1.0), "{la:?} vs {lb:?}");
    }
    // Phase 1 has no motion loss, phase 2 has.
    assert_eq!(full.history.losses[0].phase, Phase::Reconstruction);
    assert_eq!(full.history.losses[0].motion, 0.0);
    assert_eq!(full.history.losses[3].phase, Phase::Motion);
    assert!(full.history.losses[3].motion > 0.0);
}

#[test]
fn vggt_init_copies_the_point_head_and_zeroes_the_embeddings() {
    let dev = Device::Cpu;
    let (net, report) = Trainable::from_checkpoint(&fixture(), &tiny_dept3r(), &dev).unwrap();
    assert!(report.initialised_motion_head());
    assert!(report
        .initialised
        .contains(&"aggregator.query_embed".to_string()));
    assert!(report.ignored.is_empty());
    let w: std::collections::HashMap<String, Tensor> = net.weights().unwrap().into_iter().collect();
    let mut copied = 0;
    for (name, t) in &w {
        if let Some(rest) = name.strip_prefix("motion_head.") {
            let p = &w[&format!("point_head.{rest}")];
            let d = (t - p).unwrap().abs().unwrap().sum_all().unwrap();
            assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0, "{name}");
            copied += 1;
        }
    }
    assert!(copied > 10);
    for name in [
        "aggregator.query_embed",
        "aggregator.intrinsic_embed.weight",
        "aggregator.intrinsic_embed.bias",
    ] {
        let s = w[name].abs().unwrap().sum_all().unwrap();
        assert_eq!(s.to_scalar::<f32>().unwrap(), 0.0, "{name}");
    }
    // Phase groups: phase 1 trains the intrinsic embedding at 10x and freezes the motion head
    // and the query embedding; phase 2 trains those two at 10x.
    let g1 = net.groups(Phase::Reconstruction, 10.0);
    let in_group = |g: &[dept3r::train::ParamGroup], i: usize, n: &str| {
        g[i].params.iter().any(|(p, _)| p == n)
    };
    assert!(in_group(&g1, 0, "aggregator.intrinsic_embed.weight"));
    assert_eq!(g1[0].lr_scale, 10.0);
    assert!(!g1
        .iter()
        .any(|g| g.params.iter().any(|(p, _)| p.starts_with("motion_head."))));
    assert!(!g1
        .iter()
        .any(|g| g.params.iter().any(|(p, _)| p == "aggregator.query_embed")));
    let g2 = net.groups(Phase::Motion, 10.0);
    assert!(in_group(&g2, 0, "aggregator.query_embed"));
    assert!(in_group(&g2, 0, "motion_head.scratch.output_conv1.weight"));
    assert!(in_group(&g2, 1, "aggregator.intrinsic_embed.weight"));
    // A wrong config is refused, naming a tensor.
    let e = Trainable::from_checkpoint(&fixture(), &ModelConfig::dept3r_tiny(), &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("shape") || e.contains("no tensor"), "{e}");
}

#[test]
fn phase_two_from_vggt_fixture_trains() {
    let dev = Device::Cpu;
    let mut o = opts(2);
    o.phases = Phases::Two;
    let mut t = Trainer::new(o, &tiny_dept3r(), Start::Init(fixture()), &dev).unwrap();
    let before = t.net.weights().unwrap();
    t.run(None, &mut NoProgress).unwrap();
    assert!(t
        .history
        .losses
        .iter()
        .all(|r| r.phase == Phase::Motion && r.total.is_finite()));
    assert!(max_diff(&before, &t.net.weights().unwrap()) > 0.0);
}

/// A training checkpoint (weights, optimiser state and the run's metadata) loads for inference
/// as its weights; the same optimiser tensors in a file that is not marked as a training
/// checkpoint are refused by name.
#[test]
fn a_training_checkpoint_loads_for_inference_without_its_optimiser_state() {
    use dept3r::model::{Checkpoint, Dept3r, LoadOptions};
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().unwrap();
    let mut trainer = Trainer::new(opts(2), &tiny_dept3r(), Start::Scratch, &dev).unwrap();
    let ckpt = dir.path().join("run.ckpt.safetensors");
    trainer.run(Some(&ckpt), &mut NoProgress).unwrap();
    let weights = dir.path().join("run.safetensors");
    trainer.save_weights(&weights).unwrap();
    let opened = Checkpoint::open(&ckpt).unwrap();
    assert!(opened.is_training_checkpoint());
    let state = dept3r::model::loading::TRAINING_STATE_PREFIX;
    assert!(opened.shapes().keys().any(|n| n.starts_with(state)));
    assert!(!Checkpoint::open(&weights).unwrap().is_training_checkpoint());

    let load = |p: &std::path::Path| Dept3r::load(p, None, &LoadOptions::default(), &dev);
    let from_ckpt = load(&ckpt).unwrap();
    let from_weights = load(&weights).unwrap();
    let images = Tensor::rand(0f32, 1.0, (2, 3, 42, 56), &dev).unwrap();
    let a = from_ckpt.forward(&images, None, 1).unwrap();
    let b = from_weights.forward(&images, None, 1).unwrap();
    assert_eq!(max_abs_diff(&a.world_points, &b.world_points), 0.0);
    assert_eq!(
        max_abs_diff(a.motion.as_ref().unwrap(), b.motion.as_ref().unwrap()),
        0.0
    );

    // Without the marker the optimiser state is just unknown tensors.
    let tensors: std::collections::HashMap<String, Tensor> = opened
        .shapes()
        .keys()
        .map(|n| (n.clone(), opened.tensor(n, &dev).unwrap()))
        .collect();
    let unmarked = dir.path().join("unmarked.safetensors");
    candle_core::safetensors::save(&tensors, &unmarked).unwrap();
    let e = match Dept3r::load(
        &unmarked,
        Some(tiny_dept3r()),
        &LoadOptions::default(),
        &dev,
    ) {
        Ok(_) => panic!("unmarked optimiser tensors were accepted"),
        Err(e) => format!("{e:#}"),
    };
    assert!(e.contains("adam."), "{e}");
}

/// `motion_balanced`: the motion loss and its zero-motion baseline become the mean of their
/// means over the moving and the static pixels.
#[test]
fn the_balanced_motion_loss_halves_moving_and_static_pixels() {
    use dept3r::train::losses::{moving_and_static_masks, zero_prediction_loss};
    use dept3r::train::{batch_loss, sample, Batch, LossWeights};
    let dev = Device::Cpu;
    let t = Trainer::new(opts(1), &tiny_dept3r(), Start::Init(fixture()), &dev).unwrap();
    let cfg = SampleConfig {
        busy_fraction: 1.0,
        ..opts(1).sample
    };
    let s = sample(7, 0, &cfg, Phase::Motion, 14).unwrap();
    let batch = Batch::new(&s, &dev).unwrap();
    let plain = LossWeights::default();
    let balanced = LossWeights {
        motion_balanced: true,
        ..plain
    };
    let (_, a) = batch_loss(&t.net.model, &batch, Phase::Motion, &plain).unwrap();
    let (_, b) = batch_loss(&t.net.model, &batch, Phase::Motion, &balanced).unwrap();
    let (moving, still) = moving_and_static_masks(&batch.motion, &batch.motion_valid)
        .unwrap()
        .expect("a busy clip has moving and static pixels");
    let zm = zero_prediction_loss(&batch.motion, &moving).unwrap();
    let zs = zero_prediction_loss(&batch.motion, &still).unwrap();
    assert!((b.motion_zero - 0.5 * (zm + zs)).abs() < 1e-9 * zm, "{b:?}");
    let plain_zero = zero_prediction_loss(&batch.motion, &batch.motion_valid).unwrap();
    assert!((a.motion_zero - plain_zero).abs() < 1e-12);
    // The moving pixels are a minority, so their half weighs more than their share.
    assert!(b.motion_zero > a.motion_zero, "{a:?} {b:?}");
    assert!((a.motion - b.motion).abs() > 1e-6, "{a:?} {b:?}");
    // The other losses do not change.
    assert_eq!((a.depth, a.point, a.camera), (b.depth, b.point, b.camera));
}
