//! TUM RGB-D sequence folders.
//!
//! Format facts relied on:
//! * `rgb.txt`, `depth.txt`: lines `timestamp path` (path relative to the folder), `#` comments;
//! * `groundtruth.txt`: lines `timestamp tx ty tz qx qy qz qw`: the pose of the colour camera's
//!   optical centre in the motion-capture world (world-from-camera), quaternion scalar-last;
//! * depth PNGs: 16-bit, metres = value / 5000, 0 = no measurement; registered to the colour
//!   image, so the colour intrinsics apply;
//! * intrinsics are not in the folder: the published calibration of freiburg1/2/3 is chosen
//!   from the folder name (`..._freiburg1_...`), else the ROS default (525, 525, 319.5, 239.5);
//! * frames are associated by nearest timestamp within 0.02 s (TUM's `associate.py` default).
//!
//! The paper keeps only depths in (0.1, 5) m for this dataset. No tracks: reconstruction only.

use super::data::{
    model_size, nearest_source, pick_frames, push_image_chw, read_rgb, read_u16, DensePoints,
    EvalSequence,
};
use super::spec::LoadOptions;
use crate::geometry::{cam_from_world, world_from_cam};
use anyhow::Context;
use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3, Vector4};
use std::path::{Path, PathBuf};

/// Maximum timestamp difference for association, seconds.
pub const MAX_DT: f64 = 0.02;
/// Depth range kept, metres (the paper's filter for TUM).
pub const DEPTH_RANGE: (f32, f32) = (0.1, 5.0);

/// `(fx, fy, cx, cy)` for a sequence folder name.
pub fn intrinsics_for(dir: &Path) -> [f64; 4] {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    if name.contains("freiburg1") {
        [517.3, 516.5, 318.6, 255.3]
    } else if name.contains("freiburg2") {
        [520.9, 521.0, 325.1, 249.7]
    } else if name.contains("freiburg3") {
        [535.4, 539.2, 320.1, 247.6]
    } else {
        [525.0, 525.0, 319.5, 239.5]
    }
}

/// Parses a TUM list file into rows of fields (comments and blank lines skipped), requiring
/// `fields` columns; errors name the file and the line.
pub fn parse_list(path: &Path, fields: usize) -> anyhow::Result<Vec<(f64, Vec<String>)>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
    let mut rows = Vec::new();
    for (no, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parts: Vec<&str> = line.split_whitespace().collect();
        anyhow::ensure!(
            parts.len() == fields,
            "{}:{}: expected {fields} fields, got {}",
            path.display(),
            no + 1,
            parts.len()
        );
        let ts: f64 = parts[0].parse().map_err(|e| {
            anyhow::anyhow!(
                "{}:{}: bad timestamp {:?}: {e}",
                path.display(),
                no + 1,
                parts[0]
            )
        })?;
        rows.push((ts, parts[1..].iter().map(|s| s.to_string()).collect()));
    }
    anyhow::ensure!(!rows.is_empty(), "{}: no entries", path.display());
    Ok(rows)
}

fn nearest(rows: &[(f64, Vec<String>)], ts: f64) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (i, (t, _)) in rows.iter().enumerate() {
        let d = (t - ts).abs();
        if d <= MAX_DT && best.is_none_or(|b| d < b.1) {
            best = Some((i, d));
        }
    }
    best.map(|b| b.0)
}

/// Loads the first frames of a TUM sequence.
pub fn load(dir: &Path, opts: &LoadOptions) -> anyhow::Result<EvalSequence> {
    anyhow::ensure!(dir.is_dir(), "{}: not a folder", dir.display());
    let rgb = parse_list(&dir.join("rgb.txt"), 2)?;
    let depth = parse_list(&dir.join("depth.txt"), 2)?;
    let gt_path = dir.join("groundtruth.txt");
    let gt = parse_list(&gt_path, 8)?;
    // Colour, depth and the camera-from-world pose.
    let mut assoc: Vec<(PathBuf, PathBuf, Isometry3<f64>)> = Vec::new();
    for (ts, f) in &rgb {
        let (Some(d), Some(g)) = (nearest(&depth, *ts), nearest(&gt, *ts)) else {
            continue;
        };
        let v: Vec<f64> = gt[g]
            .1
            .iter()
            .map(|s| s.parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| {
                format!(
                    "{}: bad number in the pose at {}",
                    gt_path.display(),
                    gt[g].0
                )
            })?;
        let q = Vector4::new(v[3], v[4], v[5], v[6]);
        anyhow::ensure!(
            q.norm() > 1e-9,
            "{}: zero quaternion at {}",
            gt_path.display(),
            gt[g].0
        );
        // TUM stores world-from-camera as `tx ty tz qx qy qz qw`; the quaternion need not be
        // exactly unit.
        let world_from_cam = Isometry3::from_parts(
            Translation3::new(v[0], v[1], v[2]),
            UnitQuaternion::new_normalize(Quaternion::new(q[3], q[0], q[1], q[2])),
        );
        assoc.push((
            dir.join(&f[0]),
            dir.join(&depth[d].1[0]),
            world_from_cam.inverse(),
        ));
    }
    anyhow::ensure!(
        !assoc.is_empty(),
        "{}: no colour frame has a depth and a ground-truth pose within {MAX_DT} s",
        dir.display()
    );
    let idx = pick_frames(assoc.len(), opts.frames, opts.stride);
    let [fx, fy, cx, cy] = intrinsics_for(dir);
    let first = read_rgb(&assoc[idx[0]].0)?;
    let (w, h) = (first.width() as usize, first.height() as usize);
    let (nw, nh) = model_size(w, h, opts.width);
    let k_in = super::data::scale_intrinsics(
        &Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0),
        w,
        h,
        nw,
        nh,
    );
    let e0 = assoc[idx[0]].2;
    let mut images = Vec::new();
    let mut points = Vec::new();
    let mut valid = Vec::new();
    for &i in &idx {
        let (rp, dp, e) = &assoc[i];
        let img = read_rgb(rp)?;
        anyhow::ensure!(
            img.dimensions() == (w as u32, h as u32),
            "{}: size differs from the first frame",
            rp.display()
        );
        push_image_chw(&img, nw, nh, &mut images);
        let d = read_u16(dp)?;
        anyhow::ensure!(
            d.dimensions() == (w as u32, h as u32),
            "{}: depth size {:?} differs from the colour image {w}x{h}",
            dp.display(),
            d.dimensions()
        );
        for v in 0..nh {
            let vs = nearest_source(v, h, nh);
            for u in 0..nw {
                let us = nearest_source(u, w, nw);
                let z = d.get_pixel(us as u32, vs as u32).0[0] as f32 / 5000.0;
                let ok = z > DEPTH_RANGE.0 && z < DEPTH_RANGE.1;
                let zc = z as f64;
                let cam = Vector3::new((us as f64 - cx) * zc / fx, (vs as f64 - cy) * zc / fy, zc);
                let world = world_from_cam(e, &cam);
                let c0 = cam_from_world(&e0, &world);
                points.push([c0.x as f32, c0.y as f32, c0.z as f32]);
                valid.push(ok);
            }
        }
    }
    Ok(EvalSequence {
        name: dir.display().to_string(),
        frames: idx.len(),
        height: nh,
        width: nw,
        images,
        intrinsics: Some(vec![k_in; idx.len()]),
        points: Some(DensePoints { points, valid }),
        tracks: None,
    })
}
