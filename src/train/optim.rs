//! Adam with parameter groups (each its own learning-rate multiplier), a linear warm-up then a
//! cosine schedule, and global gradient-norm clipping. The state (moments, step count) can be
//! exported as named tensors and restored, so a resumed run continues exactly.

use std::collections::HashMap;

use anyhow::{bail, Context};
use candle_core::{backprop::GradStore, DType, Tensor, Var};

/// Name prefix of the optimiser state in a training checkpoint (the model's loaders skip it).
pub use crate::model::loading::TRAINING_STATE_PREFIX as STATE_PREFIX;

/// A set of parameters sharing one learning-rate multiplier.
pub struct ParamGroup {
    pub name: String,
    pub lr_scale: f64,
    pub params: Vec<(String, Var)>,
}

/// Warm-up then cosine decay from `peak` to `peak * final_fraction` over `total` steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schedule {
    pub peak: f64,
    pub warmup: usize,
    pub total: usize,
    pub final_fraction: f64,
}

impl Schedule {
    /// Learning rate at step `step` (0-based) of this schedule.
    pub fn lr(&self, step: usize) -> f64 {
        if self.warmup > 0 && step < self.warmup {
            return self.peak * (step + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1);
        let p = ((step - self.warmup.min(step)) as f64 / span as f64).min(1.0);
        let lo = self.peak * self.final_fraction;
        lo + 0.5 * (self.peak - lo) * (1.0 + (std::f64::consts::PI * p).cos())
    }
}

pub struct Adam {
    pub groups: Vec<ParamGroup>,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Global gradient-norm clip (none when `<= 0`).
    pub clip_norm: f64,
    /// Updates done.
    pub t: usize,
    m: HashMap<String, Tensor>,
    v: HashMap<String, Tensor>,
}

/// What one update did.
#[derive(Debug, Clone, Copy)]
pub struct StepInfo {
    pub grad_norm: f64,
}

impl Adam {
    pub fn new(groups: Vec<ParamGroup>, clip_norm: f64) -> anyhow::Result<Self> {
        let mut seen = std::collections::HashSet::new();
        for g in &groups {
            for (n, _) in &g.params {
                if !seen.insert(n.clone()) {
                    bail!("parameter {n} is in two optimiser groups");
                }
            }
        }
        Ok(Self {
            groups,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            clip_norm,
            t: 0,
            m: HashMap::new(),
            v: HashMap::new(),
        })
    }

    /// One update with base learning rate `lr` (each group scales it). Parameters without a
    /// gradient (not on the loss's path) are left alone.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> anyhow::Result<StepInfo> {
        let mut sq = 0f64;
        for g in &self.groups {
            for (_, p) in &g.params {
                if let Some(gr) = grads.get(p.as_tensor()) {
                    sq += gr
                        .sqr()?
                        .sum_all()?
                        .to_dtype(DType::F64)?
                        .to_scalar::<f64>()?;
                }
            }
        }
        let norm = sq.sqrt();
        if !norm.is_finite() {
            bail!("gradient norm is {norm}");
        }
        let clip = if self.clip_norm > 0.0 && norm > self.clip_norm {
            self.clip_norm / norm
        } else {
            1.0
        };
        self.t += 1;
        let t = self.t as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        for g in &self.groups {
            let glr = lr * g.lr_scale;
            for (name, p) in &g.params {
                let Some(gr) = grads.get(p.as_tensor()) else {
                    continue;
                };
                let gr = (gr.detach() * clip)?;
                let m = match self.m.get(name) {
                    Some(m) => ((m * self.beta1)? + (&gr * (1.0 - self.beta1))?)?,
                    None => (&gr * (1.0 - self.beta1))?,
                };
                let v = match self.v.get(name) {
                    Some(v) => ((v * self.beta2)? + (gr.sqr()? * (1.0 - self.beta2))?)?,
                    None => (gr.sqr()? * (1.0 - self.beta2))?,
                };
                let denom = ((&v / bc2)?.sqrt()? + self.eps)?;
                let upd = ((&m / bc1)? / denom)?;
                let new = (p.as_tensor().detach() - (upd * glr)?)?;
                p.set(&new)?;
                self.m.insert(name.clone(), m);
                self.v.insert(name.clone(), v);
            }
        }
        Ok(StepInfo { grad_norm: norm })
    }

