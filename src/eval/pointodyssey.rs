//! PointOdyssey sequence folders.
//!
//! Format facts relied on:
//! * `rgbs/rgb_NNNNN.jpg` frames and `depths/depth_NNNNN.png` 16-bit depth maps, matched by
//!   sorted file name; metres = value / 65535 * 1000 (the dataset's own loaders);
//! * `anno.npz`: `trajs_2d` `[T, N, 2]` pixels (x, y), `trajs_3d` `[T, N, 3]` world metres,
//!   `visibs` `[T, N]`, optional `valids` `[T, N]` (all valid when absent), `intrinsics`
//!   `[T, 3, 3]`, `extrinsics` `[T, 4, 4]` world-to-camera (OpenCV axes).
//!
//! Tracks scored: those visible and valid in frame 0, at every time where valid (visible or
//! occluded). Point maps: depth unprojected with the frame's own camera, in frame-0 coordinates;
//! saturated (65535) and zero depths are invalid.

use super::data::{
    list_images, model_size, nearest_source, pick_frames, push_image_chw, read_rgb, read_u16,
    scale_intrinsics, DensePoints, EvalSequence, GtTracks,
};
use super::npz::Npz;
use super::spec::LoadOptions;
use crate::geometry::isometry_from_matrix;
use crate::geometry::{cam_from_world, world_from_cam};
use nalgebra::{Matrix3, Matrix3x4, Vector3};
use std::path::Path;

