//! Issue 5 test (a): the node in-process with the deterministic test model; a second
//! participant streams synthetic Image + CameraInfo and checks every output topic's type,
//! frame_id, stamp (equal to an input stamp) and size. Runs in a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use dept3r::msgs::dept3r::{TrackArray, WindowState};
use dept3r::msgs::diagnostic::DiagnosticArray;
use dept3r::msgs::sensor::{CameraInfo, Image, PointCloud2};
use dept3r::msgs::tf2::TFMessage;
use dept3r::msgs::visualization::MarkerArray;
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::ros::{args, dds::DdsEnv, node};
use image::ImageEncoder;
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[test]
fn outputs_match_inputs_in_a_private_namespace() {
    in_netns("inner_outputs_match_inputs", Duration::from_secs(90));
}

#[test]
#[ignore = "run inside a private network namespace by outputs_match_inputs_in_a_private_namespace"]
fn inner_outputs_match_inputs() {
    assert_private_netns();
    let domain = 11;
    let argv: Vec<String> = [
        "--ros-args",
        "-p",
        "window_size:=3",
        "-p",
        "world_frame:=test_world",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let (_, ros) = args::split(&argv).unwrap();
    let launch = node::Launch::new(ros).unwrap();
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
    let points = peer.subscription::<PointCloud2>("/dept3r/points");
    let motion = peer.subscription::<PointCloud2>("/dept3r/motion");
    let depth = peer.subscription::<Image>("/dept3r/depth");
    // The small outputs are reliable by default: a reliable reader (RViz's default) sees them.
    let tracks = peer.reliable_subscription::<MarkerArray>("/dept3r/track_markers");
    let track_array = peer.reliable_subscription::<TrackArray>("/dept3r/tracks");
    let window = peer.reliable_subscription::<WindowState>("/dept3r/window_state");
    let tf = peer.subscription::<TFMessage>("/tf");
    let diag = peer.subscription::<DiagnosticArray>("/diagnostics");
    // The relative-name bug of ros2-client would put outputs on rt//...; nothing may arrive
    // on the un-prefixed name either.
    let stray = peer.subscription::<PointCloud2>("/points");

    let (mut p, mut m, mut d, mut t, mut ta, mut w, mut f, mut g, mut s) = (
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
        vec![],
    );
    let mut sent = BTreeSet::new();
    let start = Instant::now();
    let mut sec = 1000;
    while start.elapsed() < Duration::from_secs(40) && !runner.is_finished() {
        info_pub
            .publish(camera_info(64, 48, 40.0, sec, "cam_optical"))
            .unwrap();
        img_pub.publish(image(64, 48, sec, "cam_optical")).unwrap();
        sent.insert((sec, 500u32));
        sec += 1;
        std::thread::sleep(Duration::from_millis(50));
        drain(&points, &mut p);
        drain(&motion, &mut m);
        drain(&depth, &mut d);
        drain(&tracks, &mut t);
        drain(&track_array, &mut ta);
        drain(&window, &mut w);
        drain(&tf, &mut f);
        drain(&diag, &mut g);
        drain(&stray, &mut s);
        let all = [
            p.len(),
            m.len(),
            d.len(),
            t.len(),
            ta.len(),
            w.len(),
            f.len(),
            g.len(),
        ];
        if all.iter().all(|n| *n >= 2) {
            break;
        }
    }
    shutdown.store(true, Ordering::SeqCst);
    let summary = runner.join().unwrap().unwrap();
    for (name, n) in [
        ("points", p.len()),
        ("motion", m.len()),
        ("depth", d.len()),
        ("track_markers", t.len()),
        ("tracks", ta.len()),
        ("window_state", w.len()),
        ("tf", f.len()),
        ("diagnostics", g.len()),
    ] {
        assert!(n >= 2, "{name}: {n} messages; stats {:?}", summary.stats);
    }
    assert!(s.is_empty(), "outputs leaked onto /points");
    let in_stamps = |h: &dept3r::msgs::Header| sent.contains(&(h.stamp.sec, h.stamp.nanosec));

    // 64x48 at model width 28: 28x21, cropped to a multiple of 14 rows = 28x14.
    for c in &p {
        assert_eq!(c.header.frame_id, "cam_optical");
        assert!(in_stamps(&c.header), "points stamp {:?}", c.header.stamp);
        assert_eq!((c.width, c.height), (28, 14));
        assert_eq!(c.data.len(), (c.row_step * c.height) as usize);
        let names: Vec<&str> = c.fields.iter().map(|f| f.name.as_str()).collect();
        assert!(names.starts_with(&["x", "y", "z"]), "{names:?}");
    }
    for c in &m {
        assert_eq!(c.header.frame_id, "cam_optical");
        assert!(in_stamps(&c.header));
        assert_eq!((c.width, c.height), (28, 14));
        assert!(
            c.fields.iter().any(|f| f.name == "dx"),
            "motion fields {:?}",
            c.fields
        );
    }
    for i in &d {
        assert_eq!(i.header.frame_id, "cam_optical");
        assert!(in_stamps(&i.header));
        assert_eq!((i.width, i.height, i.encoding.as_str()), (28, 14, "32FC1"));
        assert_eq!(i.data.len(), 28 * 14 * 4);
    }
    for a in &t {
        assert!(!a.markers.is_empty());
        for mk in &a.markers {
            assert_eq!(mk.header.frame_id, "cam_optical");
            assert!(in_stamps(&mk.header));
        }
    }
    for a in &ta {
        assert_eq!(a.header.frame_id, "cam_optical");
        assert!(in_stamps(&a.header));
        assert!(!a.tracks.is_empty());
    }
    for s in &w {
        assert_eq!(s.header.frame_id, "test_world");
        assert!(in_stamps(&s.header));
        assert_eq!(s.stamps.len(), 3, "window of 3");
        assert_eq!(s.stamps.last(), Some(&s.header.stamp));
        assert_eq!((s.input_width, s.input_height), (28, 14));
    }
    for m in &f {
        assert_eq!(m.transforms.len(), 1);
        let tr = &m.transforms[0];
        // The image frame parents the odometry frame: TF never gives it a second parent.
        assert_eq!(tr.header.frame_id, "cam_optical");
        assert_eq!(tr.child_frame_id, "dept3r_odom");
        assert!(in_stamps(&tr.header));
    }
    // The same stamp on every output of one window.
    let last = w.last().unwrap().header.stamp;
    assert!(p.iter().any(|c| c.header.stamp == last) || p.last().unwrap().header.stamp > last);
    let dg = g.last().unwrap();
    assert_eq!(dg.status[0].hardware_id, "/dept3r");
    let windows: u64 = diag_value(dg, "windows published")
        .unwrap()
        .parse()
        .unwrap();
    assert!(windows >= 1, "{dg:?}");
    assert!(diag_value(dg, "inference latency p50 (ms)").is_some_and(|v| v != "n/a"));
    assert!(summary.stats.windows >= 2);
    assert_eq!(
        summary.stats.bad_input.len(),
        0,
        "{:?}",
        summary.stats.bad_input
    );
}

#[test]
fn parameter_services_in_a_private_namespace() {
    in_netns("inner_parameter_services", Duration::from_secs(90));
}

/// What `ros2 param set` does: call `<node>/set_parameters` (rcl_interfaces, the Fast DDS
/// request/reply mapping). An invalid value is refused with the reason, a start-up parameter is
/// refused, and a valid window size applies from the next window. `ros2 param describe`'s
/// `<node>/describe_parameters` gives the declaration's description, range and read-only flag.
#[test]
#[ignore = "run inside a private network namespace by parameter_services_in_a_private_namespace"]
fn inner_parameter_services() {
    use ros2_client::rcl_interfaces::{
        DescribeParametersRequest, DescribeParametersResponse, SetParametersRequest,
        SetParametersResponse,
    };
    use ros2_client::{Name, Parameter, ParameterValue, ServiceMapping, ServiceTypeName};
    assert_private_netns();
    let domain = 12;
    let argv: Vec<String> = ["--ros-args", "-p", "window_size:=3"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let (_, ros) = args::split(&argv).unwrap();
    let launch = node::Launch::new(ros).unwrap();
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
    let mut peer = Peer::new(domain, "param_tester");
    let img_pub = peer.publisher::<Image>("/image");
    let info_pub = peer.publisher::<CameraInfo>("/camera_info");
    let window = peer.subscription::<WindowState>("/dept3r/window_state");
    let qos = ros2_client::QosProfile::publisher_default()
        .history(ros2_client::qos::History::KeepLast { depth: 10 });
    let client = peer
        .node
        .create_client::<SetParametersRequest, SetParametersResponse>(
            ServiceMapping::Enhanced,
            &Name::new("/dept3r", "set_parameters").unwrap(),
            &ServiceTypeName::new("rcl_interfaces", "SetParameters"),
            qos.clone(),
            qos,
        )
        .unwrap();
    // Retries until the service is matched; returns (successful, reason).
    let set = |name: &str, value: ParameterValue| -> (bool, String) {
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline {
            let req = SetParametersRequest {
                parameter: vec![Parameter {
                    name: name.into(),
                    value: value.clone(),
                }
                .into()],
            };
            let Ok(id) = client.send_request(req) else {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            };
            let wait = Instant::now() + Duration::from_millis(700);
            while Instant::now() < wait {
                if let Ok(Some((rid, resp))) = client.receive_response() {
                    if rid == id {
                        let r = &resp.results[0];
                        return (r.successful, r.reason.clone());
                    }
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        panic!("no answer from /dept3r/set_parameters");
    };
    let (ok, reason) = set("window_size", ParameterValue::Integer(1));
    assert!(
        !ok && reason.contains("window_size") && reason.contains("outside"),
        "{reason}"
    );
    let (ok, reason) = set("window_size", ParameterValue::String("big".into()));
    // ros2-client refuses a type change itself, naming the parameter and both types.
    assert!(
        !ok && reason.contains("window_size") && reason.contains("String"),
        "{reason}"
    );
    let (ok, reason) = set("model.weights", ParameterValue::String("/x".into()));
    assert!(!ok && reason.contains("start-up"), "{reason}");
    // The confidence filter takes a double (absolute) or a string (either form), and names a
    // bad value.
    for v in [
        ParameterValue::Double(1.5),
        ParameterValue::String("q0.3".into()),
        ParameterValue::Integer(2),
    ] {
        let (ok, reason) = set("confidence_threshold", v.clone());
        assert!(ok, "{v:?}: {reason}");
    }
    for (v, shown) in [
        (ParameterValue::String("q1.5".into()), "\"q1.5\""),
        (ParameterValue::String("abc".into()), "\"abc\""),
        (ParameterValue::Double(f64::NAN), "NaN"),
    ] {
        let (ok, reason) = set("confidence_threshold", v.clone());
        assert!(
            !ok && reason.contains("confidence_threshold") && reason.contains(shown),
            "{v:?}: {reason}"
        );
    }
    let (ok, reason) = set(
        "confidence_threshold",
        ParameterValue::String("q0.5".into()),
    );
    assert!(ok, "{reason}");

    let qos = ros2_client::QosProfile::publisher_default()
        .history(ros2_client::qos::History::KeepLast { depth: 10 });
    let describe = peer
        .node
        .create_client::<DescribeParametersRequest, DescribeParametersResponse>(
            ServiceMapping::Enhanced,
            &Name::new("/dept3r", "describe_parameters").unwrap(),
            &ServiceTypeName::new("rcl_interfaces", "DescribeParameters"),
            qos.clone(),
            qos,
        )
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut described = None;
    while described.is_none() && Instant::now() < deadline {
        let req = DescribeParametersRequest {
            names: vec![
                "window_size".into(),
                "sync_slop".into(),
                "confidence_threshold".into(),
            ],
        };
        let Ok(id) = describe.send_request(req) else {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        };
        let wait = Instant::now() + Duration::from_millis(700);
        while Instant::now() < wait {
            if let Ok(Some((rid, resp))) = describe.receive_response() {
                if rid == id {
                    described = Some(resp.values);
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let d = described.expect("no answer from /dept3r/describe_parameters");
    assert_eq!(d.len(), 3);
    assert!(d[0].description.starts_with("frames per window"), "{d:?}");
    assert!(!d[0].read_only, "window_size is live");
    let w = dept3r::ranges::WINDOW;
    assert_eq!(
        (
            d[0].integer_range[0].from_value,
            d[0].integer_range[0].to_value
        ),
        (w.min as i64, w.max as i64)
    );
    assert!(d[1].read_only, "sync_slop is fixed at start-up");
    assert_eq!(
        d[1].floating_point_range[0].to_value,
        dept3r::ranges::SYNC_SLOP_S.max
    );
    // A string parameter that takes a double too: the forms are in the constraints.
    assert!(!d[2].read_only && d[2].r#type == 4, "{:?}", d[2]);
    assert!(
        d[2].additional_constraints.contains("per-frame quantile"),
        "{}",
        d[2].additional_constraints
    );

    // Stream until windows of 3 arrive, switch to 4, and expect windows of 4 afterwards.
    let mut got: Vec<WindowState> = vec![];
    let mut sec = 100;
    let mut switched = false;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(40) && !runner.is_finished() {
        info_pub
            .publish(camera_info(64, 48, 40.0, sec, "cam"))
            .unwrap();
        img_pub.publish(image(64, 48, sec, "cam")).unwrap();
        sec += 1;
        std::thread::sleep(Duration::from_millis(50));
        drain(&window, &mut got);
        if !switched && got.iter().any(|w| w.stamps.len() == 3) {
            let (ok, reason) = set("window_size", ParameterValue::Integer(4));
            assert!(ok, "window_size 4 refused: {reason}");
            switched = true;
            got.clear();
        }
        if switched && got.iter().any(|w| w.stamps.len() == 4) {
            break;
        }
    }
    shutdown.store(true, Ordering::SeqCst);
    runner.join().unwrap().unwrap();
    assert!(switched, "no window of 3 before the change");
    let sizes: Vec<usize> = got.iter().map(|w| w.stamps.len()).collect();
    assert!(sizes.contains(&4), "window size did not change: {sizes:?}");
    // Once 4 is reached, no window is of the old size again.
    let first4 = sizes.iter().position(|s| *s == 4).unwrap();
    assert!(sizes[first4..].iter().all(|s| *s == 4), "{sizes:?}");
}

#[test]
fn compressed_input_in_a_private_namespace() {
    in_netns("inner_compressed_input", Duration::from_secs(90));
}

/// With `image_transport:=compressed`, PNG frames on `<image>/compressed` (here remapped image
/// `/cam/image_raw`, so `/cam/image_raw/compressed`, with camera_info beside it on
/// `/cam/camera_info`) are decoded and processed like raw ones, and only they: the same frames
/// also offered raw on `/cam/image_raw` are not read (they would be repeated stamps).
#[test]
#[ignore = "run inside a private network namespace by compressed_input_in_a_private_namespace"]
fn inner_compressed_input() {
    use dept3r::msgs::sensor::CompressedImage;
    assert_private_netns();
    let domain = 13;
    let argv: Vec<String> = [
        "--ros-args",
        "-r",
        "image:=/cam/image_raw",
        "-p",
        "image_transport:=compressed",
        "-p",
        "window_size:=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let (_, ros) = args::split(&argv).unwrap();
    let launch = node::Launch::new(ros).unwrap();
    assert_eq!(launch.topics.image_compressed, "/cam/image_raw/compressed");
    assert_eq!(launch.topics.camera_info, "/cam/camera_info");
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
    let mut peer = Peer::new(domain, "png_tester");
    let png_pub = peer.publisher::<CompressedImage>("/cam/image_raw/compressed");
    let raw_pub = peer.publisher::<Image>("/cam/image_raw");
    let info_pub = peer.publisher::<CameraInfo>("/cam/camera_info");
    let points = peer.subscription::<PointCloud2>("/dept3r/points");
    let raw = image(64, 48, 0, "cam");
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&raw.data, 64, 48, image::ExtendedColorType::Rgb8)
        .unwrap();
    let mut got = vec![];
    let mut sent = 0;
    let mut sec = 500;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) && got.len() < 2 && !runner.is_finished() {
        info_pub
            .publish(camera_info(64, 48, 40.0, sec, "png_cam"))
            .unwrap();
        png_pub
            .publish(CompressedImage {
                header: header(sec, "png_cam"),
                format: "rgb8; png compressed rgb8".into(),
                data: png.clone(),
            })
            .unwrap();
        raw_pub.publish(image(64, 48, sec, "png_cam")).unwrap();
        sent += 1;
        sec += 1;
        std::thread::sleep(Duration::from_millis(50));
        drain(&points, &mut got);
    }
    shutdown.store(true, Ordering::SeqCst);
    let summary = runner.join().unwrap().unwrap();
    assert!(
        got.len() >= 2,
        "no points from compressed input: {:?}",
        summary.stats
    );
    assert_eq!(got[0].header.frame_id, "png_cam");
    assert_eq!((got[0].width, got[0].height), (28, 14));
    assert!(
        summary.stats.images <= sent,
        "{} images read for {sent} compressed ones sent: the raw stream was read too",
        summary.stats.images
    );
    assert!(
        summary.stats.bad_input.is_empty(),
        "{:?}",
        summary.stats.bad_input
    );
}
