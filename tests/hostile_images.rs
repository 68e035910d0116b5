//! Hostile input: tiny messages that claim huge or degenerate images, and camera or
//! model values that overflow. Each must end as a counted drop with its reason, within a memory
//! and time bound, and the replay must go on with the good frames.
//!
//! The bags are replayed by the `dept3r` binary with the tiny fixture network under
//! `ulimit -v`, so an image that were decoded or resized in full would abort the process instead
//! of passing.

use dept3r::bag::{replay, BagError, BagWriter, Qos, ReplayOptions};
use dept3r::msgs::sensor::{CameraInfo, CompressedImage, Image};
use dept3r::msgs::{Header, Time};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::EngineConfig;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Virtual memory bound of one replay, in KiB. A normal replay of these bags with the fixture
/// network peaks at about 1.0 GiB of virtual memory (VmPeak, debug build: mostly reserved
/// thread stacks and allocator arenas); a 1 x 100000 image resized in full would need 15 GB.
const VMEM_KIB: u64 = 2_500_000;
/// Wall-clock bound of one replay (the good frames take well under a second each).
const TIME_BOUND: Duration = Duration::from_secs(60);

fn header(i: i64) -> Header {
    Header {
        stamp: Time::from_nanos(1_000_000_000 + i * 100_000_000),
        frame_id: "cam".into(),
    }
}

fn info(i: i64, w: u32, h: u32, f: f64) -> CameraInfo {
    CameraInfo {
        header: header(i),
        width: w,
        height: h,
        k: [
            f,
            0.0,
            w as f64 / 2.0,
            0.0,
            f,
            h as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        ],
        ..Default::default()
    }
}

/// A good 56 x 42 RGB frame (the fixture model is 70 wide: 1.25x upscaling).
const GOOD: (u32, u32) = (56, 42);

fn good_raw(i: i64) -> Image {
    let (w, h) = GOOD;
    Image {
        header: header(i),
        width: w,
        height: h,
        encoding: "rgb8".into(),
        step: 3 * w,
        data: (0..3 * w * h).map(|v| (v * 7 % 251) as u8).collect(),
        ..Default::default()
    }
}

fn png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, (y / 64) as u8, 90]));
    let mut v = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
        .unwrap();
    v
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A PNG whose header claims `w x h` RGB8 pixels, with one empty IDAT: 57 bytes.
fn png_bomb(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let crc = crc32(&out[start..]);
        out.extend_from_slice(&crc.to_be_bytes());
    }
    let mut out = vec![0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    // An empty zlib stream.
    chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

/// One frame of a test bag: what the image topic carries, and the CameraInfo beside it.
enum Msg {
    Raw(Image),
    Png(i64, Vec<u8>),
}

/// Writes a bag with a CameraInfo (focal length `f` of `fs`, 40 for the others) before each
/// image; raw and compressed images go to their own topics, so a bag holds one kind.
fn bag(path: &Path, frames: Vec<(Msg, (u32, u32))>, fs: &[(usize, f64)]) {
    let mut w = BagWriter::create(path).unwrap();
    let cc = w
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    let raw = w
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    let compressed = w
        .add_topic::<CompressedImage>("/cam/image_raw/compressed", &Qos::default())
        .unwrap();
    for (n, (msg, (iw, ih))) in frames.into_iter().enumerate() {
        let f = fs
            .iter()
            .find(|(k, _)| *k == n)
            .map(|(_, f)| *f)
            .unwrap_or(40.0);
        let i = n as i64;
        let t = header(i).stamp.to_nanos() as u64;
        w.write(cc, &info(i, iw, ih, f), t).unwrap();
        match msg {
            Msg::Raw(m) => w.write(raw, &m, t + 1).unwrap(),
            Msg::Png(i, data) => w
                .write(
                    compressed,
                    &CompressedImage {
                        header: header(i),
                        format: "png".into(),
                        data,
                    },
                    t + 1,
                )
                .unwrap(),
        }
    }
    w.finish().unwrap();
}

struct Replayed {
    ok: bool,
    text: String,
    took: Duration,
}

/// `dept3r replay` of `input` with the fixture network under the memory bound.
fn replay_cli(input: &Path, out: &Path, topic: &str) -> Replayed {
    let weights = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a/weights.safetensors");
    let cmd = format!(
        "ulimit -v {VMEM_KIB}; exec \"$0\" replay \"$1\" --out \"$2\" --image-topic {topic} \
         --weights \"$3\" --config tiny --input-width 70 --window-size 2"
    );
    let start = Instant::now();
    let o = Command::new("sh")
        .arg("-c")
        .arg(cmd)
        .arg(env!("CARGO_BIN_EXE_dept3r"))
        .arg(input)
        .arg(out)
        .arg(&weights)
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    let took = start.elapsed();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        !text.contains("panicked") && !text.contains("memory allocation"),
        "{text}"
    );
    assert!(took < TIME_BOUND, "took {took:?}: {text}");
    Replayed {
        ok: o.status.success(),
        text,
        took,
    }
}

