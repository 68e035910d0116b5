//! Metric scale from a measured depth image (an RGB-D camera's depth registered to the colour
//! image, `sensor_msgs/Image` 16UC1 in millimetres or 32FC1 in metres, REP-118).
//!
//! Each depth image is paired with the window frame of its stamp (within the sync slop),
//! sampled at that frame's model-input pixels, and kept with the frame while it is in the
//! window, so a depth image that arrives after its colour frame still counts for the later runs.
//! A run's scale is the median of measured over predicted depth over the confident pixels of
//! every window frame with a depth image; it multiplies the prediction once, before any output
//! is built, so everything the run publishes is in metres.
//!
//! The depth is sampled at the colour pixel it is registered to; with undistortion on, the
//! colour image is rectified and the depth is not, which a median over the window tolerates for
//! the mild distortion of RGB-D cameras.

use super::engine::Rejected;
use super::preprocess::Preprocessed;
use super::{ConfidenceFilter, DensePrediction};
use crate::msgs::sensor::Image;
use crate::msgs::Time;
use std::collections::VecDeque;

/// Drop reason of a depth image in another encoding than 16UC1 or 32FC1.
pub const DEPTH_ENCODING: &str = "depth encoding not 16UC1 or 32FC1";
/// Drop reason of a depth image whose data does not hold its rows.
pub const DEPTH_MALFORMED: &str = "depth image data too short";
/// Drop reason of a depth image whose size is not the colour image's or an integer multiple.
pub const DEPTH_SIZE: &str = "depth size does not fit the image";
/// Drop reason of a depth image without one finite, positive pixel (all NaN or zero).
pub const DEPTH_NO_VALID: &str = "depth without valid pixels";
/// Drop reason of a depth message that does not deserialize.
pub const UNDECODABLE_DEPTH: &str = "undecodable depth message";
/// Drop reason of a depth image no colour frame within the slop of its stamp came for.
pub const DEPTH_UNPAIRED: &str = "depth without an image of its stamp";

/// Fewest confident pixels with a measured depth for a run's scale.
pub const MIN_SAMPLES: usize = 64;

/// Depth images kept waiting for their colour frame.
const PENDING: usize = 16;

/// A decoded depth image in metres, NaN where there is no measurement (0, NaN, negative or
/// infinite in the message).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub stamp: Time,
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

fn rejected(reason: &'static str, detail: String) -> Rejected {
    Rejected { reason, detail }
}

