//! From a decoded image and its CameraInfo to the pinhole image the model is given, and the
//! intrinsics of exactly those pixels.
//!
//! What image_proc's rectify and image_geometry's `PinholeCameraModel` do, for one camera:
//!
//! - **Binning and ROI** (`binning_x/y`, `roi`): the image is the ROI of the full-resolution
//!   calibration, binned. Its intrinsics are K and P with the principal point moved by the ROI
//!   offset and everything divided by the binning (`binning` 0 means 1, an all-zero ROI the
//!   full image). Its size must be `roi.width / binning_x × roi.height / binning_y` (the
//!   CameraInfo's `width × height` when there is no ROI), unless the CameraInfo leaves its
//!   size unset (0 × 0).
//! - **Undistortion** ([`RectifyMode`]): a remap table from each pixel of the rectified image to
//!   the raw one, `cv::initUndistortRectifyMap(K, D, R, P)` (or its fisheye variant), sampled
//!   bilinearly as `cv::remap` with its fixed-point maps does (1/32 pixel, black outside the
//!   raw image). The table is built once per CameraInfo (D, K, R, P, model, size, binning,
//!   ROI) and kept.
//! - **The intrinsics** of the result are P's left 3x3 (the rectified camera), whether this
//!   module undistorted the image or the stream arrived rectified. A P of all zeros means the
//!   driver filled in K only (CameraInfo.msg: an uncalibrated camera leaves D, K, R and P zero;
//!   a driver that knows its intrinsics but was never rectified often sets K alone), so K is
//!   used instead, and as the new camera of the undistortion, as `cv::undistort` does.
//!
//! A CameraInfo that cannot describe the image (NaN anywhere, an unknown model or a wrong
//! coefficient count when undistorting, a size that disagrees) is a [`CameraInfoError`], whose
//! [`cause`](CameraInfoError::cause) the node and the replay count as a dropped frame.

use super::image::RgbFrame;
use crate::geometry::distortion::{Distortion, DistortionError};
use crate::msgs::sensor::CameraInfo;
use std::sync::Arc;

/// Whether images are undistorted before preprocessing (node parameter and `dept3r replay`
/// flag `rectify`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum RectifyMode {
    /// Undistort when D has a non-zero coefficient; otherwise the stream is taken as rectified.
    #[default]
    Auto,
    /// Always remap with D, R and P (also applies R and P when D is zero).
    On,
    /// Never: the images are already rectified (an `image_rect` topic); P's left 3x3 is K.
    Off,
}

/// Drop cause of a CameraInfo with a NaN or infinite entry in D, K, R or P.
pub const CAMERA_INFO_NOT_FINITE: &str = "camera_info not finite";

/// Why a CameraInfo cannot describe its image; each names the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraInfoError {
    #[error("camera_info {field} = {values:?} is not finite")]
    NotFinite {
        field: &'static str,
        values: Vec<f64>,
    },
    #[error(transparent)]
    Distortion(#[from] DistortionError),
    #[error("image is {image_width}x{image_height}, camera_info ({detail}) says {width}x{height}")]
    SizeMismatch {
        image_width: u32,
        image_height: u32,
        width: u32,
        height: u32,
        detail: String,
    },
    #[error("camera_info {what} has no focal length to undistort with")]
    NoIntrinsics { what: String },
}

impl CameraInfoError {
    /// The stable drop-counter key.
    pub fn cause(&self) -> &'static str {
        match self {
            CameraInfoError::NotFinite { .. } => CAMERA_INFO_NOT_FINITE,
            CameraInfoError::Distortion(e) => e.cause(),
            CameraInfoError::SizeMismatch { .. } => "camera_info size mismatch",
            CameraInfoError::NoIntrinsics { .. } => "camera_info without intrinsics",
        }
    }
}

/// The first of D, K, R, P with a non-finite entry, by its field name.
pub fn non_finite(info: &CameraInfo) -> Option<(&'static str, &[f64])> {
    [
        ("d", info.d.as_slice()),
        ("k", info.k.as_slice()),
        ("r", info.r.as_slice()),
        ("p", info.p.as_slice()),
    ]
    .into_iter()
    .find(|(_, v)| v.iter().any(|x| !x.is_finite()))
}

