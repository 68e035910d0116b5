//! Size limits of an input image, derived from the model input it will be preprocessed to.
//!
//! Every image message, raw or compressed, is checked against them from its header alone
//! (the raw `width`/`height`/`step` fields, the PNG/JPEG header) before any pixel buffer is
//! allocated, so a few-kilobyte message cannot claim gigabytes. The rules, for a model input
//! width `W` and a largest model input height `Hc` (the engine's `max_height`, rounded down to
//! a multiple of the patch size); the preprocessing scales the image by `s = W / w` and then
//! crops its height to at most `Hc`:
//!
//! - **scale**: `1/16 ≤ s ≤ 8`. More than 8x upscaling invents the model input from a handful
//!   of pixels; more than 16x downscaling throws away almost everything that was decoded. So
//!   `ceil(W / 8) ≤ w ≤ 16·W`.
//! - **tall**: the scaled height `round(h·s)` is at most `8·Hc`, i.e. the model sees at least
//!   1/8 of the image's rows.
//! - **wide**: the scaled height is at least one patch (14 rows), or there is no model input.
//! - **pixels**: `w·h ≤ 256·W·Hc` (16x downscaling of a full-height model input, both ways).
//! - **height**: `h ≤ 128·Hc` (the tall rule at the widest width: `16·W · 8·Hc / W`).
//! - **bytes**: the message data is at most `6·max_pixels + 64·max_height` (the widest
//!   encoding, rgb16, plus row padding up to 64 bytes a row).
//!
//! For VGGT (`W = Hc = 518`) that is widths 65..=8288, heights up to 66304, 68.7 Mpx, 412 MB.
//! The memory bound these give for one message is in `docs/architecture.md` ("Input limits").

use super::image::DecodeError;
use super::preprocess::PATCH;

/// Most upscaling from the image width to the model width.
pub const MAX_UPSCALE: u64 = 8;
/// Most downscaling from the image width to the model width.
pub const MAX_DOWNSCALE: u64 = 16;
/// The model sees at least `1 / MIN_COVERAGE` of an image's rows.
pub const MIN_COVERAGE: u64 = 8;
/// Row padding allowed per row of a raw image, beyond the pixels of its widest encoding.
pub const ROW_PADDING: u64 = 64;
/// Bytes per pixel of the widest raw encoding (rgb16, bgr16).
pub const MAX_BYTES_PER_PIXEL: u64 = 6;
/// Bytes per pixel of the largest buffer a PNG/JPEG decoder may produce (16-bit RGBA).
pub const MAX_DECODED_BYTES_PER_PIXEL: u64 = 8;

/// The limits of one model input size; see the module documentation for the rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLimits {
    /// Model input width W.
    pub model_width: u32,
    /// Largest model input height Hc (a multiple of the patch size).
    pub crop_height: u32,
    pub min_width: u32,
    pub max_width: u32,
    pub max_height: u32,
    pub max_pixels: u64,
    /// Largest `data` of a message, raw or compressed.
    pub max_bytes: u64,
}

impl Default for ImageLimits {
    /// VGGT's input: 518 wide, at most 518 high.
    fn default() -> Self {
        ImageLimits::for_model(518, 518)
    }
}

impl ImageLimits {
    /// The limits for a model input `input_width` wide and at most `max_height` high. Sizes
    /// under one patch are taken as one patch, so the limits are always usable (the engine
    /// refuses such a model itself).
    pub fn for_model(input_width: usize, max_height: usize) -> Self {
        let patch = PATCH as u64;
        let w = (input_width as u64).clamp(patch, u32::MAX as u64 / MAX_DOWNSCALE);
        let hc = ((max_height as u64 / patch) * patch).clamp(patch, u32::MAX as u64 / 128);
        let max_width = MAX_DOWNSCALE * w;
        let max_height = MAX_DOWNSCALE * MIN_COVERAGE * hc;
        let max_pixels = MAX_DOWNSCALE * MAX_DOWNSCALE * w * hc;
        ImageLimits {
            model_width: w as u32,
            crop_height: hc as u32,
            min_width: w.div_ceil(MAX_UPSCALE) as u32,
            max_width: max_width as u32,
            max_height: max_height as u32,
            max_pixels,
            max_bytes: MAX_BYTES_PER_PIXEL * max_pixels + ROW_PADDING * max_height,
        }
    }

    /// The largest buffer a PNG/JPEG decoder may allocate for an image within the limits.
    pub fn max_decode_alloc(&self) -> u64 {
        self.max_pixels.saturating_mul(MAX_DECODED_BYTES_PER_PIXEL)
    }

    /// Checks the length of a message's data.
    pub fn check_bytes(&self, len: usize) -> Result<(), DecodeError> {
        if len as u64 > self.max_bytes {
            return Err(DecodeError::MessageTooLarge {
                len,
                limit: self.max_bytes,
            });
        }
        Ok(())
    }

