//! The persistent odometry frame through the replay: a 32-frame synthetic bag (`dept3r synth
//! --bag --frames 32`) replayed with window 8 and stride 2. `/tf` never has the image frame as
//! a child; the chain stays one segment and each run's pose of the frame it shares with the
//! previous run lands where the previous run put it, within what the fit allows; and with the
//! ground-truth oracle the chained trajectory's ATE is under 1% of the path.

use dept3r::bag::synth_bag::{write_synthetic_bag, SynthBagOptions};
use dept3r::bag::{replay, BagReader, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::eval::odometry::{trajectory_error, OracleWindowModel};
use dept3r::msgs::dept3r::WindowState;
use dept3r::msgs::from_cdr;
use dept3r::msgs::nav::{Odometry, Path as NavPath};
use dept3r::msgs::tf2::TFMessage;
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::{EngineConfig, WindowModel};
use dept3r::synth::{Sequence, SynthConfig};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::path::Path;

const FRAME: &str = "camera_optical_frame";

fn synth_bag(dir: &Path) -> std::path::PathBuf {
    let cfg = SynthConfig {
        seed: 5,
        frames: 32,
        width: 112,
        height: 84,
        ..Default::default()
    };
    let seq = Sequence::render(&cfg).unwrap();
    let path = dir.join("synth32.mcap");
    write_synthetic_bag(&seq, &path, &SynthBagOptions::default()).unwrap();
    path
}

struct Out {
    tf: Vec<TFMessage>,
    states: Vec<WindowState>,
    odom: Vec<Odometry>,
    paths: Vec<NavPath>,
}

fn run(input: &Path, out: &Path, model: &mut dyn WindowModel) -> Out {
    run_with_depth(input, out, model, None)
}

/// [`run`], with `depth_topic` as the replay's `--depth-topic`.
fn run_with_depth(
    input: &Path,
    out: &Path,
    model: &mut dyn WindowModel,
    depth_topic: Option<&str>,
) -> Out {
    let opts = ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 8,
            stride: 2,
            ..EngineConfig::default()
        },
        depth_topic: depth_topic.map(str::to_string),
        ..ReplayOptions::default()
    };
    let s = replay(input, out, model, &opts).unwrap();
    // Windows end at frames 7, 9, ..., 31.
    assert_eq!(s.windows, 13, "{s}");
    let mut r = BagReader::open(out, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
    let mut o = Out {
        tf: vec![],
        states: vec![],
        odom: vec![],
        paths: vec![],
    };
    while let Some(m) = r.next_message().unwrap() {
        match m.channel.topic.as_str() {
            "/tf" => o.tf.push(from_cdr(&m.data).unwrap()),
            "/dept3r/window_state" => o.states.push(from_cdr(&m.data).unwrap()),
            "/dept3r/odom" => o.odom.push(from_cdr(&m.data).unwrap()),
            "/dept3r/path" => o.paths.push(from_cdr(&m.data).unwrap()),
            _ => {}
        }
    }
    assert_eq!(o.tf.len(), 13);
    for tf in &o.tf {
        for t in &tf.transforms {
            assert_ne!(
                t.child_frame_id, FRAME,
                "/tf gives the image frame a parent"
            );
            assert_eq!(
                (t.header.frame_id.as_str(), t.child_frame_id.as_str()),
                (FRAME, "dept3r_odom")
            );
        }
    }
    o
}

/// Frame `i` of a WindowState's window in odom.
fn in_odom(s: &WindowState, i: usize) -> Vector3<f64> {
    let q = &s.odom_from_world.orientation;
    let r = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
    let t = &s.odom_from_world.position;
    let c = &s.camera_poses[i].position;
    r * Vector3::new(c.x, c.y, c.z) * s.odom_scale + Vector3::new(t.x, t.y, t.z)
}

