//! Track ids that last across runs and metric scale from a depth topic, through the replay of a
//! synthetic bag (`dept3r synth --bag --frames 32`) with window 8 and stride 2.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use dept3r::bag::synth_bag::{write_synthetic_bag, SynthBagOptions};
use dept3r::bag::{replay, BagReader, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::msgs::dept3r::{TrackArray, WindowState};
use dept3r::msgs::sensor::{Image, PointCloud2};
use dept3r::msgs::visualization::{Marker, MarkerArray};
use dept3r::msgs::{from_cdr, Time};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::tracks::marker_id;
use dept3r::pipeline::{DensePrediction, EngineConfig, WindowInput, WindowModel};
use dept3r::synth::{Sequence, SynthConfig};

/// 56x42: the 56-wide test model takes the frames at their own size, so a cloud pixel is the
/// image pixel of the same coordinates.
const W: usize = 56;
const H: usize = 42;

fn sequence() -> Sequence {
    Sequence::render(&SynthConfig {
        seed: 5,
        frames: 32,
        width: W,
        height: H,
        ..Default::default()
    })
    .unwrap()
}

fn synth_bag(dir: &Path) -> std::path::PathBuf {
    let seq = sequence();
    let path = dir.join("synth.mcap");
    write_synthetic_bag(&seq, &path, &SynthBagOptions::default()).unwrap();
    path
}

fn options(depth_topic: Option<&str>) -> ReplayOptions {
    ReplayOptions {
        progress: false,
        depth_topic: depth_topic.map(str::to_string),
        engine: EngineConfig {
            window: 8,
            stride: 2,
            track_step: 8,
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    }
}

/// Every message of `path`, CDR by topic, in log order.
fn messages(path: &Path) -> BTreeMap<String, Vec<Vec<u8>>> {
    let mut r = BagReader::open(path, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
    let mut out: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    while let Some(m) = r.next_message().unwrap() {
        out.entry(m.channel.topic.clone())
            .or_default()
            .push(m.data.to_vec());
    }
    out
}

fn decode<M: dept3r::msgs::RosMessage>(all: &BTreeMap<String, Vec<Vec<u8>>>, t: &str) -> Vec<M> {
    all.get(t)
        .unwrap_or_else(|| panic!("no {t} in {:?}", all.keys().collect::<Vec<_>>()))
        .iter()
        .map(|d| from_cdr(d).unwrap())
        .collect()
}

#[test]
fn track_ids_last_across_runs_and_are_never_reused() {
    let dir = tempfile::tempdir().unwrap();
    let bag = synth_bag(dir.path());
    let out = dir.path().join("out.mcap");
    let s = replay(&bag, &out, &mut PlaneModel::new(W), &options(None)).unwrap();
    // Runs at frames 7, 9, .., 31.
    assert_eq!(s.windows, 13, "{s}");
    let all = messages(&out);
    let arrays: Vec<TrackArray> = decode(&all, "/dept3r/tracks");
    let markers: Vec<MarkerArray> = decode(&all, "/dept3r/track_markers");
    assert_eq!((arrays.len(), markers.len()), (13, 13));
    let ids = |a: &TrackArray| a.tracks.iter().map(|t| t.id).collect::<BTreeSet<u64>>();
    let mut ended: BTreeSet<u64> = BTreeSet::new();
    for (r, pair) in arrays.windows(2).enumerate() {
        let (a, b) = (ids(&pair[0]), ids(&pair[1]));
        assert_eq!(
            a.len(),
            pair[0].tracks.len(),
            "run {r}: an id twice in one run"
        );
        let kept = a.intersection(&b).count();
        eprintln!("run {r}: {kept} of {} ids carried to the next run", a.len());
        assert!(
            2 * kept >= a.len() && !a.is_empty(),
            "run {r}: {kept} of {} ids carried to the next run",
            a.len()
        );
        // An id that ended never comes back for another track.
        ended.extend(a.difference(&b));
        assert!(
            b.is_disjoint(&ended),
            "run {}: ended ids reused: {:?}",
            r + 1,
            b.intersection(&ended).collect::<Vec<_>>()
        );
        // A carried id is the same point: its anchor moved by the motion of two frames (under
        // a pixel for the test model's 0.01 per frame at fx ~ 44), not to another grid cell.
        for t in &pair[1].tracks {
            if let Some(prev) = pair[0].tracks.iter().find(|p| p.id == t.id) {
                let (du, dv) = (t.u - prev.u, t.v - prev.v);
                assert!(
                    (0.0..1.5).contains(&du) && dv.abs() < 1e-3,
                    "track {} moved by ({du}, {dv}) between runs {r} and {}",
                    t.id,
                    r + 1
                );
            }
        }
    }
    // Markers follow the ids: one ADD line per track of the run, a DELETE for each that ended.
    for (r, (m, a)) in markers.iter().zip(&arrays).enumerate() {
        let by = |action: i32| {
            m.markers
                .iter()
                .filter(|k| k.action == action)
                .map(|k| k.id)
                .collect::<BTreeSet<i32>>()
        };
        let want: BTreeSet<i32> = a.tracks.iter().map(|t| marker_id(t.id)).collect();
        assert_eq!(by(Marker::ADD), want, "run {r}");
        let gone: BTreeSet<i32> = match r {
            0 => BTreeSet::new(),
            _ => ids(&arrays[r - 1])
                .difference(&ids(a))
                .map(|&i| marker_id(i))
                .collect(),
        };
        assert_eq!(by(Marker::DELETE), gone, "run {r}");
        assert_eq!(!by(Marker::DELETEALL).is_empty(), r == 0, "run {r}");
    }
}

/// The ground truth of the synthetic sequence as a prediction, in window frame 0's camera and
/// at a scale factor of its own per run (as a network's normalised scale): run r covers frames
/// 2r..2r+7 (window 8, stride 2, no frame dropped).
struct ScaledTruth {
    seq: Sequence,
    calls: usize,
}

impl WindowModel for ScaledTruth {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        let (s, h, w) = (input.frames, input.height, input.width);
        anyhow::ensure!((h, w) == (H, W), "the frames are taken at their own size");
        let first = 2 * self.calls;
        let factor = 0.3 + 0.1 * self.calls as f32;
        self.calls += 1;
        let ext = self.seq.extrinsics();
        let e0 = ext[first];
        let mut p = PlaneModel::new(W).predict(input)?;
        for f in 0..s {
            let frame = &self.seq.frames[first + f];
            // Camera-from-world with frame 0's camera as the world.
            let mut e = ext[first + f] * e0.inverse();
            e.translation.vector *= factor as f64;
            p.extrinsics[f] = e;
            for i in 0..h * w {
                let k = f * h * w + i;
                p.depth[k] = frame.depth[i] * factor;
                let wp = frame.points[i];
                let c = e0 * nalgebra::Point3::new(wp[0] as f64, wp[1] as f64, wp[2] as f64);
                for (j, v) in [c.x, c.y, c.z].into_iter().enumerate() {
                    p.world_points[3 * k + j] = v as f32 * factor;
                }
            }
        }
        Ok(p)
    }
    fn has_motion(&self) -> bool {
        true
    }
    fn input_width(&self) -> usize {
        W
    }
}

#[test]
fn a_depth_topic_puts_the_clouds_in_metres() {
    let dir = tempfile::tempdir().unwrap();
    let bag = synth_bag(dir.path());
    let out = dir.path().join("metric.mcap");
    let mut model = ScaledTruth {
        seq: sequence(),
        calls: 0,
    };
    let s = replay(
        &bag,
        &out,
        &mut model,
        &options(Some("/ground_truth/depth")),
    )
    .unwrap();
    assert_eq!((s.depth_read, s.windows), (32, 13), "{s}");
    assert_eq!(s.metric_windows, 13, "{s}");
    assert!(s.depth_dropped.is_empty(), "{s}");
    let input = messages(&bag);
    let truth: BTreeMap<Time, Image> = decode::<Image>(&input, "/ground_truth/depth")
        .into_iter()
        .map(|d| (d.header.stamp, d))
        .collect();
    let all = messages(&out);
    let states: Vec<WindowState> = decode(&all, "/dept3r/window_state");
    assert!(states
        .iter()
        .all(|w| w.scale_convention == WindowState::SCALE_METRIC));
    let clouds: Vec<PointCloud2> = decode(&all, "/dept3r/points");
    assert_eq!(clouds.len(), 13);
    let f32_at = |d: &[u8], o: usize| f32::from_le_bytes(d[o..o + 4].try_into().unwrap());
    let mut ratios = Vec::new();
    for c in &clouds {
        assert_eq!((c.width as usize, c.height as usize), (W, H));
        let gt = &truth[&c.header.stamp];
        for i in 0..W * H {
            let z = f32_at(&c.data, i * c.point_step as usize + 8);
            let g = f32_at(&gt.data, 4 * i);
            if z.is_finite() && g.is_finite() && g > 0.0 {
                ratios.push(z as f64 / g as f64);
            }
        }
    }
    assert!(
        ratios.len() > 13 * W * H / 2,
        "{} valid pixels",
        ratios.len()
    );
    let median = dept3r::geometry::median(&mut ratios).unwrap();
    eprintln!(
        "median cloud z / ground-truth depth over {} pixels: {median}",
        ratios.len()
    );
    assert!(
        (median - 1.0).abs() < 0.05,
        "median cloud z / ground-truth depth is {median}"
    );
    // Without the depth topic the same clouds are at the model's scale, a factor off.
    let plain = dir.path().join("plain.mcap");
    let mut model = ScaledTruth {
        seq: sequence(),
        calls: 0,
    };
    replay(&bag, &plain, &mut model, &options(None)).unwrap();
    let all = messages(&plain);
    let states: Vec<WindowState> = decode(&all, "/dept3r/window_state");
    assert!(states
        .iter()
        .all(|w| w.scale_convention == WindowState::SCALE_UP_TO_FACTOR));
    let c = &decode::<PointCloud2>(&all, "/dept3r/points")[0];
    let (z, g) = (
        f32_at(&c.data, 20 * W * 10 + 8),
        f32_at(&truth[&c.header.stamp].data, 4 * W * 10),
    );
    assert!(
        (z / g - 0.3).abs() < 1e-3,
        "{z} / {g}: the first run's factor"
    );
}