fn good_frames(range: std::ops::Range<i64>) -> Vec<(Msg, (u32, u32))> {
    range.map(|i| (Msg::Raw(good_raw(i)), GOOD)).collect()
}

#[test]
fn a_tall_raw_image_is_dropped_from_its_header_and_the_good_frames_run() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("tall.mcap");
    let tall = Image {
        header: header(2),
        width: 1,
        height: 100_000,
        encoding: "mono8".into(),
        step: 1,
        data: vec![0; 100_000],
        ..Default::default()
    };
    let mut frames = good_frames(0..2);
    frames.push((Msg::Raw(tall), (1, 100_000)));
    frames.extend(good_frames(3..5));
    bag(&p, frames, &[]);
    assert!(std::fs::metadata(&p).unwrap().len() < 16_000);
    let r = replay_cli(&p, &d.path().join("out.mcap"), "/cam/image_raw");
    assert!(r.ok, "{}", r.text);
    assert!(
        r.text.contains("frames: 5 read, 4 used, 1 dropped"),
        "{}",
        r.text
    );
    assert!(
        r.text.contains("dropped 1: image too large (first: image 1x100000 is too large: height 100000 exceeds the limit 66304 (image #2"),
        "{}",
        r.text
    );
    assert!(r.text.contains("windows: 3"), "{}", r.text);
    eprintln!("tall raw image replay: {:?}", r.took);
}

#[test]
fn compressed_bombs_are_dropped_from_their_headers() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("png.mcap");
    let (gw, gh) = GOOD;
    let tall = png(1, 200_000);
    assert!(tall.len() < 400_000, "{} bytes", tall.len());
    let frames = vec![
        (Msg::Png(0, png(gw, gh)), GOOD),
        (Msg::Png(1, tall), (1, 200_000)),
        (Msg::Png(2, png(gw, gh)), GOOD),
        (Msg::Png(3, png_bomb(60_000, 60_000)), (60_000, 60_000)),
        (Msg::Png(4, png(gw, gh)), GOOD),
        (Msg::Png(5, png(1, 20_000)), (1, 20_000)),
        (Msg::Png(6, png(gw, gh)), GOOD),
    ];
    bag(&p, frames, &[]);
    let r = replay_cli(&p, &d.path().join("out.mcap"), "/cam/image_raw/compressed");
    assert!(r.ok, "{}", r.text);
    assert!(
        r.text.contains("frames: 7 read, 4 used, 3 dropped"),
        "{}",
        r.text
    );
    assert!(
        r.text.contains(
            "dropped 2: image too large (first: image 1x200000 is too large: height 200000"
        ),
        "{}",
        r.text
    );
    assert!(
        r.text.contains("dropped 1: image too small (first: image 1x20000 is too small: it needs 70.0x upscaling"),
        "{}",
        r.text
    );
    assert!(r.text.contains("windows: 3"), "{}", r.text);
    eprintln!("compressed bombs replay: {:?}", r.took);
}

#[test]
fn a_bag_of_only_hostile_frames_fails_and_lists_the_causes() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("bad.mcap");
    let wide = Image {
        header: header(1),
        width: 1000,
        height: 1,
        encoding: "mono8".into(),
        step: 1000,
        data: vec![0; 1000],
        ..Default::default()
    };
    let short = Image {
        header: header(2),
        width: 56,
        height: 42,
        encoding: "rgb8".into(),
        step: u32::MAX,
        data: vec![0; 10],
        ..Default::default()
    };
    let tall = Image {
        header: header(0),
        width: 1,
        height: 100_000,
        encoding: "mono8".into(),
        step: 1,
        data: vec![],
        ..Default::default()
    };
    bag(
        &p,
        vec![
            (Msg::Raw(tall), (1, 100_000)),
            (Msg::Raw(wide), (1000, 1)),
            (Msg::Raw(short), GOOD),
        ],
        &[],
    );
    let out = d.path().join("out.mcap");
    let r = replay_cli(&p, &out, "/cam/image_raw");
    assert!(!r.ok, "{}", r.text);
    for cause in [
        "no image of /cam/image_raw in",
        "dropped 1: image too large",
        "dropped 1: image aspect ratio out of range (first: image 1000x1 aspect ratio out of range",
        "dropped 1: image data too short (first: image data has 10 bytes, 42 rows of step 4294967295 need 176093659263",
    ] {
        assert!(r.text.contains(cause), "{cause}: {}", r.text);
    }
    assert!(!out.exists(), "a failed replay leaves no output");
    // So does an image topic that holds no image.
    let r = replay_cli(&p, &out, "/cam/image_raw/compressed");
    assert!(!r.ok, "{}", r.text);
}