impl DepthImage {
    /// Decodes a 16UC1 (mm) or 32FC1 (m) image; an image without a single valid pixel is
    /// refused, naming how many were NaN and how many zero.
    pub fn from_msg(img: &Image) -> Result<Self, Rejected> {
        let at = || format!("depth stamped {:?}", img.header.stamp);
        let bytes = match img.encoding.as_str() {
            "16UC1" | "mono16" => 2usize,
            "32FC1" => 4,
            other => {
                return Err(rejected(
                    DEPTH_ENCODING,
                    format!("encoding {other:?} ({})", at()),
                ))
            }
        };
        let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
        if w == 0 || h == 0 || step < w * bytes || img.data.len() < step * (h - 1) + w * bytes {
            return Err(rejected(
                DEPTH_MALFORMED,
                format!(
                    "{w}x{h} {} with step {step} needs {} bytes, the message has {} ({})",
                    img.encoding,
                    step.max(w * bytes) * h,
                    img.data.len(),
                    at()
                ),
            ));
        }
        let big = img.is_bigendian != 0;
        let (mut nan, mut zero) = (0usize, 0usize);
        let mut metres = Vec::with_capacity(w * h);
        for y in 0..h {
            let row = &img.data[y * step..y * step + w * bytes];
            for px in row.chunks_exact(bytes) {
                let v = if bytes == 2 {
                    let b = [px[0], px[1]];
                    let mm = if big {
                        u16::from_be_bytes(b)
                    } else {
                        u16::from_le_bytes(b)
                    };
                    mm as f32 / 1000.0
                } else {
                    let b = [px[0], px[1], px[2], px[3]];
                    if big {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                };
                if v.is_nan() {
                    nan += 1;
                } else if v == 0.0 {
                    zero += 1;
                }
                metres.push(if v.is_finite() && v > 0.0 {
                    v
                } else {
                    f32::NAN
                });
            }
        }
        if metres.iter().all(|v| v.is_nan()) {
            return Err(rejected(
                DEPTH_NO_VALID,
                format!(
                    "{w}x{h} {}: {nan} NaN, {zero} zero, {} negative or infinite ({})",
                    img.encoding,
                    w * h - nan - zero,
                    at()
                ),
            ));
        }
        Ok(DepthImage {
            stamp: img.header.stamp,
            width: img.width,
            height: img.height,
            metres,
        })
    }

    /// The integer factor from the colour image's size to this one's, if there is one.
    fn multiple(&self, (w, h): (u32, u32)) -> Result<usize, Rejected> {
        let m = self.width.checked_div(w).unwrap_or(0);
        if m >= 1 && self.width == m * w && self.height == m * h {
            Ok(m as usize)
        } else {
            Err(rejected(
                DEPTH_SIZE,
                format!(
                    "depth stamped {:?} is {}x{}, the image is {w}x{h} (equal or an integer \
                     multiple)",
                    self.stamp, self.width, self.height
                ),
            ))
        }
    }

    /// The depth at each model-input pixel of a frame preprocessed by `pre` from a colour image
    /// of `image` size (nearest measured pixel; NaN without one).
    pub fn sample(&self, pre: &Preprocessed, image: (u32, u32)) -> Result<Vec<f32>, Rejected> {
        let m = self.multiple(image)? as f64;
        let (dw, dh) = (self.width as usize, self.height as usize);
        let mut out = Vec::with_capacity(pre.width * pre.height);
        for y in 0..pre.height {
            for x in 0..pre.width {
                let (u, v) = pre.to_input_pixel(x as f64, y as f64);
                let (du, dv) = ((u + 0.5) * m - 0.5, (v + 0.5) * m - 0.5);
                let (du, dv) = (du.round(), dv.round());
                out.push(
                    if du >= 0.0 && dv >= 0.0 && (du as usize) < dw && (dv as usize) < dh {
                        self.metres[dv as usize * dw + du as usize]
                    } else {
                        f32::NAN
                    },
                );
            }
        }
        Ok(out)
    }
}

/// Depth images waiting for the colour frame of their stamp, and the drops to report.
#[derive(Debug, Default)]
pub struct DepthPairing {
    pending: VecDeque<DepthImage>,
    drops: Vec<Rejected>,
    /// Whether any depth image was pushed (a run without a scale is then worth a warning).
    pub seen: bool,
    /// Whether the last run without a scale was warned about (once per stretch).
    warned: bool,
}

/// Whether two stamps are within `slop_ns`.
pub fn within(a: Time, b: Time, slop_ns: i64) -> bool {
    a.to_nanos().abs_diff(b.to_nanos()) <= slop_ns.max(0) as u64
}

impl DepthPairing {
    /// Keeps `depth` for a colour frame still to come. Depth images older than `newest` (the
    /// newest colour frame's stamp) by more than the slop can no longer pair and are dropped,
    /// as is the oldest one when too many wait.
    pub fn keep(&mut self, depth: DepthImage, newest: Option<Time>, slop_ns: i64) {
        self.seen = true;
        let stale = |d: &DepthImage| {
            newest.is_some_and(|n| d.stamp.to_nanos() < n.to_nanos() - slop_ns.max(0))
        };
        if stale(&depth) {
            self.drops.push(unpaired(&depth));
            return;
        }
        self.pending.push_back(depth);
        while self.pending.len() > PENDING {
            if let Some(d) = self.pending.pop_front() {
                self.drops.push(unpaired(&d));
            }
        }
    }

    /// The waiting depth image of the colour frame stamped `stamp`, if one is within the slop;
    /// the ones older than it by more than the slop are dropped.
    pub fn take(&mut self, stamp: Time, slop_ns: i64) -> Option<DepthImage> {
        let i = self
            .pending
            .iter()
            .enumerate()
            .filter(|(_, d)| within(d.stamp, stamp, slop_ns))
            .min_by_key(|(_, d)| d.stamp.to_nanos().abs_diff(stamp.to_nanos()))
            .map(|(i, _)| i);
        let found = i.and_then(|i| self.pending.remove(i));
        let limit = stamp.to_nanos() - slop_ns.max(0);
        while self
            .pending
            .front()
            .is_some_and(|d| d.stamp.to_nanos() < limit)
        {
            if let Some(d) = self.pending.pop_front() {
                self.drops.push(unpaired(&d));
            }
        }
        found
    }

    /// Records a drop found while attaching a depth image to its frame.
    pub fn drop_depth(&mut self, r: Rejected) {
        self.drops.push(r);
    }

