//! Training samples from the synthetic scenes: a clip of 2 to 10 frames at a stride of 1 to 4,
//! a query frame, the augmentation applied uniformly to the whole clip (colour jitter, random
//! aspect ratio, random centre crop that adjusts the intrinsics), and the normalised ground
//! truth of docs/conventions.md#ground-truth-normalisation (frame 0 of the clip the origin,
//! mean point distance 1; the same factor on depth, points, motion and camera translations).
//!
//! Each sample is a pure function of `(data seed, step)`, so a resumed run sees the same data.

use anyhow::Context;
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::phase::Phase;
use crate::geometry::{extri_intri_to_pose_encoding, GtNormalization, DEPTH_EPS};
use crate::synth::{build_scene, Preset, SynthConfig};

/// Scene seeds used for training stay below this (evaluation starts at 1,000,000).
pub const TRAIN_SEED_LIMIT: u64 = 1_000_000;

/// How samples are drawn.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleConfig {
    /// Rendered size (before the crop); the model input keeps this width.
    pub width: usize,
    pub height: usize,
    pub min_frames: usize,
    pub max_frames: usize,
    pub max_stride: usize,
    /// Horizontal field of view range, degrees.
    pub fov_deg: (f64, f64),
    /// Probability of a random crop (aspect ratio and zoom).
    pub crop_prob: f64,
    /// Smallest crop, as a fraction of the rendered width.
    pub min_crop: f64,
    /// Colour jitter strength (brightness, contrast, saturation: 1 +- this).
    pub jitter: f64,
    /// Fraction of "busy" scenes (the rest "default").
    pub busy_fraction: f64,
}

impl SampleConfig {
    /// Checks the sizes, counts and probabilities; the message starts with the field's name.
    pub fn validate(&self) -> Result<(), String> {
        use crate::ranges as r;
        let count = |field: &str, range: &r::Count, v: usize| {
            range
                .check_usize(v)
                .map(|_| ())
                .map_err(|e| format!("{field}: {e}"))
        };
        let real = |field: &str, range: &r::Real, v: f64| {
            range
                .check(v)
                .map(|_| ())
                .map_err(|e| format!("{field}: {e}"))
        };
        count("width", &r::RENDER_SIDE, self.width)?;
        count("height", &r::RENDER_SIDE, self.height)?;
        count("min_frames", &r::FORWARD_FRAMES, self.min_frames)?;
        count("max_frames", &r::FORWARD_FRAMES, self.max_frames)?;
        if self.min_frames > self.max_frames {
            return Err(format!(
                "min_frames {} is above max_frames {}",
                self.min_frames, self.max_frames
            ));
        }
        count("max_stride", &r::CLIP_STRIDE, self.max_stride)?;
        let fov = r::Real {
            what: "field of view (degrees)",
            min: 1.0,
            max: 179.0,
            why: "a pinhole camera sees less than 180 degrees",
        };
        real("fov_deg.0", &fov, self.fov_deg.0)?;
        real("fov_deg.1", &fov, self.fov_deg.1)?;
        if self.fov_deg.0 > self.fov_deg.1 {
            return Err(format!(
                "fov_deg ({}, {}) is not an increasing range",
                self.fov_deg.0, self.fov_deg.1
            ));
        }
        real("crop_prob", &r::FRACTION, self.crop_prob)?;
        let min_crop = r::Real {
            min: 0.05,
            ..r::FRACTION
        };
        real("min_crop", &min_crop, self.min_crop)?;
        real("jitter", &r::FRACTION, self.jitter)?;
        real("busy_fraction", &r::FRACTION, self.busy_fraction)
    }
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            width: 224,
            height: 168,
            min_frames: 2,
            max_frames: 10,
            max_stride: 4,
            fov_deg: (55.0, 75.0),
            crop_prob: 0.5,
            min_crop: 0.75,
            jitter: 0.2,
            busy_fraction: 0.2,
        }
    }
}

/// One training clip with its normalised ground truth (all row-major, frame-major).
#[derive(Debug, Clone)]
pub struct Sample {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub query: usize,
    /// `[S, 3, H, W]` RGB in [0, 1].
    pub images: Vec<f32>,
    /// Intrinsics of the model-input images.
    pub intrinsics: Vec<Matrix3<f64>>,
    /// `[S, 9]` pose encodings of the normalised extrinsics.
    pub pose_enc: Vec<f32>,
    /// `[S, H, W]` normalised depth.
    pub depth: Vec<f32>,
    /// `[S, H, W, 3]` normalised points in clip-frame-0 coordinates.
    pub points: Vec<f32>,
    /// `[S, H, W]` 1 where depth and points are valid.
    pub valid: Vec<f32>,
    /// `[S, H, W, 3]` normalised `M_{t->q}`.
    pub motion: Vec<f32>,
    /// `[S, H, W]` 1 where valid and visible in the query frame.
    pub motion_valid: Vec<f32>,
    /// Scene seed (for logs).
    pub scene_seed: u64,
}

