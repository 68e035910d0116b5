//! The node with `depth_topic`: a peer streams Image + CameraInfo + a 32FC1 depth of 2 m (and,
//! among them, depth images of another size and encoding); the outputs come out in metres
//! (WindowState SCALE_METRIC, `~/depth` twice the test model's depth of 1), the bad depth
//! images are counted by cause, and the node keeps running. Runs in a private network
//! namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use dept3r::msgs::dept3r::{TrackArray, WindowState};
use dept3r::msgs::sensor::{CameraInfo, Image};
use dept3r::pipeline::depth_scale::{DEPTH_ENCODING, DEPTH_SIZE};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::ros::{args, dds::DdsEnv, node};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[test]
fn depth_topic_makes_the_outputs_metric_in_a_private_namespace() {
    in_netns("inner_depth_topic", Duration::from_secs(90));
}

fn depth(w: u32, h: u32, sec: i32, encoding: &str, metres: f32) -> Image {
    Image {
        header: header(sec, "cam_optical"),
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: 0,
        step: 4 * w,
        data: (0..w * h).flat_map(|_| metres.to_le_bytes()).collect(),
    }
}

#[test]
#[ignore = "run inside a private network namespace by depth_topic_makes_the_outputs_metric_in_a_private_namespace"]
fn inner_depth_topic() {
    assert_private_netns();
    let domain = 17;
    let argv: Vec<String> = [
        "--ros-args",
        "-p",
        "window_size:=3",
        "-p",
        "depth_topic:=/cam/depth",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let (_, ros) = args::split(&argv).unwrap();
    let launch = node::Launch::new(ros).unwrap();
    assert_eq!(launch.topics.depth_input.as_deref(), Some("/cam/depth"));
    let shutdown = Arc::new(AtomicBool::new(false));
    let runner = {
        let shutdown = shutdown.clone();
        std::thread::spawn(move || {
            node::run(
                &launch,
                &DdsEnv::localhost(domain),
                Box::new(PlaneModel::new(28)),
                shutdown,
            )
        })
    };
    let mut peer = Peer::new(domain, "tester");
    let img_pub = peer.publisher::<Image>("/image");
    let info_pub = peer.publisher::<CameraInfo>("/camera_info");
    let depth_pub = peer.publisher::<Image>("/cam/depth");
    let depth_out = peer.subscription::<Image>("/dept3r/depth");
    let window = peer.reliable_subscription::<WindowState>("/dept3r/window_state");
    let tracks = peer.reliable_subscription::<TrackArray>("/dept3r/tracks");
    let (mut d, mut w, mut t) = (vec![], vec![], vec![]);
    let start = Instant::now();
    let mut sec = 2000;
    while start.elapsed() < Duration::from_secs(40) && !runner.is_finished() {
        info_pub
            .publish(camera_info(64, 48, 40.0, sec, "cam_optical"))
            .unwrap();
        img_pub.publish(image(64, 48, sec, "cam_optical")).unwrap();
        // Every fourth frame's depth is bad: another size, or another encoding.
        let m = match sec % 8 {
            3 => depth(60, 48, sec, "32FC1", 2.0),
            7 => depth(64, 48, sec, "rgb8", 2.0),
            _ => depth(128, 96, sec, "32FC1", 2.0),
        };
        depth_pub.publish(m).unwrap();
        sec += 1;
        std::thread::sleep(Duration::from_millis(50));
        drain(&depth_out, &mut d);
        drain(&window, &mut w);
        drain(&tracks, &mut t);
        let metric = w
            .iter()
            .filter(|s| s.scale_convention == WindowState::SCALE_METRIC)
            .count();
        if metric >= 4 && sec > 2016 {
            break;
        }
    }
    shutdown.store(true, Ordering::SeqCst);
    let summary = runner.join().unwrap().unwrap();
    let bad = &summary.stats.bad_input;
    assert!(
        bad.get(DEPTH_SIZE).is_some_and(|n| *n >= 1)
            && bad.get(DEPTH_ENCODING).is_some_and(|n| *n >= 1),
        "bad input {bad:?}"
    );
    let metric: Vec<&WindowState> = w
        .iter()
        .filter(|s| s.scale_convention == WindowState::SCALE_METRIC)
        .collect();
    assert!(
        metric.len() >= 4,
        "{} of {} runs metric",
        metric.len(),
        w.len()
    );
    // A metric run's depth image is 2 m where the test model says 1.
    let metric_depth = d.iter().filter(|i| {
        let v = f32::from_le_bytes(i.data[4 * 28 * 5..4 * 28 * 5 + 4].try_into().unwrap());
        (v - 2.0).abs() < 1e-5
    });
    assert!(metric_depth.count() >= 2, "{} depth images", d.len());
    // Track ids carry from run to run on the node too.
    let ids = |a: &TrackArray| a.tracks.iter().map(|t| t.id).collect::<Vec<_>>();
    assert!(
        t.windows(2)
            .any(|p| ids(&p[1]).iter().any(|i| ids(&p[0]).contains(i))),
        "no track id carried over {} runs",
        t.len()
    );
}
