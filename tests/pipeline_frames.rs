//! Frame conventions of the outputs with a model whose query camera is rotated and translated:
//! the cloud, motion and tracks must be in the query camera frame (through the predicted
//! camera-from-world extrinsics), WindowState must carry the inverse (the camera's pose in the
//! window-frame-0 world), and TF the odometry frame's pose in the camera.

use dept3r::msgs::sensor::{CameraInfo, PointCloud2};
use dept3r::msgs::{Header, Time};
use dept3r::pipeline::engine::Step;
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::{DensePrediction, Engine, EngineConfig, RgbFrame, WindowInput, WindowModel};

/// The plane model, but the query camera is rotated 90° about z and shifted.
struct Moved(PlaneModel);

const E: [[f64; 4]; 3] = [
    [0.0, -1.0, 0.0, 0.5],
    [1.0, 0.0, 0.0, -0.25],
    [0.0, 0.0, 1.0, 2.0],
];

impl WindowModel for Moved {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        let mut p = self.0.predict(input)?;
        let q = input.query;
        p.extrinsics[q] = dept3r::geometry::isometry_from_rows(&[
            E[0][0], E[0][1], E[0][2], E[0][3], E[1][0], E[1][1], E[1][2], E[1][3], E[2][0],
            E[2][1], E[2][2], E[2][3],
        ]);
        Ok(p)
    }
    fn has_motion(&self) -> bool {
        true
    }
    fn input_width(&self) -> usize {
        self.0.width
    }
}

fn xyz(c: &PointCloud2, i: usize, first_field: usize) -> [f32; 3] {
    let o = i * c.point_step as usize + 4 * first_field;
    let f = |k: usize| f32::from_le_bytes(c.data[o + 4 * k..o + 4 * k + 4].try_into().unwrap());
    [f(0), f(1), f(2)]
}

fn apply(p: [f32; 3]) -> [f32; 3] {
    let mut out = [0f32; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = (E[r][0] * p[0] as f64 + E[r][1] * p[1] as f64 + E[r][2] * p[2] as f64 + E[r][3])
            as f32;
    }
    out
}

#[test]
fn outputs_are_in_the_query_camera_frame_and_tf_is_the_inverse() {
    let mut model = Moved(PlaneModel::new(28));
    let cfg = EngineConfig {
        window: 2,
        track_step: 7,
        ..EngineConfig::default()
    };
    let mut engine = Engine::new(&mut model, cfg).unwrap();
    let info = CameraInfo {
        width: 28,
        height: 28,
        k: [20.0, 0.0, 13.5, 0.0, 20.0, 13.5, 0.0, 0.0, 1.0],
        ..Default::default()
    };
    let frame = RgbFrame {
        width: 28,
        height: 28,
        data: vec![10; 28 * 28 * 3],
    };
    let h = |s| Header {
        stamp: Time { sec: s, nanosec: 0 },
        frame_id: "cam".into(),
    };
    assert!(matches!(
        engine.push(h(0), &frame, &info).unwrap(),
        Step::Buffered
    ));
    let Step::Ran(o) = engine.push(h(1), &frame, &info).unwrap() else {
        panic!("no run")
    };
    // Pixel (x=20, y=10) of the query frame: world point ((20-13.5)/20, (10-13.5)/20, 1).
    let i = 10 * 28 + 20;
    let world = [(20.0 - 13.5) / 20.0, (10.0 - 13.5) / 20.0, 1.0];
    let got = xyz(o.cloud.as_ref().unwrap(), i, 0);
    let want = apply(world);
    for k in 0..3 {
        assert!((got[k] - want[k]).abs() < 1e-6, "{got:?} vs {want:?}");
    }
    // Motion: source (oldest) points in the query frame, displacement rotated only.
    let m = o.motion.as_ref().unwrap();
    let d = xyz(m, i, 3);
    // Plane motion is +0.01 x in the world; R maps x to y.
    assert!(
        d[0].abs() < 1e-6 && (d[1] - 0.01).abs() < 1e-6 && d[2].abs() < 1e-6,
        "{d:?}"
    );
    // WindowState: the camera's pose in the window-frame-0 world = inverse of E: R^T, -R^T t.
    let state = o.state.as_ref().unwrap();
    let pose = state.camera_poses[1];
    assert!((pose.position.x - 0.25).abs() < 1e-9, "{pose:?}");
    assert!((pose.position.y - 0.5).abs() < 1e-9, "{pose:?}");
    assert!((pose.position.z + 2.0).abs() < 1e-9, "{pose:?}");
    // Rotation by -90° about z.
    let s = std::f64::consts::FRAC_1_SQRT_2;
    let q = pose.orientation;
    assert!((q.z + s).abs() < 1e-9 && (q.w - s).abs() < 1e-9, "{q:?}");
    // The first run puts odom at window frame 0 with REP-103 axes (x = optical z, y = -x,
    // z = -y): the odometry is the same camera centre in those axes.
    let odom = &o.odom.as_ref().unwrap().pose.pose.position;
    assert!(
        (odom.x + 2.0).abs() < 1e-9 && (odom.y + 0.25).abs() < 1e-9 && (odom.z + 0.5).abs() < 1e-9,
        "{odom:?}"
    );
    // TF: the camera parents odom; its transform takes odom coordinates into the camera's, so
    // a world point in odom axes lands where E puts it.
    let t = &o.tf.as_ref().unwrap().transforms[0];
    assert_eq!(
        (t.header.frame_id.as_str(), t.child_frame_id.as_str()),
        ("cam", "dept3r_odom")
    );
    let r = &t.transform.rotation;
    let rot =
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r.w, r.x, r.y, r.z));
    let tr = &t.transform.translation;
    let x = [0.3f32, -0.2, 1.5];
    let in_odom = nalgebra::Vector3::new(x[2] as f64, -x[0] as f64, -x[1] as f64);
    let got = rot * in_odom + nalgebra::Vector3::new(tr.x, tr.y, tr.z);
    let want = apply(x);
    for k in 0..3 {
        assert!(
            (got[k] - want[k] as f64).abs() < 1e-6,
            "{got:?} vs {want:?}"
        );
    }
    // Frame 0 is the world itself.
    assert_eq!(state.camera_poses[0].position.z, 0.0);
    assert_eq!(state.camera_poses[0].orientation.w, 1.0);
    // Tracks: anchor positions are the oldest frame's points through E.
    let tracks = o.tracks.as_ref().unwrap();
    let t = &tracks.tracks[0];
    assert_eq!(tracks.header.frame_id, "cam");
    assert_eq!(t.positions.len(), 2);
    assert!(((t.positions[1].y - t.positions[0].y) - 0.01).abs() < 1e-6);
    // The anchor pixel maps back to input pixels (same size here).
    assert_eq!((t.u, t.v), (3.0, 3.0));
}
