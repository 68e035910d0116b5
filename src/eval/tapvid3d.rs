//! TAPVid-3D `.npz` files (the format its Panoptic Studio, ADT and DriveTrack splits use).
//!
//! Format facts relied on:
//! * `tracks_XYZ`: float `[T, N, 3]`, metres, in the camera frame of each time step;
//! * `visibility`: bool `[T, N]`;
//! * `fx_fy_cx_cy`: float `[4]`, intrinsics of the original video;
//! * optional `extrinsics_w2c`: `[T, 4, 4]` world-to-camera; without it the camera is static
//!   (Panoptic Studio), so camera coordinates of every frame are frame 0's;
//! * frames: the released files store them as `images_jpeg_bytes`, a *pickled* object array,
//!   which this reader cannot parse. It reads instead a uint8 `video` array `[T, H, W, 3]` in the
//!   same file, or the image files of a folder named after the file (`seq.npz` -> `seq/`).
//!
//! Tracks scored: those visible in frame 0 (the paper's first-frame protocol), at every time,
//! visible or occluded. Their frame-0 pixel is the projection of their frame-0 position.

use super::data::{
    list_images, model_size, pick_frames, push_image_chw, read_rgb, scale_intrinsics, EvalSequence,
    GtTracks,
};
use super::npz::Npz;
use super::spec::LoadOptions;
use crate::geometry::rigid::is_finite;
use crate::geometry::{cam_from_world, isometry_from_matrix};
use nalgebra::{Isometry3, Matrix3, Matrix4, Vector3};
use std::path::{Path, PathBuf};

/// `.npz` files of a folder (sorted), or the file itself.
pub fn list(path: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_owned()]);
    }
    let rd = std::fs::read_dir(path)
        .map_err(|e| anyhow::anyhow!("{}: cannot list the folder: {e}", path.display()))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "npz"))
        .collect();
    v.sort();
    anyhow::ensure!(!v.is_empty(), "{}: no .npz files", path.display());
    Ok(v)
}

/// The rigid camera-from-world pose of a row-major 4x4 `[R | t; 0 0 0 1]`.
fn pose(data: &[f32]) -> Isometry3<f64> {
    let m = Matrix4::from_row_slice(&data.iter().map(|v| *v as f64).collect::<Vec<_>>());
    isometry_from_matrix(&m.fixed_view::<3, 4>(0, 0).into_owned())
}

