//! The evaluation protocol with reference predictors on synthetic sequences.

use dept3r::eval::synth::from_synth;
use dept3r::eval::{
    evaluate_sequence, EvalReport, EvalSequence, OraclePredictor, Predictor, SequenceInput,
    SequencePrediction,
};
use dept3r::synth::{Preset, Sequence, SynthConfig};

fn seq(seed: u64, preset: Preset, frames: usize) -> EvalSequence {
    let s = Sequence::render(&SynthConfig {
        seed,
        preset,
        frames,
        width: 56,
        height: 42,
        ..Default::default()
    })
    .unwrap();
    from_synth(&s, format!("test-{seed}"))
}

#[test]
fn oracle_scores_100_at_any_global_scale_and_static_does_not() {
    let s = seq(100, Preset::Default, 6);
    for scale in [1.0f32, 0.01, 37.0] {
        let r = evaluate_sequence(&OraclePredictor::new(&s, scale, 0.0, 0), &s).unwrap();
        let tm = r.tracking_model.unwrap();
        assert!(tm.apd > 99.999 && tm.epe < 1e-4, "scale {scale}: {tm:?}");
        assert!(
            (tm.scale * scale as f64 - 1.0).abs() < 1e-4,
            "median scale undoes {scale}"
        );
        let rec = r.reconstruction_model.unwrap();
        assert!(rec.apd > 99.999 && rec.epe < 1e-4);
        let st = r.tracking_static.unwrap();
        assert!(
            st.apd < 97.0 && st.epe > 0.01,
            "the scene must move: {st:?}"
        );
        assert_eq!(st.count, tm.count);
    }
}

#[test]
fn noise_lowers_apd_and_raises_epe_by_about_its_size() {
    let s = seq(101, Preset::Default, 4);
    let r = evaluate_sequence(&OraclePredictor::new(&s, 2.0, 0.2, 9), &s).unwrap();
    let rec = r.reconstruction_model.unwrap();
    // Uniform +-0.2 per axis: mean norm about 0.2; some points beyond 0.1 and 0.3.
    assert!(rec.epe > 0.1 && rec.epe < 0.3, "{rec:?}");
    assert!(rec.apd < 90.0 && rec.apd > 40.0, "{rec:?}");
}

#[test]
fn frozen_scenes_make_the_static_baseline_exact() {
    // Only the camera moves: in frame-0 camera coordinates nothing moves.
    let s = seq(102, Preset::Frozen, 5);
    let r = evaluate_sequence(&OraclePredictor::new(&s, 1.0, 0.0, 0), &s).unwrap();
    let sg = r.tracking_static_gt.unwrap();
    assert!(sg.apd > 99.999 && sg.epe < 1e-4, "{sg:?}");
}

#[test]
fn a_checkpoint_without_motion_gets_reconstruction_and_static_rows_only() {
    let s = seq(103, Preset::Default, 3);
    let o = OraclePredictor::new(&s, 1.0, 0.0, 0).without_motion();
    assert!(!o.has_motion());
    let r = evaluate_sequence(&o, &s).unwrap();
    assert!(r.tracking_model.is_none() && r.tracking_model_per_trajectory.is_none());
    assert!(r.tracking_static.is_some() && r.reconstruction_model.is_some());
    let report = EvalReport::from_sequences(vec![r]);
    let j = report.to_json();
    assert_eq!(j["sequences"], 1);
    assert!(j["tracking"].get("model").is_none());
    assert!(j["tracking"]["static"]["apd"].is_number());
    assert!(j["reconstruction"]["model"]["epe"].is_number());
    let table = report.to_table();
    assert!(table.contains("static (motion = 0)") && table.contains("no model tracking row"));
}

#[test]
fn rows_average_over_sequences() {
    let a = seq(104, Preset::Default, 3);
    let b = seq(105, Preset::Busy, 3);
    let ra = evaluate_sequence(&OraclePredictor::new(&a, 1.0, 0.0, 0), &a).unwrap();
    let rb = evaluate_sequence(&OraclePredictor::new(&b, 1.0, 0.0, 0), &b).unwrap();
    let (sa, sb) = (ra.tracking_static.unwrap(), rb.tracking_static.unwrap());
    let rep = EvalReport::from_sequences(vec![ra, rb]);
    let row = rep.tracking_static.unwrap();
    assert!((row.apd - (sa.apd + sb.apd) / 2.0).abs() < 1e-9);
    assert_eq!(row.sequences, 2);
    assert_eq!(row.points, sa.count + sb.count);
}

