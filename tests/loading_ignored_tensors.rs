//! Inference loading and the trainer's `--init` share one loader: a checkpoint laid out like the
//! released VGGT-1B one (with its 394 `track_head.*` tensors, no config in the metadata) loads
//! both ways with the track head skipped, while an unknown tensor is refused by name.
#![cfg(feature = "train")]

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use dept3r::model::{Checkpoint, Dept3r, LoadOptions, ModelConfig};
use dept3r::train::{Start, TrainOptions, Trainable, Trainer};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The tiny VGGT fixture's config with the three DePT3R additions.
fn tiny_dept3r() -> ModelConfig {
    ModelConfig::tiny().with_dept3r_additions()
}

/// The names of VGGT-1B's tracking-head tensors.
fn track_head_names() -> Vec<String> {
    let text = std::fs::read_to_string(fixtures().join("vggt1b_names.txt")).unwrap();
    text.lines()
        .filter(|l| l.starts_with("track_head."))
        .map(|l| l.split_whitespace().next().unwrap().to_string())
        .collect()
}

/// Writes the tiny fixture's tensors plus `extra` (small zeros) without any metadata, as the
/// upstream checkpoints are.
fn write_checkpoint(path: &Path, extra: &[String]) {
    let ckpt = Checkpoint::open(&fixtures().join("vggt_tiny_a/weights.safetensors")).unwrap();
    let mut tensors: HashMap<String, Tensor> = ckpt
        .shapes()
        .keys()
        .map(|n| (n.clone(), ckpt.tensor(n, &Device::Cpu).unwrap()))
        .collect();
    for name in extra {
        tensors.insert(
            name.clone(),
            Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
        );
    }
    candle_core::safetensors::save(&tensors, path).unwrap();
}

fn init_from_vggt() -> LoadOptions {
    LoadOptions {
        dept3r_init_from_vggt: true,
        ..Default::default()
    }
}

#[test]
fn track_head_is_skipped_by_inference_and_trainer_loading() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("vggt_with_track_head.safetensors");
    let track = track_head_names();
    assert_eq!(track.len(), 394);
    write_checkpoint(&p, &track);
    let dev = Device::Cpu;

    let plain = Dept3r::load(&p, Some(ModelConfig::tiny()), &LoadOptions::default(), &dev).unwrap();
    assert!(!plain.has_motion());
    let init = Dept3r::load(&p, Some(tiny_dept3r()), &init_from_vggt(), &dev).unwrap();
    assert!(init.has_motion());

    let (net, report) = Trainable::from_checkpoint(&p, &tiny_dept3r(), &dev).unwrap();
    assert_eq!(report.ignored, {
        let mut sorted = track.clone();
        sorted.sort();
        sorted
    });
    assert!(report.initialised_motion_head());
    // The weights are the checkpoint's.
    let weights: HashMap<String, Tensor> = net.weights().unwrap().into_iter().collect();
    let ckpt = Checkpoint::open(&p).unwrap();
    let name = "point_head.scratch.output_conv2.0.weight";
    let diff = (&weights[name] - ckpt.tensor(name, &dev).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0);

    let opts = TrainOptions {
        steps: 1,
        eval_sequences: 0,
        ..Default::default()
    };
    Trainer::new(opts, &tiny_dept3r(), Start::Init(p), &dev).unwrap();
}

#[test]
fn an_unknown_tensor_is_refused_by_name_by_both_loaders() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("vggt_with_extra.safetensors");
    let mut extra = track_head_names();
    extra.push("aggregator.bogus_head.weight".into());
    write_checkpoint(&p, &extra);
    let dev = Device::Cpu;

    for opts in [LoadOptions::default(), init_from_vggt()] {
        let e = match Dept3r::load(&p, Some(tiny_dept3r()), &opts, &dev) {
            Ok(_) => panic!("a checkpoint with an unknown tensor loaded"),
            Err(e) => format!("{e:#}"),
        };
        assert!(e.contains("aggregator.bogus_head.weight"), "{e}");
        assert!(!e.contains("track_head."), "{e}");
    }
    let e = match Trainable::from_checkpoint(&p, &tiny_dept3r(), &dev) {
        Ok(_) => panic!("the trainer took a checkpoint with an unknown tensor"),
        Err(e) => format!("{e:#}"),
    };
    assert!(e.contains("aggregator.bogus_head.weight"), "{e}");
    assert!(!e.contains("track_head."), "{e}");
}

#[test]
fn a_missing_tensor_is_refused_by_name_by_the_trainer() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("vggt_short.safetensors");
    write_checkpoint(&p, &[]);
    let mut cfg = tiny_dept3r();
    cfg.aggregator.depth += 1;
    let e = match Trainable::from_checkpoint(&p, &cfg, &Device::Cpu) {
        Ok(_) => panic!("the trainer took a checkpoint of a shallower config"),
        Err(e) => format!("{e:#}"),
    };
    assert!(e.contains("missing") && e.contains("blocks."), "{e}");
}
