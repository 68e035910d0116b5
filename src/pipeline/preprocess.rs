//! Resize and crop to the model input, with the intrinsics moved along.
//!
//! VGGT's "crop" preprocessing: scale the image to the model width W keeping the aspect ratio,
//! then centre-crop the height to a multiple of 14 (the patch size), at most `max_height`. The
//! intrinsic embedding of DePT3R reads the intrinsics of exactly this model input, so they are
//! transformed with the same scale and crop (pixel-centre convention: a pixel's centre at integer
//! coordinates, so `c' = (c + 0.5)·s − 0.5`).

use super::image::RgbFrame;
use anyhow::{bail, Context};

/// Patch size of the ViT; the model input height and width must be multiples of it.
pub const PATCH: usize = 14;

/// One frame at the model input size.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocessed {
    /// `[3, H, W]` RGB in [0, 1].
    pub chw: Vec<f32>,
    /// `[H, W, 3]` RGB8 of the same pixels (colours of the output clouds). Shared, so the
    /// outputs of a run colour their clouds from the window's frame without a copy.
    pub rgb: std::sync::Arc<[u8]>,
    pub width: usize,
    pub height: usize,
    /// Intrinsics in model-input pixels.
    pub k: [[f64; 3]; 3],
    /// Horizontal and vertical scale from input pixels to resized pixels.
    pub scale: (f64, f64),
    /// Rows removed at the top by the centre crop (in resized pixels).
    pub crop_top: usize,
}

impl Preprocessed {
    /// Maps a model-input pixel back to the input image's pixel coordinates.
    pub fn to_input_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        (
            (u + 0.5) / self.scale.0 - 0.5,
            (v + self.crop_top as f64 + 0.5) / self.scale.1 - 0.5,
        )
    }
}

/// The resized height and the cropped (model input) height for an input of `w × h`.
pub fn input_size(
    w: u32,
    h: u32,
    model_width: usize,
    max_height: usize,
) -> anyhow::Result<(usize, usize)> {
    if model_width == 0 || !model_width.is_multiple_of(PATCH) {
        bail!("model input width {model_width} is not a positive multiple of {PATCH}");
    }
    if w == 0 || h == 0 {
        bail!("cannot preprocess an empty {w}x{h} image");
    }
    let resized_h = ((h as f64 * model_width as f64 / w as f64).round() as usize).max(1);
    let crop_h = (resized_h / PATCH * PATCH).min(max_height / PATCH * PATCH);
    if crop_h == 0 {
        bail!(
            "a {w}x{h} image scaled to width {model_width} is {resized_h} rows high, fewer than one {PATCH}-pixel patch"
        );
    }
    Ok((resized_h, crop_h))
}

/// Antialiased bilinear (triangle-filter) resize of the rows `top .. top + rows` (fractional,
/// in source pixels) of packed RGB8 to `to`. fast_image_resize's SIMD convolution: the image
/// crate's generic Triangle filter took 8 ms for 640x480 to 70 wide, most of the node's
/// per-window overhead. Resizing the crop box directly allocates only the output, however tall
/// the source: the rows outside the box are never scaled.
fn resize_rows_rgb8(
    src: &[u8],
    from: (u32, u32),
    (top, rows): (f64, f64),
    to: (u32, u32),
) -> anyhow::Result<Vec<u8>> {
    use fast_image_resize as fr;
    let src = fr::images::ImageRef::new(from.0, from.1, src, fr::PixelType::U8x3)
        .with_context(|| format!("{}x{} RGB8 source image", from.0, from.1))?;
    let mut dst = fr::images::Image::new(to.0, to.1, fr::PixelType::U8x3);
    let options = fr::ResizeOptions::new()
        .resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear))
        .crop(0.0, top, from.0 as f64, rows);
    fr::Resizer::new()
        .resize(&src, &mut dst, &options)
        .with_context(|| {
            format!(
                "resizing rows {top}..{} of {}x{} to {}x{}",
                top + rows,
                from.0,
                from.1,
                to.0,
                to.1
            )
        })?;
    Ok(dst.into_vec())
}