/// Returns buffers of the wrong size.
struct Broken;

impl Predictor for Broken {
    fn predict(&self, _: &SequenceInput) -> anyhow::Result<SequencePrediction> {
        Ok(SequencePrediction {
            world_points: vec![0.0; 7],
            ..Default::default()
        })
    }
    fn has_motion(&self) -> bool {
        true
    }
}

/// Passes the query through so the test can check the protocol's calls.
struct Recorder(std::sync::Mutex<Vec<usize>>, OraclePredictor);

impl Predictor for Recorder {
    fn predict(&self, input: &SequenceInput) -> anyhow::Result<SequencePrediction> {
        self.0.lock().unwrap().push(input.query);
        assert!(input.intrinsics.is_some());
        self.1.predict(input)
    }
    fn has_motion(&self) -> bool {
        true
    }
}

#[test]
fn bad_predictions_are_errors_and_each_query_runs_once() {
    let s = seq(106, Preset::Default, 4);
    let e = evaluate_sequence(&Broken, &s).unwrap_err();
    assert!(format!("{e:#}").contains("point values"), "{e:#}");
    let rec = Recorder(Default::default(), OraclePredictor::new(&s, 1.0, 0.0, 0));
    evaluate_sequence(&rec, &s).unwrap();
    assert_eq!(*rec.0.lock().unwrap(), vec![0, 1, 2, 3]);
}

/// Returns ground-truth depth and cameras (relative to frame 0, at 2x scale) and point maps.
struct DepthRoute {
    depth: Vec<f32>,
    extrinsics: Vec<nalgebra::Isometry3<f64>>,
    intrinsics: Vec<nalgebra::Matrix3<f64>>,
    oracle: OraclePredictor,
}

impl Predictor for DepthRoute {
    fn predict(&self, input: &SequenceInput) -> anyhow::Result<SequencePrediction> {
        let mut p = self.oracle.predict(input)?;
        p.depth = Some(self.depth.clone());
        p.extrinsics = Some(self.extrinsics.clone());
        p.intrinsics = Some(self.intrinsics.clone());
        Ok(p)
    }
    fn has_motion(&self) -> bool {
        false
    }
}

#[test]
fn the_depth_unprojection_route_is_scored_in_frame_0_coordinates() {
    let s = Sequence::render(&SynthConfig {
        seed: 107,
        frames: 3,
        width: 56,
        height: 42,
        ..Default::default()
    })
    .unwrap();
    let e = from_synth(&s, "depth".into());
    let scale = 2.0;
    let mut extrinsics: Vec<nalgebra::Isometry3<f64>> =
        dept3r::geometry::relative_to_first(&s.extrinsics());
    for x in &mut extrinsics {
        x.translation.vector *= scale;
    }
    let pred = DepthRoute {
        depth: s
            .frames
            .iter()
            .flat_map(|f| f.depth.iter().map(|d| d * scale as f32))
            .collect(),
        extrinsics,
        intrinsics: s.intrinsics(),
        oracle: OraclePredictor::new(&e, 1.0, 0.0, 0),
    };
    let r = evaluate_sequence(&pred, &e).unwrap();
    let d = r.reconstruction_depth.unwrap();
    assert!(d.apd > 99.999 && d.epe < 1e-3, "{d:?}");
    assert!((d.scale - 0.5).abs() < 1e-4);
}

