//! The training loop: the paper's two phases, parameter groups, checkpoints that resume
//! exactly, periodic evaluation on held-out synthetic sequences and the loss history.
//!
//! Phase 1: camera, depth and point losses (with the confidence term); the intrinsic embedding
//! learns at 10x the base rate; the query embedding and the motion head are frozen (the query
//! embedding stays at its zero initialisation, so the query frame is not marked).
//! Phase 2: the motion head (initialised from the point head when the phase starts a model that
//! never trained one) and the query embedding join at 10x; the motion loss is on; no confidence
//! terms (the paper: "for stability and speed").

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::data::{sample, Sample, SampleConfig};
use super::losses::{
    camera_loss, dense_loss_total, moving_and_static_masks, zero_prediction_loss, DenseTerms,
    CONF_ALPHA,
};
use super::optim::{Adam, ParamGroup, Schedule, STATE_PREFIX};
use super::phase::{Phase, Phases};
use super::prefetch::{NextClip, StepTimes};
use crate::eval::{evaluate_sequence, EvalReport, EvalSequence};
use crate::kernels::{normal_draws, on_pool};
use crate::model::loading::{
    vggt_init, Addition, Checkpoint, FillOptions, LoadReport, MissingAdditions, Substitute,
};
use crate::model::{save_checkpoint, Dept3r, ForwardOptions, ModelConfig, Predictions};

/// Loss weights (lambda_c, lambda_d, lambda_p, lambda_m).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    pub camera: f64,
    pub depth: f64,
    pub point: f64,
    pub motion: f64,
    /// The motion loss is the mean of its means over the moving and over the static pixels
    /// ([`super::losses::moving_and_static_masks`]) instead of one mean over every pixel.
    #[serde(default)]
    pub motion_balanced: bool,
}

impl Default for LossWeights {
    /// VGGT's released weights (camera 5, depth 1, point 1), motion 1.
    fn default() -> Self {
        Self {
            camera: 5.0,
            depth: 1.0,
            point: 1.0,
            motion: 1.0,
            motion_balanced: false,
        }
    }
}

/// Everything that defines a run (stored in its checkpoints).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainOptions {
    pub phases: Phases,
    /// Total steps over all phases of the run.
    pub steps: usize,
    /// With `Both`: the fraction of the steps spent in phase 1.
    pub phase1_fraction: f64,
    /// Base learning rate of phase 1 ("the rest"; the intrinsic embedding gets 10x).
    pub lr1: f64,
    /// Base learning rate of phase 2 (motion head and query embedding get 10x).
    pub lr2: f64,
    /// Multiplier of the fast group in both phases (the paper: 10).
    pub fast_factor: f64,
    /// Warm-up steps at the start of each phase.
    pub warmup: usize,
    /// Final learning rate as a fraction of the peak.
    pub final_lr_fraction: f64,
    pub clip_norm: f64,
    pub weights: LossWeights,
    /// Data seed (scene seeds and augmentation are functions of it and the step).
    pub data_seed: u64,
    /// Weight-initialisation seed (from-scratch runs).
    pub init_seed: u64,
    pub sample: SampleConfig,
    /// Evaluate every this many steps (0: only at the end).
    pub eval_every: usize,
    /// Held-out sequences per evaluation.
    pub eval_sequences: usize,
    /// Frames of the held-out sequences.
    pub eval_frames: usize,
    /// Write the resumable checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: usize,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            phases: Phases::Both,
            steps: 1000,
            phase1_fraction: 0.5,
            lr1: 3e-4,
            lr2: 1e-4,
            fast_factor: 10.0,
            warmup: 50,
            final_lr_fraction: 0.05,
            clip_norm: 1.0,
            weights: LossWeights::default(),
            data_seed: 0,
            init_seed: 0,
            sample: SampleConfig::default(),
            eval_every: 0,
            eval_sequences: 4,
            eval_frames: 8,
            checkpoint_every: 100,
        }
    }
}

