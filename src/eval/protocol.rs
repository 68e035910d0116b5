//! The evaluation protocol (dept3r_additions.md §3, the paper's Sec. 4.1):
//!
//! * **Tracking**: the trajectories of frame 0's points. For each query time `q` the model runs
//!   once with that query and the track is `P_0 + M_{0->q}` read at the track's frame-0 pixel
//!   (nearest pixel) from that pass. Every (track, time) with a ground-truth position is scored,
//!   visible or occluded, as the paper scores GT tracks. One global median scale per sequence;
//!   the per-trajectory variant is reported beside it.
//! * **Static baseline**: motion = 0, every point stays where the model saw it (`P_0` of the
//!   `q = 0` pass). It is what a checkpoint without a motion head can do. `static_gt` also holds
//!   the *ground-truth* frame-0 positions fixed: it measures how much the scene moves.
//! * **Reconstruction**: the point maps `P_t` of every frame (the `q = 0` pass) against the
//!   valid ground-truth points, global median scaling; the depth-unprojection route too when
//!   the predictor returns depth and cameras. Beside it, the same at the pixels the confidence
//!   filter keeps (the rule the published clouds use, [`ConfidenceFilter`], per frame).
//! * **Motion**: the motion head alone. The scene flow `M_{0->q}` of each pass `q >= 1`, read
//!   at the tracks' frame-0 pixels that are visible in frame 0 and in frame `q`, against the
//!   ground-truth flow (the track's position at `q` minus at 0), EPE after one scale per
//!   sequence: the global median scale of the `q = 0` pass's frame-0 point map against the
//!   tracks' frame-0 positions. Reconstruction errors of the point map do not enter; the
//!   scale does. Beside it the zero-motion baseline (the mean ground-truth flow).
//!
//! Per-sequence APD/EPE are averaged over sequences (each sequence weighs the same).

use super::data::EvalSequence;
use super::predictor::{Predictor, SequenceInput, SequencePrediction};
use crate::geometry::{
    global_median_scores, median_scale, per_trajectory_scores, scores_with_scale, unproject_depth,
    Scores,
};
use crate::pipeline::ConfidenceFilter;
use anyhow::Context;

/// Scores of one sequence; `None` where the data or the model cannot give the row.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SequenceReport {
    pub name: String,
    pub tracking_model: Option<Scores>,
    pub tracking_model_per_trajectory: Option<Scores>,
    pub tracking_static: Option<Scores>,
    pub tracking_static_gt: Option<Scores>,
    pub reconstruction_model: Option<Scores>,
    pub reconstruction_depth: Option<Scores>,
    /// The point maps at the pixels the confidence filter keeps.
    pub reconstruction_confident: Option<Scores>,
    /// Scene-flow EPE of the motion head (`None` without one).
    pub motion_model: Option<Scores>,
    /// Scene-flow EPE of zero motion at the same points.
    pub motion_zero: Option<Scores>,
    /// The motion head's scene-flow EPE at the points of those whose ground-truth flow is at
    /// least [`MOVING_FLOW_M`]: whether it predicts the motion where there is some.
    pub motion_model_moving: Option<Scores>,
    /// Zero motion's EPE at the same moving points (their mean flow).
    pub motion_zero_moving: Option<Scores>,
}

/// Ground-truth scene flow (metres) from which a point counts as moving in the motion rows'
/// split: static points of the synthetic scenes move by float rounding only, the slowest
/// objects by centimetres between frames.
pub const MOVING_FLOW_M: f32 = 1e-3;

fn is_moving(flow: &[f32; 3]) -> bool {
    flow.iter().map(|c| c * c).sum::<f32>().sqrt() >= MOVING_FLOW_M
}

fn input(seq: &EvalSequence, query: usize) -> SequenceInput {
    SequenceInput {
        images: seq.images.clone(),
        frames: seq.frames,
        height: seq.height,
        width: seq.width,
        intrinsics: seq.intrinsics.clone(),
        query,
    }
}

fn check_prediction(
    seq: &EvalSequence,
    p: &SequencePrediction,
    motion: bool,
) -> anyhow::Result<()> {
    let n = seq.frames * seq.height * seq.width;
    anyhow::ensure!(
        p.world_points.len() == n * 3,
        "prediction has {} point values, expected {} ([S,H,W,3])",
        p.world_points.len(),
        n * 3
    );
    if motion {
        let m = p
            .motion
            .as_ref()
            .context("the predictor says it has motion but returned none")?;
        anyhow::ensure!(
            m.len() == n * 3,
            "motion has {} values, expected {}",
            m.len(),
            n * 3
        );
    }
    Ok(())
}