/// Each run's pose of its newest shared frame (the previous run's query) agrees with the
/// previous run's, within three times the fit's RMS residual; the odometry is the run's
/// newest camera; the path grows by one pose per run.
fn assert_continuous(o: &Out) -> f64 {
    let mut extent: f64 = 0.0;
    for (k, s) in o.states.iter().enumerate() {
        let newest = in_odom(s, s.stamps.len() - 1);
        let p = &o.odom[k].pose.pose.position;
        assert!(
            (newest - Vector3::new(p.x, p.y, p.z)).norm() < 1e-9,
            "run {k}"
        );
        assert_eq!(o.paths[k].poses.len(), k + 1);
        extent = extent.max(newest.norm());
        if k == 0 {
            assert!(s.new_segment && s.segment == 1);
            continue;
        }
        assert!(!s.new_segment, "run {k} started a new segment: {s:?}");
        let prev = &o.states[k - 1];
        let stamp = prev.stamps.last().unwrap();
        let i = s.stamps.iter().position(|t| t == stamp).unwrap();
        let jump = (in_odom(s, i) - in_odom(prev, prev.stamps.len() - 1)).norm();
        let allowed = 3.0 * s.fit_rms + 1e-6 * extent.max(1.0);
        assert!(
            jump <= allowed,
            "run {k}: the shared frame moved {jump} (fit rms {}, {} of {} inliers)",
            s.fit_rms,
            s.fit_inliers,
            s.fit_correspondences
        );
    }
    extent
}

#[test]
fn the_oracle_chains_into_one_segment_with_an_ate_under_one_percent() {
    let dir = tempfile::tempdir().unwrap();
    let bag = synth_bag(dir.path());
    let out = dir.path().join("oracle.mcap");
    let mut oracle = OracleWindowModel::from_bag(&bag, 112).unwrap();
    let o = run(&bag, &out, &mut oracle);
    let extent = assert_continuous(&o);
    assert!(extent > 0.0, "the camera moves");
    // Each window has its own scale (the oracle's), the chain carries the first one's.
    let scales: Vec<f64> = o.states.iter().map(|s| s.odom_scale).collect();
    assert!(
        scales.iter().any(|s| (s - scales[0]).abs() > 0.1),
        "{scales:?}"
    );
    for s in &o.states[1..] {
        assert!(
            s.fit_inliers as f64 > 0.9 * s.fit_correspondences as f64,
            "{s:?}"
        );
    }
    let e = trajectory_error(&bag, &out, "/dept3r").unwrap();
    assert_eq!((e.matched, e.segments), (13, 1));
    assert!(e.path_length > 0.0);
    assert!(e.fraction() < 0.01, "{e}");
}

#[test]
fn the_test_model_chains_and_tf_never_parents_the_image_frame() {
    let dir = tempfile::tempdir().unwrap();
    let bag = synth_bag(dir.path());
    let out = dir.path().join("plane.mcap");
    let mut m = PlaneModel::new(56);
    let o = run(&bag, &out, &mut m);
    assert_continuous(&o);
}

/// With the ground truth's depth as the depth topic every run is in metres, so the chain holds
/// its scale at one and carries the metric scale: the odometry's path is as long as the true
/// one, although the oracle gives each window a scale of its own.
#[test]
fn a_depth_topic_makes_the_chain_metric() {
    let dir = tempfile::tempdir().unwrap();
    let bag = synth_bag(dir.path());
    let out = dir.path().join("metric.mcap");
    let mut oracle = OracleWindowModel::from_bag(&bag, 112).unwrap();
    let o = run_with_depth(&bag, &out, &mut oracle, Some("/ground_truth/depth"));
    assert_continuous(&o);
    for s in &o.states {
        assert_eq!(s.scale_convention, WindowState::SCALE_METRIC, "{s:?}");
        assert!((s.odom_scale - 1.0).abs() < 1e-9, "{}", s.odom_scale);
    }
    let e = trajectory_error(&bag, &out, "/dept3r").unwrap();
    assert_eq!((e.matched, e.segments), (13, 1));
    let position = |o: &Odometry| {
        let p = &o.pose.pose.position;
        Vector3::new(p.x, p.y, p.z)
    };
    let length: f64 = o
        .odom
        .windows(2)
        .map(|w| (position(&w[1]) - position(&w[0])).norm())
        .sum();
    assert!(
        (length / e.path_length - 1.0).abs() < 0.05,
        "odometry path {length} m, true path {} m",
        e.path_length
    );
}
