//! Decoding `sensor_msgs/Image` and `CompressedImage` into packed RGB8.
//!
//! The model wants RGB, so everything is converted once here (the raw encodings and their
//! conversions are in [`super::encoding`]); bad input (unknown encoding, a step shorter than a
//! row, a buffer shorter than its rows, a size outside the model's [`ImageLimits`]) is an error
//! naming the value, which the replay and the node count as a dropped frame instead of aborting.
//! The limits are checked on the header fields before any pixel buffer is allocated.

use super::encoding::{Encoding, SUPPORTED};
use super::limits::ImageLimits;
use super::rectify::CameraInfoError;
use crate::msgs::sensor::{CompressedImage, Image};
use std::io::Cursor;

/// A packed RGB8 image (row-major, 3 bytes per pixel, no row padding).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbFrame {
    /// The pixel at (x, y).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// Why an image message could not be turned into an [`RgbFrame`]. The one decode error of the
/// node and the replay: both count dropped images by [`cause`](Self::cause), so a bad message is
/// reported under the same key whichever path read it.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The serialized message itself is malformed (bad CDR), so not even its header is known.
    #[error("undecodable image message: {0}")]
    Message(String),
    #[error("unsupported image encoding {0:?} (supported: {list})", list = SUPPORTED)]
    UnsupportedEncoding(String),
    #[error("unsupported compressed image format {0:?} (supported: jpeg, png)")]
    UnsupportedFormat(String),
    #[error("empty image ({width}x{height})")]
    Empty { width: u32, height: u32 },
    #[error(
        "image step {step} is shorter than a row of {width} pixels of {encoding} ({row} bytes)"
    )]
    StepTooShort {
        step: u32,
        width: u32,
        encoding: String,
        row: u64,
    },
    #[error("image data has {len} bytes, {height} rows of step {step} need {need}")]
    DataTooShort {
        len: usize,
        height: u32,
        step: u32,
        need: usize,
    },
    #[error("cannot decode {format} image: {source}")]
    Compressed {
        format: String,
        source: ::image::ImageError,
    },
    /// Over a size limit of [`ImageLimits`]; `what` names the dimension.
    #[error("image {width}x{height} is too large: {what} {value} exceeds the limit {limit}")]
    TooLarge {
        width: u32,
        height: u32,
        what: &'static str,
        value: u64,
        limit: u64,
    },
    #[error("image message data of {len} bytes exceeds the limit of {limit} bytes")]
    MessageTooLarge { len: usize, limit: u64 },
    #[error(
        "image {width}x{height} is too small: it needs {upscale:.1}x upscaling to the model \
         width {model_width} (limit {limit}x)"
    )]
    TooSmall {
        width: u32,
        height: u32,
        upscale: f64,
        model_width: u32,
        limit: u64,
    },
    #[error("image {width}x{height} aspect ratio out of range: {detail}")]
    AspectRatio {
        width: u32,
        height: u32,
        detail: String,
    },
    /// The paired CameraInfo cannot describe the image (see [`CameraInfoError`]).
    #[error(transparent)]
    Camera(#[from] CameraInfoError),
}

impl DecodeError {
    /// A short stable key for drop counters and diagnostics (the message itself carries the
    /// offending value).
    pub fn cause(&self) -> &'static str {
        match self {
            DecodeError::Message(_) => "undecodable image message",
            DecodeError::UnsupportedEncoding(_) => "unsupported image encoding",
            DecodeError::UnsupportedFormat(_) => "unsupported compressed format",
            DecodeError::Empty { .. } => "empty image",
            DecodeError::StepTooShort { .. } => "image step too short",
            DecodeError::DataTooShort { .. } => "image data too short",
            DecodeError::Compressed { .. } => "undecodable compressed image",
            DecodeError::TooLarge { .. } | DecodeError::MessageTooLarge { .. } => "image too large",
            DecodeError::TooSmall { .. } => "image too small",
            DecodeError::AspectRatio { .. } => "image aspect ratio out of range",
            DecodeError::Camera(e) => e.cause(),
        }
    }
}