fn at(buf: &[f32], idx: usize) -> [f32; 3] {
    [buf[3 * idx], buf[3 * idx + 1], buf[3 * idx + 2]]
}

/// Depth-route point maps, if the prediction has depth and cameras of the right sizes.
fn depth_points(seq: &EvalSequence, p: &SequencePrediction) -> Option<Vec<[f32; 3]>> {
    let (d, e, k) = (
        p.depth.as_ref()?,
        p.extrinsics.as_ref()?,
        p.intrinsics.as_ref()?,
    );
    let hw = seq.height * seq.width;
    if d.len() != seq.frames * hw || e.len() != seq.frames || k.len() != seq.frames {
        return None;
    }
    let mut out = Vec::with_capacity(d.len());
    for t in 0..seq.frames {
        let u = unproject_depth(
            &d[t * hw..(t + 1) * hw],
            seq.height,
            seq.width,
            &e[t],
            &k[t],
        )
        .ok()?;
        out.extend(u.points);
    }
    Some(out)
}

/// Runs the protocol on one sequence, the confident row with [`ConfidenceFilter::DEFAULT`].
pub fn evaluate_sequence(
    predictor: &dyn Predictor,
    seq: &EvalSequence,
) -> anyhow::Result<SequenceReport> {
    evaluate_sequence_with(predictor, seq, ConfidenceFilter::DEFAULT)
}

/// The keep-mask of every frame's point confidences, `None` when the prediction has none of
/// the right size.
fn confident_mask(
    seq: &EvalSequence,
    p: &SequencePrediction,
    f: ConfidenceFilter,
) -> Option<Vec<bool>> {
    let hw = seq.height * seq.width;
    if p.world_points_conf.len() != seq.frames * hw {
        return None;
    }
    Some(
        p.world_points_conf
            .chunks(hw)
            .flat_map(|c| f.mask(c))
            .collect(),
    )
}