/// Crop and resize of one clip: output pixel (x, y) reads source pixel
/// `(x0 + floor((x + 0.5) cw / W), y0 + floor((y + 0.5) ch / H))`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crop {
    pub x0: usize,
    pub y0: usize,
    pub cw: usize,
    pub ch: usize,
    pub out_w: usize,
    pub out_h: usize,
}

impl Crop {
    pub fn identity(w: usize, h: usize) -> Self {
        Self {
            x0: 0,
            y0: 0,
            cw: w,
            ch: h,
            out_w: w,
            out_h: h,
        }
    }

    /// A centred crop of about `scale` of the width with output aspect `out_h / out_w`,
    /// both output sides multiples of `patch`.
    pub fn centred(w: usize, h: usize, scale: f64, aspect: f64, patch: usize) -> Self {
        let out_w = w;
        let out_h = (((w as f64 * aspect) / patch as f64).round() as usize * patch).max(patch);
        let mut cw = (w as f64 * scale).round().max(1.0) as usize;
        let mut ch = (cw as f64 * out_h as f64 / out_w as f64).round() as usize;
        if ch > h {
            ch = h;
            cw = ((ch as f64 * out_w as f64 / out_h as f64).round() as usize).min(w);
        }
        Self {
            x0: (w - cw) / 2,
            y0: (h - ch) / 2,
            cw,
            ch,
            out_w,
            out_h,
        }
    }

    fn src_x(&self, x: usize) -> usize {
        self.x0
            + (((x as f64 + 0.5) * self.cw as f64 / self.out_w as f64) as usize).min(self.cw - 1)
    }

    fn src_y(&self, y: usize) -> usize {
        self.y0
            + (((y as f64 + 0.5) * self.ch as f64 / self.out_h as f64) as usize).min(self.ch - 1)
    }

    /// Source pixel index (row-major in a `src_w`-wide image) of every output pixel.
    pub fn source_indices(&self, src_w: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(self.out_w * self.out_h);
        for y in 0..self.out_h {
            let sy = self.src_y(y);
            for x in 0..self.out_w {
                out.push(sy * src_w + self.src_x(x));
            }
        }
        out
    }

    /// Intrinsics of the output image: shift by the crop offset, scale by the resize.
    pub fn intrinsics(&self, k: &Matrix3<f64>) -> Matrix3<f64> {
        let sx = self.out_w as f64 / self.cw as f64;
        let sy = self.out_h as f64 / self.ch as f64;
        let mut o = *k;
        o[(0, 0)] = k[(0, 0)] * sx;
        o[(1, 1)] = k[(1, 1)] * sy;
        o[(0, 1)] = k[(0, 1)] * sx;
        o[(0, 2)] = (k[(0, 2)] - self.x0 as f64 + 0.5) * sx - 0.5;
        o[(1, 2)] = (k[(1, 2)] - self.y0 as f64 + 0.5) * sy - 0.5;
        o
    }
}

/// Colour jitter shared by every frame of a clip.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Jitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
}

impl Jitter {
    pub fn none() -> Self {
        Self {
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
        }
    }

    /// Applies the jitter to `[S, 3, H, W]` images in place (clamped to [0, 1]); the contrast
    /// pivots on the clip's mean grey, so every frame gets the same map.
    pub fn apply(&self, images: &mut [f32], frames: usize, hw: usize) {
        if *self == Self::none() {
            return;
        }
        let grey = |r: f32, g: f32, b: f32| 0.299 * r + 0.587 * g + 0.114 * b;
        let mut mean = 0f64;
        for f in 0..frames {
            let base = f * 3 * hw;
            for i in 0..hw {
                mean += grey(
                    images[base + i],
                    images[base + hw + i],
                    images[base + 2 * hw + i],
                ) as f64;
            }
        }
        let mean = (mean / (frames * hw).max(1) as f64) as f32 * self.brightness;
        for f in 0..frames {
            let base = f * 3 * hw;
            for i in 0..hw {
                let mut c = [0f32; 3];
                for (ch, v) in c.iter_mut().enumerate() {
                    *v = images[base + ch * hw + i] * self.brightness;
                }
                let g = grey(c[0], c[1], c[2]);
                for (ch, v) in c.iter().enumerate() {
                    let s = g + (v - g) * self.saturation;
                    let s = mean + (s - mean) * self.contrast;
                    images[base + ch * hw + i] = s.clamp(0.0, 1.0);
                }
            }
        }
    }
}

