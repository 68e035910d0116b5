//! Bags as rosbag2 writes them, in and out, with rosbags (Python) as the reference: rosbag2
//! directories out (metadata.yaml read by rosbags, QoS in Humble's form), sqlite3 `.db3` and
//! split bags in (written by rosbags, replayed with the same outputs as the plain `.mcap`),
//! `rosbags-convert` round trips, and inputs that are corrupt or whose metadata lies.

#[path = "python/pyrun.rs"]
mod pyrun;

use dept3r::bag::{
    recover, replay, BagError, BagSource, BagWriter, Qos, ReplayOptions, ReplaySummary,
};
use dept3r::msgs::dept3r::TrackArray;
use dept3r::msgs::visualization::MarkerArray;
use dept3r::msgs::{from_cdr, to_cdr, Time};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::EngineConfig;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

const T0: i64 = 1_700_000_000_000_000_000;
const DT: i64 = 100_000_000;

fn make_bag(out: &Path, extra: &[&str]) {
    let mut args = vec![OsStr::new("rosbags"), out.as_os_str()];
    args.extend(extra.iter().map(OsStr::new));
    pyrun::run_python("make_bag.py", &args);
}

fn opts() -> ReplayOptions {
    ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 3,
            stride: 1,
            track_step: 7,
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    }
}

/// Replays `input` into `out` with the plane model, copying the inputs too.
fn replay_with_inputs(input: &Path, out: &Path) -> ReplaySummary {
    replay(
        input,
        out,
        &mut PlaneModel::new(28),
        &ReplayOptions {
            with_inputs: true,
            ..opts()
        },
    )
    .unwrap()
}

/// Every message of a bag as (topic, log time, data), in read order. The window state carries
/// the measured inference latency, so its data is left out of comparisons between runs. Track
/// ids are unique for the life of the process, so two replays in one test give the same tracks
/// other ids: tracks and markers are compared with their ids numbered by first appearance
/// (and the markers without their colour, which follows the id).
fn messages(path: &Path) -> Vec<(String, u64, Vec<u8>)> {
    let mut s = BagSource::open(path, 1 << 28).unwrap();
    let mut out = Vec::new();
    let mut track_ids = std::collections::HashMap::new();
    let mut marker_ids = std::collections::HashMap::new();
    while let Some(m) = s.next_message().unwrap() {
        let topic = m.channel.topic.as_str();
        let data = if topic.ends_with("/window_state") {
            Vec::new()
        } else if topic.ends_with("/tracks") {
            let mut t: TrackArray = from_cdr(&m.data).unwrap();
            for track in &mut t.tracks {
                let n = track_ids.len() as u64;
                track.id = *track_ids.entry(track.id).or_insert(n);
            }
            to_cdr(&t).unwrap()
        } else if topic.ends_with("/track_markers") {
            let mut a: MarkerArray = from_cdr(&m.data).unwrap();
            for marker in &mut a.markers {
                let n = marker_ids.len() as i32;
                marker.id = *marker_ids.entry(marker.id).or_insert(n);
                // Its colour is a function of the id.
                marker.color = Default::default();
            }
            to_cdr(&a).unwrap()
        } else {
            m.data.to_vec()
        };
        out.push((m.channel.topic.clone(), m.log_time, data));
    }
    out
}