impl TrainOptions {
    /// Checks every count and rate against [`crate::ranges`], naming the field: a run whose
    /// options come from a checkpoint's metadata is held to the same bounds as the flags.
    pub fn validate(&self) -> anyhow::Result<()> {
        use crate::ranges::{self as r, Count};
        let count = |field: &str, range: &Count, v: usize| {
            range
                .check_usize(v)
                .map(|_| ())
                .map_err(|e| anyhow::anyhow!("training option {field}: {e}"))
        };
        let real = |field: &str, range: &r::Real, v: f64| {
            range
                .check(v)
                .map(|_| ())
                .map_err(|e| anyhow::anyhow!("training option {field}: {e}"))
        };
        // Zero means "only at the end" for these two, so their range starts at 0.
        let every = Count {
            min: 0,
            ..r::TRAIN_STEPS
        };
        count("steps", &r::TRAIN_STEPS, self.steps)?;
        count("warmup", &every, self.warmup)?;
        count("eval_every", &every, self.eval_every)?;
        count("checkpoint_every", &every, self.checkpoint_every)?;
        count("eval_sequences", &r::EVAL_SEQUENCES, self.eval_sequences)?;
        count("eval_frames", &r::FORWARD_FRAMES, self.eval_frames)?;
        real("phase1_fraction", &r::FRACTION, self.phase1_fraction)?;
        real("final_lr_fraction", &r::FRACTION, self.final_lr_fraction)?;
        real("lr1", &r::LEARNING_RATE, self.lr1)?;
        real("lr2", &r::LEARNING_RATE, self.lr2)?;
        real("fast_factor", &r::FAST_FACTOR, self.fast_factor)?;
        real("clip_norm", &r::LOSS_WEIGHT, self.clip_norm)?;
        let w = &self.weights;
        for (field, v) in [
            ("weights.camera", w.camera),
            ("weights.depth", w.depth),
            ("weights.point", w.point),
            ("weights.motion", w.motion),
        ] {
            real(field, &r::LOSS_WEIGHT, v)?;
        }
        self.sample
            .validate()
            .map_err(|e| anyhow::anyhow!("training option sample.{e}"))
    }

    /// Steps of phase 1 in this run.
    pub fn phase1_steps(&self) -> usize {
        match self.phases {
            Phases::One => self.steps,
            Phases::Two => 0,
            Phases::Both => ((self.steps as f64) * self.phase1_fraction).round() as usize,
        }
    }

    /// The phase of step `step`.
    pub fn phase_of(&self, step: usize) -> Phase {
        if step < self.phase1_steps() {
            Phase::Reconstruction
        } else {
            Phase::Motion
        }
    }

    /// The schedule of the phase holding `step`, and the step index inside that phase.
    pub fn schedule(&self, step: usize) -> (Schedule, usize) {
        let p1 = self.phase1_steps();
        let (peak, start, len) = if step < p1 {
            (self.lr1, 0, p1)
        } else {
            (self.lr2, p1, self.steps - p1)
        };
        (
            Schedule {
                peak,
                warmup: self.warmup.min(len / 4),
                total: len,
                final_fraction: self.final_lr_fraction,
            },
            step - start,
        )
    }
}

/// One step's losses (plain numbers).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LossRecord {
    pub step: usize,
    pub phase: Phase,
    pub total: f64,
    pub camera: f64,
    pub depth: f64,
    pub point: f64,
    pub motion: f64,
    /// Phase 2: the motion loss a zero-motion prediction would score on the same clip, the
    /// baseline the motion head has to beat (absent from histories that predate it).
    #[serde(default)]
    pub motion_zero: f64,
    pub lr: f64,
    pub grad_norm: f64,
}

/// One periodic evaluation (means over the held-out sequences).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalRecord {
    pub step: usize,
    pub tracking_apd: Option<f64>,
    pub tracking_static_apd: Option<f64>,
    pub reconstruction_apd: Option<f64>,
    pub reconstruction_epe: Option<f64>,
    /// The motion head's scene-flow EPE, and zero motion's at the same points (the motion row
    /// of `dept3r eval`; absent from the histories of runs that predate it).
    #[serde(default)]
    pub motion_epe: Option<f64>,
    #[serde(default)]
    pub motion_zero_epe: Option<f64>,
}

/// What a run has done so far (the resumable state besides weights and optimiser).
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct History {
    /// Next step to run.
    pub step: usize,
    pub losses: Vec<LossRecord>,
    pub evals: Vec<EvalRecord>,
    /// Whether the motion head has been initialised (from the point head or a checkpoint).
    pub motion_initialised: bool,
    /// Adam's update count in the current phase.
    pub adam_t: usize,
    /// Seconds spent training so far (over all resumed segments).
    pub seconds: f64,
}

impl History {
    /// The mean motion loss of the last `last` phase-2 steps that logged a zero-motion
    /// baseline, that baseline's mean over the same steps, and their count (`None` without any
    /// such step). A ratio under 1 means the motion head beats predicting no motion.
    pub fn motion_against_zero(&self, last: usize) -> Option<(f64, f64, usize)> {
        let recent: Vec<&LossRecord> = self
            .losses
            .iter()
            .rev()
            .filter(|r| r.phase == Phase::Motion && r.motion_zero > 0.0)
            .take(last)
            .collect();
        if recent.is_empty() {
            return None;
        }
        let n = recent.len() as f64;
        let motion = recent.iter().map(|r| r.motion).sum::<f64>() / n;
        let zero = recent.iter().map(|r| r.motion_zero).sum::<f64>() / n;
        Some((motion, zero, recent.len()))
    }
}

