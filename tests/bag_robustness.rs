//! Replay on bad and unusual input: truncated, corrupt, empty and topic-less bags, unsupported
//! encodings, compressed images, missing CameraInfo, resolution changes, time ranges, and the
//! CLI end to end with the real network.

#[path = "python/pyrun.rs"]
mod pyrun;

use dept3r::bag::{replay, BagError, BagWriter, Qos, ReplayOptions};
use dept3r::msgs::sensor::{CameraInfo, CompressedImage, Image};
use dept3r::msgs::{Header, Time};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::EngineConfig;
use std::path::{Path, PathBuf};

fn make_bag(writer: &str, out: &Path, extra: &[&str]) {
    let mut args = vec![writer.as_ref(), out.as_os_str()];
    args.extend(extra.iter().map(|s| std::ffi::OsStr::new(*s)));
    pyrun::run_python("make_bag.py", &args);
}

fn opts() -> ReplayOptions {
    ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 3,
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    }
}

fn run(
    input: &Path,
    out: &Path,
    o: &ReplayOptions,
) -> Result<dept3r::bag::ReplaySummary, BagError> {
    replay(input, out, &mut PlaneModel::new(28), o)
}

/// A chunked mcap-ros2 bag: about one frame per chunk, so a cut keeps the frames before it.
fn chunked_bag(dir: &Path, frames: usize) -> PathBuf {
    let p = dir.join("in.mcap");
    make_bag(
        "mcap",
        &p,
        &["--frames", &frames.to_string(), "--chunk-size", "4096"],
    );
    p
}

#[test]
fn truncated_bag_is_processed_up_to_the_cut() {
    let d = tempfile::tempdir().unwrap();
    let p = chunked_bag(d.path(), 12);
    let bytes = std::fs::read(&p).unwrap();
    let cut = d.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let out = d.path().join("out.mcap");
    let s = run(&cut, &out, &opts()).unwrap();
    let t = s.truncated.as_deref().expect("truncation not reported");
    assert!(t.contains("ends in the middle of a record"), "{t}");
    assert!(s.to_string().contains("WARNING: input truncated"), "{s}");
    assert!(s.frames_read >= 4 && s.frames_read < 12, "{s}");
    assert_eq!(s.windows, s.frames_used - 2, "{s}");
    // The output is a complete bag.
    let ob = std::fs::read(&out).unwrap();
    let summary = mcap::Summary::read(&ob).unwrap().unwrap();
    assert_eq!(summary.stats.unwrap().message_count, s.messages_written);
}

#[test]
fn corrupt_length_is_skipped_not_an_abort() {
    let d = tempfile::tempdir().unwrap();
    let p = chunked_bag(d.path(), 4);
    let mut bytes = std::fs::read(&p).unwrap();
    // The record after the header: overwrite its u64 length with an absurd value, which
    // without a record-length limit makes the mcap crate attempt a huge allocation.
    let header_len = u64::from_le_bytes(bytes[9..17].try_into().unwrap()) as usize;
    let rec = 8 + 9 + header_len;
    bytes[rec + 1..rec + 9].copy_from_slice(&(1u64 << 60).to_le_bytes());
    let bad = d.path().join("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let out = d.path().join("out.mcap");
    let s = run(&bad, &out, &opts()).unwrap();
    assert_eq!(s.skipped_chunks.len(), 1, "{s}");
    assert_eq!(s.skipped_chunks[0].offset, rec as u64, "{s}");
    assert!(
        s.skipped_chunks[0].reason.contains("1152921504606846976"),
        "{s}"
    );
    assert!(s.frames_read >= 2, "{s}");
    // Under --strict it is an error, and nothing is left behind.
    std::fs::remove_file(&out).unwrap();
    let strict = ReplayOptions {
        strict: true,
        ..opts()
    };
    let e = run(&bad, &out, &strict).unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains(&format!("byte {rec}")), "{msg}");
    assert!(matches!(e, BagError::Integrity(_)), "{e:?}");
    assert!(!out.exists(), "a failed replay left an output");
    assert_eq!(
        std::fs::read_dir(d.path()).unwrap().count(),
        2,
        "temporary file left behind"
    );
}