    /// The moments as named tensors (`adam.m.<param>`, `adam.v.<param>`, under
    /// [`STATE_PREFIX`]).
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = Vec::new();
        for (n, m) in &self.m {
            out.push((format!("adam.m.{n}"), m.clone()));
        }
        for (n, v) in &self.v {
            out.push((format!("adam.v.{n}"), v.clone()));
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Restores what [`Adam::state_tensors`] wrote (and the update count `t`).
    pub fn load_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        t: usize,
    ) -> anyhow::Result<()> {
        let names: std::collections::HashSet<&String> = self
            .groups
            .iter()
            .flat_map(|g| g.params.iter().map(|(n, _)| n))
            .collect();
        self.m.clear();
        self.v.clear();
        for (k, tensor) in tensors {
            let (map, name) = if let Some(n) = k.strip_prefix("adam.m.") {
                (&mut self.m, n)
            } else if let Some(n) = k.strip_prefix("adam.v.") {
                (&mut self.v, n)
            } else {
                continue;
            };
            if !names.contains(&name.to_string()) {
                bail!("optimiser state for {name}, which is not a trained parameter");
            }
            map.insert(name.to_string(), tensor.clone());
        }
        self.t = t;
        Ok(())
    }

    /// Learning rate multiplier of the group holding `param`.
    pub fn lr_scale_of(&self, param: &str) -> anyhow::Result<f64> {
        self.groups
            .iter()
            .find(|g| g.params.iter().any(|(n, _)| n == param))
            .map(|g| g.lr_scale)
            .with_context(|| format!("{param} is in no optimiser group"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_warms_up_then_decays() {
        let s = Schedule {
            peak: 1.0,
            warmup: 4,
            total: 14,
            final_fraction: 0.1,
        };
        assert!((s.lr(0) - 0.25).abs() < 1e-12);
        assert!((s.lr(3) - 1.0).abs() < 1e-12);
        assert!((s.lr(4) - 1.0).abs() < 1e-12);
        assert!((s.lr(9) - 0.55).abs() < 1e-12);
        assert!((s.lr(14) - 0.1).abs() < 1e-12);
        assert!((s.lr(100) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn first_adam_step_moves_by_lr_per_group() {
        // Adam's first step is lr * sign(g) (bias-corrected moments, eps aside).
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::new(&[1.0f32, -2.0], &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::new(&[3.0f32], &dev).unwrap()).unwrap();
        let loss = ((a.as_tensor().sqr().unwrap().sum_all().unwrap())
            + (b.as_tensor() * 5.0).unwrap().sum_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        let mut opt = Adam::new(
            vec![
                ParamGroup {
                    name: "rest".into(),
                    lr_scale: 1.0,
                    params: vec![("a".into(), a.clone())],
                },
                ParamGroup {
                    name: "fast".into(),
                    lr_scale: 10.0,
                    params: vec![("b".into(), b.clone())],
                },
            ],
            0.0,
        )
        .unwrap();
        opt.step(&grads, 0.01).unwrap();
        let av: Vec<f32> = a.as_tensor().to_vec1().unwrap();
        let bv: Vec<f32> = b.as_tensor().to_vec1().unwrap();
        assert!(
            (av[0] - 0.99).abs() < 1e-6 && (av[1] + 1.99).abs() < 1e-6,
            "{av:?}"
        );
        assert!((bv[0] - 2.9).abs() < 1e-6, "{bv:?}");
        assert_eq!(opt.lr_scale_of("b").unwrap(), 10.0);
        // State round trip.
        let st: HashMap<String, Tensor> = opt.state_tensors().into_iter().collect();
        assert_eq!(st.len(), 4);
        opt.load_state(&st, 1).unwrap();
    }

    #[test]
    fn clipping_bounds_the_gradient() {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::new(&[0.0f32], &dev).unwrap()).unwrap();
        let loss = (a.as_tensor() * 1000.0).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let mut opt = Adam::new(
            vec![ParamGroup {
                name: "all".into(),
                lr_scale: 1.0,
                params: vec![("a".into(), a.clone())],
            }],
            1.0,
        )
        .unwrap();
        let info = opt.step(&grads, 0.1).unwrap();
        assert!((info.grad_norm - 1000.0).abs() < 1e-3);
    }
}