    /// Checks an image's dimensions (from its header) against every rule.
    pub fn check(&self, width: u32, height: u32) -> Result<(), DecodeError> {
        if width == 0 || height == 0 {
            return Err(DecodeError::Empty { width, height });
        }
        let too_large = |what: &'static str, value: u64, limit: u64| DecodeError::TooLarge {
            width,
            height,
            what,
            value,
            limit,
        };
        if width > self.max_width {
            return Err(too_large("width", width as u64, self.max_width as u64));
        }
        if height > self.max_height {
            return Err(too_large("height", height as u64, self.max_height as u64));
        }
        let pixels = width as u64 * height as u64;
        if pixels > self.max_pixels {
            return Err(too_large("pixel count", pixels, self.max_pixels));
        }
        if width < self.min_width {
            return Err(DecodeError::TooSmall {
                width,
                height,
                upscale: self.model_width as f64 / width as f64,
                model_width: self.model_width,
                limit: MAX_UPSCALE,
            });
        }
        // Computed as the preprocessing does, so an image passing here has a model input.
        let scaled = (height as f64 * self.model_width as f64 / width as f64).round() as u64;
        let most = MIN_COVERAGE * self.crop_height as u64;
        if scaled > most {
            return Err(DecodeError::AspectRatio {
                width,
                height,
                detail: format!(
                    "scaled to width {} it is {scaled} rows high, over {most} \
                     ({MIN_COVERAGE}x the {}-row model input, which would see under 1/{MIN_COVERAGE} of it)",
                    self.model_width, self.crop_height
                ),
            });
        }
        if scaled < PATCH as u64 {
            return Err(DecodeError::AspectRatio {
                width,
                height,
                detail: format!(
                    "scaled to width {} it is {scaled} rows high, under one {PATCH}-row patch",
                    self.model_width
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::preprocess::input_size;

    #[test]
    fn vggt_limits_follow_the_documented_rules() {
        let l = ImageLimits::for_model(518, 518);
        assert_eq!(l, ImageLimits::default());
        assert_eq!((l.min_width, l.max_width, l.max_height), (65, 8288, 66304));
        assert_eq!(l.max_pixels, 8288 * 8288);
        assert_eq!(l.max_bytes, 6 * 8288 * 8288 + 64 * 66304);
        // A max height that is not a multiple of 14 is rounded down like the crop.
        assert_eq!(ImageLimits::for_model(518, 520).crop_height, 518);
    }

    #[test]
    fn common_cameras_pass() {
        let l = ImageLimits::default();
        for (w, h) in [
            (640, 480),
            (1920, 1080),
            (3840, 2160),
            (7680, 4320),
            (480, 640),
            (1280, 40),
        ] {
            assert!(l.check(w, h).is_ok(), "{w}x{h}: {:?}", l.check(w, h));
        }
    }

    #[test]
    fn each_rule_refuses_with_its_cause_and_the_value() {
        let l = ImageLimits::for_model(224, 518);
        let cases: [(u32, u32, &str, &str); 8] = [
            (1, 100_000, "image too large", "height 100000"),
            (1, 200_000, "image too large", "height 200000"),
            (60_000, 60_000, "image too large", "width 60000"),
            (3584, 66304, "image too large", "pixel count 237633536"),
            (1, 20_000, "image too small", "224.0x upscaling"),
            (27, 27, "image too small", "limit 8x"),
            (100, 20_000, "image aspect ratio out of range", "44800 rows"),
            (3000, 100, "image aspect ratio out of range", "7 rows high"),
        ];
        for (w, h, cause, text) in cases {
            let e = l.check(w, h).unwrap_err();
            assert_eq!(e.cause(), cause, "{w}x{h}: {e}");
            let msg = e.to_string();
            assert!(msg.contains(text), "{w}x{h}: {msg}");
            assert!(msg.contains(&format!("{w}x{h}")), "{msg}");
        }
        assert!(matches!(l.check(0, 5), Err(DecodeError::Empty { .. })));
        let e = l.check_bytes(l.max_bytes as usize + 1).unwrap_err();
        assert_eq!(e.cause(), "image too large");
        assert!(e.to_string().contains(&l.max_bytes.to_string()), "{e}");
        assert!(l.check_bytes(l.max_bytes as usize).is_ok());
    }

    #[test]
    fn an_image_within_the_limits_has_a_model_input() {
        // The boundary of every rule, on both sides, agrees with the preprocessing's sizes.
        for (mw, mh) in [(518usize, 518usize), (224, 518), (28, 518), (70, 42)] {
            let l = ImageLimits::for_model(mw, mh);
            for w in [l.min_width, l.min_width + 1, 640, l.max_width] {
                for h in [1u32, 7, 8, 13, 14, 15, 100, 480, 5000, 60_000] {
                    if l.check(w, h).is_ok() {
                        let (resized, crop) = input_size(w, h, mw, mh).unwrap();
                        assert!(crop >= PATCH && resized as u64 <= 8 * l.crop_height as u64);
                    }
                }
            }
        }
    }
}
