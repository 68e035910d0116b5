//! One function per fuzz target: each takes arbitrary bytes and must return (any error is
//! fine) without panicking, aborting or hanging. Shared by the stable harness
//! (tests/fuzz_inputs.rs) and the cargo-fuzz targets (fuzz/fuzz_targets/), so both exercise
//! the same code. docs/fuzzing.md says how to run them.

#![allow(dead_code)]

use std::io::Write;

use dept3r::msgs::from_cdr;
use dept3r::msgs::sensor::{CameraInfo, CompressedImage, Image};
use dept3r::pipeline::image::{decode_compressed, decode_image, RgbFrame};
use dept3r::pipeline::limits::ImageLimits;

/// The limits of the largest model input (518 wide, 518 high), which admit the largest
/// images: what a node running VGGT-1B accepts from a peer.
fn limits() -> ImageLimits {
    ImageLimits::for_model(518, 518)
}

/// A fuzz target: arbitrary bytes in, nothing out.
pub type Target = fn(&[u8]);

/// The targets by name, as the harness and docs/fuzzing.md list them.
pub const TARGETS: &[(&str, Target)] = &[
    ("bag", bag),
    ("cdr", cdr),
    ("image", image),
    ("compressed", compressed),
    ("preprocess", preprocess),
    ("config", config),
    ("checkpoint", checkpoint),
];

/// The bytes as an MCAP file, read to the end (or the first error).
pub fn bag(data: &[u8]) {
    let Ok(mut f) = tempfile::Builder::new().suffix(".mcap").tempfile() else {
        return;
    };
    if f.write_all(data).and_then(|_| f.flush()).is_err() {
        return;
    }
    let Ok(mut reader) = dept3r::bag::BagReader::open(f.path(), 1 << 20) else {
        return;
    };
    // A reader that returns messages forever on a finite file is a bug too: each message
    // consumes at least one record header, so more messages than bytes cannot be right.
    for _ in 0..=data.len() {
        match reader.next_message() {
            Ok(Some(m)) => {
                // What the replay does with a message: decode it by its schema.
                let schema = m.channel.schema.as_ref().map(|s| s.name.as_str());
                match schema {
                    Some("sensor_msgs/msg/Image") => {
                        if let Ok(img) = from_cdr::<Image>(&m.data) {
                            let _ = decode_image(&img, &limits());
                        }
                    }
                    Some("sensor_msgs/msg/CompressedImage") => {
                        if let Ok(img) = from_cdr::<CompressedImage>(&m.data) {
                            let _ = decode_compressed(&img, &limits());
                        }
                    }
                    Some("sensor_msgs/msg/CameraInfo") => {
                        let _ = from_cdr::<CameraInfo>(&m.data);
                    }
                    _ => {}
                }
            }
            Ok(None) | Err(_) => return,
        }
    }
    panic!("the reader returned more messages than the file has bytes");
}

/// The bytes as the CDR of each message type the node subscribes to, and what the node then
/// does with an image.
pub fn cdr(data: &[u8]) {
    if let Ok(img) = from_cdr::<Image>(data) {
        let _ = decode_image(&img, &limits());
    }
    if let Ok(img) = from_cdr::<CompressedImage>(data) {
        let _ = decode_compressed(&img, &limits());
    }
    if let Ok(info) = from_cdr::<CameraInfo>(data) {
        let _ = info.k;
    }
}

/// Little-endian u32 at `at`, zero past the end.
fn u32_at(data: &[u8], at: usize) -> u32 {
    let mut b = [0u8; 4];
    for (i, v) in b.iter_mut().enumerate() {
        *v = data.get(at + i).copied().unwrap_or(0);
    }
    u32::from_le_bytes(b)
}

const ENCODINGS: &[&str] = &[
    "rgb8",
    "bgr8",
    "rgba8",
    "bgra8",
    "mono8",
    "mono16",
    "16UC1",
    "32FC1",
    "bayer_rggb8",
    "yuv422",
    "8UC3",
    "",
];

/// An Image built field by field: 13 bytes of header (width, height, step, encoding,
/// endianness), the rest is the pixel data. Sizes are full u32s: a hostile publisher sends any.
pub fn image(data: &[u8]) {
    let msg = Image {
        width: u32_at(data, 0),
        height: u32_at(data, 4),
        step: u32_at(data, 8),
        encoding: ENCODINGS[data.get(12).copied().unwrap_or(0) as usize % ENCODINGS.len()].into(),
        is_bigendian: data.get(13).copied().unwrap_or(0) & 1,
        data: data.get(14..).unwrap_or_default().to_vec(),
        ..Image::default()
    };
    let _ = decode_image(&msg, &limits());
}

const FORMATS: &[&str] = &[
    "png",
    "jpeg",
    "rgb8; jpeg compressed bgr8",
    "bgr8; png compressed bgr8",
    "mono8; png compressed",
    "",
];

/// A CompressedImage: first byte picks the format, the rest is the payload.
pub fn compressed(data: &[u8]) {
    let msg = CompressedImage {
        format: FORMATS[data.first().copied().unwrap_or(0) as usize % FORMATS.len()].into(),
        data: data.get(1..).unwrap_or_default().to_vec(),
        ..CompressedImage::default()
    };
    let _ = decode_compressed(&msg, &limits());
}

/// Resize and crop: a small frame (its size from the first bytes, possibly inconsistent with
/// the buffer), intrinsics from raw f64 bits (NaN included), a model width of whole patches.
pub fn preprocess(data: &[u8]) {
    let width = u32_at(data, 0) % 97;
    let height = u32_at(data, 4) % 97;
    let model_width = 14 * (1 + (data.get(8).copied().unwrap_or(0) as usize % 8));
    let max_height = data.get(9).copied().unwrap_or(0) as usize * 4;
    let mut k = [[0.0f64; 3]; 3];
    for (i, v) in k.iter_mut().flatten().enumerate() {
        let mut b = [0u8; 8];
        for (j, x) in b.iter_mut().enumerate() {
            *x = data.get(10 + 8 * i + j).copied().unwrap_or(0);
        }
        *v = f64::from_le_bytes(b);
    }
    let frame = RgbFrame {
        width,
        height,
        data: data.get(82..).unwrap_or_default().to_vec(),
    };
    let _ = dept3r::pipeline::preprocess::preprocess(&frame, &k, model_width, max_height);
}

/// The bytes as a model config JSON; a config that loads must also validate.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(c) = dept3r::model::ModelConfig::from_json(text) {
        c.validate().expect("a loaded config validates");
        let _ = c.needed_layers();
    }
}

/// The bytes as a safetensors checkpoint: open it, read its stored config and every tensor.
pub fn checkpoint(data: &[u8]) {
    let Ok(mut f) = tempfile::Builder::new().suffix(".safetensors").tempfile() else {
        return;
    };
    if f.write_all(data).and_then(|_| f.flush()).is_err() {
        return;
    }
    let Ok(ckpt) = dept3r::model::Checkpoint::open(f.path()) else {
        return;
    };
    let _ = ckpt.stored_config();
    let names: Vec<String> = ckpt.shapes().keys().cloned().collect();
    for name in names {
        let _ = ckpt.tensor(&name, &candle_core::Device::Cpu);
    }
}
