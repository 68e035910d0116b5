//! Image files to model input, as upstream `load_and_preprocess_images(mode="crop")` does:
//! RGBA composited over white, resized (bicubic, a = -0.5, antialiased) to 518 wide with the
//! height rounded to a multiple of 14 (Python's round-half-to-even), centre-cropped to 518 high
//! when taller, values in [0, 1]. Images of different sizes are padded with white, centred, to
//! the largest. Pillow resizes 8-bit data in fixed point, this code in f32, so values can
//! differ by about one grey level; feed identical tensors for bit-level comparisons.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use nalgebra::Matrix3;

use super::resize::bicubic_antialias_weights;

/// Upstream's target width (and maximum height) in crop mode.
pub const TARGET_SIZE: usize = 518;

/// Python's `round` (half to even) of a non-negative value.
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 && r % 2.0 != 0.0 {
        r - x.signum()
    } else {
        r
    }
}

/// How one image was mapped to the model input: `u_model = scale * u_orig - crop_left + pad_left`
/// (same for v with top). Used to carry camera intrinsics along.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageTransform {
    pub scale_x: f64,
    pub scale_y: f64,
    pub offset_x: f64,
    pub offset_y: f64,
}

impl ImageTransform {
    /// The intrinsics of the model-input image, given those of the original.
    pub fn apply_to_intrinsics(&self, k: &Matrix3<f64>) -> Matrix3<f64> {
        // Pixel centres map as u' + 0.5 = s (u + 0.5), so c' = s (c + 0.5) - 0.5 + offset.
        let mut out = *k;
        out[(0, 0)] *= self.scale_x;
        out[(0, 1)] *= self.scale_x;
        out[(1, 1)] *= self.scale_y;
        out[(0, 2)] = self.scale_x * (k[(0, 2)] + 0.5) - 0.5 + self.offset_x;
        out[(1, 2)] = self.scale_y * (k[(1, 2)] + 0.5) - 0.5 + self.offset_y;
        out
    }
}

/// Image files of a folder (png, jpg, jpeg), sorted by name.
pub fn list_images(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read image folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .map(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
                .unwrap_or(false)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no PNG or JPEG files in {}", dir.display());
    }
    Ok(files)
}

/// Resizes a planar [3, h, w] f32 image to (out_h, out_w) with the antialiased bicubic filter.
fn resize_planar(src: &[f32], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    let wx = bicubic_antialias_weights(w, out_w);
    let wy = bicubic_antialias_weights(h, out_h);
    let mut tmp = vec![0f32; 3 * h * out_w];
    for c in 0..3 {
        for y in 0..h {
            let row = &src[(c * h + y) * w..(c * h + y + 1) * w];
            for x in 0..out_w {
                let weights = &wx[x * w..(x + 1) * w];
                let mut acc = 0f64;
                for (j, &wt) in weights.iter().enumerate() {
                    if wt != 0.0 {
                        acc += wt * row[j] as f64;
                    }
                }
                tmp[(c * h + y) * out_w + x] = acc as f32;
            }
        }
    }
    let mut out = vec![0f32; 3 * out_h * out_w];
    for c in 0..3 {
        for y in 0..out_h {
            let weights = &wy[y * h..(y + 1) * h];
            for (j, &wt) in weights.iter().enumerate() {
                if wt == 0.0 {
                    continue;
                }
                let src_row = &tmp[(c * h + j) * out_w..(c * h + j + 1) * out_w];
                let dst = &mut out[(c * out_h + y) * out_w..(c * out_h + y + 1) * out_w];
                for (d, s) in dst.iter_mut().zip(src_row) {
                    *d += (wt * *s as f64) as f32;
                }
            }
        }
    }
    // Pillow clamps to the 8-bit range; keep [0, 1] likewise.
    for v in &mut out {
        *v = v.clamp(0.0, 1.0);
    }
    out
}

/// Decodes an image file to planar RGB [3, h, w] in [0, 1], alpha composited over white.
pub fn read_rgb(path: &Path) -> anyhow::Result<(Vec<f32>, usize, usize)> {
    let img = image::open(path)
        .with_context(|| format!("cannot decode image {}", path.display()))?
        .to_rgba8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        bail!("image {} is empty", path.display());
    }
    let mut out = vec![0f32; 3 * h * w];
    for (i, px) in img.pixels().enumerate() {
        let a = px[3] as f32 / 255.0;
        for c in 0..3 {
            let v = px[c] as f32 / 255.0;
            // Composite over white, then quantise like PIL's RGBA -> RGB conversion.
            let comp = v * a + (1.0 - a);
            out[c * h * w + i] = (comp * 255.0).round() / 255.0;
        }
    }
    Ok((out, h, w))
}

