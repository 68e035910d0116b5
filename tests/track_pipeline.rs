//! Tracker tracks through the replay: a bag of the `vggt_track_a` fixture's frames through the
//! fixture's model gives the TrackArray that `dept3r infer` gives on the same frames (its
//! `track_world` in the query camera, confidences vis x conf, visibility at 0.5).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{Device, Tensor};
use dept3r::bag::{replay, BagReader, BagWriter, Qos, ReplayOptions};
use dept3r::model::{Dept3r, LoadOptions, ModelConfig};
use dept3r::msgs::dept3r::TrackArray;
use dept3r::msgs::sensor::{CameraInfo, Image};
use dept3r::msgs::{from_cdr, Header, Time};
use dept3r::pipeline::model::NetworkModel;
use dept3r::pipeline::{EngineConfig, TrackSource};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_track_a")
        .join(name)
}

/// The fixture's 4 frames as rgb8 bytes (HWC), and the same bytes back as [S, 3, H, W] in
/// [0, 1]: what the pipeline feeds the model.
fn frames() -> (Vec<Vec<u8>>, Tensor) {
    let images = candle_core::safetensors::load(fixture("input.safetensors"), &Device::Cpu)
        .unwrap()
        .remove("images")
        .unwrap(); // [4, 3, 140, 154]
    let (s, _, h, w) = images.dims4().unwrap();
    let chw: Vec<f32> = images.flatten_all().unwrap().to_vec1().unwrap();
    let mut bytes = Vec::new();
    let mut back = Vec::new();
    for f in 0..s {
        let mut hwc = vec![0u8; h * w * 3];
        for c in 0..3 {
            for i in 0..h * w {
                let v = (chw[(f * 3 + c) * h * w + i] * 255.0)
                    .round()
                    .clamp(0.0, 255.0) as u8;
                hwc[i * 3 + c] = v;
            }
        }
        for c in 0..3 {
            for i in 0..h * w {
                back.push(hwc[i * 3 + c] as f32 / 255.0);
            }
        }
        bytes.push(hwc);
    }
    (
        bytes,
        Tensor::from_vec(back, (s, 3, h, w), &Device::Cpu).unwrap(),
    )
}

fn write_bag(path: &Path, frames: &[Vec<u8>], (w, h): (u32, u32)) {
    let mut bag = BagWriter::create(path).unwrap();
    let ci = bag
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    let cc = bag
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    for (i, data) in frames.iter().enumerate() {
        let header = Header {
            stamp: Time::from_nanos(1_000_000_000 + i as i64 * 100_000_000),
            frame_id: "cam".into(),
        };
        let t = header.stamp.to_nanos() as u64;
        let info = CameraInfo {
            header: header.clone(),
            width: w,
            height: h,
            k: [100.0, 0.0, 77.0, 0.0, 100.0, 70.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        bag.write(cc, &info, t).unwrap();
        let img = Image {
            header,
            width: w,
            height: h,
            encoding: "rgb8".into(),
            step: 3 * w,
            data: data.clone(),
            ..Default::default()
        };
        bag.write(ci, &img, t + 1).unwrap();
    }
    bag.finish().unwrap();
}

fn read_tracks(path: &Path) -> Vec<TrackArray> {
    let mut r = BagReader::open(path, 1 << 30).unwrap();
    let mut out = Vec::new();
    while let Some(m) = r.next_message().unwrap() {
        if m.channel.topic.ends_with("/tracks") {
            out.push(from_cdr::<TrackArray>(&m.data).unwrap());
        }
    }
    out
}

#[test]
fn replayed_tracker_tracks_equal_infer_on_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let (bytes, images) = frames();
    let (h, w) = (140u32, 154u32);
    let bag = dir.path().join("in.mcap");
    write_bag(&bag, &bytes, (w, h));
    let step = 40;
    let net = Dept3r::load(
        &fixture("weights.safetensors"),
        Some(ModelConfig::tiny_track()),
        &LoadOptions::default(),
        &Device::Cpu,
    )
    .unwrap();
    let mut model = NetworkModel::new(net, Some(154)).unwrap();
    let out = dir.path().join("out.mcap");
    let opts = ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 4,
            stride: 4,
            track_step: step,
            track_source: TrackSource::Tracker,
            conf_threshold: dept3r::pipeline::ConfidenceFilter::Absolute(0.0),
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    };
    replay(&bag, &out, &mut model, &opts).unwrap();
    let arrays = read_tracks(&out);
    assert_eq!(arrays.len(), 1, "one window of 4 frames");
    let tracks = &arrays[0].tracks;
    // 154x140, step 40 from 20: 4 x 3 grid.
    assert_eq!(tracks.len(), 12);

    // The same frames through `dept3r infer`.
    let input = dir.path().join("frames.safetensors");
    candle_core::safetensors::save(&HashMap::from([("images".to_string(), images)]), &input)
        .unwrap();
    let inferred = dir.path().join("infer.safetensors");
    let o = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["infer", "--config", "tiny-track", "--weights"])
        .arg(fixture("weights.safetensors"))
        .arg("--input")
        .arg(&input)
        .arg("--output")
        .arg(&inferred)
        .args(["--track-grid", &step.to_string(), "--query", "3"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = candle_core::safetensors::load(&inferred, &Device::Cpu).unwrap();
    let world: Vec<f32> = t["track_world"].flatten_all().unwrap().to_vec1().unwrap(); // [1,4,12,3]
    let vis: Vec<f32> = t["vis"].flatten_all().unwrap().to_vec1().unwrap();
    let conf: Vec<f32> = t["conf"].flatten_all().unwrap().to_vec1().unwrap();
    let ext: Vec<f32> = t["extrinsic"].flatten_all().unwrap().to_vec1().unwrap(); // [1,4,3,4]
    let q = &ext[3 * 12..4 * 12]; // the query (newest) frame's camera-from-world
    let n = 12;
    let mut max_pos = 0f64;
    let mut max_conf = 0f32;
    for (i, track) in tracks.iter().enumerate() {
        assert_eq!(track.positions.len(), 4);
        for f in 0..4 {
            let p = &world[(f * n + i) * 3..(f * n + i) * 3 + 3];
            let cam: Vec<f64> = (0..3)
                .map(|r| {
                    (0..3)
                        .map(|c| q[r * 4 + c] as f64 * p[c] as f64)
                        .sum::<f64>()
                        + q[r * 4 + 3] as f64
                })
                .collect();
            let got = &track.positions[f];
            for (a, b) in [got.x, got.y, got.z].iter().zip(&cam) {
                max_pos = max_pos.max((a - b).abs());
            }
            let k = f * n + i;
            max_conf = max_conf.max((track.confidences[f] - vis[k] * conf[k]).abs());
            assert_eq!(track.visible[f], vis[k] >= 0.5);
        }
    }
    assert!(max_pos < 1e-4, "positions differ from infer's by {max_pos}");
    assert!(max_conf < 1e-5, "confidences differ by {max_conf}");
}
