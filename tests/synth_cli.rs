//! `dept3r synth` writes a readable, self-consistent sequence folder.

use safetensors::SafeTensors;
use std::process::Command;

fn f32s(t: &safetensors::tensor::TensorView) -> Vec<f32> {
    t.data()
        .chunks(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn synth_writes_frames_ground_truth_and_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let status = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["synth", "--out"])
        .arg(&out)
        .args([
            "--seed", "5", "--frames", "4", "--size", "56x42", "--query", "2",
        ])
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    for k in 0..4 {
        let img = image::open(out.join(format!("rgb/{k:05}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (56, 42));
    }
    let bytes = std::fs::read(out.join("gt.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let shape = |n: &str| st.tensor(n).unwrap().shape().to_vec();
    assert_eq!(shape("depth"), [4, 42, 56]);
    assert_eq!(shape("world_points"), [4, 42, 56, 3]);
    assert_eq!(shape("motion"), [4, 42, 56, 3]);
    assert_eq!(shape("visible"), [4, 42, 56]);
    assert_eq!(shape("object_id"), [4, 42, 56]);
    let n = shape("track_uv")[0];
    assert_eq!(shape("tracks_xyz"), [4, n, 3]);
    assert_eq!(shape("tracks_visible"), [4, n]);
    // 56x42 with stride 8 from offset 4: 7 x 5 tracks.
    assert_eq!(n, 35);

    // The file agrees with an in-memory render of the same seed.
    let seq = dept3r::synth::Sequence::render(&dept3r::synth::SynthConfig {
        seed: 5,
        frames: 4,
        width: 56,
        height: 42,
        ..Default::default()
    })
    .unwrap();
    let m = seq.motion_map(1, 2);
    let motion = f32s(&st.tensor("motion").unwrap());
    let hw = 56 * 42;
    for i in 0..hw {
        for c in 0..3 {
            assert_eq!(motion[(hw + i) * 3 + c], m.motion[i][c]);
        }
    }
    // Frame 2's points at the query are their own: zero motion, and the tracks at t = 0 are the
    // world points of their pixels.
    assert!(motion[2 * hw * 3..3 * hw * 3].iter().all(|v| *v == 0.0));
    let uv = f32s(&st.tensor("track_uv").unwrap());
    let txyz = f32s(&st.tensor("tracks_xyz").unwrap());
    let pts = f32s(&st.tensor("world_points").unwrap());
    let (u, v) = (uv[0] as usize, uv[1] as usize);
    assert_eq!((u, v), (4, 4));
    assert_eq!(&txyz[0..3], &pts[(v * 56 + u) * 3..(v * 56 + u) * 3 + 3]);
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    assert_eq!(meta.metadata().as_ref().unwrap().get("query").unwrap(), "2");

    let cams: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("cameras.json")).unwrap()).unwrap();
    assert_eq!(cams["frames"], 4);
    assert_eq!(cams["query"], 2);
    let e = &cams["extrinsics"][3];
    let truth = dept3r::geometry::isometry_to_matrix(&seq.extrinsics()[3]);
    for r in 0..3 {
        for c in 0..4 {
            assert!((e[r][c].as_f64().unwrap() - truth[(r, c)]).abs() < 1e-12);
        }
    }
    assert_eq!(cams["intrinsics"].as_array().unwrap().len(), 4);
    assert_eq!(cams["pose_encoding"][0].as_array().unwrap().len(), 9);
}

#[test]
fn synth_rejects_bad_arguments_without_panicking() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec!["--size", "56"],
        vec!["--frames", "0"],
        vec!["--frames", "3", "--query", "3"],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_dept3r"))
            .arg("synth")
            .arg("--out")
            .arg(dir.path().join("x"))
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{err}");
    }
}

#[test]
fn sequence_folders_read_back_and_evaluate() {
    use dept3r::eval::spec::SequenceRef;
    use dept3r::synth::{read_sequence, write_sequence, Sequence, SynthConfig, WriteOptions};
    let dir = tempfile::tempdir().unwrap();
    let seq = Sequence::render(&SynthConfig {
        seed: 8,
        frames: 3,
        width: 42,
        height: 28,
        ..Default::default()
    })
    .unwrap();
    let out = dir.path().join("a");
    write_sequence(
        &seq,
        &out,
        &WriteOptions {
            query: 2,
            track_stride: 4,
        },
    )
    .unwrap();
    let f = read_sequence(&out).unwrap();
    assert_eq!((f.frames, f.width, f.height, f.query), (3, 42, 28, 2));
    assert_eq!(f.rgb[1].as_raw(), &seq.frames[1].rgb);
    assert_eq!(f.world_points[..42 * 28], seq.frames[0].points[..]);
    // JSON keeps the cameras to within an ulp or so (serde_json's float parsing).
    for (a, b) in f.extrinsics.iter().zip(seq.extrinsics()) {
        assert!((a.to_homogeneous() - b.to_homogeneous()).norm() < 1e-12);
    }
    assert_eq!(f.track_uv.len(), 10 * 7);

    // Evaluation through synthdir: (DIR holding sequence folders).
    let list = dept3r::eval::DataSpec::SynthDir(dir.path().to_owned())
        .list()
        .unwrap();
    assert_eq!(list.len(), 1);
    let e = SequenceRef::SynthDir(out.clone())
        .load(&Default::default())
        .unwrap();
    let r =
        dept3r::eval::evaluate_sequence(&dept3r::eval::OraclePredictor::new(&e, 1.0, 0.0, 0), &e)
            .unwrap();
    assert!(r.tracking_model.unwrap().apd > 99.999);
    assert_eq!(r.tracking_static.unwrap().count, 3 * 70);

    // Broken files are named.
    std::fs::write(out.join("cameras.json"), "{ not json").unwrap();
    let err = format!("{:#}", read_sequence(&out).unwrap_err());
    assert!(
        err.contains("cameras.json") && err.contains("JSON"),
        "{err}"
    );
    let out2 = dir.path().join("b");
    write_sequence(&seq, &out2, &WriteOptions::default()).unwrap();
    let gt = out2.join("gt.safetensors");
    let bytes = std::fs::read(&gt).unwrap();
    std::fs::write(&gt, &bytes[..bytes.len() / 2]).unwrap();
    let err = format!("{:#}", read_sequence(&out2).unwrap_err());
    assert!(err.contains("gt.safetensors"), "{err}");
    std::fs::remove_file(out2.join("rgb/00001.png")).unwrap();
    std::fs::write(&gt, &bytes).unwrap();
    let err = format!("{:#}", read_sequence(&out2).unwrap_err());
    assert!(err.contains("00001.png"), "{err}");
}