#[test]
fn random_byte_damage_never_panics() {
    let d = tempfile::tempdir().unwrap();
    let p = chunked_bag(d.path(), 4);
    let bytes = std::fs::read(&p).unwrap();
    let bad = d.path().join("bad.mcap");
    let out = d.path().join("out.mcap");
    let mut errors = 0;
    let n = 60;
    for k in 0..n {
        let mut b = bytes.clone();
        let i = 8 + (k * 7919) % (b.len() - 8);
        b[i] ^= 1 << (k % 8);
        std::fs::write(&bad, &b).unwrap();
        // Detected: an error, or damage reported in the summary.
        match run(&bad, &out, &opts()) {
            Err(_) => errors += 1,
            Ok(s) => {
                if !s.skipped_chunks.is_empty()
                    || matches!(s.data_crc, dept3r::bag::DataCrc::Bad { .. })
                    || s.truncated.is_some()
                {
                    errors += 1;
                }
            }
        }
    }
    assert!(
        errors > n / 2 && errors <= n,
        "{errors} of {n} flips detected"
    );
}

#[test]
fn empty_bags_are_errors_from_both_writers() {
    let d = tempfile::tempdir().unwrap();
    for (w, name) in [("rosbags", "r_empty"), ("mcap", "m_empty.mcap")] {
        let p = d.path().join(name);
        make_bag(w, &p, &["--kind", "empty"]);
        let out = d.path().join("out.mcap");
        let err = run(&p, &out, &opts()).unwrap_err();
        assert!(matches!(err, BagError::NoMessages { .. }), "{err:?}");
        let e = format!("{err:#}");
        assert!(e.contains("contains no messages"), "{w}: {e}");
        assert!(!out.exists());
    }
}

#[test]
fn topicless_bags_are_errors_naming_the_topics() {
    let d = tempfile::tempdir().unwrap();
    for (w, name) in [("rosbags", "r_chat"), ("mcap", "m_chat.mcap")] {
        let p = d.path().join(name);
        make_bag(w, &p, &["--kind", "topicless"]);
        let out = d.path().join("out.mcap");
        let err = run(&p, &out, &opts()).unwrap_err();
        assert!(
            matches!(err, BagError::NoImageTopic { topic: None, .. }),
            "{err:?}"
        );
        let e = format!("{err:#}");
        assert!(e.contains("has no sensor_msgs/msg/Image"), "{w}: {e}");
        assert!(e.contains("/chatter (std_msgs/msg/String)"), "{w}: {e}");
    }
    // A named topic that is not there.
    let p = d.path().join("in.mcap");
    make_bag("mcap", &p, &[]);
    let o = ReplayOptions {
        image_topic: Some("/nope".into()),
        ..opts()
    };
    let e = format!("{:#}", run(&p, &d.path().join("o.mcap"), &o).unwrap_err());
    assert!(e.contains("image topic /nope is not in"), "{e}");
    // A named image topic that carries CameraInfo is a type error, not a run with 0 outputs.
    let o = ReplayOptions {
        image_topic: Some("/cam/camera_info".into()),
        ..opts()
    };
    let err = run(&p, &d.path().join("o.mcap"), &o).unwrap_err();
    assert!(
        matches!(err, BagError::TopicType { role: "image", .. }),
        "{err:?}"
    );
    let e = format!("{err:#}");
    assert!(e.contains("sensor_msgs/msg/CameraInfo"), "{e}");
}

#[test]
fn time_range_and_max_frames() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("in.mcap");
    make_bag("mcap", &p, &["--frames", "8"]);
    let o = ReplayOptions {
        max_frames: Some(5),
        ..opts()
    };
    let s = run(&p, &d.path().join("a.mcap"), &o).unwrap();
    assert_eq!((s.frames_read, s.windows), (5, 3), "{s}");
    // Frames are 0.1 s apart; [0.25, 0.55] holds frames 3, 4, 5.
    let o = ReplayOptions {
        start: Some(0.25),
        end: Some(0.55),
        ..opts()
    };
    let s = run(&p, &d.path().join("b.mcap"), &o).unwrap();
    assert_eq!((s.frames_read, s.windows), (3, 1), "{s}");
    let o = ReplayOptions {
        start: Some(1.0),
        end: Some(0.5),
        ..opts()
    };
    assert!(matches!(
        run(&p, &d.path().join("c.mcap"), &o),
        Err(BagError::Options(_))
    ));
}