/// Runs the protocol on one sequence; `confidence` selects the confident reconstruction row.
pub fn evaluate_sequence_with(
    predictor: &dyn Predictor,
    seq: &EvalSequence,
    confidence: ConfidenceFilter,
) -> anyhow::Result<SequenceReport> {
    seq.check()?;
    let mut report = SequenceReport {
        name: seq.name.clone(),
        ..Default::default()
    };
    let first = predictor
        .predict(&input(seq, 0))
        .with_context(|| format!("{}: model run with query 0", seq.name))?;
    check_prediction(seq, &first, false).with_context(|| seq.name.clone())?;

    if let Some(gt) = &seq.points {
        let sel: Vec<usize> = (0..gt.points.len()).filter(|&i| gt.valid[i]).collect();
        let g: Vec<[f32; 3]> = sel.iter().map(|&i| gt.points[i]).collect();
        let p: Vec<[f32; 3]> = sel.iter().map(|&i| at(&first.world_points, i)).collect();
        report.reconstruction_model = global_median_scores(&p, &g);
        if let Some(dp) = depth_points(seq, &first) {
            let p: Vec<[f32; 3]> = sel.iter().map(|&i| dp[i]).collect();
            report.reconstruction_depth = global_median_scores(&p, &g);
        }
        if let Some(keep) = confident_mask(seq, &first, confidence) {
            let sel: Vec<usize> = sel.into_iter().filter(|&i| keep[i]).collect();
            let g: Vec<[f32; 3]> = sel.iter().map(|&i| gt.points[i]).collect();
            let p: Vec<[f32; 3]> = sel.iter().map(|&i| at(&first.world_points, i)).collect();
            report.reconstruction_confident = global_median_scores(&p, &g);
        }
    }

    let Some(tracks) = &seq.tracks else {
        return Ok(report);
    };
    let n = tracks.count;
    // Tracks whose frame-0 pixel is inside the model input; scored at every time with a GT.
    let idx: Vec<Option<usize>> = tracks.pixels.iter().map(|p| seq.pixel_index(p)).collect();
    let mask: Vec<bool> = (0..seq.frames * n)
        .map(|k| tracks.valid[k] && idx[k % n].is_some())
        .collect();
    let sel: Vec<usize> = (0..mask.len()).filter(|&k| mask[k]).collect();
    let gt: Vec<[f32; 3]> = sel.iter().map(|&k| tracks.positions[k]).collect();
    let pixel_of = |k: usize| idx[k % n].unwrap_or(0);

    let stat: Vec<[f32; 3]> = sel
        .iter()
        .map(|&k| at(&first.world_points, pixel_of(k)))
        .collect();
    report.tracking_static = global_median_scores(&stat, &gt);
    let static_gt_sel: Vec<usize> = sel
        .iter()
        .copied()
        .filter(|&k| tracks.valid[k % n])
        .collect();
    let sg: Vec<[f32; 3]> = static_gt_sel
        .iter()
        .map(|&k| tracks.positions[k % n])
        .collect();
    let sg_truth: Vec<[f32; 3]> = static_gt_sel.iter().map(|&k| tracks.positions[k]).collect();
    report.tracking_static_gt = global_median_scores(&sg, &sg_truth);

    // The motion rows' points: (track, time q >= 1) seen in frame 0 and in frame q.
    let seen = |k: usize| tracks.valid[k] && tracks.visible[k];
    let flow_sel: Vec<usize> = (n..seq.frames * n)
        .filter(|&k| idx[k % n].is_some() && seen(k) && seen(k % n))
        .collect();
    let flow_gt: Vec<[f32; 3]> = flow_sel
        .iter()
        .map(|&k| {
            let (a, b) = (tracks.positions[k % n], tracks.positions[k]);
            [b[0] - a[0], b[1] - a[1], b[2] - a[2]]
        })
        .collect();
    report.motion_zero = scores_with_scale(&vec![[0.0; 3]; flow_gt.len()], &flow_gt, 1.0);
    let moving: Vec<usize> = (0..flow_gt.len())
        .filter(|&j| is_moving(&flow_gt[j]))
        .collect();
    let moving_gt: Vec<[f32; 3]> = moving.iter().map(|&j| flow_gt[j]).collect();
    report.motion_zero_moving =
        scores_with_scale(&vec![[0.0; 3]; moving_gt.len()], &moving_gt, 1.0);
    // The sequence's scale: the frame-0 point map against the tracks' frame-0 positions.
    let frame0: Vec<usize> = (0..n)
        .filter(|&i| idx[i].is_some() && tracks.valid[i])
        .collect();
    let flow_scale = median_scale(
        &frame0
            .iter()
            .map(|&i| at(&first.world_points, pixel_of(i)))
            .collect::<Vec<_>>(),
        &frame0
            .iter()
            .map(|&i| tracks.positions[i])
            .collect::<Vec<_>>(),
    );

    if predictor.has_motion() {
        let mut full = vec![[0.0f32; 3]; seq.frames * n];
        let mut flow = vec![[0.0f32; 3]; seq.frames * n];
        for q in 0..seq.frames {
            let pass = if q == 0 {
                first.clone()
            } else {
                let p = predictor
                    .predict(&input(seq, q))
                    .with_context(|| format!("{}: model run with query {q}", seq.name))?;
                check_prediction(seq, &p, true).with_context(|| seq.name.clone())?;
                p
            };
            check_prediction(seq, &pass, true).with_context(|| seq.name.clone())?;
            let motion = pass.motion.as_deref().unwrap_or_default();
            for i in 0..n {
                if let Some(px) = idx[i] {
                    let (p, m) = (at(&pass.world_points, px), at(motion, px));
                    full[q * n + i] = [p[0] + m[0], p[1] + m[1], p[2] + m[2]];
                    flow[q * n + i] = m;
                }
            }
        }
        let pred: Vec<[f32; 3]> = sel.iter().map(|&k| full[k]).collect();
        report.tracking_model = global_median_scores(&pred, &gt);
        let gt_full: Vec<[f32; 3]> = tracks.positions.clone();
        report.tracking_model_per_trajectory = per_trajectory_scores(&full, &gt_full, &mask, n);
        if let Some(scale) = flow_scale {
            let pred: Vec<[f32; 3]> = flow_sel.iter().map(|&k| flow[k]).collect();
            report.motion_model = scores_with_scale(&pred, &flow_gt, scale);
            let pred: Vec<[f32; 3]> = moving.iter().map(|&j| pred[j]).collect();
            report.motion_model_moving = scores_with_scale(&pred, &moving_gt, scale);
        }
    }
    Ok(report)
}