    /// The drops since the last call.
    pub fn take_drops(&mut self) -> Vec<Rejected> {
        std::mem::take(&mut self.drops)
    }

    /// Logs a run without a scale while depth is coming in, once per stretch of such runs.
    pub fn note_scale(&mut self, fit: &ScaleFit) {
        match fit.scale {
            Some(_) => self.warned = false,
            None if self.seen && !self.warned => {
                self.warned = true;
                tracing::warn!(
                    "no metric scale for this run: {} confident pixels with a measured depth \
                     in the window, {MIN_SAMPLES} needed; its outputs are up to a factor \
                     (WindowState says so)",
                    fit.samples
                );
            }
            None => {}
        }
    }
}

fn unpaired(d: &DepthImage) -> Rejected {
    rejected(
        DEPTH_UNPAIRED,
        format!(
            "depth stamped {:?}: no image within the sync slop of it",
            d.stamp
        ),
    )
}

/// A run's scale fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScaleFit {
    /// Metres per model unit; `None` with fewer than [`MIN_SAMPLES`] samples.
    pub scale: Option<f64>,
    /// Confident pixels with a measured and a predicted depth.
    pub samples: usize,
}

/// The median of measured over predicted depth over the pixels of the frames in `measured`
/// (window index, depth per model-input pixel) whose depth confidence passes `threshold` (its
/// cut in that frame).
pub fn fit_scale<'a>(
    measured: impl Iterator<Item = (usize, &'a [f32])>,
    pred: &DensePrediction,
    threshold: ConfidenceFilter,
) -> ScaleFit {
    let hw = pred.height * pred.width;
    let mut ratios = Vec::new();
    for (f, m) in measured {
        let (d, c) = (
            &pred.depth[f * hw..(f + 1) * hw],
            &pred.depth_conf[f * hw..(f + 1) * hw],
        );
        let threshold = threshold.cut(c);
        for ((&m, &d), &c) in m.iter().zip(d).zip(c) {
            if c >= threshold && m.is_finite() && m > 0.0 && d.is_finite() && d > 0.0 {
                ratios.push(m as f64 / d as f64);
            }
        }
    }
    let samples = ratios.len();
    let scale = if samples >= MIN_SAMPLES {
        crate::geometry::median(&mut ratios).filter(|s| s.is_finite() && *s > 0.0)
    } else {
        None
    };
    ScaleFit { scale, samples }
}