const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// What to do with one CameraInfo's images.
#[derive(Debug, Clone, PartialEq)]
struct Plan {
    /// The CameraInfo of the pixels the model gets: K = the rectified intrinsics, no
    /// distortion, R = I, no binning or ROI, the image's size.
    out: CameraInfo,
    /// The remap, when undistorting.
    table: Option<Arc<RemapTable>>,
}

/// K (3x3) and P (3x4) of the delivered (binned, cropped) image, as image_geometry's
/// `PinholeCameraModel::fromCameraInfo` computes them: ROI offset first, then binning.
fn binned(info: &CameraInfo) -> ([f64; 9], [f64; 12]) {
    let bx = info.binning_x.max(1) as f64;
    let by = info.binning_y.max(1) as f64;
    let (ox, oy) = (info.roi.x_offset as f64, info.roi.y_offset as f64);
    let mut k = info.k;
    k[2] = (k[2] - ox) / bx;
    k[0] /= bx;
    k[5] = (k[5] - oy) / by;
    k[4] /= by;
    let mut p = info.p;
    if p.iter().any(|v| *v != 0.0) {
        p[2] = (p[2] - ox) / bx;
        p[0] /= bx;
        p[3] /= bx;
        p[6] = (p[6] - oy) / by;
        p[5] /= by;
        p[7] /= by;
    }
    (k, p)
}

/// The image size the CameraInfo describes, `None` when it leaves it unset.
fn expected_size(info: &CameraInfo) -> Option<(u32, u32, String)> {
    let roi = &info.roi;
    let full_roi = roi.x_offset == 0 && roi.y_offset == 0 && roi.width == 0 && roi.height == 0;
    if info.width == 0 && info.height == 0 && full_roi {
        return None;
    }
    let (bx, by) = (info.binning_x.max(1), info.binning_y.max(1));
    let rw = if roi.width == 0 {
        info.width.saturating_sub(roi.x_offset)
    } else {
        roi.width
    };
    let rh = if roi.height == 0 {
        info.height.saturating_sub(roi.y_offset)
    } else {
        roi.height
    };
    let detail = format!(
        "{}x{}, binning {}x{}, roi {}x{} at ({}, {})",
        info.width, info.height, info.binning_x, info.binning_y, rw, rh, roi.x_offset, roi.y_offset
    );
    Some((rw / bx, rh / by, detail))
}

fn plan(
    info: &CameraInfo,
    mode: RectifyMode,
    width: u32,
    height: u32,
) -> Result<Plan, CameraInfoError> {
    if let Some((field, values)) = non_finite(info) {
        return Err(CameraInfoError::NotFinite {
            field,
            values: values.to_vec(),
        });
    }
    if let Some((w, h, detail)) = expected_size(info) {
        if (w, h) != (width, height) {
            return Err(CameraInfoError::SizeMismatch {
                image_width: width,
                image_height: height,
                width: w,
                height: h,
                detail,
            });
        }
    }
    let distortion = match mode {
        RectifyMode::Off => Distortion::None,
        RectifyMode::Auto | RectifyMode::On => {
            Distortion::from_camera_info(&info.distortion_model, &info.d)?
        }
    };
    let undistort = match mode {
        RectifyMode::Off => false,
        RectifyMode::On => true,
        RectifyMode::Auto => !distortion.is_none(),
    };
    let (k, p) = binned(info);
    let p_set = p.iter().any(|v| *v != 0.0);
    let new_k = if p_set {
        [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]
    } else {
        k
    };
    let table = if undistort {
        if !(k[0] > 0.0 && k[4] > 0.0) {
            return Err(CameraInfoError::NoIntrinsics {
                what: format!("K = {:?}", info.k),
            });
        }
        if !(new_k[0] > 0.0 && new_k[4] > 0.0) {
            return Err(CameraInfoError::NoIntrinsics {
                what: format!("P = {:?}", info.p),
            });
        }
        // An all-zero R is an unset one (uncalibrated drivers): no rotation.
        let r = if info.r.iter().all(|v| *v == 0.0) {
            IDENTITY
        } else {
            info.r
        };
        let table =
            RemapTable::build(&k, &distortion, &r, &new_k, width, height).ok_or_else(|| {
                CameraInfoError::NoIntrinsics {
                    what: format!("P·R = P {:?} · R {:?} (not invertible)", info.p, info.r),
                }
            })?;
        Some(Arc::new(table))
    } else {
        None
    };
    let t = if p_set { [p[3], p[7], p[11]] } else { [0.0; 3] };
    let out = CameraInfo {
        header: info.header.clone(),
        width,
        height,
        distortion_model: info.distortion_model.clone(),
        d: Vec::new(),
        k: new_k,
        r: IDENTITY,
        p: [
            new_k[0], new_k[1], new_k[2], t[0], new_k[3], new_k[4], new_k[5], t[1], new_k[6],
            new_k[7], new_k[8], t[2],
        ],
        binning_x: 0,
        binning_y: 0,
        roi: Default::default(),
    };
    Ok(Plan { out, table })
}

