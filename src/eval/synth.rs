//! Held-out synthetic sequences (`synth:N[:seed]`) as evaluation data: dense ground truth, and
//! tracks for every frame-0 pixel (the renderer knows them all exactly).

use super::data::{DensePoints, EvalSequence, GtTracks};
use crate::geometry::cam_from_world;
use crate::synth::{Sequence, SynthConfig};
use nalgebra::Vector3;

/// First seed of `synth:N` when none is given. Far from the small seeds `dept3r synth` users
/// and tests pick, so the evaluation scenes are held out from anything rendered for training.
pub const HELD_OUT_SEED: u64 = 1_000_000;

/// Converts a rendered sequence: world ground truth moved to frame-0 camera coordinates.
pub fn from_synth(seq: &Sequence, name: String) -> EvalSequence {
    let (s, h, w) = (seq.len(), seq.height(), seq.width());
    let e0 = seq.extrinsics()[0];
    let to_cam0 = |p: &[f32; 3]| -> [f32; 3] {
        let c = cam_from_world(&e0, &Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        [c.x as f32, c.y as f32, c.z as f32]
    };
    let mut images = Vec::with_capacity(s * 3 * h * w);
    for f in &seq.frames {
        for c in 0..3 {
            images.extend(f.rgb.chunks(3).map(|px| px[c] as f32 / 255.0));
        }
    }
    let points: Vec<[f32; 3]> = seq
        .frames
        .iter()
        .flat_map(|f| f.points.iter().map(to_cam0))
        .collect();
    let valid = seq
        .frames
        .iter()
        .flat_map(|f| f.depth.iter().map(|d| *d > 0.0))
        .collect();
    let pixels: Vec<usize> = (0..h * w).collect();
    let tr = seq.tracks(0, &pixels);
    let n = pixels.len();
    EvalSequence {
        name,
        frames: s,
        height: h,
        width: w,
        images,
        intrinsics: Some(seq.intrinsics()),
        points: Some(DensePoints { points, valid }),
        tracks: Some(GtTracks {
            count: n,
            pixels: pixels
                .iter()
                .map(|i| [(i % w) as f64, (i / w) as f64])
                .collect(),
            positions: tr.positions.iter().flatten().map(to_cam0).collect(),
            valid: vec![true; s * n],
            visible: tr.visible.into_iter().flatten().collect(),
        }),
    }
}

/// Renders held-out sequence `index` of a `synth:N:seed` spec.
pub fn load(seed: u64, index: usize, base: &SynthConfig) -> anyhow::Result<EvalSequence> {
    let cfg = SynthConfig {
        seed: seed + index as u64,
        ..base.clone()
    };
    let seq = Sequence::render(&cfg)?;
    Ok(from_synth(&seq, format!("synth-{}", cfg.seed)))
}