/// Multiplies every length of the prediction by `s`: depth, points, motion and the camera
/// translations (intrinsics, confidences and the track head's pixels have no length).
pub fn apply_scale(p: &mut DensePrediction, s: f64) {
    let sf = s as f32;
    for v in p.depth.iter_mut().chain(p.world_points.iter_mut()) {
        *v *= sf;
    }
    if let Some(m) = p.motion.as_mut() {
        m.iter_mut().for_each(|v| *v *= sf);
    }
    for e in &mut p.extrinsics {
        e.translation.vector *= s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::Header;

    fn depth_msg(encoding: &str, w: u32, h: u32, px: &[u8]) -> Image {
        Image {
            header: Header {
                stamp: Time { sec: 3, nanosec: 0 },
                frame_id: "cam".into(),
            },
            width: w,
            height: h,
            encoding: encoding.into(),
            is_bigendian: 0,
            step: px.len() as u32 / h,
            data: px.to_vec(),
        }
    }

    #[test]
    fn decodes_millimetres_and_metres_and_refuses_bad_images() {
        let mm: Vec<u8> = [1500u16, 0, 2000, 65535]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let d = DepthImage::from_msg(&depth_msg("16UC1", 2, 2, &mm)).unwrap();
        assert_eq!(d.metres[0], 1.5);
        assert!(d.metres[1].is_nan(), "0 is no measurement");
        assert_eq!(d.metres[3], 65.535);
        let m: Vec<u8> = [2.5f32, f32::NAN, -1.0, f32::INFINITY]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let d = DepthImage::from_msg(&depth_msg("32FC1", 2, 2, &m)).unwrap();
        assert_eq!(d.metres[0], 2.5);
        assert!(d.metres[1..].iter().all(|v| v.is_nan()));
        let e = DepthImage::from_msg(&depth_msg("rgb8", 2, 2, &[0; 12])).unwrap_err();
        assert_eq!(e.reason, DEPTH_ENCODING);
        assert!(e.detail.contains("\"rgb8\""), "{}", e.detail);
        let e = DepthImage::from_msg(&depth_msg("32FC1", 2, 2, &[0; 16])).unwrap_err();
        assert_eq!(e.reason, DEPTH_NO_VALID);
        assert!(e.detail.contains("4 zero"), "{}", e.detail);
        let mut short = depth_msg("32FC1", 2, 2, &m);
        short.data.truncate(10);
        assert_eq!(
            DepthImage::from_msg(&short).unwrap_err().reason,
            DEPTH_MALFORMED
        );
    }

    #[test]
    fn samples_through_the_preprocessing_and_checks_the_size() {
        // A 4x2 image scaled by 0.5 to 2x1; depth at twice the image size (8x4).
        let pre = Preprocessed {
            chw: Vec::new(),
            rgb: Vec::<u8>::new().into(),
            width: 2,
            height: 1,
            k: [[1.0, 0.0, 1.0], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]],
            scale: (0.5, 0.5),
            crop_top: 0,
        };
        let d = DepthImage {
            stamp: Time::default(),
            width: 8,
            height: 4,
            metres: (0..32).map(|i| i as f32).collect(),
        };
        // Model pixel (0, 0) is image pixel (0.5, 0.5), depth pixel (1.5, 1.5) -> (2, 2).
        let s = d.sample(&pre, (4, 2)).unwrap();
        assert_eq!(s, [2.0 * 8.0 + 2.0, 2.0 * 8.0 + 6.0]);
        let e = d.sample(&pre, (3, 2)).unwrap_err();
        assert_eq!(e.reason, DEPTH_SIZE);
        assert!(
            e.detail.contains("8x4") && e.detail.contains("3x2"),
            "{}",
            e.detail
        );
        assert!(d.sample(&pre, (4, 3)).is_err());
    }

    #[test]
    fn pairing_waits_within_the_slop_and_drops_what_cannot_pair() {
        let d = |ns: i64| DepthImage {
            stamp: Time::from_nanos(ns),
            width: 1,
            height: 1,
            metres: vec![1.0],
        };
        let mut p = DepthPairing::default();
        p.keep(d(100), None, 10);
        p.keep(d(200), None, 10);
        assert_eq!(
            p.take(Time::from_nanos(105), 10).map(|d| d.stamp),
            Some(Time::from_nanos(100))
        );
        // A colour frame at 300 leaves 200 behind for good.
        assert!(p.take(Time::from_nanos(300), 10).is_none());
        let drops = p.take_drops();
        assert_eq!(drops.len(), 1);
        assert_eq!(drops[0].reason, DEPTH_UNPAIRED);
        // Older than the newest colour frame: dropped at once.
        p.keep(d(50), Some(Time::from_nanos(300)), 10);
        assert_eq!(p.take_drops().len(), 1);
        for i in 0..(PENDING as i64 + 3) {
            p.keep(d(1000 + i), None, 0);
        }
        assert_eq!(p.take_drops().len(), 3);
    }

    #[test]
    fn scale_is_the_median_ratio_over_confident_pixels() {
        use crate::pipeline::test_model::PlaneModel;
        use crate::pipeline::{WindowInput, WindowModel};
        let k = [[10.0, 0.0, 7.0], [0.0, 10.0, 7.0], [0.0, 0.0, 1.0]];
        let mut p = PlaneModel::new(14)
            .predict(&WindowInput {
                images: vec![0.5; 2 * 3 * 14 * 14],
                frames: 2,
                height: 14,
                width: 14,
                intrinsics: vec![k; 2],
                query: 1,
                track_queries: None,
            })
            .unwrap();
        // Predicted depth 1 everywhere; measured 2.5, but 40 outliers at 100 and row 0 (low
        // confidence) at 7.
        let mut m = vec![2.5f32; 14 * 14];
        m[..14].fill(7.0);
        m[14..54].fill(100.0);
        let fit = fit_scale(
            [(1usize, &m[..])].into_iter(),
            &p,
            ConfidenceFilter::Absolute(1.5),
        );
        assert_eq!((fit.scale, fit.samples), (Some(2.5), 13 * 14));
        let few = fit_scale(
            [(1usize, &m[..40])].into_iter(),
            &p,
            ConfidenceFilter::Absolute(1.5),
        );
        assert_eq!(few.scale, None);
        apply_scale(&mut p, 2.5);
        assert_eq!(p.depth[0], 2.5);
        assert_eq!(p.world_points[2], 2.5);
        assert!((p.motion.as_ref().unwrap()[0] - 0.025).abs() < 1e-7);
    }
}