/// Subpixel steps of the remap, as OpenCV's fixed-point maps (`INTER_BITS` = 5).
const SUBPIXEL_BITS: u32 = 5;
const SUBPIXEL: i64 = 1 << SUBPIXEL_BITS;
/// A rectified pixel whose source lies wholly outside the raw image.
const OUTSIDE: u32 = u32::MAX;

/// For each rectified pixel, the raw pixel its bilinear sample starts at and the subpixel
/// offset. Sources index a copy of the raw image with a one-pixel black border, so a sample
/// that straddles the edge blends with black (OpenCV's `BORDER_CONSTANT`) without a branch.
#[derive(Debug, PartialEq)]
struct RemapTable {
    width: u32,
    height: u32,
    /// Index into the bordered image (`(width + 2)` wide) of the top-left of the 2x2
    /// neighbourhood, or [`OUTSIDE`].
    source: Vec<u32>,
    /// Subpixel x in the low 5 bits, y in the next 5.
    fraction: Vec<u16>,
}

/// The inverse of a 3x3 row-major matrix; `None` when singular or not finite.
fn invert3(m: &[f64; 9]) -> Option<[f64; 9]> {
    let c = |a: usize, b: usize, c: usize, d: usize| m[a] * m[d] - m[b] * m[c];
    let cof = [
        c(4, 5, 7, 8),
        -c(3, 5, 6, 8),
        c(3, 4, 6, 7),
        -c(1, 2, 7, 8),
        c(0, 2, 6, 8),
        -c(0, 1, 6, 7),
        c(1, 2, 4, 5),
        -c(0, 2, 3, 5),
        c(0, 1, 3, 4),
    ];
    let det = m[0] * cof[0] + m[1] * cof[1] + m[2] * cof[2];
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    // Transposed cofactors over the determinant.
    let inv = [
        cof[0] / det,
        cof[3] / det,
        cof[6] / det,
        cof[1] / det,
        cof[4] / det,
        cof[7] / det,
        cof[2] / det,
        cof[5] / det,
        cof[8] / det,
    ];
    inv.iter().all(|v| v.is_finite()).then_some(inv)
}

fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut m = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            m[i * 3 + j] = (0..3).map(|k| a[i * 3 + k] * b[k * 3 + j]).sum();
        }
    }
    m
}

impl RemapTable {
    /// `initUndistortRectifyMap(K, D, R, new_k)` over a `width × height` image: each rectified
    /// pixel's ray `(new_k · R)⁻¹ (u, v, 1)` is distorted and projected with K (its skew
    /// ignored, as OpenCV does). `None` when `new_k · R` is singular.
    fn build(
        k: &[f64; 9],
        distortion: &Distortion,
        r: &[f64; 9],
        new_k: &[f64; 9],
        width: u32,
        height: u32,
    ) -> Option<Self> {
        let inv = invert3(&mul3(new_k, r))?;
        let (fx, cx, fy, cy) = (k[0], k[2], k[4], k[5]);
        let (w, h) = (width as i64, height as i64);
        let n = width as usize * height as usize;
        let mut source = Vec::with_capacity(n);
        let mut fraction = Vec::with_capacity(n);
        for v in 0..height {
            for u in 0..width {
                let (u, v) = (u as f64, v as f64);
                let rx = inv[0] * u + inv[1] * v + inv[2];
                let ry = inv[3] * u + inv[4] * v + inv[5];
                let rz = inv[6] * u + inv[7] * v + inv[8];
                let mut tap = (OUTSIDE, 0u16);
                if rz > 0.0 {
                    let (xd, yd) = distortion.distort(rx / rz, ry / rz);
                    let (sx, sy) = (fx * xd + cx, fy * yd + cy);
                    // Far outside (or not finite): no need to quantize.
                    let near = |s: f64, size: i64| s > -2.0 && s < size as f64 + 1.0;
                    if near(sx, w) && near(sy, h) {
                        let qx = (sx * SUBPIXEL as f64).round() as i64;
                        let qy = (sy * SUBPIXEL as f64).round() as i64;
                        let (x0, y0) = (qx >> SUBPIXEL_BITS, qy >> SUBPIXEL_BITS);
                        if (-1..w).contains(&x0) && (-1..h).contains(&y0) {
                            let index = (y0 + 1) * (w + 2) + (x0 + 1);
                            let frac = (qx & (SUBPIXEL - 1)) | ((qy & (SUBPIXEL - 1)) << 5);
                            tap = (index as u32, frac as u16);
                        }
                    }
                }
                source.push(tap.0);
                fraction.push(tap.1);
            }
        }
        Some(RemapTable {
            width,
            height,
            source,
            fraction,
        })
    }

