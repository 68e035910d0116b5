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

/// A folder written by `dept3r synth` (`synthdir:DIR`): dense point maps and the sparse
/// tracks of the file (frames and size as written; `--frames` keeps the first ones).
pub fn load_dir(dir: &std::path::Path, max_frames: usize) -> anyhow::Result<EvalSequence> {
    let f = crate::synth::read_sequence(dir)?;
    let s = f.frames.min(max_frames.max(1));
    let (h, w) = (f.height, f.width);
    let hw = h * w;
    let e0 = f.extrinsics[0];
    let to_cam0 = |p: &[f32; 3]| -> [f32; 3] {
        let c = cam_from_world(&e0, &Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        [c.x as f32, c.y as f32, c.z as f32]
    };
    let mut images = Vec::with_capacity(s * 3 * hw);
    for img in &f.rgb[..s] {
        super::data::push_image_chw(img, w, h, &mut images);
    }
    let n = f.track_uv.len();
    Ok(EvalSequence {
        name: dir.display().to_string(),
        frames: s,
        height: h,
        width: w,
        images,
        intrinsics: Some(f.intrinsics[..s].to_vec()),
        points: Some(DensePoints {
            points: f.world_points[..s * hw].iter().map(to_cam0).collect(),
            valid: f.depth[..s * hw].iter().map(|d| *d > 0.0).collect(),
        }),
        tracks: Some(GtTracks {
            count: n,
            pixels: f
                .track_uv
                .iter()
                .map(|p| [p[0] as f64, p[1] as f64])
                .collect(),
            positions: f.tracks_xyz[..s * n].iter().map(to_cam0).collect(),
            valid: vec![true; s * n],
            visible: f.tracks_visible[..s * n].to_vec(),
        }),
    })
}

/// Sequence folders of `synthdir:DIR`: DIR itself if it holds `cameras.json`, else its
/// subfolders that do, sorted.
pub fn list_dirs(dir: &std::path::Path) -> anyhow::Result<Vec<std::path::PathBuf>> {
    if dir.join("cameras.json").is_file() {
        return Ok(vec![dir.to_owned()]);
    }
    let rd = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("{}: cannot list the folder: {e}", dir.display()))?;
    let mut v: Vec<_> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("cameras.json").is_file())
        .collect();
    v.sort();
    anyhow::ensure!(
        !v.is_empty(),
        "{}: no sequence folder (with cameras.json) found",
        dir.display()
    );
    Ok(v)
}
