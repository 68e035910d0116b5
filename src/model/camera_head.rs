//! VGGT's camera head: iterative refinement of the 9-d pose encoding with adaLN modulation.
//!
//! The camera token of the last aggregator level is normalised once and stays fixed. Each
//! iteration embeds the current **raw** (pre-activation) running sum of the deltas (or the
//! learnt empty token the first time), turns it into `shift, scale, gate` (in that order),
//! modulates the fixed tokens, runs the trunk (attention across the frames) and adds a delta.
//! Activations (T linear, quaternion linear, FoV ReLU) are applied to each iteration's output
//! only.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::config::ModelConfig;
use super::layers::{linear, Block, BlockSpec, CastLinear, LayerNorm, MatmulPrecision, Mlp};
use crate::kernels::Backend;

#[derive(Clone, Debug)]
pub struct CameraHead {
    token_norm: LayerNorm,
    trunk: Vec<Block>,
    trunk_norm: LayerNorm,
    adaln_norm: LayerNorm,
    embed_pose: CastLinear,
    pose_ln_modulation: CastLinear,
    pose_branch: Mlp,
    empty_pose_tokens: Tensor, // [1, 1, 9]
    iterations: usize,
}

impl CameraHead {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig, backend: Backend) -> Result<Self> {
        let d = cfg.head_dim_in();
        let spec = BlockSpec {
            dim: d,
            num_heads: cfg.camera_head.num_heads,
            mlp_ratio: cfg.camera_head.mlp_ratio,
            norm_eps: 1e-5,
            qk_norm: false,
        };
        let trunk = (0..cfg.camera_head.trunk_depth)
            .map(|i| Block::new(vb.pp(format!("trunk.{i}")), spec, backend))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            token_norm: LayerNorm::new(vb.pp("token_norm"), d, 1e-5, backend)?,
            trunk,
            trunk_norm: LayerNorm::new(vb.pp("trunk_norm"), d, 1e-5, backend)?,
            adaln_norm: LayerNorm::no_affine(1e-6, backend),
            embed_pose: CastLinear::new(linear(vb.pp("embed_pose"), 9, d, true)?, backend),
            // Index 0 of upstream's Sequential is the parameter-free SiLU.
            pose_ln_modulation: CastLinear::new(
                linear(vb.pp("poseLN_modulation.1"), d, 3 * d, true)?,
                backend,
            ),
            pose_branch: Mlp::new(vb.pp("pose_branch"), d, d / 2, 9, backend)?,
            empty_pose_tokens: vb.get((1, 1, 9), "empty_pose_tokens")?,
            iterations: cfg.camera_head.iterations,
        })
    }

    /// T and the quaternion stay linear, the two FoV entries go through ReLU.
    fn activate(raw: &Tensor) -> Result<Tensor> {
        let lin = raw.narrow(D::Minus1, 0, 7)?;
        let fov = raw.narrow(D::Minus1, 7, 2)?.relu()?;
        Tensor::cat(&[lin, fov], D::Minus1)
    }

    /// `last_level` [B, S, P, 2E] -> the activated pose encoding of each iteration, [B, S, 9].
    /// The trunk's blocks; the pose branch and the modulation stay f32 (they are the head).
    pub fn set_matmul_precision(&mut self, p: MatmulPrecision) -> Result<()> {
        self.trunk
            .iter_mut()
            .try_for_each(|b| b.set_matmul_precision(p))
    }

    pub fn forward(&self, last_level: &Tensor) -> Result<Vec<Tensor>> {
        let (b, s, _p, _c) = last_level.dims4()?;
        let tokens = self
            .token_norm
            .forward(&last_level.narrow(2, 0, 1)?.squeeze(2)?.contiguous()?)?;
        let normed = self.adaln_norm.forward(&tokens)?;
        let mut raw: Option<Tensor> = None;
        let mut out = Vec::with_capacity(self.iterations);
        for _ in 0..self.iterations {
            let input = match &raw {
                None => self
                    .embed_pose
                    .forward(&self.empty_pose_tokens.broadcast_as((b, s, 9))?)?,
                // Upstream detaches the running sum before re-embedding it.
                Some(r) => self.embed_pose.forward(&r.detach())?,
            };
            let m = self.pose_ln_modulation.forward(&input.silu()?)?;
            let d = tokens.dim(D::Minus1)?;
            let shift = m.narrow(D::Minus1, 0, d)?;
            let scale = m.narrow(D::Minus1, d, d)?;
            let gate = m.narrow(D::Minus1, 2 * d, d)?;
            let modulated = (normed.mul(&(scale + 1.0)?)? + shift)?;
            let mut h = (gate.mul(&modulated)? + &tokens)?;
            for block in &self.trunk {
                h = block.forward(&h, None)?;
            }
            let delta = self.pose_branch.forward(&self.trunk_norm.forward(&h)?)?;
            let next = match raw {
                None => delta,
                Some(r) => (r + delta)?,
            };
            out.push(Self::activate(&next)?);
            raw = Some(next);
        }
        Ok(out)
    }
}