fn names_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn directory_output_with_inputs_is_read_by_rosbags_and_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    // Frames 2 and 6 are 16UC1, which the pipeline does not take: they are not copied either.
    make_bag(
        &input,
        &["--frames", "8", "--encodings", "rgb8,bgr8,16UC1,mono8"],
    );
    let out = dir.path().join("run");
    let s = replay_with_inputs(&input, &out);
    assert_eq!((s.frames_used, s.windows), (6, 4), "{s}");
    assert_eq!(s.inputs_written, 12, "{s}");
    assert_eq!(s.output, out);
    assert!(s.metadata_mismatches.is_empty(), "{s}");
    assert_eq!(names_in(&out), ["metadata.yaml", "run_0.mcap"]);
    assert_eq!(names_in(dir.path()), ["in", "run"]);

    let query: Vec<i64> = [3, 4, 5, 7].iter().map(|i| T0 + i * DT).collect();
    let expect = serde_json::json!({
        "stamps": query.iter().map(|t| [t / 1_000_000_000, t % 1_000_000_000]).collect::<Vec<_>>(),
        "log_times": query,
        "frame_id": "cam_optical",
        "world_frame": "dept3r_world",
        "namespace": "/dept3r",
        "height": 14,
        "width": 28,
        "window": 3,
        "has_motion": true,
        "motion_steps": 2,
        "track_len": 2,
        "inputs": {
            "/cam/image_raw": ["sensor_msgs/msg/Image", 6],
            "/cam/camera_info": ["sensor_msgs/msg/CameraInfo", 6],
        },
    });
    let ej = dir.path().join("expect.json");
    std::fs::write(&ej, expect.to_string()).unwrap();
    let text = pyrun::run_python("check_output.py", &[out.as_os_str(), ej.as_os_str()]);
    assert!(text.contains("checked 9 topics x 4 outputs"), "{text}");
    let text = pyrun::run_python("check_rosbag2_dir.py", &[out.as_os_str()]);
    assert!(
        // 4 outputs of 9 per-run topics, one map (0.3 s of stamps at 1 Hz), 12 inputs.
        text.contains("rosbag2 dir ok: 49 messages, 12 topics"),
        "{text}"
    );
    // The input copies are the messages as read, at their log times.
    let read = messages(&input);
    let copied: Vec<_> = messages(&out)
        .into_iter()
        .filter(|(t, _, _)| t == "/cam/image_raw")
        .collect();
    let used: Vec<_> = read
        .into_iter()
        .filter(|(t, lt, _)| t == "/cam/image_raw" && ![2, 6].contains(&((*lt as i64 - T0) / DT)))
        .collect();
    assert_eq!(copied, used);
}

#[test]
fn db3_and_split_bags_replay_with_the_same_outputs_as_the_mcap() {
    let dir = tempfile::tempdir().unwrap();
    let frames = ["--frames", "7"];
    let cases: [(&str, &[&str]); 4] = [
        ("mcap", &[]),
        ("db3", &["--storage", "sqlite3"]),
        ("split_mcap", &["--split", "3"]),
        ("split_db3", &["--storage", "sqlite3", "--split", "4"]),
    ];
    let mut outputs = Vec::new();
    for (name, extra) in cases {
        let input = dir.path().join(name);
        let args: Vec<&str> = frames.iter().chain(extra.iter()).copied().collect();
        make_bag(&input, &args);
        let out = dir.path().join(format!("{name}.mcap"));
        let mut model = PlaneModel::new(28);
        let s = replay(&input, &out, &mut model, &opts()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            (s.frames_read, s.frames_used, s.windows),
            (7, 7, 5),
            "{name}: {s}"
        );
        assert!(s.metadata_mismatches.is_empty(), "{name}: {s}");
        assert_eq!(s.skipped_messages, 0, "{name}: {s}");
        outputs.push((name, messages(&out)));
    }
    let files = |name: &str| names_in(&dir.path().join(name));
    assert_eq!(files("db3"), ["db3.db3", "metadata.yaml"]);
    assert_eq!(
        files("split_db3"),
        ["metadata.yaml", "split_db3_0.db3", "split_db3_1.db3"]
    );
    let (_, reference) = &outputs[0];
    // 9 per-run topics, and one map within the 1 s of map.rate.
    assert_eq!(reference.len(), 5 * 9 + 1);
    for (name, got) in &outputs[1..] {
        let differ: Vec<(&str, u64)> = got
            .iter()
            .zip(reference)
            .filter(|(a, b)| a != b)
            .map(|(a, _)| (a.0.as_str(), a.1))
            .collect();
        assert!(
            got.len() == reference.len() && differ.is_empty(),
            "{name}: {} messages against the .mcap's {}; these differ: {differ:?}",
            got.len(),
            reference.len()
        );
    }
    // A single .db3 file, without its directory, reads too.
    let mut model = PlaneModel::new(28);
    let single = dir.path().join("db3/db3.db3");
    let s = replay(
        &single,
        &dir.path().join("single.mcap"),
        &mut model,
        &opts(),
    )
    .unwrap();
    assert_eq!(s.windows, 5, "{s}");
}

