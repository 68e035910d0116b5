//! Writing a rendered sequence as a folder (format documented in README.md, "Synthetic
//! sequences"): `rgb/NNNNN.png`, `gt.safetensors`, `cameras.json`.

use super::render::Sequence;
use anyhow::Context;
use safetensors::tensor::{Dtype, TensorView};
use std::collections::HashMap;
use std::path::Path;

/// Version tag written into `cameras.json` and the safetensors metadata.
pub const FORMAT: &str = "dept3r-synth-v1";

/// What to write beside the frames.
#[derive(Debug, Clone)]
pub struct WriteOptions {
    /// Query frame of the motion maps and visibility (`M_{t->query}`).
    pub query: usize,
    /// Sparse tracks start on a grid of frame-0 pixels with this spacing (offset stride/2).
    pub track_stride: usize,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            query: 0,
            track_stride: 8,
        }
    }
}

fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> anyhow::Result<TensorView<'_>> {
    TensorView::new(dtype, shape, data).context("building a safetensors view")
}

fn f32_bytes(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(f32::to_le_bytes).collect()
}

/// Writes `seq` into `dir` (created if needed). Existing files of the same names are replaced.
pub fn write_sequence(seq: &Sequence, dir: &Path, opts: &WriteOptions) -> anyhow::Result<()> {
    let (s, h, w) = (seq.len(), seq.height(), seq.width());
    anyhow::ensure!(
        opts.query < s,
        "query frame {} is outside the sequence (0..{s})",
        opts.query
    );
    anyhow::ensure!(opts.track_stride >= 1, "track stride must be at least 1");
    let rgb_dir = dir.join("rgb");
    std::fs::create_dir_all(&rgb_dir)
        .with_context(|| format!("cannot create {}", rgb_dir.display()))?;
    for (k, f) in seq.frames.iter().enumerate() {
        let path = rgb_dir.join(format!("{k:05}.png"));
        image::save_buffer(
            &path,
            &f.rgb,
            w as u32,
            h as u32,
            image::ExtendedColorType::Rgb8,
        )
        .with_context(|| format!("cannot write {}", path.display()))?;
    }

    let depth = f32_bytes(seq.frames.iter().flat_map(|f| f.depth.iter().copied()));
    let points = f32_bytes(
        seq.frames
            .iter()
            .flat_map(|f| f.points.iter().flatten().copied()),
    );
    let ids: Vec<u8> = seq
        .frames
        .iter()
        .flat_map(|f| f.object_id.iter().copied())
        .collect();
    let maps: Vec<_> = (0..s).map(|t| seq.motion_map(t, opts.query)).collect();
    let motion = f32_bytes(maps.iter().flat_map(|m| m.motion.iter().flatten().copied()));
    let visible: Vec<u8> = maps
        .iter()
        .flat_map(|m| m.visible.iter().map(|v| *v as u8))
        .collect();
    let st = opts.track_stride;
    let pixels: Vec<usize> = (st / 2..h)
        .step_by(st)
        .flat_map(|v| (st / 2..w).step_by(st).map(move |u| v * w + u))
        .collect();
    let n = pixels.len();
    let uv = f32_bytes(pixels.iter().flat_map(|i| [(i % w) as f32, (i / w) as f32]));
    let tracks = seq.tracks(0, &pixels);
    let txyz = f32_bytes(tracks.positions.iter().flatten().flatten().copied());
    let tvis: Vec<u8> = tracks.visible.iter().flatten().map(|v| *v as u8).collect();

    let tensors = vec![
        ("depth", view(Dtype::F32, vec![s, h, w], &depth)?),
        ("world_points", view(Dtype::F32, vec![s, h, w, 3], &points)?),
        ("object_id", view(Dtype::U8, vec![s, h, w], &ids)?),
        ("motion", view(Dtype::F32, vec![s, h, w, 3], &motion)?),
        ("visible", view(Dtype::U8, vec![s, h, w], &visible)?),
        ("track_uv", view(Dtype::F32, vec![n, 2], &uv)?),
        ("tracks_xyz", view(Dtype::F32, vec![s, n, 3], &txyz)?),
        ("tracks_visible", view(Dtype::U8, vec![s, n], &tvis)?),
    ];
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("query".to_string(), opts.query.to_string()),
    ]);
    let gt_path = dir.join("gt.safetensors");
    safetensors::tensor::serialize_to_file(tensors, Some(meta), &gt_path)
        .with_context(|| format!("cannot write {}", gt_path.display()))?;

    let exts = seq.extrinsics();
    let k = seq.scene.intrinsics;
    let mat = |m: &dyn Fn(usize, usize) -> f64, r: usize, c: usize| -> Vec<Vec<f64>> {
        (0..r).map(|i| (0..c).map(|j| m(i, j)).collect()).collect()
    };
    let cameras = serde_json::json!({
        "format": FORMAT,
        "convention": "OpenCV camera-from-world: X_cam = R X_world + t; x right, y down, z forward; pixel (u, v) = (column, row), no +0.5 offset",
        "units": "metres",
        "seed": seq.config.seed,
        "preset": seq.config.preset.name(),
        "frames": s,
        "width": w,
        "height": h,
        "query": opts.query,
        "objects": seq.scene.objects.iter().map(|o| serde_json::json!({
            "shape": o.shape, "rigid": o.is_rigid()
        })).collect::<Vec<_>>(),
        "intrinsics": (0..s).map(|_| mat(&|i, j| k[(i, j)], 3, 3)).collect::<Vec<_>>(),
        "extrinsics": exts.iter().map(|e| mat(&|i, j| e[(i, j)], 3, 4)).collect::<Vec<_>>(),
        "pose_encoding": exts.iter().map(|e| crate::geometry::extri_intri_to_pose_encoding(e, &k, h, w).to_vec()).collect::<Vec<_>>(),
    });
    let json_path = dir.join("cameras.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&cameras)?)
        .with_context(|| format!("cannot write {}", json_path.display()))?;
    Ok(())
}