/// Decodes a raw image within `limits`, in any of the encodings of [`super::encoding`].
pub fn decode_image(msg: &Image, limits: &ImageLimits) -> Result<RgbFrame, DecodeError> {
    let encoding = Encoding::from_name(&msg.encoding)
        .ok_or_else(|| DecodeError::UnsupportedEncoding(msg.encoding.clone()))?;
    limits.check(msg.width, msg.height)?;
    limits.check_bytes(msg.data.len())?;
    let row = encoding.row_bytes(msg.width);
    if (msg.step as u64) < row {
        return Err(DecodeError::StepTooShort {
            step: msg.step,
            width: msg.width,
            encoding: msg.encoding.clone(),
            row,
        });
    }
    // The last row only needs its pixels, not the full step (some drivers trim the padding).
    let need = encoding.data_bytes(msg.width, msg.height, msg.step);
    if (msg.data.len() as u64) < need {
        return Err(DecodeError::DataTooShort {
            len: msg.data.len(),
            height: msg.height,
            step: msg.step,
            need: usize::try_from(need).unwrap_or(usize::MAX),
        });
    }
    let data = encoding.to_rgb(
        &msg.data,
        msg.width,
        msg.height,
        msg.step,
        msg.is_bigendian != 0,
    );
    Ok(RgbFrame {
        width: msg.width,
        height: msg.height,
        data,
    })
}