#[test]
fn rosbags_convert_round_trips_the_output() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    make_bag(&input, &["--frames", "4"]);
    let out = dir.path().join("out");
    replay_with_inputs(&input, &out);
    let ours = messages(&out);
    let to_db3 = dir.path().join("as_db3");
    let back = dir.path().join("back");
    for (src, dst, storage) in [(&out, &to_db3, "sqlite3"), (&to_db3, &back, "mcap")] {
        let run = Command::new("rosbags-convert")
            .args([OsStr::new("--src"), src.as_os_str()])
            .args([OsStr::new("--dst"), dst.as_os_str()])
            .args(["--dst-storage", storage])
            .output()
            .unwrap_or_else(|e| {
                panic!("cannot run rosbags-convert ({e}): pip install -r tests/requirements.txt")
            });
        assert!(
            run.status.success(),
            "rosbags-convert {} -> {storage}: {}",
            src.display(),
            String::from_utf8_lossy(&run.stderr)
        );
    }
    assert!(names_in(&to_db3).iter().any(|n| n.ends_with(".db3")));
    let sort = |mut v: Vec<(String, u64, Vec<u8>)>| {
        v.sort();
        v
    };
    let ours = sort(ours);
    assert_eq!(ours.len(), 2 * 9 + 1 + 4 * 2, "outputs and inputs");
    assert!(
        sort(messages(&to_db3)) == ours,
        "our output through sqlite3 differs"
    );
    assert!(
        sort(messages(&back)) == ours,
        "our output back in mcap differs"
    );
    // What rosbags wrote replays again (its depth output is an Image topic too, so the input
    // topic is named).
    let mut model = PlaneModel::new(28);
    let again = ReplayOptions {
        image_topic: Some("/cam/image_raw".into()),
        ..opts()
    };
    let s = replay(&back, &dir.path().join("again.mcap"), &mut model, &again).unwrap();
    assert_eq!(s.windows, 2, "{s}");
}

/// A sqlite3 bag directory of 5 frames, for the damage cases.
fn db3_bag(dir: &Path) -> (PathBuf, PathBuf) {
    let bag = dir.join("bag");
    make_bag(&bag, &["--frames", "5", "--storage", "sqlite3"]);
    let db = bag.join("bag.db3");
    (bag, db)
}

#[test]
fn corrupt_db3_files_fail_clearly_or_are_counted() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    // Not a database at all.
    let junk = dir.path().join("junk.db3");
    std::fs::write(&junk, b"this is not a database, just text").unwrap();
    let mut model = PlaneModel::new(28);
    let e = replay(&junk, &out, &mut model, &opts())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("junk.db3") && e.contains("not an SQLite database"),
        "{e}"
    );
    // An SQLite database without rosbag2's tables.
    let other = dir.path().join("other.db3");
    rusqlite::Connection::open(&other)
        .unwrap()
        .execute_batch("CREATE TABLE t(x INTEGER);")
        .unwrap();
    let e = replay(&other, &out, &mut model, &opts())
        .unwrap_err()
        .to_string();
    assert!(e.contains("other.db3") && e.contains("topics"), "{e}");
    assert!(!out.exists());

    // Rows that cannot be messages: a topic id the topics table lacks, a blob over the
    // record-length limit, a text value. Skipped, counted, the first one named.
    let (bag, db) = db3_bag(dir.path());
    let c = rusqlite::Connection::open(&db).unwrap();
    c.execute_batch(&format!(
        "INSERT INTO messages(topic_id, timestamp, data) VALUES (99, {t}, x'00');
         INSERT INTO messages(topic_id, timestamp, data) VALUES (1, {t}, zeroblob(3000000));
         INSERT INTO messages(topic_id, timestamp, data) VALUES (1, {t}, 'text');",
        t = T0 + 1
    ))
    .unwrap();
    drop(c);
    let limited = ReplayOptions {
        record_length_limit: 1 << 20,
        ..opts()
    };
    let s = replay(&bag, &out, &mut model, &limited).unwrap();
    assert_eq!(s.skipped_messages, 3, "{s}");
    let first = s.first_skipped_message.as_deref().unwrap();
    assert!(first.contains("topic_id 99"), "{first}");
    assert!(s.to_string().contains("3 input message(s) skipped"), "{s}");
    // metadata.yaml does not know these rows: the file holds more than it says.
    assert_eq!(s.windows, 3, "{s}");
    let strict = ReplayOptions {
        strict: true,
        ..limited
    };
    let e = replay(&bag, &dir.path().join("strict.mcap"), &mut model, &strict).unwrap_err();
    assert!(matches!(e, BagError::Integrity(_)), "{e}");
    assert!(e.to_string().contains("topic_id 99"), "{e}");
    assert!(!dir.path().join("strict.mcap").exists());
}

