//! Writing a rendered sequence as a folder (format documented in
//! docs/formats.md#synthetic-sequences): `rgb/NNNNN.png`, `gt.safetensors`, `cameras.json`.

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
        crate::output_file::write_atomically(&path, |tmp| {
            image::save_buffer_with_format(
                tmp,
                &f.rgb,
                w as u32,
                h as u32,
                image::ExtendedColorType::Rgb8,
                image::ImageFormat::Png,
            )
            .with_context(|| format!("cannot write {}", path.display()))
        })?;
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
    crate::output_file::write_atomically(&gt_path, |tmp| {
        safetensors::tensor::serialize_to_file(tensors, Some(meta), tmp)
            .with_context(|| format!("cannot write {}", gt_path.display()))
    })?;

    let exts = seq.extrinsics();
    // cameras.json stores each pose as its 3x4 `[R | t]` rows.
    let ext_rows: Vec<nalgebra::Matrix3x4<f64>> = exts
        .iter()
        .map(crate::geometry::isometry_to_matrix)
        .collect();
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
        "extrinsics": ext_rows.iter().map(|e| mat(&|i, j| e[(i, j)], 3, 4)).collect::<Vec<_>>(),
        "pose_encoding": exts.iter().map(|e| crate::geometry::extri_intri_to_pose_encoding(e, &k, h, w).to_vec()).collect::<Vec<_>>(),
    });
    let json_path = dir.join("cameras.json");
    let text = serde_json::to_string_pretty(&cameras)?;
    crate::output_file::write_atomically(&json_path, |tmp| {
        std::fs::write(tmp, &text).with_context(|| format!("cannot write {}", json_path.display()))
    })?;
    Ok(())
}

/// A sequence folder read back (for training loaders and `synthdir:` evaluation).
#[derive(Debug, Clone)]
pub struct SequenceFiles {
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub query: usize,
    /// `[S]` RGB images.
    pub rgb: Vec<image::RgbImage>,
    pub intrinsics: Vec<nalgebra::Matrix3<f64>>,
    pub extrinsics: Vec<nalgebra::Isometry3<f64>>,
    /// `[S*H*W]` each (docs/formats.md#synthetic-sequences gives the meaning of every tensor).
    pub depth: Vec<f32>,
    pub world_points: Vec<[f32; 3]>,
    pub object_id: Vec<u8>,
    pub motion: Vec<[f32; 3]>,
    pub visible: Vec<bool>,
    /// `[N]` frame-0 pixels and `[S*N]` positions / visibility of the sparse tracks.
    pub track_uv: Vec<[f32; 2]>,
    pub tracks_xyz: Vec<[f32; 3]>,
    pub tracks_visible: Vec<bool>,
}

fn tensor<'a>(
    st: &'a safetensors::SafeTensors<'a>,
    path: &Path,
    name: &str,
    dtype: Dtype,
    shape: &[usize],
) -> anyhow::Result<&'a [u8]> {
    let t = st
        .tensor(name)
        .map_err(|e| anyhow::anyhow!("{}: tensor '{name}': {e}", path.display()))?;
    anyhow::ensure!(
        t.dtype() == dtype && t.shape() == shape,
        "{}: tensor '{name}' is {:?} {:?}, expected {dtype:?} {shape:?}",
        path.display(),
        t.dtype(),
        t.shape()
    );
    Ok(t.data())
}

fn to_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn to_vec3(b: &[u8]) -> Vec<[f32; 3]> {
    to_f32(b)
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect()
}

fn matrices<const R: usize, const C: usize>(
    v: &serde_json::Value,
    key: &str,
    frames: usize,
    path: &Path,
) -> anyhow::Result<Vec<nalgebra::SMatrix<f64, R, C>>> {
    let bad = || {
        anyhow::anyhow!(
            "{}: '{key}' must be [{frames}][{R}][{C}] numbers",
            path.display()
        )
    };
    let arr = v.get(key).and_then(|a| a.as_array()).ok_or_else(bad)?;
    anyhow::ensure!(arr.len() == frames, bad());
    arr.iter()
        .map(|m| {
            let rows = m.as_array().filter(|r| r.len() == R).ok_or_else(bad)?;
            let mut out = nalgebra::SMatrix::<f64, R, C>::zeros();
            for (i, row) in rows.iter().enumerate() {
                let row = row.as_array().filter(|r| r.len() == C).ok_or_else(bad)?;
                for (j, x) in row.iter().enumerate() {
                    out[(i, j)] = x.as_f64().ok_or_else(bad)?;
                }
            }
            Ok(out)
        })
        .collect()
}