#[test]
fn an_overflowing_focal_length_drops_one_frame_and_the_replay_goes_on() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("fx.mcap");
    bag(&p, good_frames(0..8), &[(5, 1e308)]);
    let r = replay_cli(&p, &d.path().join("out.mcap"), "/cam/image_raw");
    assert!(r.ok, "{}", r.text);
    assert!(
        r.text.contains("frames: 8 read, 7 used, 1 dropped"),
        "{}",
        r.text
    );
    assert!(
        r.text
            .contains("dropped 1: non-finite intrinsics after scaling (first: K = [1e308"),
        "{}",
        r.text
    );
    assert!(r.text.contains("image #5 stamped"), "{}", r.text);
    // The dropped frame does not reset the window: 7 used frames, window 2, 6 runs.
    assert!(r.text.contains("windows: 6 (0 resets)"), "{}", r.text);
}

#[test]
fn a_non_finite_prediction_drops_its_window_and_the_replay_goes_on() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("nan.mcap");
    bag(&p, good_frames(0..6), &[]);
    let out = d.path().join("out.mcap");
    let mut model = PlaneModel::new(28);
    model.nan_calls = vec![3];
    let opts = ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 2,
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    };
    let s = replay(&p, &out, &mut model, &opts).unwrap();
    assert_eq!((s.frames_used, s.windows), (6, 4), "{s}");
    assert_eq!(s.windows_dropped.values().sum::<u64>(), 1, "{s}");
    let first = &s.first_window_drop["non-finite model output"];
    // Run 3 is the window of images #2 and #3; its query is image #3.
    assert!(first.contains("query image #3 stamped"), "{first}");
    assert!(first.contains("depth is NaN at pixel (1, 1)"), "{first}");
    let text = s.to_string();
    assert!(
        text.contains("windows dropped 1: non-finite model output"),
        "{text}"
    );
    // Four windows' outputs written: 9 per-run topics each, the motion cloud included, and
    // one map (the stamps span 0.4 s, the map is due at 1 Hz).
    assert_eq!(s.messages_written, 4 * 9 + 1, "{s}");
}

#[test]
fn a_replay_without_a_used_frame_is_an_error_with_its_summary() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("e.mcap");
    bag(&p, good_frames(0..3), &[(0, -1.0), (1, 0.0), (2, f64::NAN)]);
    let err = replay(
        &p,
        &d.path().join("out.mcap"),
        &mut PlaneModel::new(28),
        &ReplayOptions {
            progress: false,
            ..ReplayOptions::default()
        },
    )
    .unwrap_err();
    let BagError::NoFramesUsed(s) = &err else {
        panic!("{err:?}");
    };
    assert_eq!((s.frames_read, s.frames_used), (3, 0));
    // f = -1 and 0 have no focal length; f = NaN is not finite (named as such, as the node
    // names it).
    assert_eq!(s.dropped["camera_info without intrinsics"], 2, "{s}");
    assert_eq!(s.dropped["camera_info not finite"], 1, "{s}");
    assert!(
        err.to_string()
            .contains("dropped 2: camera_info without intrinsics"),
        "{err}"
    );
}

/// Writes the bag of the tall-PNG memory measurement (docs/architecture.md, "Input limits") to
/// `$HOSTILE_BAG`: two good 56 x 42 PNG frames around a 1 x 20000 PNG. Run with
/// `HOSTILE_BAG=/tmp/png20000.mcap cargo test --test hostile_images -- --ignored`, then
/// `/usr/bin/time -v dept3r replay /tmp/png20000.mcap --out /tmp/o.mcap`.
#[test]
#[ignore]
fn write_the_measurement_bag() {
    let Some(p) = std::env::var_os("HOSTILE_BAG") else {
        return;
    };
    let (gw, gh) = GOOD;
    bag(
        Path::new(&p),
        vec![
            (Msg::Png(0, png(gw, gh)), GOOD),
            (Msg::Png(1, png(1, 20_000)), (1, 20_000)),
            (Msg::Png(2, png(gw, gh)), GOOD),
        ],
        &[],
    );
}
