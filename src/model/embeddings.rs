//! DePT3R's two token embeddings (see docs/conventions.md#the-three-additions-to-vggt).
//!
//! - Intrinsic embedding: `Linear(3 -> E)` on `k = (fx/W, fy/H, cy/H)` of the model-input image,
//!   added to every patch token of every frame right after the ViT and before the camera and
//!   register tokens are put in front. Not applied when no intrinsics are given (VGGT behaviour).
//! - Query embedding: one learnt vector `(1, 1, E)` added to all tokens of the query frame after
//!   the concatenation, before the first frame block.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::layers::linear;

#[derive(Clone, Debug)]
pub struct IntrinsicEmbed {
    proj: Linear,
}

impl IntrinsicEmbed {
    pub fn new(vb: VarBuilder, embed_dim: usize) -> Result<Self> {
        Ok(Self {
            proj: linear(vb, 3, embed_dim, true)?,
        })
    }

    /// The normalised intrinsics features [B, S, 3] of `intrinsics` [B, S, 3, 3] for an image of
    /// `height` x `width` pixels.
    pub fn features(intrinsics: &Tensor, height: usize, width: usize) -> Result<Tensor> {
        let fx = (intrinsics.narrow(2, 0, 1)?.narrow(3, 0, 1)? / width as f64)?;
        let fy = (intrinsics.narrow(2, 1, 1)?.narrow(3, 1, 1)? / height as f64)?;
        let cy = (intrinsics.narrow(2, 1, 1)?.narrow(3, 2, 1)? / height as f64)?;
        Tensor::cat(&[fx, fy, cy], 3)?.squeeze(2)
    }

    /// The per-frame embedding [B, S, E].
    pub fn forward(&self, intrinsics: &Tensor, height: usize, width: usize) -> Result<Tensor> {
        self.proj
            .forward(&Self::features(intrinsics, height, width)?)
    }
}

#[derive(Clone, Debug)]
pub struct QueryEmbed {
    vector: Tensor, // [1, 1, E]
}

impl QueryEmbed {
    pub fn new(vb: VarBuilder, embed_dim: usize) -> Result<Self> {
        Ok(Self {
            vector: vb.get((1, 1, embed_dim), "query_embed")?,
        })
    }

    /// Adds the embedding to frame `query` of `tokens` [B, S, P, E].
    pub fn apply(&self, tokens: &Tensor, query: usize) -> Result<Tensor> {
        let (_b, s, _p, _e) = tokens.dims4()?;
        let mut parts = Vec::with_capacity(3);
        if query > 0 {
            parts.push(tokens.narrow(1, 0, query)?);
        }
        parts.push(
            tokens
                .narrow(1, query, 1)?
                .broadcast_add(&self.vector.unsqueeze(0)?)?,
        );
        if query + 1 < s {
            parts.push(tokens.narrow(1, query + 1, s - query - 1)?);
        }
        Tensor::cat(&parts, 1)
    }
}
