//! `dept3r synth --bag`: a synthetic sequence as a ROS 2 bag that the replay reads, with ground
//! truth that matches the renderer.

use dept3r::bag::synth_bag::{write_synthetic_bag, SynthBagOptions};
use dept3r::bag::{replay, BagReader, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::msgs::from_cdr;
use dept3r::msgs::sensor::{CameraInfo, Image};
use dept3r::msgs::tf2::TFMessage;
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::EngineConfig;
use dept3r::synth::{Sequence, SynthConfig};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

#[test]
fn synthetic_bag_carries_frames_intrinsics_and_exact_poses() {
    let cfg = SynthConfig {
        seed: 3,
        frames: 4,
        width: 56,
        height: 42,
        ..Default::default()
    };
    let seq = Sequence::render(&cfg).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.mcap");
    let n = write_synthetic_bag(&seq, &path, &SynthBagOptions::default()).unwrap();
    assert_eq!(n, 16);
    let mut reader = BagReader::open(&path, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
    assert_eq!(reader.profile(), "ros2");
    let (mut images, mut infos, mut tfs) = (0, 0, 0);
    while let Some(m) = reader.next_message().unwrap() {
        match m.channel.topic.as_str() {
            "/camera/image_raw" => {
                let img: Image = from_cdr(&m.data).unwrap();
                assert_eq!(
                    (img.width, img.height, img.encoding.as_str()),
                    (56, 42, "rgb8")
                );
                assert_eq!(img.data, seq.frames[images].rgb);
                images += 1;
            }
            "/camera/camera_info" => {
                let info: CameraInfo = from_cdr(&m.data).unwrap();
                let k = seq.intrinsics()[infos];
                assert_eq!(info.k[0], k[(0, 0)]);
                assert_eq!(info.k[5], k[(1, 2)]);
                infos += 1;
            }
            "/ground_truth/tf" => {
                let tf: TFMessage = from_cdr(&m.data).unwrap();
                let t = &tf.transforms[0].transform;
                let q = UnitQuaternion::from_quaternion(Quaternion::new(
                    t.rotation.w,
                    t.rotation.x,
                    t.rotation.y,
                    t.rotation.z,
                ));
                let p = Vector3::new(t.translation.x, t.translation.y, t.translation.z);
                // world-from-camera composed with camera-from-world is the identity.
                let e = seq.extrinsics()[tfs];
                let r = e.rotation.to_rotation_matrix().into_inner();
                let back = r * (q.to_rotation_matrix().matrix() * Vector3::new(0.3, -0.2, 1.0) + p)
                    + e.translation.vector;
                assert!((back - Vector3::new(0.3, -0.2, 1.0)).norm() < 1e-9);
                tfs += 1;
            }
            "/ground_truth/depth" => {}
            other => panic!("unexpected topic {other}"),
        }
    }
    assert_eq!((images, infos, tfs), (4, 4, 4));
    // And the replay takes it as it is.
    let out = dir.path().join("out.mcap");
    let opts = ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 2,
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    };
    let s = replay(&path, &out, &mut PlaneModel::new(56), &opts).unwrap();
    assert_eq!((s.frames_read, s.frames_used, s.windows), (4, 4, 3), "{s}");
}
