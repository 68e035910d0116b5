//! Whether the motion head can learn motion at all: phase 2 on one fixed busy clip, repeated,
//! should drive the motion loss well under the loss of predicting no motion on that clip.
//!
//! It does not today, so the test is ignored (`cargo test --test train_motion_fits --
//! --ignored` runs it, ~90 s). On this clip (112x84, 3 frames, the golden fixture's tiny VGGT
//! with the paper's initialisation) zero motion scores 0.0149, and after 150 steps the motion
//! loss is still above it:
//! - this test as written (all losses, motion weight 4, motion head at 10x 3e-4): 0.021 and
//!   0.028 in two runs (the loss swings from step to step, and parallel sums make runs differ);
//! - the motion head at the base rate, 3e-4 or 1e-4: 0.0156 and 0.0186, still falling slowly;
//!   at 3e-4 for 400 steps it goes under zero motion from about step 175 and reaches 0.0081
//!   (0.55x) at step 400, with swings (0.0156 at step 375): the 10x rate is what holds it at
//!   zero;
//! - at 224x168 instead, 10x: 0.025;
//! - the copied point head's last layer scaled by 0.01 first (starting from almost no motion
//!   instead of from the point map): 0.0151, flat;
//! - the motion loss alone: ~0.022.
//!
//! The depth and point losses on the same clip fall several-fold in those steps. The motion
//! loss is a per-pixel Euclidean norm, so on a clip whose pixels are mostly static it behaves
//! like an L1 loss whose minimiser is zero motion wherever the head cannot place moving
//! objects to the pixel, and with the motion head at 10x the rate its steps are too coarse to
//! leave that minimiser: the bundled model's motion head should train at the base rate
//! (`--fast-factor 1`; docs/training.md#the-bundled-model).
#![cfg(feature = "train")]

use candle_core::Device;
use dept3r::model::ModelConfig;
use dept3r::train::{
    batch_forward, predictions_loss, sample, Adam, Batch, LossWeights, Phase, SampleConfig,
    Trainable,
};

#[test]
#[ignore = "the motion head does not fit one clip yet (issue 20; the module docs give the figures)"]
fn phase_2_on_one_clip_beats_zero_motion() {
    let dev = Device::Cpu;
    let config = ModelConfig::tiny().with_dept3r_additions();
    // The paper's start: VGGT weights (the golden fixture's tiny model), the motion head copied
    // from the point head, both embeddings zero.
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/vggt_tiny_a/weights.safetensors"
    );
    let (net, _) = Trainable::from_checkpoint(fixture.as_ref(), &config, &dev).unwrap();
    let cfg = SampleConfig {
        width: 112,
        height: 84,
        min_frames: 3,
        max_frames: 3,
        max_stride: 2,
        crop_prob: 0.0,
        jitter: 0.0,
        busy_fraction: 1.0,
        ..Default::default()
    };
    // A clip whose query frame is not frame 0, with objects moving in it.
    let clip = (0..64)
        .map(|step| sample(5, step, &cfg, Phase::Motion, config.patch_size).unwrap())
        .find(|s| s.query > 0 && s.motion.iter().any(|m| m.abs() > 0.02))
        .expect("a busy clip with motion");
    let batch = Batch::new(&clip, &dev).unwrap();
    let weights = LossWeights {
        motion: 4.0,
        ..Default::default()
    };
    let mut adam = Adam::new(net.groups(Phase::Motion, 10.0), 1.0).unwrap();
    let mut first = None;
    let mut last = (0.0, 0.0);
    for step in 0..150 {
        let out = batch_forward(&net.model, &batch).unwrap();
        let (loss, rec) = predictions_loss(&out, &batch, Phase::Motion, &weights).unwrap();
        first.get_or_insert((rec.motion, rec.motion_zero));
        last = (rec.motion, rec.motion_zero);
        let grads = loss.backward().unwrap();
        // A linear warm-up, as the trainer's: Adam's first steps move every weight by about
        // the rate; without it (1e-3, the motion head at 1e-2) the copied point head's
        // exponential activation overflowed after the first step.
        let lr = 3e-4 * ((step + 1) as f64 / 20.0).min(1.0);
        adam.step(&grads, lr).unwrap();
    }
    let (first_motion, zero) = first.unwrap();
    assert!(zero > 0.0, "the clip has motion");
    assert_eq!(last.1, zero, "the same clip every step");
    assert!(
        last.0 < 0.5 * zero,
        "motion loss {:.5} after 150 steps (first {first_motion:.5}) against {zero:.5} for zero motion",
        last.0
    );
}