fn header(i: i64) -> Header {
    Header {
        stamp: Time::from_nanos(1_000_000_000 + i * 50_000_000),
        frame_id: "cam".into(),
    }
}

fn info(i: i64, w: u32, h: u32) -> CameraInfo {
    CameraInfo {
        header: header(i),
        width: w,
        height: h,
        k: [
            40.0,
            0.0,
            w as f64 / 2.0,
            0.0,
            40.0,
            h as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        ],
        ..Default::default()
    }
}

fn encode(w: u32, h: u32, fmt: image::ImageFormat) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8 * 4, y as u8 * 4, 90]));
    let mut v = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut v), fmt)
        .unwrap();
    v
}

#[test]
fn compressed_images_decode_and_unknown_formats_are_counted() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("c.mcap");
    let mut w = BagWriter::create(&p).unwrap();
    let ci = w
        .add_topic::<CompressedImage>("/cam/image_raw/compressed", &Qos::default())
        .unwrap();
    let cc = w
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    for i in 0..6i64 {
        let (format, data) = match i {
            3 => ("tiff".to_string(), vec![1, 2, 3]),
            _ if i % 2 == 0 => (
                "rgb8; jpeg compressed bgr8".to_string(),
                encode(56, 42, image::ImageFormat::Jpeg),
            ),
            _ => ("png".to_string(), encode(56, 42, image::ImageFormat::Png)),
        };
        let t = header(i).stamp.to_nanos() as u64;
        w.write(cc, &info(i, 56, 42), t).unwrap();
        w.write(
            ci,
            &CompressedImage {
                header: header(i),
                format,
                data,
            },
            t + 1,
        )
        .unwrap();
    }
    w.finish().unwrap();
    let s = run(&p, &d.path().join("o.mcap"), &opts()).unwrap();
    assert_eq!(s.image_topic.as_deref(), Some("/cam/image_raw/compressed"));
    assert_eq!(s.info_topic.as_deref(), Some("/cam/camera_info"));
    assert_eq!((s.frames_read, s.frames_used, s.windows), (6, 5, 3), "{s}");
    assert_eq!(
        s.dropped.get("unsupported compressed format"),
        Some(&1),
        "{s}"
    );
    assert!(
        s.first_drop["unsupported compressed format"].contains("tiff"),
        "{s}"
    );
}

#[test]
fn images_without_camera_info_are_dropped_and_resolution_changes_reset() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("i.mcap");
    let mut w = BagWriter::create(&p).unwrap();
    let ci = w
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    let cc = w
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    let img = |i: i64, wd: u32, h: u32| Image {
        header: header(i),
        width: wd,
        height: h,
        encoding: "rgb8".into(),
        step: 3 * wd,
        data: vec![100; (3 * wd * h) as usize],
        ..Default::default()
    };
    // Two images before any CameraInfo, then 4 at 56x42, then 4 at 70x42.
    for i in 0..10i64 {
        let t = header(i).stamp.to_nanos() as u64;
        let (wd, h) = if i < 6 { (56, 42) } else { (70, 42) };
        w.write(ci, &img(i, wd, h), t).unwrap();
        if i >= 2 {
            w.write(cc, &info(i, wd, h), t + 1).unwrap();
        }
    }
    w.finish().unwrap();
    let s = run(&p, &d.path().join("o.mcap"), &opts()).unwrap();
    assert_eq!(
        s.dropped.get("no camera_info received yet"),
        Some(&2),
        "{s}"
    );
    assert_eq!((s.frames_used, s.resets, s.windows), (8, 1, 4), "{s}");
}

#[test]
fn camera_info_from_another_namespace_is_used_when_none_is_beside_the_image() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("ns.mcap");
    let mut w = BagWriter::create(&p).unwrap();
    let ci = w
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    let cc = w
        .add_topic::<CameraInfo>("/calib/camera_info", &Qos::default())
        .unwrap();
    for i in 0..4i64 {
        let t = header(i).stamp.to_nanos() as u64;
        let img = Image {
            header: header(i),
            width: 28,
            height: 28,
            encoding: "mono8".into(),
            step: 28,
            data: vec![50; 28 * 28],
            ..Default::default()
        };
        w.write(ci, &img, t).unwrap();
        w.write(cc, &info(i, 28, 28), t + 1).unwrap();
    }
    w.finish().unwrap();
    let s = run(&p, &d.path().join("o.mcap"), &opts()).unwrap();
    assert_eq!(s.info_topic.as_deref(), Some("/calib/camera_info"), "{s}");
    assert_eq!((s.frames_used, s.windows), (4, 2), "{s}");
}