/// Metadata keys of a training checkpoint.
pub use crate::model::loading::TRAINING_OPTIONS_METADATA_KEY as META_OPTIONS;
pub const META_HISTORY: &str = "dept3r_train_history";

/// A model with trainable variables.
pub struct Trainable {
    pub config: ModelConfig,
    pub varmap: VarMap,
    pub model: Dept3r,
    /// The same variables without the motion head (phase 1 does not run it: a third less
    /// head work per step).
    pub model_no_motion: Dept3r,
    device: Device,
}

impl Trainable {
    /// The network with every parameter a variable (values not yet chosen).
    fn build(config: &ModelConfig, device: &Device) -> anyhow::Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let model = Dept3r::trainable(vb, config)?;
        let reduced = ModelConfig {
            motion_head: false,
            ..config.clone()
        };
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let model_no_motion = Dept3r::trainable(vb, &reduced)?;
        Ok(Self {
            config: config.clone(),
            varmap,
            model,
            model_no_motion,
            device: device.clone(),
        })
    }

    /// Builds the network with every parameter a variable, initialised from scratch: weights
    /// normal with std 1/sqrt(fan_in), biases 0, norms 1, layer scales 0.1, tokens and position
    /// embeddings normal(0.02), the query and intrinsic embeddings 0.
    pub fn from_scratch(config: &ModelConfig, seed: u64, device: &Device) -> anyhow::Result<Self> {
        let t = Self::build(config, device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (name, var) in t.sorted_vars() {
            let shape = var.as_tensor().dims().to_vec();
            let n: usize = shape.iter().product();
            let leaf = name.rsplit('.').next().unwrap_or("");
            let values: Vec<f32> = if vggt_init(&name) == Some(Substitute::Zeros) || leaf == "bias"
            {
                vec![0.0; n]
            } else if leaf == "gamma" {
                vec![0.1; n]
            } else if shape.len() == 1 && leaf == "weight" {
                vec![1.0; n]
            } else if matches!(
                leaf,
                "pos_embed"
                    | "camera_token"
                    | "register_token"
                    | "register_tokens"
                    | "cls_token"
                    | "mask_token"
            ) || name.ends_with("empty_pose_tokens")
            {
                normal_draws(&mut rng, n, 0.02)
            } else {
                let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
                normal_draws(&mut rng, n, 1.0 / (fan_in as f64).sqrt())
            };
            var.set(&Tensor::from_vec(values, shape.as_slice(), device)?)?;
        }
        Ok(t)
    }

    /// Builds the network and sets every variable from a VGGT or DePT3R checkpoint through the
    /// model's strict loader ([`Checkpoint::fill_varmap`]): VGGT's track head is skipped, any
    /// other tensor the config does not use, a missing or a mis-shaped one is an error naming
    /// it. Additions the checkpoint lacks get the paper's initialisation (motion head from the
    /// point head, embeddings zero); the report says which. A training checkpoint's optimiser
    /// moments are skipped.
    pub fn from_checkpoint(
        path: &Path,
        config: &ModelConfig,
        device: &Device,
    ) -> anyhow::Result<(Self, LoadReport)> {
        Self::from_opened(&Checkpoint::open(path)?, config, device)
    }

    fn from_opened(
        ckpt: &Checkpoint,
        config: &ModelConfig,
        device: &Device,
    ) -> anyhow::Result<(Self, LoadReport)> {
        let t = Self::build(config, device)?;
        let report = ckpt.fill_varmap(
            &t.varmap,
            &FillOptions {
                missing_additions: MissingAdditions::InitFromVggt,
                also_ignored: &[STATE_PREFIX],
            },
        )?;
        Ok((t, report))
    }

    /// The variables sorted by name.
    pub fn sorted_vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// A copy of the weights as plain tensors (checkpoint order).
    pub fn weights(&self) -> anyhow::Result<Vec<(String, Tensor)>> {
        self.sorted_vars()
            .into_iter()
            .map(|(n, v)| Ok((n, v.as_tensor().detach().copy()?)))
            .collect()
    }

    /// An inference model (fast fused kernels) holding a copy of the current weights.
    pub fn snapshot(&self) -> anyhow::Result<Dept3r> {
        let map: HashMap<String, Tensor> = self.weights()?.into_iter().collect();
        let vb = VarBuilder::from_tensors(map, DType::F32, &self.device);
        Dept3r::new(vb, &self.config)
    }

    /// Copies the point head into the motion head (the paper's motion-head initialisation).
    pub fn copy_point_head_to_motion_head(&self) -> anyhow::Result<()> {
        let vars: HashMap<String, Var> = self.sorted_vars().into_iter().collect();
        let mut copied = 0;
        for (name, var) in &vars {
            if let (Some(Addition::MotionHead), Some(Substitute::Rename(source))) =
                (Addition::of(name), vggt_init(name))
            {
                let src = vars
                    .get(&source)
                    .with_context(|| format!("no {source} for {name}"))?;
                var.set(&src.as_tensor().detach().copy()?)?;
                copied += 1;
            }
        }
        if copied == 0 {
            bail!("the model has no motion head");
        }
        Ok(())
    }

    /// The optimiser groups of a phase: (fast, rest) with the fast group at `fast` times the
    /// base rate. Frozen parameters are in no group.
    pub fn groups(&self, phase: Phase, fast: f64) -> Vec<ParamGroup> {
        let mut fast_g = Vec::new();
        let mut rest = Vec::new();
        for (name, var) in self.sorted_vars() {
            let addition = Addition::of(&name);
            let is_motion = addition == Some(Addition::MotionHead);
            let is_query = addition == Some(Addition::QueryEmbed);
            let is_intr = addition == Some(Addition::IntrinsicEmbed);
            match phase {
                Phase::Reconstruction => {
                    if is_motion || is_query {
                        continue;
                    } else if is_intr {
                        fast_g.push((name, var));
                    } else {
                        rest.push((name, var));
                    }
                }
                Phase::Motion => {
                    if is_motion || is_query {
                        fast_g.push((name, var));
                    } else {
                        rest.push((name, var));
                    }
                }
            }
        }
        let fast_name = match phase {
            Phase::Reconstruction => "intrinsic embedding",
            Phase::Motion => "motion head + query embedding",
        };
        vec![
            ParamGroup {
                name: fast_name.into(),
                lr_scale: fast,
                params: fast_g,
            },
            ParamGroup {
                name: "rest".into(),
                lr_scale: 1.0,
                params: rest,
            },
        ]
    }
}