#[test]
fn metadata_that_lies_about_the_files_fails_clearly_or_is_counted() {
    let dir = tempfile::tempdir().unwrap();
    let (bag, _) = db3_bag(dir.path());
    let meta = bag.join("metadata.yaml");
    let text = std::fs::read_to_string(&meta).unwrap();
    let mut model = PlaneModel::new(28);
    let out = dir.path().join("o");

    // Wrong counts: the replay runs, and says so; --strict refuses.
    assert!(text.contains("message_count: 10"), "{text}");
    std::fs::write(
        &meta,
        text.replace("message_count: 10", "message_count: 12"),
    )
    .unwrap();
    let s = replay(&bag, &out, &mut model, &opts()).unwrap();
    assert!(
        s.metadata_mismatches
            .iter()
            .any(|m| m.contains("message_count 12") && m.contains("hold 10")),
        "{s}"
    );
    assert!(s.to_string().contains("WARNING: metadata.yaml says"), "{s}");
    let strict = ReplayOptions {
        strict: true,
        ..opts()
    };
    let e = replay(&bag, &dir.path().join("o2"), &mut model, &strict).unwrap_err();
    assert!(e.to_string().contains("message_count 12"), "{e}");
    assert!(!dir.path().join("o2").exists());
    assert!(!names_in(dir.path()).iter().any(|n| n.contains("partial")));

    // A listed file that is not there, or that is not a bag.
    std::fs::write(&meta, text.replace("bag.db3", "bag_7.db3")).unwrap();
    let e = replay(&bag, &dir.path().join("o3"), &mut model, &opts())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("\"bag_7.db3\"") && e.contains("metadata.yaml"),
        "{e}"
    );
    std::fs::write(bag.join("bag_7.db3"), b"garbage").unwrap();
    let e = replay(&bag, &dir.path().join("o3"), &mut model, &opts())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bag_7.db3") && e.contains("not an SQLite database"),
        "{e}"
    );
    // Not metadata at all.
    std::fs::write(&meta, "- just\n- a list\n").unwrap();
    let e = replay(&bag, &dir.path().join("o3"), &mut model, &opts())
        .unwrap_err()
        .to_string();
    assert!(e.contains("metadata.yaml"), "{e}");
    assert!(!dir.path().join("o3").exists());
}

#[test]
fn output_directories_are_never_merged_into_and_a_killed_writer_can_be_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    make_bag(&input, &["--frames", "3"]);
    // An existing non-empty directory is refused before anything is written.
    let busy = dir.path().join("busy");
    std::fs::create_dir(&busy).unwrap();
    std::fs::write(busy.join("keep"), b"x").unwrap();
    let mut model = PlaneModel::new(28);
    let e = replay(&input, &busy, &mut model, &opts())
        .unwrap_err()
        .to_string();
    assert!(e.contains("busy") && e.contains("not empty"), "{e}");
    assert_eq!(names_in(&busy), ["keep"]);
    assert_eq!(names_in(dir.path()), ["busy", "in"]);

    // A writer that dies (no Drop, no finish) leaves only its partial directory, whose
    // partial .mcap `bag recover` reads from the directory itself.
    let dst = dir.path().join("run");
    let mut w = BagWriter::create_output(&dst, None).unwrap();
    let ch = w.add_topic::<Time>("/t", &Qos::default()).unwrap();
    for t in 0..3 {
        w.write(ch, &Time::default(), t).unwrap();
    }
    w.flush().unwrap();
    let partial = w.partial_dir().unwrap().to_path_buf();
    std::mem::forget(w);
    assert!(!dst.exists());
    let fixed = dir.path().join("fixed.mcap");
    let r = recover(&partial, &fixed, 1 << 20).unwrap();
    assert_eq!(r.messages, 3, "{r}");
    // The next writer of the same directory replaces the stale partial one.
    let w = BagWriter::create_output(&dst, None).unwrap();
    w.finish().unwrap();
    assert!(!partial.exists() && dst.join("metadata.yaml").exists());
}
