//! Decoding `sensor_msgs/Image` and `CompressedImage` into packed RGB8.
//!
//! The model wants RGB, so everything is converted once here; bad input (unknown encoding, a
//! buffer shorter than `step × height`) is an error naming the value, which the replay counts as a
//! dropped frame instead of aborting.

use crate::msgs::sensor::{CompressedImage, Image};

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
    #[error("unsupported image encoding {0:?} (supported: rgb8, bgr8, rgba8, bgra8, mono8)")]
    UnsupportedEncoding(String),
    #[error("unsupported compressed image format {0:?} (supported: jpeg, png)")]
    UnsupportedFormat(String),
    #[error("empty image ({width}x{height})")]
    Empty { width: u32, height: u32 },
    #[error("image step {step} is shorter than a row of {width} pixels of {encoding}")]
    StepTooShort {
        step: u32,
        width: u32,
        encoding: String,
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
        }
    }
}

/// Decodes a raw image. `is_bigendian` is irrelevant for these 8-bit encodings.
pub fn decode_image(msg: &Image) -> Result<RgbFrame, DecodeError> {
    let (channels, order): (usize, [usize; 3]) = match msg.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8UC1" => (1, [0, 0, 0]),
        other => return Err(DecodeError::UnsupportedEncoding(other.to_string())),
    };
    let (w, h) = (msg.width as usize, msg.height as usize);
    if w == 0 || h == 0 {
        return Err(DecodeError::Empty {
            width: msg.width,
            height: msg.height,
        });
    }
    let step = msg.step as usize;
    if step < w * channels {
        return Err(DecodeError::StepTooShort {
            step: msg.step,
            width: msg.width,
            encoding: msg.encoding.clone(),
        });
    }
    // The last row only needs its pixels, not the full step (some drivers trim the padding).
    let need = step * (h - 1) + w * channels;
    if msg.data.len() < need {
        return Err(DecodeError::DataTooShort {
            len: msg.data.len(),
            height: msg.height,
            step: msg.step,
            need,
        });
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        let r = &msg.data[row * step..row * step + w * channels];
        for px in r.chunks_exact(channels) {
            data.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
        }
    }
    Ok(RgbFrame {
        width: msg.width,
        height: msg.height,
        data,
    })
}

/// Decodes a JPEG or PNG `CompressedImage`. The `format` field is free text (`jpeg`,
/// `rgb8; jpeg compressed bgr8`, `png`), so it is searched for the codec name; when it names
/// neither, the magic bytes decide. The colour order written after "compressed" describes the
/// original raw image; the codec itself always decodes to RGB.
pub fn decode_compressed(msg: &CompressedImage) -> Result<RgbFrame, DecodeError> {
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
    let img = ::image::load_from_memory_with_format(&msg.data, format).map_err(|source| {
        DecodeError::Compressed {
            format: msg.format.clone(),
            source,
        }
    })?;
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
            assert_eq!(decode_image(c).unwrap().data, want, "{}", c.encoding);
        }
        let m = decode_image(&img("mono8", 2, 1, 2, vec![7, 200])).unwrap();
        assert_eq!(m.data, vec![7, 7, 7, 200, 200, 200]);
    }

    #[test]
    fn row_padding_is_skipped() {
        let m = decode_image(&img("mono8", 1, 2, 4, vec![1, 0, 0, 0, 2])).unwrap();
        assert_eq!(m.data, vec![1, 1, 1, 2, 2, 2]);
    }

    #[test]
    fn bad_images_are_errors_with_the_value() {
        let e = decode_image(&img("16UC1", 1, 1, 2, vec![0, 0])).unwrap_err();
        assert!(matches!(e, DecodeError::UnsupportedEncoding(ref s) if s == "16UC1"));
        let e = decode_image(&img("rgb8", 2, 2, 6, vec![0; 11])).unwrap_err();
        assert!(e.to_string().contains("11 bytes"), "{e}");
        let e = decode_image(&img("rgb8", 2, 2, 5, vec![0; 12])).unwrap_err();
        assert!(e.to_string().contains("step 5"), "{e}");
        assert!(decode_image(&img("rgb8", 0, 2, 0, vec![])).is_err());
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
        assert_eq!(decode_compressed(&m).unwrap().data, src.as_raw().clone());
        // Format text without a codec name falls back to the magic bytes.
        let m = CompressedImage {
            format: String::new(),
            data: png,
            ..Default::default()
        };
        assert_eq!(decode_compressed(&m).unwrap().width, 4);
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
        let d = decode_compressed(&m).unwrap();
        assert_eq!((d.width, d.height), (4, 2));
        assert!((d.pixel(0, 0)[1] as i32 - 100).abs() < 12);
        let bad = CompressedImage {
            format: "jpeg".into(),
            data: vec![1, 2, 3],
            ..Default::default()
        };
        assert!(decode_compressed(&bad).is_err());
        let tiff = CompressedImage {
            format: "tiff".into(),
            data: vec![1],
            ..Default::default()
        };
        assert!(matches!(
            decode_compressed(&tiff),
            Err(DecodeError::UnsupportedFormat(_))
        ));
    }
}
