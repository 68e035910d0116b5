//! Camera input against OpenCV (opencv-python-headless, tests/requirements.txt): every raw
//! encoding decodes as cv2.cvtColor converts it with cv_bridge's code, and the undistortion of
//! each distortion model matches cv2.undistort / cv2.fisheye.undistortImage (and
//! image_geometry's binning and ROI handling) within one grey level on average.
//! tests/python/camera_reference.py writes the inputs and the references. A replay then shows
//! both on the whole path: a YUYV stream with a distorted camera runs, and CameraInfos that
//! cannot undistort are counted drops naming the value.

#[path = "python/pyrun.rs"]
mod pyrun;

use dept3r::bag::{replay, BagWriter, Qos, ReplayOptions};
use dept3r::msgs::sensor::{CameraInfo, Image, RegionOfInterest};
use dept3r::msgs::{Header, Time};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::{decode_image, EngineConfig, ImageLimits, Rectifier, RectifyMode, RgbFrame};
use serde_json::Value;
use std::path::Path;

fn references(what: &str) -> (tempfile::TempDir, Vec<Value>) {
    let dir = tempfile::tempdir().unwrap();
    pyrun::run_python(
        "camera_reference.py",
        &[what.as_ref(), dir.path().as_os_str()],
    );
    let manifest = std::fs::read(dir.path().join("manifest.json")).unwrap();
    let cases: Vec<Value> = serde_json::from_slice(&manifest).unwrap();
    assert!(!cases.is_empty());
    (dir, cases)
}

fn blob(dir: &Path, case: &Value, key: &str) -> Vec<u8> {
    std::fs::read(dir.join(case[key].as_str().unwrap())).unwrap()
}

fn u32_of(case: &Value, key: &str) -> u32 {
    case[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key}: {case}")) as u32
}

fn floats<const N: usize>(case: &Value, key: &str) -> [f64; N] {
    let v: Vec<f64> = case[key]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    v.try_into().unwrap()
}

#[test]
fn every_encoding_decodes_as_cv_bridge_converts_it() {
    let (dir, cases) = references("encodings");
    let limits = ImageLimits::for_model(56, 518);
    let mut seen = std::collections::BTreeSet::new();
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let msg = Image {
            encoding: case["encoding"].as_str().unwrap().into(),
            width: u32_of(case, "width"),
            height: u32_of(case, "height"),
            step: u32_of(case, "step"),
            is_bigendian: u32_of(case, "is_bigendian") as u8,
            data: blob(dir.path(), case, "data"),
            ..Default::default()
        };
        let want = blob(dir.path(), case, "reference");
        let got = decode_image(&msg, &limits).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((got.width, got.height), (msg.width, msg.height), "{name}");
        assert_eq!(got.data.len(), want.len(), "{name}");
        let diffs: Vec<(usize, i32)> = got
            .data
            .iter()
            .zip(&want)
            .enumerate()
            .map(|(i, (a, b))| (i, (*a as i32 - *b as i32).abs()))
            .filter(|(_, d)| *d > 0)
            .collect();
        assert!(
            diffs.is_empty(),
            "{name}: {} of {} values differ from OpenCV, first (index, diff) {:?}",
            diffs.len(),
            want.len(),
            &diffs[..diffs.len().min(8)]
        );
        seen.insert(msg.encoding.clone());
    }
    for e in [
        "rgb8",
        "bgr8",
        "rgba8",
        "bgra8",
        "mono8",
        "mono16",
        "rgb16",
        "bgr16",
        "yuv422",
        "yuv422_yuy2",
        "nv21",
        "nv24",
        "bayer_rggb8",
        "bayer_bggr8",
        "bayer_gbrg8",
        "bayer_grbg8",
    ] {
        assert!(seen.contains(e), "no reference case for {e}");
    }
}