/// The CLI runs the real network (the tiny fixture weights) over a bag end to end.
#[test]
fn cli_replays_a_bag_with_the_network() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("in.mcap");
    make_bag("mcap", &p, &["--frames", "4"]);
    let out = d.path().join("out.mcap");
    let weights = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a/weights.safetensors");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args([
            "replay".as_ref(),
            p.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ])
        .args(["--weights".as_ref(), weights.as_os_str()])
        .args([
            "--config",
            "tiny",
            "--input-width",
            "70",
            "--window-size",
            "2",
        ])
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{text}");
    assert!(text.contains("frames: 4 read, 4 used"), "{text}");
    assert!(std::fs::metadata(&out).unwrap().len() > 1000, "{text}");
    // A missing weights file is a clear error, not a panic.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args([
            "replay".as_ref(),
            p.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ])
        .args([
            "--weights",
            "/nonexistent/w.safetensors",
            "--config",
            "tiny",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/nonexistent/w.safetensors") && !err.contains("panicked"),
        "{err}"
    );
    // So is a device this binary cannot use (a CPU-only build, or an unknown name).
    let device_error = |device: &str| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_dept3r"))
            .args(["replay".as_ref(), p.as_os_str()])
            .args(["--out".as_ref(), out.as_os_str()])
            .args(["--weights".as_ref(), weights.as_os_str()])
            .args(["--config", "tiny", "--device", device])
            .env("RUST_BACKTRACE", "0")
            .output()
            .unwrap();
        assert!(!o.status.success(), "--device {device} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let err = device_error("tpu");
    assert!(
        err.contains("unknown device \"tpu\"") && !err.contains("panicked"),
        "{err}"
    );
    if !cfg!(feature = "cuda") {
        let err = device_error("cuda");
        assert!(
            err.contains("--features cuda") && !err.contains("panicked"),
            "{err}"
        );
    }
}

/// The node decodes typed messages from DDS, the replay CDR bytes from a bag: the same bad
/// image must be counted under the same cause on both paths.
#[test]
fn node_and_replay_paths_give_the_same_drop_cause() {
    use dept3r::pipeline::{ImageMessage, Ingest, SyncConfig};
    let bad_raw = Image {
        header: header(0),
        width: 4,
        height: 2,
        encoding: "16UC1".into(),
        step: 8,
        data: vec![0; 16],
        ..Default::default()
    };
    let bad_compressed = CompressedImage {
        header: header(1),
        format: "jpeg".into(),
        data: vec![0xff, 0xd8, 1, 2],
    };
    let d = tempfile::tempdir().unwrap();
    for (n, msg) in [
        ImageMessage::Raw(bad_raw),
        ImageMessage::Compressed(bad_compressed),
    ]
    .into_iter()
    .enumerate()
    {
        let mut node_path = Ingest::new(SyncConfig::default());
        node_path.push_info(info(0, 4, 2));
        let out = node_path.push_image(&msg, ());
        let node_cause = out[0].cause().expect("a bad image is dropped");

        let p = d.path().join(format!("bad{n}.mcap"));
        let mut w = BagWriter::create(&p).unwrap();
        let cc = w
            .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
            .unwrap();
        w.write(cc, &info(0, 4, 2), 1).unwrap();
        match &msg {
            ImageMessage::Raw(m) => {
                let c = w
                    .add_topic::<Image>("/cam/image_raw", &Qos::default())
                    .unwrap();
                w.write(c, m, 2).unwrap();
            }
            ImageMessage::Compressed(m) => {
                let c = w
                    .add_topic::<CompressedImage>("/cam/image_raw/compressed", &Qos::default())
                    .unwrap();
                w.write(c, m, 2).unwrap();
            }
        }
        w.finish().unwrap();
        // Its only image dropped, the replay used no frame: an error carrying the summary.
        let err = run(&p, &d.path().join(format!("out{n}.mcap")), &opts()).unwrap_err();
        let BagError::NoFramesUsed(s) = err else {
            panic!("{err:?}");
        };
        assert_eq!(s.dropped.keys().collect::<Vec<_>>(), [node_cause], "{s}");
    }
}

/// A replay with outputs off writes no message on their topics, and the rest as before.
#[test]
fn disabled_outputs_get_no_messages() {
    use dept3r::bag::{BagReader, DEFAULT_RECORD_LENGTH_LIMIT};
    use dept3r::pipeline::OutputSet;
    use std::collections::BTreeMap;
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("in.mcap");
    frame_bag(&p, 4, (56, 42), None, |_, _| 100);
    let counts = |outputs: OutputSet| -> BTreeMap<String, usize> {
        let out = d.path().join("out.mcap");
        let _ = std::fs::remove_file(&out);
        let s = run(&p, &out, &ReplayOptions { outputs, ..opts() }).unwrap();
        assert_eq!(s.windows, 2, "{s}");
        let mut r = BagReader::open(&out, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
        let mut n = BTreeMap::new();
        while let Some(m) = r.next_message().unwrap() {
            *n.entry(m.channel.topic.clone()).or_insert(0) += 1;
        }
        n
    };
    let all = counts(OutputSet::ALL);
    assert_eq!(all.get("/dept3r/points"), Some(&2), "{all:?}");
    assert_eq!(all.get("/tf"), Some(&2), "{all:?}");
    let some = counts(OutputSet {
        points: false,
        tf: false,
        ..OutputSet::ALL
    });
    assert_eq!(some.get("/dept3r/points"), None, "{some:?}");
    assert_eq!(some.get("/tf"), None, "{some:?}");
    assert_eq!(some.get("/dept3r/depth"), Some(&2), "{some:?}");
    assert_eq!(some.get("/dept3r/window_state"), Some(&2), "{some:?}");
}

/// A bag of `frames` rgb8 frames of `size` with their CameraInfo, in chunks of about
/// `chunk_size` bytes (the writer's default when `None`); `pixel(frame, byte)` fills the data.
fn frame_bag(
    p: &Path,
    frames: i64,
    (w, h): (u32, u32),
    chunk_size: Option<u64>,
    pixel: impl Fn(i64, usize) -> u8,
) {
    let mut bag = BagWriter::create_with_chunk_size(p, chunk_size).unwrap();
    let ci = bag
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    let cc = bag
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    let len = 3 * w as usize * h as usize;
    for i in 0..frames {
        let t = header(i).stamp.to_nanos() as u64;
        bag.write(cc, &info(i, w, h), t).unwrap();
        let img = Image {
            header: header(i),
            width: w,
            height: h,
            encoding: "rgb8".into(),
            step: 3 * w,
            data: (0..len).map(|k| pixel(i, k)).collect(),
            ..Default::default()
        };
        bag.write(ci, &img, t + 1).unwrap();
    }
    bag.finish().unwrap();
}

/// A bag of `frames` 28x28 frames in chunks of about one frame each.
fn small_chunk_bag(p: &Path, frames: i64) {
    // Varied pixels, so zstd cannot shrink a chunk to a few bytes.
    frame_bag(p, frames, (28, 28), Some(2048), |i, k| {
        (k as i64 * 31 + i * 17) as u8
    });
}

/// Offsets of the chunk records of a well-formed MCAP file.
fn chunk_offsets(b: &[u8]) -> Vec<usize> {
    let mut at = 8;
    let mut chunks = Vec::new();
    while at + 9 <= b.len() {
        let len = u64::from_le_bytes(b[at + 1..at + 9].try_into().unwrap()) as usize;
        match b[at] {
            0x06 => chunks.push(at),
            0x0f => break,
            _ => {}
        }
        at += 9 + len;
    }
    chunks
}

/// Damages chunk 2 of a 10-frame bag with `damage`, then checks the replay skips exactly that
/// chunk, reads the others, and fails under --strict naming the offset.
fn replay_with_damaged_chunk(damage: impl Fn(&mut Vec<u8>, usize)) {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("in.mcap");
    small_chunk_bag(&p, 10);
    let bytes = std::fs::read(&p).unwrap();
    let chunks = chunk_offsets(&bytes);
    assert!(chunks.len() >= 8, "{} chunks", chunks.len());
    let clean = run(&p, &d.path().join("clean.mcap"), &opts()).unwrap();
    assert!(clean.skipped_chunks.is_empty(), "{clean}");
    assert_eq!(clean.data_crc, dept3r::bag::DataCrc::Ok, "{clean}");
    let mut b = bytes.clone();
    let at = chunks[2];
    damage(&mut b, at);
    let bad = d.path().join("bad.mcap");
    std::fs::write(&bad, &b).unwrap();
    let out = d.path().join("out.mcap");
    let s = run(&bad, &out, &opts()).unwrap();
    assert_eq!(s.skipped_chunks.len(), 1, "{s}");
    assert_eq!(s.skipped_chunks[0].offset, at as u64, "{s}");
    assert!(
        matches!(s.data_crc, dept3r::bag::DataCrc::Bad { .. }),
        "{s}"
    );
    let text = s.to_string();
    assert!(
        text.contains("1 damaged input chunk(s) skipped")
            && text.contains(&format!("skipped chunk at byte {at}")),
        "{text}"
    );
    // One chunk holds at most the messages of about one frame: the rest were read.
    assert!(
        s.messages_read < clean.messages_read && s.messages_read + 3 >= clean.messages_read,
        "{} of {}",
        s.messages_read,
        clean.messages_read
    );
    assert!(s.frames_read >= 8, "{s}");
    assert!(mcap::Summary::read(&std::fs::read(&out).unwrap())
        .unwrap()
        .is_some());
    // Under --strict the same input is an error naming the chunk, with no output.
    let out2 = d.path().join("strict.mcap");
    let strict = ReplayOptions {
        strict: true,
        ..opts()
    };
    let e = run(&bad, &out2, &strict).unwrap_err();
    assert!(matches!(e, BagError::Integrity(_)), "{e:?}");
    assert!(e.to_string().contains(&format!("byte {at}")), "{e}");
    assert!(!out2.exists());
    // And strict passes a clean input.
    run(&p, &out2, &strict).unwrap();
}

#[test]
fn a_chunk_with_a_bad_crc_is_skipped() {
    // The uncompressed CRC field: 9 bytes of record header, then 24 bytes of times and size.
    replay_with_damaged_chunk(|b, at| b[at + 9 + 24] ^= 0x01);
}

#[test]
fn a_chunk_with_flipped_compressed_bytes_is_skipped() {
    replay_with_damaged_chunk(|b, at| {
        let len = u64::from_le_bytes(b[at + 1..at + 9].try_into().unwrap()) as usize;
        for k in (at + 9 + 48..at + 9 + len).step_by(97) {
            b[k] ^= 0x5a;
        }
    });
}

#[test]
fn a_chunk_with_a_broken_length_is_skipped_by_resynchronising() {
    // Far beyond the file.
    replay_with_damaged_chunk(|b, at| b[at + 6] ^= 0x40);
    // Within the file: the chunk's own sizes no longer add up to its length.
    replay_with_damaged_chunk(|b, at| b[at + 1] ^= 0x10);
}

/// A resynchronisation over a large damaged stretch reads it about once, not once per
/// candidate offset.
#[test]
fn resynchronising_is_bounded_on_a_large_file() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("big.mcap");
    small_chunk_bag(&p, 4);
    let mut b = std::fs::read(&p).unwrap();
    // Chunk 1: chunk 0 defines the channels, and the summary's offsets no longer fit once
    // bytes are inserted.
    let at = chunk_offsets(&b)[1];
    b[at + 8] ^= 0x01; // The length is now above 2^56.
                       // 32 MiB of chunk opcodes among pseudo-random bytes inside the broken chunk.
    let mut x = 12345u64;
    let junk: Vec<u8> = (0..32usize << 20)
        .map(|k| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            if k % 5 == 0 {
                0x06
            } else {
                (x >> 56) as u8
            }
        })
        .collect();
    b.splice(at + 9..at + 9, junk);
    std::fs::write(&p, &b).unwrap();
    let t = std::time::Instant::now();
    let mut r = dept3r::bag::BagReader::open(&p, 256 << 20).unwrap();
    let mut n = 0;
    while r.next_message().unwrap().is_some() {
        n += 1;
    }
    assert!(
        t.elapsed() < std::time::Duration::from_secs(30),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(r.stats().skipped.len(), 1, "{:?}", r.stats());
    assert_eq!(r.stats().skipped[0].offset, at as u64);
    assert!(n >= 4, "{n}");
}