    /// Remaps a frame of the table's size (bilinear, fixed point with rounding, as `cv::remap`).
    fn apply(&self, frame: &RgbFrame) -> RgbFrame {
        let (w, h) = (self.width as usize, self.height as usize);
        let bw = w + 2;
        let mut bordered = vec![0u8; bw * (h + 2) * 3];
        for (y, row) in frame.data.chunks_exact(w * 3).take(h).enumerate() {
            let o = ((y + 1) * bw + 1) * 3;
            bordered[o..o + w * 3].copy_from_slice(row);
        }
        let stride = bw * 3;
        let mut data = vec![0u8; w * h * 3];
        let s = SUBPIXEL as u32;
        for ((px, &src), &frac) in data
            .chunks_exact_mut(3)
            .zip(&self.source)
            .zip(&self.fraction)
        {
            if src == OUTSIDE {
                continue;
            }
            let (ax, ay) = ((frac & 31) as u32, ((frac >> 5) & 31) as u32);
            let weights = [(s - ax) * (s - ay), ax * (s - ay), (s - ax) * ay, ax * ay];
            let o = src as usize * 3;
            let taps = [o, o + 3, o + stride, o + stride + 3];
            for (c, out) in px.iter_mut().enumerate() {
                let sum: u32 = taps
                    .iter()
                    .zip(weights)
                    .map(|(t, wt)| bordered[t + c] as u32 * wt)
                    .sum();
                *out = ((sum + (s * s / 2)) >> (2 * SUBPIXEL_BITS)) as u8;
            }
        }
        RgbFrame {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// What a cached plan was made from: every CameraInfo field the plan reads, bit for bit.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Key {
    model: String,
    numbers: Vec<u64>,
    sizes: [u32; 10],
}

impl Key {
    fn new(info: &CameraInfo, width: u32, height: u32) -> Self {
        let numbers = info
            .d
            .iter()
            .chain(&info.k)
            .chain(&info.r)
            .chain(&info.p)
            .map(|v| v.to_bits())
            .collect();
        let roi = &info.roi;
        Key {
            model: info.distortion_model.clone(),
            numbers,
            sizes: [
                info.width,
                info.height,
                info.binning_x,
                info.binning_y,
                roi.x_offset,
                roi.y_offset,
                roi.width,
                roi.height,
                width,
                height,
            ],
        }
    }
}

/// CameraInfos whose plans are kept: a stream has one, and a second covers one change back
/// and forth. Few, because a table is 6 bytes a pixel (412 MB at VGGT's largest input).
const CACHED: usize = 2;

/// Turns decoded frames into the model's pinhole frames, caching one remap table per
/// CameraInfo.
#[derive(Debug)]
pub struct Rectifier {
    mode: RectifyMode,
    /// Most recently used first.
    cache: Vec<(Key, Plan)>,
    tables_built: u64,
}

impl Rectifier {
    pub fn new(mode: RectifyMode) -> Self {
        Rectifier {
            mode,
            cache: Vec::new(),
            tables_built: 0,
        }
    }

    pub fn mode(&self) -> RectifyMode {
        self.mode
    }

    /// Remap tables built so far (one per distinct CameraInfo while it stays cached).
    pub fn tables_built(&self) -> u64 {
        self.tables_built
    }

    /// The frame the model gets (undistorted when the mode and D say so) and the CameraInfo
    /// of exactly those pixels: K the rectified intrinsics, no distortion, no binning or ROI.
    pub fn apply(
        &mut self,
        frame: RgbFrame,
        info: &CameraInfo,
    ) -> Result<(RgbFrame, CameraInfo), CameraInfoError> {
        let key = Key::new(info, frame.width, frame.height);
        let hit = self.cache.iter().position(|(k, _)| *k == key);
        let plan = match hit {
            Some(i) => {
                let entry = self.cache.remove(i);
                self.cache.insert(0, entry);
                &self.cache[0].1
            }
            None => {
                let p = plan(info, self.mode, frame.width, frame.height)?;
                if p.table.is_some() {
                    self.tables_built += 1;
                }
                self.cache.truncate(CACHED - 1);
                self.cache.insert(0, (key, p));
                &self.cache[0].1
            }
        };
        let mut out = plan.out.clone();
        out.header = info.header.clone();
        let frame = match &plan.table {
            Some(t) => t.apply(&frame),
            None => frame,
        };
        Ok((frame, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::distortion::{EQUIDISTANT, PLUMB_BOB};
    use crate::msgs::sensor::RegionOfInterest;

    fn textured(w: u32, h: u32) -> RgbFrame {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[(x * 5 % 256) as u8, (y * 7 % 256) as u8, 90]);
            }
        }
        RgbFrame {
            width: w,
            height: h,
            data,
        }
    }

    fn distorted(w: u32, h: u32) -> CameraInfo {
        let mut i = CameraInfo::centred(Default::default(), w, h, 40.0);
        i.d = vec![-0.2, 0.05, 0.001, -0.001, 0.0];
        i
    }

    #[test]
    fn a_rectified_stream_takes_k_from_p() {
        let mut i = CameraInfo::centred(Default::default(), 64, 48, 40.0);
        // P differs from K (a stereo pair's rectified camera).
        i.p = [
            38.0, 0.0, 30.0, -3.8, 0.0, 38.0, 22.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let frame = textured(64, 48);
        let mut r = Rectifier::new(RectifyMode::Auto);
        let (out, info) = r.apply(frame.clone(), &i).unwrap();
        assert_eq!(out, frame, "no distortion: pixels unchanged");
        assert_eq!(info.k, [38.0, 0.0, 30.0, 0.0, 38.0, 22.0, 0.0, 0.0, 1.0]);
        assert_eq!(info.p[3], -3.8);
        assert_eq!(r.tables_built(), 0);
        // `off` ignores D entirely, even an unknown model.
        i.d = vec![0.3];
        i.distortion_model = "mystery".into();
        let mut off = Rectifier::new(RectifyMode::Off);
        let (out, info) = off.apply(frame.clone(), &i).unwrap();
        assert_eq!((out, info.k[0]), (frame.clone(), 38.0));
        // P all zero: K is the intrinsics (a driver that set K alone).
        i.p = [0.0; 12];
        let (_, info) = off.apply(frame, &i).unwrap();
        assert_eq!(info.k, i.k);
        assert_eq!(info.p[3], 0.0);
    }

    #[test]
    fn binning_and_roi_move_the_intrinsics_as_image_geometry() {
        // Full resolution 640x480, ROI 320x240 at (100, 60), binned 2x2: a 160x120 image.
        let mut i = CameraInfo::pinhole(
            Default::default(),
            640,
            480,
            [500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0],
        );
        i.binning_x = 2;
        i.binning_y = 2;
        i.roi = RegionOfInterest {
            x_offset: 100,
            y_offset: 60,
            width: 320,
            height: 240,
            do_rectify: false,
        };
        let mut r = Rectifier::new(RectifyMode::Auto);
        let (_, info) = r.apply(textured(160, 120), &i).unwrap();
        assert_eq!(info.k, [250.0, 0.0, 110.0, 0.0, 255.0, 90.0, 0.0, 0.0, 1.0]);
        assert_eq!((info.width, info.height, info.binning_x), (160, 120, 0));
        // Any other size is a mismatch naming both.
        let e = r.apply(textured(320, 240), &i).unwrap_err();
        assert_eq!(e.cause(), "camera_info size mismatch");
        let text = e.to_string();
        assert!(
            text.contains("320x240") && text.contains("says 160x120"),
            "{text}"
        );
        assert!(
            text.contains("binning 2x2") && text.contains("at (100, 60)"),
            "{text}"
        );
        // A CameraInfo without a size describes any image.
        i.width = 0;
        i.height = 0;
        i.roi = Default::default();
        assert!(r.apply(textured(320, 240), &i).is_ok());
    }

    #[test]
    fn identity_remap_keeps_the_pixels() {
        // `on` with no distortion and P = K: every pixel maps onto itself.
        let i = CameraInfo::centred(Default::default(), 40, 30, 25.0);
        let frame = textured(40, 30);
        let mut r = Rectifier::new(RectifyMode::On);
        let (out, _) = r.apply(frame.clone(), &i).unwrap();
        assert_eq!(out, frame);
        assert_eq!(r.tables_built(), 1);
    }

    #[test]
    fn a_pure_shift_of_p_shifts_the_image() {
        // P's principal point 3 pixels right of K's: rectified pixel u shows raw pixel u - 3.
        let mut i = CameraInfo::centred(Default::default(), 40, 30, 25.0);
        i.p[2] += 3.0;
        let frame = textured(40, 30);
        let (out, info) = Rectifier::new(RectifyMode::On)
            .apply(frame.clone(), &i)
            .unwrap();
        assert_eq!(info.k[2], i.p[2]);
        for y in 0..30 {
            assert_eq!(out.pixel(2, y), [0, 0, 0], "outside the raw image: black");
            for x in 3..40 {
                assert_eq!(out.pixel(x, y), frame.pixel(x - 3, y), "{x},{y}");
            }
        }
    }

    #[test]
    fn tables_are_cached_per_camera_info() {
        let i = distorted(48, 36);
        let mut r = Rectifier::new(RectifyMode::Auto);
        let (a, info) = r.apply(textured(48, 36), &i).unwrap();
        assert_ne!(a, textured(48, 36), "distortion changes the pixels");
        assert!(info.d.is_empty() && info.r == IDENTITY);
        let (b, _) = r.apply(textured(48, 36), &i).unwrap();
        assert_eq!((a, r.tables_built()), (b, 1));
        // A new stamp is the same camera; a new D is not.
        let mut j = i.clone();
        j.header.stamp.sec = 9;
        r.apply(textured(48, 36), &j).unwrap();
        assert_eq!(r.tables_built(), 1);
        j.d[0] = -0.1;
        r.apply(textured(48, 36), &j).unwrap();
        r.apply(textured(48, 36), &i).unwrap();
        assert_eq!(r.tables_built(), 2, "both kept");
    }

    #[test]
    fn bad_camera_infos_are_errors_naming_the_value() {
        let frame = textured(32, 24);
        let mut r = Rectifier::new(RectifyMode::Auto);
        let mut i = distorted(32, 24);
        i.distortion_model = "kannala_brandt".into();
        let e = r.apply(frame.clone(), &i).unwrap_err();
        assert_eq!(e.cause(), "unknown distortion model");
        assert!(e.to_string().contains("kannala_brandt"), "{e}");
        i.distortion_model = EQUIDISTANT.into();
        let e = r.apply(frame.clone(), &i).unwrap_err();
        assert_eq!(e.cause(), "wrong distortion coefficient count");
        i.distortion_model = PLUMB_BOB.into();
        i.d[2] = f64::NAN;
        let e = r.apply(frame.clone(), &i).unwrap_err();
        assert_eq!(e.cause(), CAMERA_INFO_NOT_FINITE);
        assert!(e.to_string().contains("camera_info d = [") && e.to_string().contains("NaN"));
        let mut i = distorted(32, 24);
        i.k = [0.0; 9];
        let e = r.apply(frame.clone(), &i).unwrap_err();
        assert_eq!(e.cause(), "camera_info without intrinsics");
        // An unknown model with zero coefficients is simply undistorted.
        let mut i = CameraInfo::centred(Default::default(), 32, 24, 20.0);
        i.distortion_model = String::new();
        i.d.clear();
        assert!(r.apply(frame, &i).is_ok());
    }

    #[test]
    fn inverse_of_a_matrix() {
        let m = [2.0, 0.0, 1.0, 0.0, 3.0, 2.0, 0.0, 0.0, 1.0];
        let inv = invert3(&m).unwrap();
        let id = mul3(&m, &inv);
        for (a, b) in id.iter().zip(IDENTITY) {
            assert!((a - b).abs() < 1e-12, "{id:?}");
        }
        assert!(invert3(&[0.0; 9]).is_none());
    }
}