/// Reads a folder written by [`write_sequence`]; errors name the file and the problem.
pub fn read_sequence(dir: &Path) -> anyhow::Result<SequenceFiles> {
    let json_path = dir.join("cameras.json");
    let text = std::fs::read_to_string(&json_path)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", json_path.display()))?;
    let cams: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not valid JSON: {e}", json_path.display()))?;
    anyhow::ensure!(
        cams.get("format").and_then(|f| f.as_str()) == Some(FORMAT),
        "{}: 'format' is not {FORMAT}",
        json_path.display()
    );
    let num = |key: &str| -> anyhow::Result<usize> {
        cams.get(key)
            .and_then(|v| v.as_u64())
            .map(|v| v as usize)
            .ok_or_else(|| anyhow::anyhow!("{}: missing integer '{key}'", json_path.display()))
    };
    let (s, w, h, query) = (num("frames")?, num("width")?, num("height")?, num("query")?);
    anyhow::ensure!(
        s >= 1 && w >= 1 && h >= 1 && query < s,
        "{}: bad sizes",
        json_path.display()
    );
    let intrinsics = matrices::<3, 3>(&cams, "intrinsics", s, &json_path)?;
    let extrinsics = matrices::<3, 4>(&cams, "extrinsics", s, &json_path)?
        .iter()
        .map(crate::geometry::isometry_from_matrix)
        .collect();

    let gt_path = dir.join("gt.safetensors");
    let bytes = std::fs::read(&gt_path)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", gt_path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: not a safetensors file: {e}", gt_path.display()))?;
    let g = &gt_path;
    let n = st
        .tensor("track_uv")
        .map(|t| t.shape().first().copied().unwrap_or(0))
        .map_err(|e| anyhow::anyhow!("{}: tensor 'track_uv': {e}", g.display()))?;
    let depth = to_f32(tensor(&st, g, "depth", Dtype::F32, &[s, h, w])?);
    let world_points = to_vec3(tensor(&st, g, "world_points", Dtype::F32, &[s, h, w, 3])?);
    let object_id = tensor(&st, g, "object_id", Dtype::U8, &[s, h, w])?.to_vec();
    let motion = to_vec3(tensor(&st, g, "motion", Dtype::F32, &[s, h, w, 3])?);
    let visible = tensor(&st, g, "visible", Dtype::U8, &[s, h, w])?
        .iter()
        .map(|v| *v != 0)
        .collect();
    let track_uv = to_f32(tensor(&st, g, "track_uv", Dtype::F32, &[n, 2])?)
        .chunks_exact(2)
        .map(|c| [c[0], c[1]])
        .collect();
    let tracks_xyz = to_vec3(tensor(&st, g, "tracks_xyz", Dtype::F32, &[s, n, 3])?);
    let tracks_visible = tensor(&st, g, "tracks_visible", Dtype::U8, &[s, n])?
        .iter()
        .map(|v| *v != 0)
        .collect();

    let mut rgb = Vec::with_capacity(s);
    for k in 0..s {
        let p = dir.join("rgb").join(format!("{k:05}.png"));
        let img = image::open(&p)
            .map_err(|e| anyhow::anyhow!("{}: cannot read image: {e}", p.display()))?
            .to_rgb8();
        anyhow::ensure!(
            img.dimensions() == (w as u32, h as u32),
            "{}: image is {:?}, cameras.json says {w}x{h}",
            p.display(),
            img.dimensions()
        );
        rgb.push(img);
    }
    Ok(SequenceFiles {
        frames: s,
        width: w,
        height: h,
        query,
        rgb,
        intrinsics,
        extrinsics,
        depth,
        world_points,
        object_id,
        motion,
        visible,
        track_uv,
        tracks_xyz,
        tracks_visible,
    })
}