#[test]
fn the_motion_row_scores_the_oracle_near_zero_and_under_zero_motion() {
    let s = seq(108, Preset::Busy, 4);
    for (scale, noise) in [(3.0f32, 0.0f32), (0.5, 0.02)] {
        let r = evaluate_sequence(&OraclePredictor::new(&s, scale, noise, 1), &s).unwrap();
        let (m, z) = (r.motion_model.unwrap(), r.motion_zero.unwrap());
        assert_eq!(m.count, z.count);
        assert!(m.count > 0);
        // Noise on the point map only moves the scale a little; the flow itself is exact.
        let tol = if noise == 0.0 { 1e-4 } else { 0.02 };
        assert!(m.epe < tol, "scale {scale} noise {noise}: {m:?}");
        assert!(
            z.epe > 0.01 && z.epe > 10.0 * m.epe,
            "the scene must move: {z:?}"
        );
        // The moving points are a part of them, where zero motion does worse than on all.
        let (mm, zm) = (
            r.motion_model_moving.unwrap(),
            r.motion_zero_moving.unwrap(),
        );
        assert_eq!(mm.count, zm.count);
        assert!(zm.count > 0 && zm.count < z.count, "{zm:?} of {z:?}");
        assert!(zm.epe > z.epe && mm.epe < tol, "{zm:?} {z:?} {mm:?}");
        // Zero motion's EPE over all points is its moving points' share of their mean flow.
        let share = zm.count as f64 / z.count as f64;
        assert!(
            (z.epe - share * zm.epe).abs() < 1e-3 * z.epe,
            "{z:?} {zm:?}"
        );
    }
    let r = evaluate_sequence(&OraclePredictor::new(&s, 1.0, 0.0, 0), &s).unwrap();
    let report = EvalReport::from_sequences(vec![r]);
    let j = report.to_json();
    for row in ["model", "zero", "model_moving", "zero_moving"] {
        assert!(j["motion"][row]["epe"].is_number(), "{}", j["motion"]);
        assert!(j["motion"][row]["points"].as_u64().unwrap() > 0);
    }
    let table = report.to_table();
    assert!(table.contains("model (motion head)") && table.contains("zero motion"));
}

#[test]
fn without_a_motion_head_the_motion_section_holds_zero_motion_only() {
    let s = seq(109, Preset::Busy, 3);
    let r = evaluate_sequence(&OraclePredictor::new(&s, 1.0, 0.0, 0).without_motion(), &s).unwrap();
    assert!(r.motion_model.is_none());
    let z = r.motion_zero.unwrap();
    assert!(z.epe > 0.0 && z.count > 0);
    let report = EvalReport::from_sequences(vec![r]);
    let j = report.to_json();
    assert!(j["motion"].get("model").is_none(), "{}", j["motion"]);
    assert!(j["motion"]["zero"]["epe"].is_number());
    assert!(report.to_table().contains("no model motion row"));
}

/// The oracle with every even pixel pushed 1 m off and marked unconfident.
struct HalfWrong(OraclePredictor);

impl Predictor for HalfWrong {
    fn predict(&self, input: &SequenceInput) -> anyhow::Result<SequencePrediction> {
        let mut p = self.0.predict(input)?;
        for (i, c) in p.world_points_conf.iter_mut().enumerate() {
            if i % 2 == 0 {
                *c = 1.0;
                p.world_points[3 * i] += 1.0;
            } else {
                *c = 2.0;
            }
        }
        Ok(p)
    }
    fn has_motion(&self) -> bool {
        false
    }
}

#[test]
fn the_confident_row_scores_the_pixels_the_filter_keeps() {
    use dept3r::eval::evaluate_sequence_with;
    use dept3r::pipeline::ConfidenceFilter;
    let s = seq(110, Preset::Default, 2);
    let p = HalfWrong(OraclePredictor::new(&s, 1.0, 0.0, 0));
    let r = evaluate_sequence_with(&p, &s, ConfidenceFilter::Quantile(0.5)).unwrap();
    let (all, conf) = (
        r.reconstruction_model.unwrap(),
        r.reconstruction_confident.unwrap(),
    );
    assert!(conf.epe < 1e-4 && all.epe > 0.3, "{conf:?} {all:?}");
    let share = conf.count as f64 / all.count as f64;
    assert!((0.45..=0.55).contains(&share), "{share}");
    // An absolute cut under every confidence keeps them all.
    let r = evaluate_sequence_with(&p, &s, ConfidenceFilter::Absolute(1.0)).unwrap();
    assert_eq!(
        r.reconstruction_confident.unwrap().count,
        r.reconstruction_model.unwrap().count
    );
    let j = EvalReport::from_sequences(vec![r])
        .with_confidence(ConfidenceFilter::Absolute(1.0))
        .to_json();
    assert_eq!(j["confidence_filter"], "1");
    assert!(j["reconstruction"]["model_confident"]["apd"].is_number());
}