/// Loads the first frames of a PointOdyssey sequence.
pub fn load(dir: &Path, opts: &LoadOptions) -> anyhow::Result<EvalSequence> {
    anyhow::ensure!(dir.is_dir(), "{}: not a folder", dir.display());
    let anno_path = dir.join("anno.npz");
    let npz = Npz::open(&anno_path)?;
    let an = anno_path.display().to_string();
    let t2 = npz.f32("trajs_2d", &[3])?;
    let t3 = npz.f32("trajs_3d", &[3])?;
    let (t_all, n_all) = (t3.shape[0], t3.shape[1]);
    anyhow::ensure!(
        t3.shape[2] == 3 && t2.shape == [t_all, n_all, 2],
        "{an}: trajs_3d {:?} and trajs_2d {:?} must be [T, N, 3] and [T, N, 2]",
        t3.shape,
        t2.shape
    );
    let vis = npz.bool("visibs", &[2])?;
    anyhow::ensure!(
        vis.shape == [t_all, n_all],
        "{an}: visibs has shape {:?}",
        vis.shape
    );
    let valids = if npz.has("valids") {
        let v = npz.bool("valids", &[2])?;
        anyhow::ensure!(
            v.shape == [t_all, n_all],
            "{an}: valids has shape {:?}",
            v.shape
        );
        v.data
    } else {
        vec![true; t_all * n_all]
    };
    let intr = npz.f32("intrinsics", &[3])?;
    anyhow::ensure!(
        intr.shape == [t_all, 3, 3],
        "{an}: intrinsics has shape {:?}, expected [{t_all}, 3, 3]",
        intr.shape
    );
    let extr = npz.f32("extrinsics", &[3])?;
    anyhow::ensure!(
        extr.shape == [t_all, 4, 4],
        "{an}: extrinsics has shape {:?}, expected [{t_all}, 4, 4]",
        extr.shape
    );
    let rgbs = list_images(&dir.join("rgbs"))?;
    let depths = list_images(&dir.join("depths"))?;
    anyhow::ensure!(
        !rgbs.is_empty() && rgbs.len() == depths.len(),
        "{}: {} frames in rgbs/ but {} in depths/",
        dir.display(),
        rgbs.len(),
        depths.len()
    );
    let idx = pick_frames(rgbs.len().min(t_all), opts.frames, opts.stride);
    let k_of = |f: usize| {
        let d: Vec<f64> = intr.data[f * 9..f * 9 + 9]
            .iter()
            .map(|v| *v as f64)
            .collect();
        Matrix3::from_row_slice(&d)
    };
    let e_of = |f: usize| {
        let d: Vec<f64> = extr.data[f * 16..f * 16 + 12]
            .iter()
            .map(|v| *v as f64)
            .collect();
        isometry_from_matrix(&Matrix3x4::from_row_slice(&d))
    };
    let first = read_rgb(&rgbs[idx[0]])?;
    let (w, h) = (first.width() as usize, first.height() as usize);
    let (nw, nh) = model_size(w, h, opts.width);
    let e0 = e_of(idx[0]);
    let mut images = Vec::new();
    let mut points = Vec::new();
    let mut valid = Vec::new();
    let mut ks = Vec::new();
    for &f in &idx {
        let img = read_rgb(&rgbs[f])?;
        anyhow::ensure!(
            img.dimensions() == (w as u32, h as u32),
            "{}: size differs from the first frame",
            rgbs[f].display()
        );
        push_image_chw(&img, nw, nh, &mut images);
        let d = read_u16(&depths[f])?;
        anyhow::ensure!(
            d.dimensions() == (w as u32, h as u32),
            "{}: depth size {:?} differs from the colour image {w}x{h}",
            depths[f].display(),
            d.dimensions()
        );
        let (k, e) = (k_of(f), e_of(f));
        anyhow::ensure!(
            k[(0, 0)] > 0.0 && k[(1, 1)] > 0.0,
            "{an}: non-positive focal length in frame {f}"
        );
        ks.push(scale_intrinsics(&k, w, h, nw, nh));
        for v in 0..nh {
            let vs = nearest_source(v, h, nh);
            for u in 0..nw {
                let us = nearest_source(u, w, nw);
                let raw = d.get_pixel(us as u32, vs as u32).0[0];
                let z = raw as f64 / 65535.0 * 1000.0;
                let cam = Vector3::new(
                    (us as f64 - k[(0, 2)]) * z / k[(0, 0)],
                    (vs as f64 - k[(1, 2)]) * z / k[(1, 1)],
                    z,
                );
                let c0 = cam_from_world(&e0, &world_from_cam(&e, &cam));
                points.push([c0.x as f32, c0.y as f32, c0.z as f32]);
                valid.push(raw > 0 && raw < u16::MAX);
            }
        }
    }
    let f0 = idx[0];
    let chosen: Vec<usize> = (0..n_all)
        .filter(|&i| vis.data[f0 * n_all + i] && valids[f0 * n_all + i])
        .collect();
    let n = chosen.len();
    let (sx, sy) = (nw as f64 / w as f64, nh as f64 / h as f64);
    let pixels = chosen
        .iter()
        .map(|&i| {
            let o = (f0 * n_all + i) * 2;
            [
                (t2.data[o] as f64 + 0.5) * sx - 0.5,
                (t2.data[o + 1] as f64 + 0.5) * sy - 0.5,
            ]
        })
        .collect();
    let mut positions = Vec::with_capacity(idx.len() * n);
    let mut tvalid = Vec::with_capacity(idx.len() * n);
    let mut visible = Vec::with_capacity(idx.len() * n);
    for &f in &idx {
        for &i in &chosen {
            let o = (f * n_all + i) * 3;
            let p = Vector3::new(
                t3.data[o] as f64,
                t3.data[o + 1] as f64,
                t3.data[o + 2] as f64,
            );
            let c = cam_from_world(&e0, &p);
            positions.push([c.x as f32, c.y as f32, c.z as f32]);
            tvalid.push(valids[f * n_all + i] && p.iter().all(|v| v.is_finite()));
            visible.push(vis.data[f * n_all + i]);
        }
    }
    Ok(EvalSequence {
        name: dir.display().to_string(),
        frames: idx.len(),
        height: nh,
        width: nw,
        images,
        intrinsics: Some(ks),
        points: Some(DensePoints { points, valid }),
        tracks: Some(GtTracks {
            count: n,
            pixels,
            positions,
            valid: tvalid,
            visible,
        }),
    })
}
