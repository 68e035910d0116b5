//! What a dataset loader hands to the evaluation: model-ready images and metric ground truth in
//! frame-0 camera coordinates (the frame every model output lives in).

use nalgebra::Matrix3;

/// Dense ground-truth point maps.
#[derive(Debug, Clone)]
pub struct DensePoints {
    /// `[S * H * W]`: position of each pixel's scene point at its own time, frame-0 camera
    /// coordinates, metres.
    pub points: Vec<[f32; 3]>,
    pub valid: Vec<bool>,
}

/// Ground-truth trajectories of points seen in frame 0.
#[derive(Debug, Clone)]
pub struct GtTracks {
    /// Number of tracks `N`.
    pub count: usize,
    /// `[N]`: the track's pixel `(u, v)` = (column, row) in the model-input frame 0.
    pub pixels: Vec<[f64; 2]>,
    /// `[S * N]`, time-major (`t * N + i`): positions in frame-0 camera coordinates, metres.
    pub positions: Vec<[f32; 3]>,
    /// `[S * N]`: a ground-truth position exists (it is scored, visible or not).
    pub valid: Vec<bool>,
    /// `[S * N]`: visible in frame t (reported for reference; not a scoring filter).
    pub visible: Vec<bool>,
}

/// One evaluation sequence at model-input resolution.
#[derive(Debug, Clone)]
pub struct EvalSequence {
    pub name: String,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// `[S, 3, H, W]` in [0, 1].
    pub images: Vec<f32>,
    /// Intrinsics of the model-input images, when the dataset has them.
    pub intrinsics: Option<Vec<Matrix3<f64>>>,
    /// For the reconstruction table.
    pub points: Option<DensePoints>,
    /// For the tracking table.
    pub tracks: Option<GtTracks>,
}

impl EvalSequence {
    /// Row-major index of the pixel nearest to `(u, v)`, if inside the image.
    pub fn pixel_index(&self, px: &[f64; 2]) -> Option<usize> {
        let (u, v) = (px[0].round(), px[1].round());
        (u >= 0.0 && v >= 0.0 && (u as usize) < self.width && (v as usize) < self.height)
            .then(|| v as usize * self.width + u as usize)
    }

    /// Checks that every buffer has the length its shape implies (loaders call this so that a
    /// malformed dataset is an error, never an index panic later).
    pub fn check(&self) -> anyhow::Result<()> {
        let (s, hw) = (self.frames, self.height * self.width);
        anyhow::ensure!(s >= 1 && hw >= 1, "{}: empty sequence", self.name);
        anyhow::ensure!(
            self.images.len() == s * 3 * hw,
            "{}: images have {} values, expected {}",
            self.name,
            self.images.len(),
            s * 3 * hw
        );
        if let Some(k) = &self.intrinsics {
            anyhow::ensure!(
                k.len() == s,
                "{}: {} intrinsics for {s} frames",
                self.name,
                k.len()
            );
        }
        if let Some(p) = &self.points {
            anyhow::ensure!(
                p.points.len() == s * hw && p.valid.len() == s * hw,
                "{}: point maps have the wrong size",
                self.name
            );
        }
        if let Some(t) = &self.tracks {
            let n = t.count;
            anyhow::ensure!(
                t.pixels.len() == n
                    && t.positions.len() == s * n
                    && t.valid.len() == s * n
                    && t.visible.len() == s * n,
                "{}: tracks have inconsistent sizes",
                self.name
            );
        }
        Ok(())
    }
}

/// The model-input size for an image of `w x h` resized to width `target_w`: the height keeps
/// the aspect ratio, rounded to a multiple of 14 (VGGT's "crop" preprocessing without the crop).
pub fn model_size(w: usize, h: usize, target_w: usize) -> (usize, usize) {
    let nh = ((h as f64 * target_w as f64 / w as f64) / 14.0).round() as usize * 14;
    (target_w, nh.max(14))
}