/// The sample as batched tensors (B = 1).
pub struct Batch {
    pub images: Tensor,
    pub intrinsics: Tensor,
    pub pose_enc: Tensor,
    pub depth: Tensor,
    pub points: Tensor,
    pub valid: Tensor,
    pub motion: Tensor,
    pub motion_valid: Tensor,
    pub query: usize,
}

impl Batch {
    pub fn new(s: &Sample, dev: &Device) -> anyhow::Result<Self> {
        let (n, h, w) = (s.frames, s.height, s.width);
        let k: Vec<f32> = s
            .intrinsics
            .iter()
            .flat_map(|m| {
                let mut v = Vec::with_capacity(9);
                for r in 0..3 {
                    for c in 0..3 {
                        v.push(m[(r, c)] as f32);
                    }
                }
                v
            })
            .collect();
        Ok(Self {
            images: Tensor::from_slice(&s.images, (1, n, 3, h, w), dev)?,
            intrinsics: Tensor::from_vec(k, (1, n, 3, 3), dev)?,
            pose_enc: Tensor::from_slice(&s.pose_enc, (1, n, 9), dev)?,
            depth: Tensor::from_slice(&s.depth, (1, n, h, w, 1), dev)?,
            points: Tensor::from_slice(&s.points, (1, n, h, w, 3), dev)?,
            valid: Tensor::from_slice(&s.valid, (1, n, h, w), dev)?,
            motion: Tensor::from_slice(&s.motion, (1, n, h, w, 3), dev)?,
            motion_valid: Tensor::from_slice(&s.motion_valid, (1, n, h, w), dev)?,
            query: s.query,
        })
    }
}

/// The weighted loss of one batch in a phase, and its parts as numbers.
pub fn batch_loss(
    model: &Dept3r,
    batch: &Batch,
    phase: Phase,
    w: &LossWeights,
) -> anyhow::Result<(Tensor, LossRecord)> {
    let out = batch_forward(model, batch)?;
    predictions_loss(&out, batch, phase, w)
}

/// The model's forward pass on a batch (its query frame and intrinsics).
pub fn batch_forward(model: &Dept3r, batch: &Batch) -> anyhow::Result<Predictions> {
    model.forward_with(
        &batch.images,
        Some(&batch.intrinsics),
        &ForwardOptions {
            query: batch.query,
            ..Default::default()
        },
    )
}

