//! CDR parity with the PyPI `rosbags` package: every message type is serialized here, rebuilt
//! from the same field values by tests/python/check_cdr.py with rosbags' Humble and Jazzy
//! typestores, and the bytes compared; the definitions are compared with rosbags'
//! `generate_msgdef` for the distro the `jazzy` feature selects.

#[path = "python/pyrun.rs"]
mod pyrun;

use dept3r::msgs::dept3r::{Track, TrackArray, WindowState};
use dept3r::msgs::diagnostic::{DiagnosticArray, DiagnosticStatus, KeyValue};
use dept3r::msgs::geometry::*;
use dept3r::msgs::nav::{Odometry, Path};
use dept3r::msgs::sensor::*;
use dept3r::msgs::tf2::TFMessage;
use dept3r::msgs::visualization::{Marker, MarkerArray, MeshFile, UVCoordinate, DISTRO};
use dept3r::msgs::{to_cdr, ColorRGBA, Duration, Header, RosMessage, Time};
use std::io::Write;

struct Cases(Vec<String>);

impl Cases {
    fn add<T: RosMessage>(&mut self, name: &str, msg: &T) {
        let cdr = to_cdr(msg).unwrap();
        let hex: String = cdr.iter().map(|b| format!("{b:02x}")).collect();
        let line = serde_json::json!({
            "type": T::type_name(),
            "name": name,
            "definition": T::definition(),
            "cdr": hex,
            "value": serde_json::to_value(msg).unwrap(),
        });
        self.0.push(line.to_string());
    }
}

fn header(frame: &str) -> Header {
    Header {
        stamp: Time {
            sec: 1_700_000_123,
            nanosec: 456_789,
        },
        frame_id: frame.into(),
    }
}

fn pose(k: f64) -> Pose {
    Pose {
        position: Point {
            x: k,
            y: -2.5 * k,
            z: 3.25,
        },
        orientation: Quaternion {
            x: 0.1,
            y: -0.2,
            z: 0.3,
            w: 0.927,
        },
    }
}