fn mix(a: u64, b: u64) -> u64 {
    // splitmix64 of a combination: decorrelates consecutive steps.
    let mut z = a
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(b)
        .wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The sample of training step `step` for data seed `seed`. In [`Phase::Motion`] the query
/// frame is random and the motion targets are computed; in [`Phase::Reconstruction`] the query
/// is frame 0 and the motion targets stay zero.
pub fn sample(
    seed: u64,
    step: u64,
    cfg: &SampleConfig,
    phase: Phase,
    patch: usize,
) -> anyhow::Result<Sample> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, step));
    let s = rng.gen_range(cfg.min_frames.max(1)..=cfg.max_frames.max(cfg.min_frames.max(1)));
    let stride = rng.gen_range(1..=cfg.max_stride.max(1));
    let query = match phase {
        Phase::Motion => rng.gen_range(0..s),
        Phase::Reconstruction => 0,
    };
    let scene_seed = mix(seed ^ 0xD1B5_4A32_D192_ED03, step) % TRAIN_SEED_LIMIT;
    let preset = if rng.gen_bool(cfg.busy_fraction.clamp(0.0, 1.0)) {
        Preset::Busy
    } else {
        Preset::Default
    };
    let fov = if cfg.fov_deg.1 > cfg.fov_deg.0 {
        rng.gen_range(cfg.fov_deg.0..cfg.fov_deg.1)
    } else {
        cfg.fov_deg.0
    };
    let crop = if rng.gen_bool(cfg.crop_prob.clamp(0.0, 1.0)) {
        let scale = rng.gen_range(cfg.min_crop.min(1.0)..=1.0);
        let aspect = rng.gen_range(0.5..=0.8);
        Crop::centred(cfg.width, cfg.height, scale, aspect, patch)
    } else {
        Crop::identity(cfg.width, cfg.height)
    };
    let j = cfg.jitter;
    let jitter = if j > 0.0 {
        Jitter {
            brightness: rng.gen_range(1.0 - j..1.0 + j) as f32,
            contrast: rng.gen_range(1.0 - j..1.0 + j) as f32,
            saturation: rng.gen_range(1.0 - j..1.0 + j) as f32,
        }
    } else {
        Jitter::none()
    };
    let synth = SynthConfig {
        seed: scene_seed,
        frames: (s - 1) * stride + 1,
        width: cfg.width,
        height: cfg.height,
        preset,
        fov_x_deg: fov,
    };
    build_sample(&synth, stride, s, query, crop, jitter, phase)
        .with_context(|| format!("training sample of step {step} (scene seed {scene_seed})"))
}