/// The weighted loss of a forward pass's predictions against the batch, and its parts.
pub fn predictions_loss(
    out: &Predictions,
    batch: &Batch,
    phase: Phase,
    w: &LossWeights,
) -> anyhow::Result<(Tensor, LossRecord)> {
    // The paper drops the confidence terms in phase 2 "for stability and speed".
    let conf = phase == Phase::Reconstruction;
    let terms = DenseTerms {
        conf,
        grad: true,
        alpha: CONF_ALPHA,
    };
    let cam = camera_loss(&out.pose_enc_list, &batch.pose_enc)?;
    let depth = dense_loss_total(
        &out.depth,
        &out.depth_conf,
        &batch.depth,
        &batch.valid,
        terms,
    )?;
    let point = dense_loss_total(
        &out.world_points,
        &out.world_points_conf,
        &batch.points,
        &batch.valid,
        terms,
    )?;
    let mut total = ((&cam * w.camera)? + (&depth * w.depth)? + (&point * w.point)?)?;
    let (mut motion_v, mut motion_zero) = (0.0, 0.0);
    if phase == Phase::Motion {
        let (Some(m), Some(mc)) = (&out.motion, &out.motion_conf) else {
            bail!("phase 2 needs a model with a motion head (config motion_head: true)");
        };
        let mterms = DenseTerms {
            conf: false,
            grad: false,
            alpha: CONF_ALPHA,
        };
        let split = if w.motion_balanced {
            moving_and_static_masks(&batch.motion, &batch.motion_valid)?
        } else {
            None
        };
        // Zero motion under the same weighting is the baseline of this loss.
        let ml = match &split {
            Some((moving, still)) => {
                let a = dense_loss_total(m, mc, &batch.motion, moving, mterms)?;
                let b = dense_loss_total(m, mc, &batch.motion, still, mterms)?;
                motion_zero = 0.5
                    * (zero_prediction_loss(&batch.motion, moving)?
                        + zero_prediction_loss(&batch.motion, still)?);
                ((a + b)? * 0.5)?
            }
            None => {
                motion_zero = zero_prediction_loss(&batch.motion, &batch.motion_valid)?;
                dense_loss_total(m, mc, &batch.motion, &batch.motion_valid, mterms)?
            }
        };
        motion_v = ml.to_scalar::<f32>()? as f64;
        total = (total + (ml * w.motion)?)?;
    }
    let rec = LossRecord {
        phase,
        total: total.to_scalar::<f32>()? as f64,
        camera: cam.to_scalar::<f32>()? as f64,
        depth: depth.to_scalar::<f32>()? as f64,
        point: point.to_scalar::<f32>()? as f64,
        motion: motion_v,
        motion_zero,
        ..Default::default()
    };
    Ok((total, rec))
}

/// Renders the held-out sequences used by the periodic evaluation.
pub fn eval_sequences(count: usize, frames: usize) -> anyhow::Result<Vec<EvalSequence>> {
    let base = crate::synth::SynthConfig {
        frames,
        ..Default::default()
    };
    (0..count)
        .map(|i| crate::eval::synth::load(crate::eval::synth::HELD_OUT_SEED, i, &base))
        .collect()
}