/// Loads one TAPVid-3D file.
pub fn load(path: &Path, opts: &LoadOptions) -> anyhow::Result<EvalSequence> {
    let npz = Npz::open(path)?;
    let name = path.display().to_string();
    let xyz = npz.f32("tracks_XYZ", &[3])?;
    anyhow::ensure!(
        xyz.shape[2] == 3,
        "{name}: tracks_XYZ must be [T, N, 3], got {:?}",
        xyz.shape
    );
    let (t_all, n_all) = (xyz.shape[0], xyz.shape[1]);
    let vis = npz.bool("visibility", &[2])?;
    anyhow::ensure!(
        vis.shape == [t_all, n_all],
        "{name}: visibility has shape {:?}, tracks_XYZ has [{t_all}, {n_all}, 3]",
        vis.shape
    );
    let k = npz.f32("fx_fy_cx_cy", &[1])?;
    anyhow::ensure!(k.data.len() == 4, "{name}: fx_fy_cx_cy must have 4 values");
    let [fx, fy, cx, cy] = [0, 1, 2, 3].map(|i| k.data[i] as f64);
    anyhow::ensure!(
        fx > 0.0 && fy > 0.0,
        "{name}: non-positive focal length in fx_fy_cx_cy"
    );
    let extr = if npz.has("extrinsics_w2c") {
        let e = npz.f32("extrinsics_w2c", &[3])?;
        anyhow::ensure!(
            e.shape == [t_all, 4, 4],
            "{name}: extrinsics_w2c has shape {:?}, expected [{t_all}, 4, 4]",
            e.shape
        );
        Some(e)
    } else {
        None
    };

    // Frames.
    let frames_dir = path.with_extension("");
    let images: Vec<image::RgbImage> = if npz.has("video") {
        let v = npz.u8("video", &[4])?;
        anyhow::ensure!(v.shape[3] == 3, "{name}: video must be [T, H, W, 3] RGB");
        let (h, w) = (v.shape[1], v.shape[2]);
        anyhow::ensure!(
            h > 0 && w > 0,
            "{name}: video frames are empty ({:?})",
            v.shape
        );
        v.data
            .chunks(h * w * 3)
            .map(|c| image::RgbImage::from_raw(w as u32, h as u32, c.to_vec()))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| anyhow::anyhow!("{name}: video has a truncated frame"))?
    } else if frames_dir.is_dir() {
        list_images(&frames_dir)?
            .iter()
            .map(|p| read_rgb(p))
            .collect::<anyhow::Result<Vec<_>>>()?
    } else if npz.has("images_jpeg_bytes") {
        anyhow::bail!(
            "{name}: frames are stored as images_jpeg_bytes (a pickled object array), which \
             cannot be read here; add a uint8 'video' array [T, H, W, 3] or put the frames \
             into {}",
            frames_dir.display()
        );
    } else {
        anyhow::bail!(
            "{name}: no frames: neither a 'video' array nor a folder {}",
            frames_dir.display()
        );
    };
    let avail = images.len().min(t_all);
    anyhow::ensure!(avail > 0, "{name}: no frames");
    let idx = pick_frames(avail, opts.frames, opts.stride);
    let (w, h) = images[0].dimensions();
    let (w, h) = (w as usize, h as usize);
    let (nw, nh) = model_size(w, h, opts.width);
    let mut rgb = Vec::with_capacity(idx.len() * 3 * nw * nh);
    for &f in &idx {
        anyhow::ensure!(
            images[f].dimensions() == (w as u32, h as u32),
            "{name}: frame {f} has another size than frame 0"
        );
        push_image_chw(&images[f], nw, nh, &mut rgb);
    }
    let k_src = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
    let k_in = scale_intrinsics(&k_src, w, h, nw, nh);

    // Camera-t coordinates -> camera-0 coordinates.
    let to_cam0: Vec<Isometry3<f64>> = match &extr {
        Some(e) => {
            let e0 = pose(&e.data[idx[0] * 16..idx[0] * 16 + 16]);
            idx.iter()
                .map(|&f| {
                    let et = pose(&e.data[f * 16..f * 16 + 16]);
                    anyhow::ensure!(
                        is_finite(&et) && is_finite(&e0),
                        "{name}: extrinsics_w2c of frame {f} is not finite"
                    );
                    Ok(e0 * et.inverse())
                })
                .collect::<anyhow::Result<_>>()?
        }
        None => vec![Isometry3::identity(); idx.len()],
    };
    let pos = |f: usize, i: usize| {
        let o = (f * n_all + i) * 3;
        Vector3::new(
            xyz.data[o] as f64,
            xyz.data[o + 1] as f64,
            xyz.data[o + 2] as f64,
        )
    };
    let f0 = idx[0];
    let chosen: Vec<usize> = (0..n_all)
        .filter(|&i| {
            vis.data[f0 * n_all + i]
                && pos(f0, i).iter().all(|c| c.is_finite())
                && pos(f0, i).z > 0.0
        })
        .collect();
    let n = chosen.len();
    let mut positions = Vec::with_capacity(idx.len() * n);
    let mut valid = Vec::with_capacity(idx.len() * n);
    let mut visible = Vec::with_capacity(idx.len() * n);
    for (j, &f) in idx.iter().enumerate() {
        for &i in &chosen {
            let p = pos(f, i);
            let c = cam_from_world(&to_cam0[j], &p);
            positions.push([c.x as f32, c.y as f32, c.z as f32]);
            valid.push(p.iter().all(|v| v.is_finite()));
            visible.push(vis.data[f * n_all + i]);
        }
    }
    let pixels = chosen
        .iter()
        .map(|&i| {
            let p = pos(f0, i);
            [
                k_in[(0, 0)] * p.x / p.z + k_in[(0, 2)],
                k_in[(1, 1)] * p.y / p.z + k_in[(1, 2)],
            ]
        })
        .collect();
    Ok(EvalSequence {
        name,
        frames: idx.len(),
        height: nh,
        width: nw,
        images: rgb,
        intrinsics: Some(vec![k_in; idx.len()]),
        points: None,
        tracks: Some(GtTracks {
            count: n,
            pixels,
            positions,
            valid,
            visible,
        }),
    })
}
