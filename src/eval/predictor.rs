//! The interface between the evaluation and a model, in plain data, plus reference predictors
//! (an oracle built from ground truth) that make the protocol testable without a network.

use super::data::EvalSequence;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One model input: a window of frames and the query time.
#[derive(Debug, Clone)]
pub struct SequenceInput {
    /// `[S, 3, H, W]`, RGB in [0, 1] (the model normalises internally).
    pub images: Vec<f32>,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// Intrinsics of the model-input images (after resizing), when known: the intrinsic
    /// embedding's input. `None` runs the model as plain VGGT would.
    pub intrinsics: Option<Vec<nalgebra::Matrix3<f64>>>,
    /// Query frame `q`: the motion output is `M_{t->q}`.
    pub query: usize,
}

/// One model output, everything in frame-0 camera coordinates at the model's scale.
#[derive(Debug, Clone, Default)]
pub struct SequencePrediction {
    /// `[S, H, W, 3]`: point map `P_t` (point head).
    pub world_points: Vec<f32>,
    /// `[S, H, W]`: point-head confidence (not used by the metrics; kept for filtering).
    pub world_points_conf: Vec<f32>,
    /// `[S, H, W, 3]`: `M_{t->query}`; `None` for a checkpoint without a motion head.
    pub motion: Option<Vec<f32>>,
    /// `[S, H, W]` depth, with `extrinsics`/`intrinsics`: the depth-unprojection route,
    /// scored as a second reconstruction row when all three are present.
    pub depth: Option<Vec<f32>>,
    /// Camera-from-world per frame.
    pub extrinsics: Option<Vec<nalgebra::Isometry3<f64>>>,
    pub intrinsics: Option<Vec<nalgebra::Matrix3<f64>>>,
}

/// A model under evaluation.
pub trait Predictor {
    /// Runs one window. Called once per query time for tracking.
    fn predict(&self, input: &SequenceInput) -> anyhow::Result<SequencePrediction>;
    /// Whether `predict` returns motion (false for plain VGGT).
    fn has_motion(&self) -> bool;
}

/// A predictor that returns the ground truth of one sequence, multiplied by `scale` (any global
/// scale must not change the scores: the metrics median-scale) with uniform noise of
/// `+-noise` metres per coordinate. Motion is known only for frame 0's pixels that carry a GT
/// track (the rest of `M` is 0); point maps only where the ground truth is valid.
pub struct OraclePredictor {
    points: Vec<[f32; 3]>,
    // [S][H*W] track position at q of frame-0 pixel, when known.
    track_at: Vec<Vec<Option<[f32; 3]>>>,
    scale: f32,
    noise: f32,
    seed: u64,
    motion: bool,
}

impl OraclePredictor {
    pub fn new(seq: &EvalSequence, scale: f32, noise: f32, seed: u64) -> Self {
        let hw = seq.height * seq.width;
        let points = match &seq.points {
            Some(p) => p
                .points
                .iter()
                .zip(&p.valid)
                .map(|(x, ok)| if *ok { *x } else { [0.0; 3] })
                .collect(),
            None => vec![[0.0; 3]; seq.frames * hw],
        };
        let mut track_at = vec![vec![None; hw]; seq.frames];
        if let Some(t) = &seq.tracks {
            for (i, px) in t.pixels.iter().enumerate() {
                let Some(idx) = seq.pixel_index(px) else {
                    continue;
                };
                for (q, row) in track_at.iter_mut().enumerate() {
                    let k = q * t.count + i;
                    if t.valid[k] {
                        row[idx] = Some(t.positions[k]);
                    }
                }
            }
        }
        Self {
            points,
            track_at,
            scale,
            noise,
            seed,
            motion: true,
        }
    }

    /// The same oracle without a motion head (like a plain VGGT checkpoint).
    pub fn without_motion(mut self) -> Self {
        self.motion = false;
        self
    }
}

impl Predictor for OraclePredictor {
    fn predict(&self, input: &SequenceInput) -> anyhow::Result<SequencePrediction> {
        let hw = input.height * input.width;
        anyhow::ensure!(
            self.points.len() == input.frames * hw && input.query < input.frames,
            "oracle built for another sequence shape"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ (input.query as u64) << 32);
        let mut jitter = |x: f32| {
            let n = if self.noise > 0.0 {
                rng.gen_range(-self.noise..=self.noise)
            } else {
                0.0
            };
            (x + n) * self.scale
        };
        let mut points: Vec<[f32; 3]> = self.points.clone();
        // Frame 0's point map must agree with the tracks' starting points, so that
        // P_0 + M_{0->q} is the track even where the dense GT is absent.
        for (idx, p0) in self.track_at[0].iter().enumerate() {
            if let Some(p0) = p0 {
                points[idx] = *p0;
            }
        }
        let motion = self.motion.then(|| {
            let mut m = vec![0.0f32; input.frames * hw * 3];
            for idx in 0..hw {
                if let Some(pq) = self.track_at[input.query][idx] {
                    let p0 = points[idx];
                    for c in 0..3 {
                        m[idx * 3 + c] = (pq[c] - p0[c]) * self.scale;
                    }
                }
            }
            m
        });
        let world_points: Vec<f32> = points.iter().flatten().map(|x| jitter(*x)).collect();
        Ok(SequencePrediction {
            world_points_conf: vec![1.0; input.frames * hw],
            world_points,
            motion,
            ..Default::default()
        })
    }

    fn has_motion(&self) -> bool {
        self.motion
    }
}