/// Scores a model on sequences (the tables of `dept3r eval`).
pub fn evaluate(model: &Dept3r, seqs: &[EvalSequence]) -> anyhow::Result<EvalReport> {
    let reports = seqs
        .iter()
        .map(|s| evaluate_sequence(model, s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(EvalReport::from_sequences(reports))
}

fn eval_record(step: usize, r: &EvalReport) -> EvalRecord {
    EvalRecord {
        step,
        tracking_apd: r.tracking_model.map(|x| x.apd),
        tracking_static_apd: r.tracking_static.map(|x| x.apd),
        reconstruction_apd: r.reconstruction_model.map(|x| x.apd),
        reconstruction_epe: r.reconstruction_model.map(|x| x.epe),
        motion_epe: r.motion_model.map(|x| x.epe),
        motion_zero_epe: r.motion_zero.map(|x| x.epe),
    }
}

/// The fields in which two serialisable values differ, as `path: A in the checkpoint, B asked`
/// (nested fields joined with dots).
pub fn differences<T: serde::Serialize>(checkpoint: &T, asked: &T) -> Vec<String> {
    fn walk(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        use serde_json::Value;
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    walk(
                        &p,
                        x.get(k).unwrap_or(&Value::Null),
                        y.get(k).unwrap_or(&Value::Null),
                        out,
                    );
                }
            }
            _ if a != b => out.push(format!("{path}: {a} in the checkpoint, {b} asked")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    match (
        serde_json::to_value(checkpoint),
        serde_json::to_value(asked),
    ) {
        (Ok(a), Ok(b)) => walk("", &a, &b, &mut out),
        (Err(e), _) | (_, Err(e)) => out.push(format!("cannot compare: {e}")),
    }
    out
}

/// The options and model config a training checkpoint's run was started with.
pub fn stored_run(path: &Path) -> anyhow::Result<(TrainOptions, ModelConfig)> {
    let ckpt = Checkpoint::open(path)?;
    stored_run_of(&ckpt, path)
}

fn stored_run_of(ckpt: &Checkpoint, path: &Path) -> anyhow::Result<(TrainOptions, ModelConfig)> {
    let stored: TrainOptions = serde_json::from_str(
        ckpt.metadata()
            .get(META_OPTIONS)
            .with_context(|| format!("{} is not a training checkpoint", path.display()))?,
    )
    .with_context(|| format!("{}: training options", path.display()))?;
    let cfg = ckpt.stored_config()?.with_context(|| {
        format!(
            "{}: training checkpoint without model config",
            path.display()
        )
    })?;
    Ok((stored, cfg))
}

/// Where a run starts.
pub enum Start {
    Scratch,
    /// `--init`: a VGGT or DePT3R checkpoint.
    Init(PathBuf),
    /// `--resume`: a training checkpoint of this code. The run continues exactly: the model
    /// config and every option but a larger step count must be the checkpoint's, or
    /// [`Trainer::new`] refuses naming each difference.
    Resume(PathBuf),
}

/// Progress reporting hooks (the CLI's progress bar; tests pass a no-op).
pub trait Progress {
    fn step(&mut self, _rec: &LossRecord, _total_steps: usize) {}
    fn eval(&mut self, _rec: &EvalRecord) {}
}

pub struct NoProgress;
impl Progress for NoProgress {}

/// How [`Trainer::run_until`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// Every step of the run is done.
    Finished,
    /// Stopped on request before the last step; the checkpoint holds the step reached.
    Stopped,
}

/// A run in progress.
pub struct Trainer {
    pub opts: TrainOptions,
    pub net: Trainable,
    pub adam: Adam,
    pub history: History,
    phase: Phase,
    eval_seqs: Option<Arc<Vec<EvalSequence>>>,
    /// Where this process's steps spent their time (not stored in checkpoints).
    pub times: StepTimes,
}

impl Trainer {
    pub fn new(
        opts: TrainOptions,
        config: &ModelConfig,
        start: Start,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let mut history = History::default();
        let mut adam_state: Option<HashMap<String, Tensor>> = None;
        let mut opts = opts;
        let net = match start {
            Start::Scratch => Trainable::from_scratch(config, opts.init_seed, device)?,
            Start::Init(p) => {
                let (net, report) = Trainable::from_checkpoint(&p, config, device)?;
                // A VGGT checkpoint's motion head is already the copied point head.
                history.motion_initialised = config.motion_head;
                if report.initialised_motion_head() {
                    tracing::info!(
                        "{}: VGGT checkpoint: motion head initialised from the point head, embeddings zero",
                        p.display()
                    );
                }
                if !report.ignored.is_empty() {
                    tracing::info!(
                        "{}: skipped {} tensor(s) this model does not use (e.g. {})",
                        p.display(),
                        report.ignored.len(),
                        report.ignored[0]
                    );
                }
                net
            }
            Start::Resume(p) => {
                let ckpt = Checkpoint::open(&p)?;
                let (stored, cfg) = stored_run_of(&ckpt, &p)?;
                history = serde_json::from_str(
                    ckpt.metadata()
                        .get(META_HISTORY)
                        .context("training checkpoint without history")?,
                )?;
                let hint = "a resumed run continues the checkpoint's own; leave out what changes \
                            it, or start a new run without --resume";
                let d = differences(&cfg, config);
                if !d.is_empty() {
                    bail!(
                        "cannot resume {}: its model config differs: {} ({hint})",
                        p.display(),
                        d.join("; ")
                    );
                }
                // The run's definition comes from the checkpoint; only the step count may grow
                // (the schedule is laid over the total, so a smaller one is another run).
                if opts.steps < stored.steps {
                    bail!(
                        "cannot resume {}: --steps {} is below the run's total of {} steps (it may only grow; the checkpoint is at step {})",
                        p.display(),
                        opts.steps,
                        stored.steps,
                        history.step
                    );
                }
                let steps = opts.steps;
                let d = differences(
                    &stored,
                    &TrainOptions {
                        steps: stored.steps,
                        ..opts.clone()
                    },
                );
                if !d.is_empty() {
                    bail!(
                        "cannot resume {}: the run's options differ: {} ({hint})",
                        p.display(),
                        d.join("; ")
                    );
                }
                opts = TrainOptions { steps, ..stored };
                let (net, _) = Trainable::from_opened(&ckpt, &cfg, device)?;
                let mut st = HashMap::new();
                for name in ckpt.shapes().keys().filter(|n| n.starts_with(STATE_PREFIX)) {
                    st.insert(name.clone(), ckpt.tensor(name, device)?);
                }
                adam_state = Some(st);
                net
            }
        };
        opts.validate()?;
        let phase = opts.phase_of(history.step.min(opts.steps.saturating_sub(1)));
        let mut adam = Adam::new(net.groups(phase, opts.fast_factor), opts.clip_norm)?;
        if let Some(st) = adam_state {
            adam.load_state(&st, history.adam_t)?;
        }
        Ok(Self {
            opts,
            net,
            adam,
            history,
            phase,
            eval_seqs: None,
            times: StepTimes::default(),
        })
    }

    fn eval_now(&mut self, step: usize) -> anyhow::Result<EvalRecord> {
        if self.eval_seqs.is_none() {
            self.eval_seqs = Some(Arc::new(eval_sequences(
                self.opts.eval_sequences,
                self.opts.eval_frames,
            )?));
        }
        let seqs = self.eval_seqs.clone().expect("rendered");
        let model = self.net.snapshot()?;
        let rep = evaluate(&model, &seqs)?;
        let rec = eval_record(step, &rep);
        self.history.evals.push(rec);
        Ok(rec)
    }

    /// Runs the training steps left, writing `checkpoint` periodically and at the end.
    pub fn run(
        &mut self,
        checkpoint: Option<&Path>,
        progress: &mut dyn Progress,
    ) -> anyhow::Result<()> {
        self.run_until(checkpoint, progress, &AtomicBool::new(false))
            .map(|_| ())
    }

    /// [`Trainer::run`] that also ends, after the step in progress, once `stop` is set (a
    /// signal handler sets it): the checkpoint is written then too, so a stopped run resumes
    /// from the step it reached.
    pub fn run_until(
        &mut self,
        checkpoint: Option<&Path>,
        progress: &mut dyn Progress,
        stop: &AtomicBool,
    ) -> anyhow::Result<RunEnd> {
        let dev = self.net.model.device().clone();
        let mut next_clip: Option<NextClip> = None;
        while self.history.step < self.opts.steps {
            if stop.load(Ordering::Relaxed) {
                if let Some(path) = checkpoint {
                    self.save_checkpoint(path)?;
                }
                return Ok(RunEnd::Stopped);
            }
            let step = self.history.step;
            let t0 = std::time::Instant::now();
            let phase = self.opts.phase_of(step);
            if phase != self.phase {
                // A new phase: new groups (and fresh Adam moments), motion head initialised.
                self.phase = phase;
                if phase == Phase::Motion
                    && !self.history.motion_initialised
                    && self.net.config.motion_head
                {
                    self.net.copy_point_head_to_motion_head()?;
                    tracing::info!(
                        "phase 2 at step {step}: motion head initialised from the point head"
                    );
                }
                self.adam = Adam::new(
                    self.net.groups(phase, self.opts.fast_factor),
                    self.opts.clip_norm,
                )?;
                self.history.adam_t = 0;
            }
            if phase == Phase::Motion && !self.history.motion_initialised {
                if !self.net.config.motion_head {
                    bail!("phase 2 needs a config with motion_head: true");
                }
                self.history.motion_initialised = true;
            }
            let mut clock = std::time::Instant::now();
            let s = match next_clip.take() {
                Some(clip) => clip.take(step, phase)?,
                None => None,
            };
            let s = match s {
                Some(s) => s,
                None => sample(
                    self.opts.data_seed,
                    step as u64,
                    &self.opts.sample,
                    phase,
                    self.net.config.patch_size,
                )?,
            };
            // The next clip renders on its own thread while this step runs (a clip is a
            // function of the data seed and the step, so the run sees the same data).
            if step + 1 < self.opts.steps {
                next_clip = Some(NextClip::render(
                    self.opts.data_seed,
                    step + 1,
                    self.opts.sample.clone(),
                    self.opts.phase_of(step + 1),
                    self.net.config.patch_size,
                ));
            }
            let batch = Batch::new(&s, &dev)?;
            self.times.data += lap(&mut clock);
            let model = match phase {
                Phase::Reconstruction => &self.net.model_no_motion,
                Phase::Motion => &self.net.model,
            };
            // On a pool thread, as inference runs: a parallel op called from outside the pool
            // sleeps until the pool is done, and pays a wake-up each time.
            let out =
                on_pool(|| batch_forward(model, &batch)).with_context(|| format!("step {step}"))?;
            self.times.forward += lap(&mut clock);
            let weights = self.opts.weights;
            let (loss, mut rec) = on_pool(|| predictions_loss(&out, &batch, phase, &weights))
                .with_context(|| format!("step {step}"))?;
            self.times.losses += lap(&mut clock);
            if !rec.total.is_finite() {
                bail!(
                    "loss is {} at step {step} (phase {phase}, scene seed {}): camera {}, depth {}, point {}, motion {}",
                    rec.total, s.scene_seed, rec.camera, rec.depth, rec.point, rec.motion
                );
            }
            drop(out);
            let grads = on_pool(|| loss.backward())?;
            drop(loss);
            self.times.backward += lap(&mut clock);
            let (sched, local) = self.opts.schedule(step);
            let lr = sched.lr(local);
            let adam = &mut self.adam;
            let info = on_pool(|| adam.step(&grads, lr))
                .with_context(|| format!("optimiser update at step {step}"))?;
            drop(grads);
            self.times.optimiser += lap(&mut clock);
            self.times.steps += 1;
            rec.step = step;
            rec.lr = lr;
            rec.grad_norm = info.grad_norm;
            self.history.losses.push(rec);
            self.history.adam_t = self.adam.t;
            self.history.step = step + 1;
            self.history.seconds += t0.elapsed().as_secs_f64();
            progress.step(&rec, self.opts.steps);
            let done = self.history.step == self.opts.steps;
            if (self.opts.eval_every > 0 && self.history.step.is_multiple_of(self.opts.eval_every))
                || done
            {
                let e = self.eval_now(self.history.step)?;
                progress.eval(&e);
            }
            if let Some(path) = checkpoint {
                if done
                    || (self.opts.checkpoint_every > 0
                        && self.history.step.is_multiple_of(self.opts.checkpoint_every))
                {
                    self.save_checkpoint(path)?;
                }
            }
        }
        Ok(RunEnd::Finished)
    }

    /// Writes the resumable checkpoint: weights, optimiser moments, options and history.
    pub fn save_checkpoint(&self, path: &Path) -> anyhow::Result<()> {
        let mut tensors = self.net.weights()?;
        tensors.extend(self.adam.state_tensors());
        let meta = vec![
            (META_OPTIONS.to_string(), serde_json::to_string(&self.opts)?),
            (
                META_HISTORY.to_string(),
                serde_json::to_string(&self.history)?,
            ),
        ];
        save_checkpoint(path, &tensors, &self.net.config, &meta)
    }

    /// Writes the weights alone (what `--weights` loads; the config is in the metadata).
    pub fn save_weights(&self, path: &Path) -> anyhow::Result<()> {
        let meta = vec![(
            "dept3r_trained".to_string(),
            format!(
                "steps {} phases {:?} data_seed {}",
                self.history.step, self.opts.phases, self.opts.data_seed
            ),
        )];
        save_checkpoint(path, &self.net.weights()?, &self.net.config, &meta)
    }
}

/// Seconds since `clock`, restarting it.
fn lap(clock: &mut std::time::Instant) -> f64 {
    let now = std::time::Instant::now();
    let seconds = (now - *clock).as_secs_f64();
    *clock = now;
    seconds
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Row;

    fn row(apd: f64, epe: f64) -> Option<Row> {
        Some(Row {
            apd,
            epe,
            sequences: 2,
            points: 10,
        })
    }

    #[test]
    fn the_periodic_evaluation_keeps_the_motion_rows() {
        let report = EvalReport {
            tracking_model: row(30.0, 0.9),
            tracking_static: row(29.0, 1.0),
            reconstruction_model: row(31.0, 0.8),
            motion_model: row(0.0, 0.05),
            motion_zero: row(0.0, 0.11),
            ..EvalReport::from_sequences(Vec::new())
        };
        let rec = eval_record(500, &report);
        assert_eq!(rec.step, 500);
        assert_eq!(rec.tracking_apd, Some(30.0));
        assert_eq!(rec.reconstruction_epe, Some(0.8));
        assert_eq!(rec.motion_epe, Some(0.05));
        assert_eq!(rec.motion_zero_epe, Some(0.11));
    }

    #[test]
    fn the_motion_loss_is_compared_with_zero_motion_over_the_last_phase_2_steps() {
        let rec = |step, phase, motion, motion_zero| LossRecord {
            step,
            phase,
            motion,
            motion_zero,
            ..Default::default()
        };
        let mut h = History::default();
        assert_eq!(h.motion_against_zero(10), None);
        h.losses.push(rec(0, Phase::Reconstruction, 0.0, 0.0));
        assert_eq!(h.motion_against_zero(10), None);
        h.losses.push(rec(1, Phase::Motion, 0.5, 1.0));
        h.losses.push(rec(2, Phase::Motion, 0.2, 0.4));
        h.losses.push(rec(3, Phase::Motion, 0.4, 0.6));
        let (m, z, n) = h.motion_against_zero(2).unwrap();
        assert_eq!(n, 2);
        assert!(
            (m - 0.3).abs() < 1e-12 && (z - 0.5).abs() < 1e-12,
            "{m} {z}"
        );
        assert_eq!(h.motion_against_zero(10).unwrap().2, 3);
    }

    #[test]
    fn a_history_without_the_motion_rows_still_loads() {
        let old = r#"{"step":2000,"tracking_apd":24.9,"tracking_static_apd":24.9,
            "reconstruction_apd":23.3,"reconstruction_epe":1.17}"#;
        let rec: EvalRecord = serde_json::from_str(old).unwrap();
        assert_eq!(rec.reconstruction_apd, Some(23.3));
        assert_eq!(rec.motion_epe, None);
        assert_eq!(rec.motion_zero_epe, None);
        let old_loss = r#"{"step":3,"phase":2,"total":1.0,"camera":0.1,"depth":0.3,"point":0.4,
            "motion":0.05,"lr":1e-4,"grad_norm":2.0}"#;
        let rec: LossRecord = serde_json::from_str(old_loss).unwrap();
        assert_eq!((rec.motion, rec.motion_zero), (0.05, 0.0));
    }
}