/// Resizes (antialiased bilinear) and centre-crops `frame`, adjusting the intrinsics `k`.
///
/// The crop is taken first, as the box of source rows that the centre crop of the resized
/// image covers, and only that box is resized: the result is the resize-then-crop of the VGGT
/// rule (same sampling positions, same filter scale) without the full-height intermediate.
pub fn preprocess(
    frame: &RgbFrame,
    k: &[[f64; 3]; 3],
    model_width: usize,
    max_height: usize,
) -> anyhow::Result<Preprocessed> {
    let (resized_h, crop_h) = input_size(frame.width, frame.height, model_width, max_height)?;
    let needed = frame.width as usize * frame.height as usize * 3;
    if frame.data.len() < needed {
        bail!(
            "RGB buffer of {} bytes does not hold {}x{} pixels ({needed} bytes)",
            frame.data.len(),
            frame.width,
            frame.height
        );
    }
    let src = &frame.data[..needed];
    let top = (resized_h - crop_h) / 2;
    let row = model_width * 3;
    let sy = resized_h as f64 / frame.height as f64;
    let rgb: std::sync::Arc<[u8]> =
        if frame.width as usize == model_width && frame.height as usize == resized_h {
            src[top * row..(top + crop_h) * row].into()
        } else {
            // Clamped: rounding must not put the box's bottom past the last row.
            let box_top = top as f64 / sy;
            let box_rows = (crop_h as f64 / sy).min(frame.height as f64 - box_top);
            resize_rows_rgb8(
                src,
                (frame.width, frame.height),
                (box_top, box_rows),
                (model_width as u32, crop_h as u32),
            )?
            .into()
        };
    let plane = crop_h * model_width;
    let mut chw = vec![0f32; 3 * plane];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * plane + i] = px[c] as f32 / 255.0;
        }
    }
    let sx = model_width as f64 / frame.width as f64;
    let mut k2 = *k;
    k2[0][0] = k[0][0] * sx;
    k2[0][1] = k[0][1] * sx;
    k2[0][2] = (k[0][2] + 0.5) * sx - 0.5;
    k2[1][1] = k[1][1] * sy;
    k2[1][2] = (k[1][2] + 0.5) * sy - 0.5 - top as f64;
    Ok(Preprocessed {
        chw,
        rgb,
        width: model_width,
        height: crop_h,
        k: k2,
        scale: (sx, sy),
        crop_top: top,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32) -> RgbFrame {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[(x % 256) as u8, (y % 256) as u8, 7]);
            }
        }
        RgbFrame {
            width: w,
            height: h,
            data,
        }
    }

    fn k(fx: f64, cx: f64, cy: f64) -> [[f64; 3]; 3] {
        [[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]]
    }

    #[test]
    fn sizes_follow_the_vggt_crop_rule() {
        assert_eq!(input_size(640, 480, 518, 518).unwrap(), (389, 378));
        assert_eq!(input_size(1920, 1080, 518, 518).unwrap(), (291, 280));
        // Portrait: capped at max_height.
        assert_eq!(input_size(480, 640, 518, 518).unwrap(), (691, 518));
        assert!(input_size(640, 480, 500, 518).is_err());
        assert!(input_size(1000, 10, 14, 518).is_err());
    }

    #[test]
    fn principal_point_stays_on_the_same_scene_point() {
        // A camera whose principal point is the image centre keeps it at the centre of the
        // cropped model input; the focal length scales with the width.
        let f = frame(640, 480);
        let p = preprocess(&f, &k(500.0, 319.5, 239.5), 518, 518).unwrap();
        assert_eq!((p.width, p.height), (518, 378));
        assert!((p.k[0][2] - 258.5).abs() < 1e-9, "{:?}", p.k);
        assert!((p.k[1][2] - 188.5).abs() < 0.6, "{:?}", p.k);
        assert!((p.k[0][0] - 500.0 * 518.0 / 640.0).abs() < 1e-9);
        let (u, v) = p.to_input_pixel(p.k[0][2], p.k[1][2]);
        assert!(
            (u - 319.5).abs() < 1e-9 && (v - 239.5).abs() < 1e-9,
            "{u} {v}"
        );
    }

    #[test]
    fn identity_size_keeps_pixels_and_normalises() {
        let f = frame(28, 28);
        let p = preprocess(&f, &k(10.0, 13.5, 13.5), 28, 518).unwrap();
        assert_eq!(&p.rgb[..], &f.data[..]);
        assert_eq!(p.chw.len(), 3 * 28 * 28);
        assert!((p.chw[5] - 5.0 / 255.0).abs() < 1e-7);
        assert!((p.chw[2 * 784] - 7.0 / 255.0).abs() < 1e-7);
        assert_eq!(p.k, k(10.0, 13.5, 13.5));
    }

    #[test]
    fn downscale_is_antialiased_and_keeps_a_ramp_in_place() {
        // Red is a horizontal ramp 0..=213 over 640 columns; a symmetric filter maps it to the
        // ramp's value at each output pixel's centre (interior columns, away from the clamped
        // borders), and a constant channel stays constant.
        let (w, h) = (640u32, 480u32);
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for _y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[(x / 3) as u8, 200, 7]);
            }
        }
        let f = RgbFrame {
            width: w,
            height: h,
            data,
        };
        let p = preprocess(&f, &k(500.0, 319.5, 239.5), 70, 518).unwrap();
        assert_eq!((p.width, p.height), (70, 42));
        for y in 0..p.height {
            for x in 2..p.width - 2 {
                let px = &p.rgb[(y * p.width + x) * 3..][..3];
                let centre = (x as f64 + 0.5) * 640.0 / 70.0 - 0.5;
                let ramp = centre / 3.0 - 1.0 / 3.0; // mean of floor(x/3) around the centre
                assert!(
                    (px[0] as f64 - ramp).abs() <= 1.0,
                    "{x},{y}: {} vs {ramp}",
                    px[0]
                );
                assert_eq!(&px[1..], &[200, 7], "{x},{y}");
            }
        }
    }

    /// The previous preprocessing: the whole image resized to the model width, then cropped.
    fn resize_then_crop(f: &RgbFrame, model_width: usize, max_height: usize) -> Vec<u8> {
        use fast_image_resize as fr;
        let (resized_h, crop_h) = input_size(f.width, f.height, model_width, max_height).unwrap();
        let src =
            fr::images::ImageRef::new(f.width, f.height, &f.data, fr::PixelType::U8x3).unwrap();
        let mut dst =
            fr::images::Image::new(model_width as u32, resized_h as u32, fr::PixelType::U8x3);
        let options = fr::ResizeOptions::new()
            .resize_alg(fr::ResizeAlg::Convolution(fr::FilterType::Bilinear));
        fr::Resizer::new().resize(&src, &mut dst, &options).unwrap();
        let top = (resized_h - crop_h) / 2;
        let row = model_width * 3;
        dst.into_vec()[top * row..(top + crop_h) * row].to_vec()
    }

    /// A textured image: every pixel differs from its neighbours, so a shifted or rescaled
    /// crop would differ by far more than one grey level.
    fn textured(w: u32, h: u32) -> RgbFrame {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[
                    ((x * 7 + y * 3) % 256) as u8,
                    ((x * x + y * 13) % 251) as u8,
                    ((y * y / 3 + x) % 256) as u8,
                ]);
            }
        }
        RgbFrame {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn crop_then_resize_equals_resize_then_crop() {
        for (w, h, mw, mh) in [
            (640u32, 480u32, 518usize, 518usize),
            (640, 480, 224, 518),
            (480, 640, 518, 518),
            (480, 640, 70, 42),
            (100, 3000, 224, 518),
        ] {
            let f = textured(w, h);
            let p = preprocess(&f, &k(500.0, 319.5, 239.5), mw, mh).unwrap();
            let want = resize_then_crop(&f, mw, mh);
            assert_eq!(p.rgb.len(), want.len(), "{w}x{h} -> {mw}");
            let worst = p
                .rgb
                .iter()
                .zip(&want)
                .map(|(a, b)| (*a as i32 - *b as i32).abs())
                .max()
                .unwrap();
            assert!(worst <= 1, "{w}x{h} -> {mw}x{}: off by {worst}", p.height);
        }
    }

    #[test]
    fn short_buffer_is_an_error_not_a_panic() {
        let mut f = frame(64, 48);
        f.data.truncate(100);
        let e = preprocess(&f, &k(50.0, 31.5, 23.5), 28, 518).unwrap_err();
        assert!(e.to_string().contains("100 bytes"), "{e}");
    }
}