#[test]
fn cdr_bytes_equal_rosbags_for_every_type() {
    let mut c = Cases(Vec::new());
    c.add(
        "time",
        &Time {
            sec: -5,
            nanosec: 7,
        },
    );
    c.add(
        "duration",
        &Duration {
            sec: 3,
            nanosec: 999_999_999,
        },
    );
    c.add("header empty frame", &header(""));
    c.add("header odd frame", &header("cam"));
    c.add(
        "color",
        &ColorRGBA {
            r: 0.5,
            g: 0.25,
            b: 1.0,
            a: 0.75,
        },
    );
    let img = Image {
        header: header("camera_optical_frame"),
        height: 2,
        width: 3,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 9,
        data: (0..18).collect(),
    };
    c.add("image", &img);
    // An odd-length encoding string shifts the alignment of everything after it.
    c.add(
        "image odd",
        &Image {
            encoding: "mono8".into(),
            data: vec![1, 2, 3],
            ..img.clone()
        },
    );
    c.add(
        "compressed",
        &CompressedImage {
            header: header("c"),
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0, 1, 2],
        },
    );
    let roi = RegionOfInterest {
        x_offset: 1,
        y_offset: 2,
        height: 3,
        width: 4,
        do_rectify: true,
    };
    c.add("roi", &roi);
    let mut k = [0.0; 9];
    k.iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = i as f64 * 1.5);
    let mut p = [0.0; 12];
    p.iter_mut().enumerate().for_each(|(i, v)| *v = -(i as f64));
    c.add(
        "camera_info",
        &CameraInfo {
            header: header("cam"),
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, -0.2, 0.001, 0.0, 0.05],
            k,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p,
            binning_x: 1,
            binning_y: 2,
            roi,
        },
    );
    c.add("camera_info default", &CameraInfo::default());
    let fields = vec![
        PointField::f32("x", 0),
        PointField::f32("y", 4),
        PointField::f32("z", 8),
        PointField {
            name: "rgb".into(),
            offset: 12,
            datatype: PointField::UINT32,
            count: 1,
        },
    ];
    c.add("point_field", &fields[3]);
    c.add(
        "cloud",
        &PointCloud2 {
            header: header("world"),
            height: 1,
            width: 2,
            fields,
            is_bigendian: false,
            point_step: 16,
            row_step: 32,
            data: (0..32u8).collect(),
            is_dense: true,
        },
    );
    c.add(
        "point",
        &Point {
            x: 1.0,
            y: 2.0,
            z: 3.0,
        },
    );
    c.add(
        "vector3",
        &Vector3 {
            x: -1.0,
            y: 0.5,
            z: 1e-9,
        },
    );
    c.add("quaternion", &Quaternion::default());
    c.add("pose", &pose(1.0));
    c.add(
        "pose_array",
        &PoseArray {
            header: header("w"),
            poses: vec![pose(1.0), pose(2.0)],
        },
    );
    c.add(
        "point_stamped",
        &PointStamped {
            header: header("ab"),
            point: Point {
                x: 1.0,
                y: 0.0,
                z: 0.0,
            },
        },
    );
    let tf = TransformStamped {
        header: header("dept3r_world"),
        child_frame_id: "camera_optical_frame".into(),
        transform: Transform {
            translation: Vector3 {
                x: 0.1,
                y: 0.2,
                z: 0.3,
            },
            rotation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: std::f64::consts::FRAC_1_SQRT_2,
                w: std::f64::consts::FRAC_1_SQRT_2,
            },
        },
    };
    c.add("transform", &tf.transform);
    c.add("transform_stamped", &tf);
    c.add(
        "tf",
        &TFMessage {
            transforms: vec![tf.clone(), tf],
        },
    );
    let marker = Marker {
        header: header("cam"),
        ns: "tracks".into(),
        id: 42,
        type_: Marker::LINE_STRIP,
        action: Marker::ADD,
        pose: pose(0.0),
        scale: Vector3 {
            x: 0.01,
            y: 0.0,
            z: 0.0,
        },
        color: ColorRGBA {
            r: 1.0,
            g: 0.0,
            b: 0.0,
            a: 1.0,
        },
        lifetime: Duration {
            sec: 0,
            nanosec: 500_000_000,
        },
        frame_locked: true,
        points: vec![
            Point {
                x: 0.0,
                y: 0.0,
                z: 1.0,
            },
            Point {
                x: 0.1,
                y: 0.0,
                z: 1.0,
            },
        ],
        colors: vec![
            ColorRGBA {
                r: 0.0,
                g: 1.0,
                b: 0.0,
                a: 1.0
            };
            2
        ],
        texture_resource: "x".into(),
        texture: CompressedImage {
            header: header("t"),
            format: "png".into(),
            data: vec![9, 8, 7],
        },
        uv_coordinates: vec![UVCoordinate { u: 0.5, v: 0.25 }],
        text: "hello".into(),
        mesh_resource: String::new(),
        mesh_file: MeshFile {
            filename: "m.stl".into(),
            data: vec![1, 2],
        },
        mesh_use_embedded_materials: true,
    };
    c.add("marker", &marker);
    c.add(
        "marker_array",
        &MarkerArray {
            markers: vec![
                marker.clone(),
                Marker {
                    action: Marker::DELETEALL,
                    ..Default::default()
                },
            ],
        },
    );
    c.add("marker_array empty", &MarkerArray::default());
    c.add("uv", &UVCoordinate { u: 1.0, v: 2.0 });
    c.add(
        "mesh_file",
        &MeshFile {
            filename: "a".into(),
            data: vec![],
        },
    );
    let kv = KeyValue {
        key: "latency_ms".into(),
        value: "12.5".into(),
    };
    c.add("key_value", &kv);
    let st = DiagnosticStatus {
        level: DiagnosticStatus::WARN,
        name: "dept3r".into(),
        message: "slow".into(),
        hardware_id: "gpu0".into(),
        values: vec![kv.clone(), kv],
    };
    c.add("diagnostic_status", &st);
    c.add(
        "diagnostic_array",
        &DiagnosticArray {
            header: header(""),
            status: vec![st],
        },
    );
    let track = Track {
        id: 1 << 40 | 7,
        u: 10.5,
        v: 20.25,
        stamps: vec![Time { sec: 1, nanosec: 2 }, Time { sec: 3, nanosec: 4 }],
        positions: vec![
            Point {
                x: 0.0,
                y: 0.1,
                z: 1.0,
            },
            Point {
                x: 0.2,
                y: 0.1,
                z: 1.0,
            },
        ],
        confidences: vec![2.5, 1.25],
        visible: vec![true, false],
    };
    c.add("track", &track);
    c.add(
        "track_array",
        &TrackArray {
            header: header("cam"),
            anchor_stamp: Time { sec: 1, nanosec: 2 },
            tracks: vec![track.clone(), Track { id: 3, ..track }],
        },
    );
    c.add(
        "window_state",
        &WindowState {
            header: header("dept3r_world"),
            stamps: vec![Time { sec: 1, nanosec: 0 }, Time { sec: 2, nanosec: 5 }],
            camera_poses: vec![pose(0.0), pose(1.0)],
            intrinsics: (0..18).map(|i| i as f64).collect(),
            input_width: 518,
            input_height: 392,
            query_index: 1,
            scale_convention: WindowState::SCALE_UP_TO_FACTOR,
            inference_latency: Duration {
                sec: 0,
                nanosec: 123_456_789,
            },
            window_index: 9,
            reset: true,
            // An odd-length string before the Pose shifts its float64 alignment.
            odom_frame: "odom".into(),
            odom_from_world: pose(2.0),
            odom_scale: 0.75,
            segment: 3,
            new_segment: true,
            fit_correspondences: 1234,
            fit_inliers: 1000,
            fit_rms: 0.0125,
        },
    );
    let stamped = PoseStamped {
        header: header("dept3r_odom"),
        pose: pose(1.5),
    };
    c.add("pose_stamped", &stamped);
    let twist = Twist {
        linear: Vector3 {
            x: 0.5,
            y: 0.0,
            z: -0.25,
        },
        angular: Vector3 {
            x: 0.0,
            y: 0.1,
            z: 0.0,
        },
    };
    c.add("twist", &twist);
    let mut cov = Covariance6::default();
    cov.0
        .iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = i as f64 * 0.5 - 3.0);
    c.add(
        "pose_with_covariance",
        &PoseWithCovariance {
            pose: pose(3.0),
            covariance: cov,
        },
    );
    c.add(
        "twist_with_covariance",
        &TwistWithCovariance {
            twist,
            covariance: cov,
        },
    );
    c.add(
        "odometry",
        &Odometry {
            header: header("dept3r_odom"),
            child_frame_id: "cam".into(),
            pose: PoseWithCovariance {
                pose: pose(0.5),
                covariance: cov,
            },
            twist: TwistWithCovariance {
                twist,
                covariance: Covariance6::default(),
            },
        },
    );
    c.add(
        "path",
        &Path {
            header: header("dept3r_odom"),
            poses: vec![stamped.clone(), stamped],
        },
    );
    c.add("path empty", &Path::default());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cases.jsonl");
    let mut f = std::fs::File::create(&path).unwrap();
    for l in &c.0 {
        writeln!(f, "{l}").unwrap();
    }
    drop(f);
    let out = pyrun::run_python("check_cdr.py", &[path.as_os_str(), DISTRO.as_ref()]);
    // Each case is checked against both typestores.
    assert!(
        out.contains(&format!("checked {} messages", 2 * c.0.len())),
        "{out}"
    );
}

#[test]
fn marker_definitions_match_both_distros_whatever_the_feature() {
    use dept3r::msgs::visualization::{
        MARKER_ARRAY_HUMBLE, MARKER_ARRAY_JAZZY, MARKER_HUMBLE, MARKER_JAZZY,
    };
    let defs = serde_json::json!({
        "humble": {
            MARKER_HUMBLE.name: MARKER_HUMBLE.definition(),
            MARKER_ARRAY_HUMBLE.name: MARKER_ARRAY_HUMBLE.definition(),
        },
        "jazzy": {
            MARKER_JAZZY.name: MARKER_JAZZY.definition(),
            MARKER_ARRAY_JAZZY.name: MARKER_ARRAY_JAZZY.definition(),
        },
    });
    assert_ne!(MARKER_HUMBLE.definition(), MARKER_JAZZY.definition());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("defs.json");
    std::fs::write(&path, defs.to_string()).unwrap();
    let out = pyrun::run_python("check_defs.py", &[path.as_os_str()]);
    assert!(out.contains("checked 4 definitions"), "{out}");
}