/// Mean of the available per-sequence scores of one row.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Row {
    pub apd: f64,
    pub epe: f64,
    /// Sequences that contributed.
    pub sequences: usize,
    /// Points scored in total.
    pub points: usize,
}

fn mean_row<'a>(it: impl Iterator<Item = Option<&'a Scores>>) -> Option<Row> {
    let s: Vec<&Scores> = it.flatten().collect();
    if s.is_empty() {
        return None;
    }
    let n = s.len() as f64;
    Some(Row {
        apd: s.iter().map(|x| x.apd).sum::<f64>() / n,
        epe: s.iter().map(|x| x.epe).sum::<f64>() / n,
        sequences: s.len(),
        points: s.iter().map(|x| x.count).sum(),
    })
}

/// The tables over a set of sequences.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    pub sequences: usize,
    pub tracking_model: Option<Row>,
    pub tracking_model_per_trajectory: Option<Row>,
    pub tracking_static: Option<Row>,
    pub tracking_static_gt: Option<Row>,
    pub reconstruction_model: Option<Row>,
    pub reconstruction_depth: Option<Row>,
    pub reconstruction_confident: Option<Row>,
    pub motion_model: Option<Row>,
    pub motion_zero: Option<Row>,
    pub motion_model_moving: Option<Row>,
    pub motion_zero_moving: Option<Row>,
    /// The filter of the confident row, as spelled on the command line.
    pub confidence: String,
    pub per_sequence: Vec<SequenceReport>,
}

impl EvalReport {
    pub fn from_sequences(per_sequence: Vec<SequenceReport>) -> Self {
        let r = &per_sequence;
        Self {
            sequences: r.len(),
            tracking_model: mean_row(r.iter().map(|s| s.tracking_model.as_ref())),
            tracking_model_per_trajectory: mean_row(
                r.iter().map(|s| s.tracking_model_per_trajectory.as_ref()),
            ),
            tracking_static: mean_row(r.iter().map(|s| s.tracking_static.as_ref())),
            tracking_static_gt: mean_row(r.iter().map(|s| s.tracking_static_gt.as_ref())),
            reconstruction_model: mean_row(r.iter().map(|s| s.reconstruction_model.as_ref())),
            reconstruction_depth: mean_row(r.iter().map(|s| s.reconstruction_depth.as_ref())),
            reconstruction_confident: mean_row(
                r.iter().map(|s| s.reconstruction_confident.as_ref()),
            ),
            motion_model: mean_row(r.iter().map(|s| s.motion_model.as_ref())),
            motion_zero: mean_row(r.iter().map(|s| s.motion_zero.as_ref())),
            motion_model_moving: mean_row(r.iter().map(|s| s.motion_model_moving.as_ref())),
            motion_zero_moving: mean_row(r.iter().map(|s| s.motion_zero_moving.as_ref())),
            confidence: ConfidenceFilter::DEFAULT.to_string(),
            per_sequence,
        }
    }

    /// Names the filter the sequences' confident rows used.
    pub fn with_confidence(mut self, f: ConfidenceFilter) -> Self {
        self.confidence = f.to_string();
        self
    }

