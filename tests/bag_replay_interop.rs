//! End-to-end replay interop: an input bag written by each Python package (rosbags, and mcap +
//! mcap-ros2-support) is replayed with the deterministic plane model, and the output bag is
//! decoded by both packages with field-level checks (tests/python/check_output.py).

#[path = "python/pyrun.rs"]
mod pyrun;

use dept3r::bag::{replay, ReplayOptions};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::{EngineConfig, MotionSource, TrackMode};
use std::path::Path;

const T0: i64 = 1_700_000_000_000_000_000;
const DT: i64 = 100_000_000;

fn make_bag(writer: &str, out: &Path, extra: &[&str]) {
    let mut args = vec![writer.as_ref(), out.as_os_str()];
    args.extend(extra.iter().map(|s| std::ffi::OsStr::new(*s)));
    pyrun::run_python("make_bag.py", &args);
}

fn replay_and_check(writer: &str, input_name: &str, over_window: bool) {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join(input_name);
    // Frames 2 and 6 are 16UC1, which the pipeline does not take: they are skipped and counted.
    make_bag(
        writer,
        &input,
        &["--frames", "8", "--encodings", "rgb8,bgr8,16UC1,mono8"],
    );
    let out = dir.path().join("out.mcap");
    let mut model = PlaneModel::new(28);
    let opts = ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 3,
            stride: 1,
            track_step: 7,
            track_mode: if over_window {
                TrackMode::OverWindow
            } else {
                TrackMode::Query
            },
            motion_source: if over_window {
                MotionSource::Previous
            } else {
                MotionSource::Oldest
            },
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    };
    let s = replay(&input, &out, &mut model, &opts).unwrap();
    assert_eq!(s.frames_read, 8, "{s}");
    assert_eq!(s.frames_used, 6, "{s}");
    assert_eq!(s.dropped.get("unsupported image encoding"), Some(&2), "{s}");
    assert!(
        s.first_drop["unsupported image encoding"].contains("16UC1"),
        "{s}"
    );
    assert_eq!(s.windows, 4, "{s}");
    assert_eq!(s.latencies.len(), 4);
    assert!(s.truncated.is_none());
    assert_eq!(s.image_topic.as_deref(), Some("/cam/image_raw"));
    assert_eq!(s.info_topic.as_deref(), Some("/cam/camera_info"));
    // Over the window: one pass per window time.
    assert_eq!(model.calls, if over_window { 12 } else { 4 });
    // Used frames are 0 1 3 4 5 7; windows of 3 end at frames 3, 4, 5, 7.
    let query: Vec<i64> = [3, 4, 5, 7].iter().map(|i| T0 + i * DT).collect();
    let expect = serde_json::json!({
        "stamps": query.iter().map(|t| [t / 1_000_000_000, t % 1_000_000_000]).collect::<Vec<_>>(),
        "log_times": query,
        "frame_id": "cam_optical",
        "world_frame": "dept3r_world",
        "namespace": "/dept3r",
        // 56x42 scaled to width 28 is 28x21, centre-cropped to 14 rows.
        "height": 14,
        "width": 28,
        "window": 3,
        "has_motion": true,
        "motion_steps": if over_window { 1 } else { 2 },
        "track_len": if over_window { 3 } else { 2 },
    });
    let ej = dir.path().join("expect.json");
    std::fs::write(&ej, expect.to_string()).unwrap();
    let out_text = pyrun::run_python("check_output.py", &[out.as_os_str(), ej.as_os_str()]);
    assert!(
        out_text.contains("checked 9 topics x 4 outputs"),
        "{out_text}"
    );
    // No temporary file is left beside the output.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(!names.iter().any(|n| n.contains("partial")), "{names:?}");
}

#[test]
fn replay_of_a_rosbags_bag_is_read_by_both_packages() {
    // A rosbag2 directory (metadata.yaml + .mcap); CameraInfo follows each image.
    replay_and_check("rosbags", "in_rosbags", false);
}

#[test]
fn replay_of_an_mcap_ros2_bag_is_read_by_both_packages() {
    // A bare zstd .mcap; CameraInfo precedes each image.
    replay_and_check("mcap", "in.mcap", false);
}

#[test]
fn over_window_tracks_and_previous_frame_motion_survive_the_round_trip() {
    replay_and_check("mcap", "in.mcap", true);
}