/// Decodes a JPEG or PNG `CompressedImage`. The `format` field is free text (`jpeg`,
/// `rgb8; jpeg compressed bgr8`, `png`), so it is searched for the codec name; when it names
/// neither, the magic bytes decide. The size is read from the codec header and checked against
/// `limits` before decoding. The colour order written after "compressed" describes the
/// original raw image; the codec itself always decodes to RGB.
pub fn decode_compressed(
    msg: &CompressedImage,
    limits: &ImageLimits,
) -> Result<RgbFrame, DecodeError> {
    let f = msg.format.to_ascii_lowercase();
    let format = if f.contains("jpeg") || f.contains("jpg") {
        ::image::ImageFormat::Jpeg
    } else if f.contains("png") {
        ::image::ImageFormat::Png
    } else if f.is_empty() || f.contains("compressed") {
        match msg.data.as_slice() {
            [0xff, 0xd8, ..] => ::image::ImageFormat::Jpeg,
            [0x89, b'P', b'N', b'G', ..] => ::image::ImageFormat::Png,
            _ => return Err(DecodeError::UnsupportedFormat(msg.format.clone())),
        }
    } else {
        return Err(DecodeError::UnsupportedFormat(msg.format.clone()));
    };
    let bad = |source| DecodeError::Compressed {
        format: msg.format.clone(),
        source,
    };
    limits.check_bytes(msg.data.len())?;
    let (w, h) = ::image::ImageReader::with_format(Cursor::new(&msg.data), format)
        .into_dimensions()
        .map_err(bad)?;
    limits.check(w, h)?;
    // Second guard: the decoder itself refuses to allocate past the limits, should its header
    // parsing and its decoding ever disagree.
    let mut reader = ::image::ImageReader::with_format(Cursor::new(&msg.data), format);
    let mut decode_limits = ::image::Limits::default();
    decode_limits.max_image_width = Some(limits.max_width);
    decode_limits.max_image_height = Some(limits.max_height);
    decode_limits.max_alloc = Some(limits.max_decode_alloc());
    reader.limits(decode_limits);
    let img = reader.decode().map_err(bad)?;
    let rgb = img.to_rgb8();
    if rgb.width() == 0 || rgb.height() == 0 {
        return Err(DecodeError::Empty {
            width: rgb.width(),
            height: rgb.height(),
        });
    }
    Ok(RgbFrame {
        width: rgb.width(),
        height: rgb.height(),
        data: rgb.into_raw(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Limits that let the tests' few-pixel images through.
    const ANY: ImageLimits = ImageLimits {
        model_width: 1000,
        crop_height: 100_000,
        min_width: 1,
        max_width: u32::MAX,
        max_height: u32::MAX,
        max_pixels: u64::MAX,
        max_bytes: u64::MAX,
    };

    fn img(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            encoding: encoding.into(),
            width: w,
            height: h,
            step,
            data,
            ..Default::default()
        }
    }

    #[test]
    fn all_raw_encodings_give_the_same_rgb() {
        // 2x1: red, blue.
        let want = vec![255, 0, 0, 0, 0, 255];
        let cases = [
            img("rgb8", 2, 1, 6, vec![255, 0, 0, 0, 0, 255]),
            img("bgr8", 2, 1, 6, vec![0, 0, 255, 255, 0, 0]),
            img("rgba8", 2, 1, 8, vec![255, 0, 0, 9, 0, 0, 255, 9]),
            img("bgra8", 2, 1, 8, vec![0, 0, 255, 9, 255, 0, 0, 9]),
        ];
        for c in &cases {
            assert_eq!(decode_image(c, &ANY).unwrap().data, want, "{}", c.encoding);
        }
        let m = decode_image(&img("mono8", 2, 1, 2, vec![7, 200]), &ANY).unwrap();
        assert_eq!(m.data, vec![7, 7, 7, 200, 200, 200]);
    }

    #[test]
    fn row_padding_is_skipped() {
        let m = decode_image(&img("mono8", 1, 2, 4, vec![1, 0, 0, 0, 2]), &ANY).unwrap();
        assert_eq!(m.data, vec![1, 1, 1, 2, 2, 2]);
    }

    #[test]
    fn bad_images_are_errors_with_the_value() {
        let e = decode_image(&img("16UC1", 1, 1, 2, vec![0, 0]), &ANY).unwrap_err();
        assert!(matches!(e, DecodeError::UnsupportedEncoding(ref s) if s == "16UC1"));
        let e = decode_image(&img("rgb8", 2, 2, 6, vec![0; 11]), &ANY).unwrap_err();
        assert!(e.to_string().contains("11 bytes"), "{e}");
        let e = decode_image(&img("rgb8", 2, 2, 5, vec![0; 12]), &ANY).unwrap_err();
        assert!(e.to_string().contains("step 5"), "{e}");
        assert!(decode_image(&img("rgb8", 0, 2, 0, vec![]), &ANY).is_err());
        // A zero step, and a 4:2:2 row of odd width that lacks its last macropixel.
        let e = decode_image(&img("mono16", 2, 2, 0, vec![0; 8]), &ANY).unwrap_err();
        assert_eq!(e.cause(), "image step too short");
        assert!(
            e.to_string().contains("step 0") && e.to_string().contains("(4 bytes)"),
            "{e}"
        );
        let e = decode_image(&img("yuv422", 3, 1, 6, vec![0; 8]), &ANY).unwrap_err();
        assert!(
            e.to_string().contains("step 6") && e.to_string().contains("(8 bytes)"),
            "{e}"
        );
        // nv21 needs 1.5 planes: 2x2 with step 2 is 6 bytes.
        let e = decode_image(&img("nv21", 2, 2, 2, vec![0; 5]), &ANY).unwrap_err();
        assert!(e.to_string().contains("need 6"), "{e}");
        assert!(decode_image(&img("nv21", 2, 2, 2, vec![0; 6]), &ANY).is_ok());
        let e = decode_image(&img("bgra16", 1, 1, 8, vec![0; 8]), &ANY).unwrap_err();
        assert!(
            e.to_string().contains("\"bgra16\"") && e.to_string().contains("nv24"),
            "{e}"
        );
    }

    #[test]
    fn png_and_jpeg_decode() {
        let mut src = ::image::RgbImage::new(4, 2);
        for (x, _, p) in src.enumerate_pixels_mut() {
            *p = ::image::Rgb([x as u8 * 60, 100, 20]);
        }
        let mut png = Vec::new();
        src.write_to(
            &mut std::io::Cursor::new(&mut png),
            ::image::ImageFormat::Png,
        )
        .unwrap();
        let m = CompressedImage {
            format: "png".into(),
            data: png.clone(),
            ..Default::default()
        };
        assert_eq!(
            decode_compressed(&m, &ANY).unwrap().data,
            src.as_raw().clone()
        );
        // Format text without a codec name falls back to the magic bytes.
        let m = CompressedImage {
            format: String::new(),
            data: png,
            ..Default::default()
        };
        assert_eq!(decode_compressed(&m, &ANY).unwrap().width, 4);
        let mut jpg = Vec::new();
        src.write_to(
            &mut std::io::Cursor::new(&mut jpg),
            ::image::ImageFormat::Jpeg,
        )
        .unwrap();
        let m = CompressedImage {
            format: "rgb8; jpeg compressed bgr8".into(),
            data: jpg,
            ..Default::default()
        };
        let d = decode_compressed(&m, &ANY).unwrap();
        assert_eq!((d.width, d.height), (4, 2));
        assert!((d.pixel(0, 0)[1] as i32 - 100).abs() < 12);
        let bad = CompressedImage {
            format: "jpeg".into(),
            data: vec![1, 2, 3],
            ..Default::default()
        };
        assert!(decode_compressed(&bad, &ANY).is_err());
        let tiff = CompressedImage {
            format: "tiff".into(),
            data: vec![1],
            ..Default::default()
        };
        assert!(matches!(
            decode_compressed(&tiff, &ANY),
            Err(DecodeError::UnsupportedFormat(_))
        ));
    }
}