/// Intrinsics after resizing `w x h` to `nw x nh`, with pixel centres at integer coordinates
/// (`u' = (u + 0.5) sx - 0.5`), the convention of the unprojection.
pub fn scale_intrinsics(
    k: &Matrix3<f64>,
    w: usize,
    h: usize,
    nw: usize,
    nh: usize,
) -> Matrix3<f64> {
    let (sx, sy) = (nw as f64 / w as f64, nh as f64 / h as f64);
    Matrix3::new(
        k[(0, 0)] * sx,
        0.0,
        (k[(0, 2)] + 0.5) * sx - 0.5,
        0.0,
        k[(1, 1)] * sy,
        (k[(1, 2)] + 0.5) * sy - 0.5,
        0.0,
        0.0,
        1.0,
    )
}

/// The source pixel a nearest-neighbour resize from `w` to `nw` samples for target `x`.
pub fn nearest_source(x: usize, w: usize, nw: usize) -> usize {
    let s = ((x as f64 + 0.5) * w as f64 / nw as f64 - 0.5).round();
    (s.max(0.0) as usize).min(w - 1)
}

/// An RGB image resized (Catmull-Rom) to `nw x nh`, appended channel-planar into `out`.
pub fn push_image_chw(img: &image::RgbImage, nw: usize, nh: usize, out: &mut Vec<f32>) {
    let resized;
    let img = if img.width() as usize == nw && img.height() as usize == nh {
        img
    } else {
        resized = image::imageops::resize(
            img,
            nw as u32,
            nh as u32,
            image::imageops::FilterType::CatmullRom,
        );
        &resized
    };
    for c in 0..3 {
        out.extend(img.pixels().map(|p| p.0[c] as f32 / 255.0));
    }
}

/// Reads an image file as RGB, naming the file in the error.
pub fn read_rgb(path: &std::path::Path) -> anyhow::Result<image::RgbImage> {
    let img = image::open(path)
        .map_err(|e| anyhow::anyhow!("{}: cannot read image: {e}", path.display()))?;
    Ok(img.to_rgb8())
}

/// Reads a 16-bit single-channel PNG (depth maps), naming the file in the error.
pub fn read_u16(
    path: &std::path::Path,
) -> anyhow::Result<image::ImageBuffer<image::Luma<u16>, Vec<u16>>> {
    let img = image::open(path)
        .map_err(|e| anyhow::anyhow!("{}: cannot read depth image: {e}", path.display()))?;
    match img {
        image::DynamicImage::ImageLuma16(b) => Ok(b),
        other => anyhow::bail!(
            "{}: expected a 16-bit single-channel PNG, got {:?}",
            path.display(),
            other.color()
        ),
    }
}

/// Image files (png, jpg, jpeg) of a folder in name order.
pub fn list_images(dir: &std::path::Path) -> anyhow::Result<Vec<std::path::PathBuf>> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("{}: cannot list the folder: {e}", dir.display()))?;
    let mut out: Vec<_> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    out.sort();
    Ok(out)
}

/// Frame indices `0, stride, 2 stride, ...`, at most `frames` of them below `available`.
pub fn pick_frames(available: usize, frames: usize, stride: usize) -> Vec<usize> {
    (0..available).step_by(stride.max(1)).take(frames).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn model_size_keeps_aspect_in_multiples_of_14() {
        assert_eq!(model_size(640, 480, 224), (224, 168));
        assert_eq!(model_size(960, 540, 518), (518, 294));
    }

    #[test]
    fn resized_intrinsics_map_pixel_centres() {
        // A point at source pixel centre u projects to (u + 0.5) * s - 0.5 after a 2x downscale.
        let k = Matrix3::new(100.0, 0.0, 63.5, 0.0, 100.0, 47.5, 0.0, 0.0, 1.0);
        let k2 = scale_intrinsics(&k, 128, 96, 64, 48);
        assert!((k2[(0, 2)] - 31.5).abs() < 1e-12 && (k2[(1, 2)] - 23.5).abs() < 1e-12);
        assert!((k2[(0, 0)] - 50.0).abs() < 1e-12);
        assert_eq!(nearest_source(0, 128, 64), 1);
        assert_eq!(nearest_source(63, 128, 64), 127);
        assert_eq!(nearest_source(5, 10, 10), 5);
    }
}