#[test]
fn undistortion_matches_opencv_for_each_model() {
    let (dir, cases) = references("rectify");
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let roi: Vec<u32> = case["roi"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let info = CameraInfo {
            width: u32_of(case, "width"),
            height: u32_of(case, "height"),
            distortion_model: case["distortion_model"].as_str().unwrap().into(),
            d: case["d"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect(),
            k: floats(case, "k_in"),
            r: floats(case, "r"),
            p: floats(case, "p"),
            binning_x: u32_of(case, "binning_x"),
            binning_y: u32_of(case, "binning_y"),
            roi: RegionOfInterest {
                x_offset: roi[0],
                y_offset: roi[1],
                width: roi[2],
                height: roi[3],
                do_rectify: false,
            },
            ..Default::default()
        };
        let (w, h) = (u32_of(case, "image_width"), u32_of(case, "image_height"));
        let frame = RgbFrame {
            width: w,
            height: h,
            data: blob(dir.path(), case, "image"),
        };
        let want = blob(dir.path(), case, "reference");
        let valid = blob(dir.path(), case, "valid");
        let mut rectifier = Rectifier::new(RectifyMode::Auto);
        let (got, out) = rectifier
            .apply(frame, &info)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((got.width, got.height, out.width, out.height), (w, h, w, h));
        let k: [f64; 9] = floats(case, "k");
        for (a, b) in out.k.iter().zip(k) {
            assert!((a - b).abs() < 1e-9, "{name}: K {:?}, want {k:?}", out.k);
        }
        let (mut sum, mut n, mut worst) = (0u64, 0u64, 0i32);
        for (px, ok) in valid.iter().enumerate() {
            if *ok == 0 {
                continue;
            }
            for c in 0..3 {
                let d = (got.data[px * 3 + c] as i32 - want[px * 3 + c] as i32).abs();
                sum += d as u64;
                worst = worst.max(d);
                n += 1;
            }
        }
        let coverage = n as f64 / (3 * w * h) as f64;
        assert!(coverage > 0.5, "{name}: valid region only {coverage:.2}");
        let mean = sum as f64 / n as f64;
        eprintln!("{name}: mean abs difference {mean:.4}, worst {worst}, valid {coverage:.2}");
        assert!(
            mean <= 1.0,
            "{name}: mean abs difference {mean} > 1 (worst {worst})"
        );
        // The distortion is real: the undistorted image is not the input.
        let input = blob(dir.path(), case, "image");
        assert_ne!(got.data, input, "{name}");
    }
}

#[test]
fn a_replay_undistorts_and_counts_the_camera_infos_it_cannot_use() {
    let (w, h) = (56u32, 42u32);
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("camera.mcap");
    let mut bag = BagWriter::create(&input).unwrap();
    let info_topic = bag
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    let image_topic = bag
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    // Frames 0..4: a barrel-distorted camera; 4 and 5: an unknown model; 6: plumb_bob with
    // four coefficients.
    for i in 0..7i64 {
        let header = Header {
            stamp: Time::from_nanos(1_000_000_000 + i * 100_000_000),
            frame_id: "cam".into(),
        };
        let mut info = CameraInfo::centred(header.clone(), w, h, 45.0);
        info.d = vec![-0.2, 0.04, 0.0, 0.0, 0.0];
        if i >= 4 {
            info.distortion_model = "kannala_brandt".into();
        }
        if i == 6 {
            info.distortion_model = "plumb_bob".into();
            info.d.truncate(4);
        }
        let t = header.stamp.to_nanos() as u64;
        bag.write(info_topic, &info, t).unwrap();
        let image = Image {
            header,
            width: w,
            height: h,
            encoding: "yuv422_yuy2".into(),
            step: 2 * w,
            data: (0..2 * w * h).map(|v| (v * 13 % 251) as u8).collect(),
            ..Default::default()
        };
        bag.write(image_topic, &image, t + 1).unwrap();
    }
    bag.finish().unwrap();
    let run = |rectify| {
        let opts = ReplayOptions {
            progress: false,
            rectify,
            engine: EngineConfig {
                window: 2,
                ..EngineConfig::default()
            },
            ..ReplayOptions::default()
        };
        let out = dir.path().join(format!("out-{rectify:?}.mcap"));
        replay(&input, &out, &mut PlaneModel::new(28), &opts).unwrap()
    };
    let s = run(RectifyMode::Auto);
    assert_eq!((s.frames_read, s.frames_used), (7, 4), "{s}");
    assert_eq!(s.dropped["unknown distortion model"], 2, "{s}");
    assert!(s.first_drop["unknown distortion model"].contains("\"kannala_brandt\""));
    assert_eq!(s.dropped["wrong distortion coefficient count"], 1, "{s}");
    let first = &s.first_drop["wrong distortion coefficient count"];
    assert!(
        first.contains("takes 5") && first.contains("image #6"),
        "{first}"
    );
    // `off`: the stream is taken as rectified and D is not read.
    let s = run(RectifyMode::Off);
    assert_eq!((s.frames_used, s.dropped.len()), (7, 0), "{s}");
}