/// Renders frames `0, stride, ..` of a scene, crops them, and computes the normalised targets
/// (the motion targets in [`Phase::Motion`] only).
pub fn build_sample(
    synth: &SynthConfig,
    stride: usize,
    s: usize,
    query: usize,
    crop: Crop,
    jitter: Jitter,
    phase: Phase,
) -> anyhow::Result<Sample> {
    let scene = build_scene(synth)?;
    let ks: Vec<usize> = (0..s).map(|i| i * stride).collect();
    let frames: Vec<_> = ks.iter().map(|&k| scene.render_frame(k)).collect();
    let (h, w) = (crop.out_h, crop.out_w);
    let hw = h * w;
    let src = crop.source_indices(synth.width);
    let exts = scene.extrinsics();
    // Normalisation fitted on the pixels the model sees.
    let mut pts_all = Vec::with_capacity(s * hw);
    let mut valid_all = Vec::with_capacity(s * hw);
    for f in &frames {
        for &i in &src {
            pts_all.push(f.points[i]);
            valid_all.push(f.depth[i] > DEPTH_EPS);
        }
    }
    let norm = GtNormalization::fit(&exts[ks[0]], &pts_all, &valid_all)?;
    let k_in = crop.intrinsics(&scene.intrinsics);
    let mut images = Vec::with_capacity(s * 3 * hw);
    let mut depth = Vec::with_capacity(s * hw);
    let mut points = Vec::with_capacity(s * hw * 3);
    let mut valid = Vec::with_capacity(s * hw);
    let mut pose_enc = Vec::with_capacity(s * 9);
    for (fi, f) in frames.iter().enumerate() {
        for c in 0..3 {
            images.extend(src.iter().map(|&i| f.rgb[3 * i + c] as f32 / 255.0));
        }
        for (j, &i) in src.iter().enumerate() {
            let ok = valid_all[fi * hw + j];
            depth.push(if ok { norm.depth(f.depth[i]) } else { 0.0 });
            let p = if ok {
                norm.point(&f.points[i])
            } else {
                [0.0; 3]
            };
            points.extend_from_slice(&p);
            valid.push(if ok { 1.0 } else { 0.0 });
        }
        let e = norm.extrinsic(&exts[ks[fi]]);
        let enc = extri_intri_to_pose_encoding(&e, &k_in, h, w);
        pose_enc.extend(enc.iter().map(|v| *v as f32));
    }
    jitter.apply(&mut images, s, hw);
    let mut motion = vec![0f32; s * hw * 3];
    let mut motion_valid = vec![0f32; s * hw];
    if phase == Phase::Motion {
        use rayon::prelude::*;
        let kq = ks[query];
        for (fi, f) in frames.iter().enumerate() {
            let out: Vec<([f32; 3], bool)> = src
                .par_iter()
                .enumerate()
                .map(|(j, &i)| {
                    if valid[fi * hw + j] == 0.0 {
                        return ([0.0; 3], false);
                    }
                    let (pq, vis) = scene.locate(&f.surfaces[i], kq);
                    let p0 = f.points[i];
                    let m = Vector3::new(
                        pq.x - p0[0] as f64,
                        pq.y - p0[1] as f64,
                        pq.z - p0[2] as f64,
                    );
                    let m = norm.vector(&[m.x as f32, m.y as f32, m.z as f32]);
                    (m, vis)
                })
                .collect();
            for (j, (m, vis)) in out.into_iter().enumerate() {
                let o = fi * hw + j;
                motion[3 * o..3 * o + 3].copy_from_slice(&m);
                motion_valid[o] = if vis { 1.0 } else { 0.0 };
            }
        }
    }
    Ok(Sample {
        frames: s,
        height: h,
        width: w,
        query,
        images,
        intrinsics: vec![k_in; s],
        pose_enc,
        depth,
        points,
        valid,
        motion,
        motion_valid,
        scene_seed: synth.seed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::project;

    #[test]
    fn crop_adjusts_intrinsics_consistently() {
        // The crop's intrinsics project a point to the output pixel that reads the source
        // pixel the point projects to (up to the nearest-neighbour rounding).
        let k = Matrix3::new(200.0, 0.0, 111.5, 0.0, 200.0, 83.5, 0.0, 0.0, 1.0);
        let c = Crop::centred(224, 168, 0.8, 0.6, 14);
        assert_eq!(c.out_w % 14, 0);
        assert_eq!(c.out_h % 14, 0);
        let ko = c.intrinsics(&k);
        let ext = nalgebra::Isometry3::identity();
        let p = Vector3::new(0.3, -0.2, 2.0);
        let (u, v, _) = project(&k, &ext, &p).unwrap();
        let (uo, vo, _) = project(&ko, &ext, &p).unwrap();
        let (xo, yo) = (uo.round() as usize, vo.round() as usize);
        let sx = c.src_x(xo) as f64;
        let sy = c.src_y(yo) as f64;
        let scale = c.cw as f64 / c.out_w as f64;
        assert!((sx - u).abs() <= scale + 0.5, "{sx} vs {u}");
        assert!((sy - v).abs() <= scale + 0.5, "{sy} vs {v}");
    }

    #[test]
    fn sample_is_deterministic_and_normalised() {
        let cfg = SampleConfig {
            width: 56,
            height: 42,
            max_frames: 3,
            ..Default::default()
        };
        let a = sample(7, 3, &cfg, Phase::Motion, 14).unwrap();
        let b = sample(7, 3, &cfg, Phase::Motion, 14).unwrap();
        assert_eq!(a.images, b.images);
        assert_eq!(a.motion, b.motion);
        assert!((2..=3).contains(&a.frames));
        assert!(a.query < a.frames);
        let hw = a.height * a.width;
        // Mean distance of the valid points is 1.
        let (mut sum, mut n) = (0f64, 0usize);
        for i in 0..a.frames * hw {
            if a.valid[i] > 0.0 {
                let p = &a.points[3 * i..3 * i + 3];
                sum += (p.iter().map(|v| (*v as f64).powi(2)).sum::<f64>()).sqrt();
                n += 1;
            }
        }
        assert!((sum / n as f64 - 1.0).abs() < 1e-3, "{}", sum / n as f64);
        // Frame 0's camera is the identity: translation 0, quaternion (0, 0, 0, 1).
        assert!(a.pose_enc[..3].iter().all(|v| v.abs() < 1e-5));
        assert!((a.pose_enc[6] - 1.0).abs() < 1e-5);
        // The query frame's motion to itself is zero.
        let q = a.query;
        for i in q * hw..(q + 1) * hw {
            assert!(a.motion[3 * i..3 * i + 3].iter().all(|v| v.abs() < 1e-4));
        }
        assert!(a.images.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn jitter_is_uniform_over_the_clip() {
        let mut img = vec![0.2f32, 0.4, 0.6, 0.2, 0.4, 0.6];
        // Two frames of one pixel each, identical: they stay identical.
        let j = Jitter {
            brightness: 1.1,
            contrast: 0.9,
            saturation: 1.2,
        };
        j.apply(&mut img, 2, 1);
        assert_eq!(img[..3], img[3..]);
    }
}