/// Loads and preprocesses image files (crop mode): [S, 3, H, W] in [0, 1] and, per image, the
/// transform from its original pixels to the model input.
pub fn load_and_preprocess_images(
    paths: &[PathBuf],
    dev: &Device,
) -> anyhow::Result<(Tensor, Vec<ImageTransform>)> {
    if paths.is_empty() {
        bail!("no images given");
    }
    let mut images = Vec::with_capacity(paths.len());
    let mut transforms = Vec::with_capacity(paths.len());
    for p in paths {
        let (rgb, h, w) = read_rgb(p)?;
        let new_w = TARGET_SIZE;
        let new_h = (round_half_even(h as f64 * (new_w as f64 / w as f64) / 14.0) * 14.0) as usize;
        let new_h = new_h.max(14);
        let mut resized = resize_planar(&rgb, h, w, new_h, new_w);
        let mut out_h = new_h;
        let mut t = ImageTransform {
            scale_x: new_w as f64 / w as f64,
            scale_y: new_h as f64 / h as f64,
            offset_x: 0.0,
            offset_y: 0.0,
        };
        if new_h > TARGET_SIZE {
            let top = (new_h - TARGET_SIZE) / 2;
            let mut cropped = Vec::with_capacity(3 * TARGET_SIZE * new_w);
            for c in 0..3 {
                let start = (c * new_h + top) * new_w;
                cropped.extend_from_slice(&resized[start..start + TARGET_SIZE * new_w]);
            }
            resized = cropped;
            out_h = TARGET_SIZE;
            t.offset_y = -(top as f64);
        }
        images.push((resized, out_h, new_w));
        transforms.push(t);
    }
    let max_h = images.iter().map(|i| i.1).max().unwrap_or(0);
    let max_w = images.iter().map(|i| i.2).max().unwrap_or(0);
    let mut data = Vec::with_capacity(images.len() * 3 * max_h * max_w);
    for ((img, h, w), t) in images.iter().zip(transforms.iter_mut()) {
        let (top, left) = ((max_h - h) / 2, (max_w - w) / 2);
        t.offset_x += left as f64;
        t.offset_y += top as f64;
        for c in 0..3 {
            for y in 0..max_h {
                for x in 0..max_w {
                    let inside = y >= top && y < top + h && x >= left && x < left + w;
                    data.push(if inside {
                        img[(c * h + y - top) * w + x - left]
                    } else {
                        1.0
                    });
                }
            }
        }
    }
    let t = Tensor::from_vec(data, (images.len(), 3, max_h, max_w), dev)?;
    Ok((t, transforms))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_round_half_even() {
        assert_eq!(round_half_even(2.5), 2.0);
        assert_eq!(round_half_even(3.5), 4.0);
        assert_eq!(round_half_even(2.4999), 2.0);
        assert_eq!(round_half_even(26.0), 26.0);
    }

    #[test]
    fn crop_mode_sizes_and_white_alpha() {
        let dir = tempfile::tempdir().unwrap();
        // 640x480 landscape -> 518 x round(388.5/14)*14 = 518 x 392 (388.5/14 = 27.75 -> 28).
        let mut img = image::RgbaImage::new(640, 480);
        for p in img.pixels_mut() {
            *p = image::Rgba([0, 0, 0, 0]); // fully transparent -> white
        }
        let a = dir.path().join("a.png");
        img.save(&a).unwrap();
        // A portrait 300x600 -> 518 x 1036 -> cropped to 518 x 518.
        let b = dir.path().join("b.png");
        image::RgbImage::from_pixel(300, 600, image::Rgb([255, 0, 0]))
            .save(&b)
            .unwrap();
        let (t, tr) = load_and_preprocess_images(std::slice::from_ref(&a), &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 3, 392, 518]);
        let min: f32 = t
            .flatten_all()
            .unwrap()
            .min(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(
            min > 0.999,
            "transparent pixels must become white, got {min}"
        );
        assert!((tr[0].scale_x - 518.0 / 640.0).abs() < 1e-12);
        let (t, tr) = load_and_preprocess_images(&[a, b], &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[2, 3, 518, 518]);
        // The landscape one is padded (white, centred): 63 rows on top.
        assert_eq!(tr[0].offset_y, 63.0);
        assert_eq!(tr[1].offset_y, -259.0);
        let k = Matrix3::new(500.0, 0.0, 319.5, 0.0, 500.0, 239.5, 0.0, 0.0, 1.0);
        let k2 = tr[0].apply_to_intrinsics(&k);
        // The optical centre of the original lands in the centre of the resized area.
        assert!((k2[(0, 2)] - 258.5).abs() < 1e-9, "{}", k2[(0, 2)]);
        assert!((k2[(1, 2)] - (195.5 + 63.0)).abs() < 1e-6, "{}", k2[(1, 2)]);
    }

    #[test]
    fn unreadable_files_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("broken.png");
        std::fs::write(&p, b"not a png").unwrap();
        let e = load_and_preprocess_images(&[p], &Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains("broken.png"));
        let e = list_images(dir.path().join("nope").as_path()).unwrap_err();
        assert!(format!("{e:#}").contains("nope"));
    }
}
