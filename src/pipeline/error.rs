//! The pipeline's error type: what a caller of [`Engine`](super::Engine) can tell apart.
//! Bad input frames are not errors (they are [`Rejected`](super::engine::Rejected) or an
//! [`Ingested`](super::Ingested) drop with a cause); these stop a run.

use super::InvalidPrediction;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A setting the engine cannot run with (window size, stride, track grid, model width).
    #[error("{0}")]
    Config(String),
    /// The model's forward pass failed. Displayed with its whole cause chain, so it has no
    /// separate `source`.
    #[error("model forward pass failed: {0:#}")]
    Model(anyhow::Error),
    /// The model returned a prediction that does not fit its input.
    #[error(transparent)]
    Prediction(#[from] InvalidPrediction),
}