    /// `{"sequences": N, "tracking": {"model": {"apd", "epe"}, "static": ..}, "reconstruction":
    /// {"model": ..}}`; absent rows are left out, extra keys describe the protocol.
    pub fn to_json(&self) -> serde_json::Value {
        let row = |r: &Option<Row>| {
            r.as_ref()
                .map(|r| serde_json::to_value(r).unwrap_or_default())
        };
        let mut tracking = serde_json::Map::new();
        let mut recon = serde_json::Map::new();
        for (k, v) in [
            ("model", row(&self.tracking_model)),
            (
                "model_per_trajectory",
                row(&self.tracking_model_per_trajectory),
            ),
            ("static", row(&self.tracking_static)),
            ("static_gt", row(&self.tracking_static_gt)),
        ] {
            if let Some(v) = v {
                tracking.insert(k.into(), v);
            }
        }
        for (k, v) in [
            ("model", row(&self.reconstruction_model)),
            ("depth_unprojection", row(&self.reconstruction_depth)),
            ("model_confident", row(&self.reconstruction_confident)),
        ] {
            if let Some(v) = v {
                recon.insert(k.into(), v);
            }
        }
        let flow_row = |r: &Option<Row>| {
            r.as_ref().map(
                |r| serde_json::json!({"epe": r.epe, "points": r.points, "sequences": r.sequences}),
            )
        };
        let mut motion = serde_json::Map::new();
        for (k, v) in [
            ("model", flow_row(&self.motion_model)),
            ("zero", flow_row(&self.motion_zero)),
            ("model_moving", flow_row(&self.motion_model_moving)),
            ("zero_moving", flow_row(&self.motion_zero_moving)),
        ] {
            if let Some(v) = v {
                motion.insert(k.into(), v);
            }
        }
        serde_json::json!({
            "sequences": self.sequences,
            "scaling": "global median (per-sequence), model_per_trajectory: per-trajectory median",
            "thresholds_m": crate::geometry::APD_THRESHOLDS,
            "tracking": tracking,
            "reconstruction": recon,
            "motion": motion,
            "confidence_filter": self.confidence,
            "per_sequence": self.per_sequence,
        })
    }

    /// The two tables as text.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let line = |s: &mut String, name: &str, r: &Option<Row>| {
            if let Some(r) = r {
                s.push_str(&format!(
                    "  {name:<22} {:>8.2} {:>10.4} {:>6} {:>10}\n",
                    r.apd, r.epe, r.sequences, r.points
                ));
            }
        };
        let header = format!(
            "  {:<22} {:>8} {:>10} {:>6} {:>10}\n",
            "method", "APD", "EPE", "seqs", "points"
        );
        s.push_str(&format!(
            "3D tracking: first-frame points over the sequence, global median scaling ({} sequences)\n",
            self.sequences
        ));
        if self.tracking_static.is_none() {
            s.push_str("  (no ground-truth tracks in this dataset)\n");
        } else {
            s.push_str(&header);
            line(&mut s, "model", &self.tracking_model);
            line(
                &mut s,
                "model (per-traj scale)",
                &self.tracking_model_per_trajectory,
            );
            line(&mut s, "static (motion = 0)", &self.tracking_static);
            line(&mut s, "static, GT points", &self.tracking_static_gt);
            if self.tracking_model.is_none() {
                s.push_str("  (checkpoint without a motion head: no model tracking row)\n");
            }
        }
        s.push_str("\n3D reconstruction: point maps of every frame, global median scaling\n");
        if self.reconstruction_model.is_none() {
            s.push_str("  (no dense ground truth in this dataset)\n");
        } else {
            s.push_str(&header);
            line(&mut s, "model (point head)", &self.reconstruction_model);
            line(&mut s, "depth + cameras", &self.reconstruction_depth);
            line(
                &mut s,
                &format!("confident ({})", self.confidence),
                &self.reconstruction_confident,
            );
        }
        s.push_str(
            "\nMotion head alone: scene flow M_{0->q} at points seen in frames 0 and q, EPE after \
             the frame-0 global median scale\n",
        );
        if self.motion_zero.is_none() {
            s.push_str("  (no visible ground-truth tracks in this dataset)\n");
        } else {
            s.push_str(&format!(
                "  {:<22} {:>8} {:>10} {:>6} {:>10}\n",
                "method", "", "EPE", "seqs", "points"
            ));
            let flow = |s: &mut String, name: &str, r: &Option<Row>| {
                if let Some(r) = r {
                    s.push_str(&format!(
                        "  {name:<22} {:>8} {:>10.4} {:>6} {:>10}\n",
                        "", r.epe, r.sequences, r.points
                    ));
                }
            };
            flow(&mut s, "model (motion head)", &self.motion_model);
            flow(&mut s, "zero motion", &self.motion_zero);
            if self.motion_zero_moving.is_some() {
                s.push_str(&format!(
                    "  at the points whose flow is at least {} mm:\n",
                    MOVING_FLOW_M * 1e3
                ));
                flow(&mut s, "model (motion head)", &self.motion_model_moving);
                flow(&mut s, "zero motion", &self.motion_zero_moving);
            }
            if self.motion_model.is_none() {
                s.push_str("  (checkpoint without a motion head: no model motion row)\n");
            }
        }
        s
    }
}
