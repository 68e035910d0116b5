//! The default model embedded in the binaries: `assets/dept3r-tiny.safetensors`, a
//! `dept3r-tiny` network trained by `dept3r train` on synthetic scenes (docs/training.md#the-bundled-model). It is loaded from the embedded bytes with the same strictness as a
//! file: every tensor the config asks for must be there with its shape, and nothing else.

use std::sync::Arc;

use candle_core::Device;

use super::loading::{Checkpoint, LoadError};
use super::{Dept3r, LoadOptions, ModelConfig};

/// The embedded checkpoint.
pub static BUNDLED_WEIGHTS: &[u8] = include_bytes!("../../assets/dept3r-tiny.safetensors");

/// A name for logs and errors.
pub const BUNDLED_NAME: &str = "bundled dept3r-tiny (assets/dept3r-tiny.safetensors)";

/// The config stored in the embedded checkpoint.
pub fn bundled_config() -> Result<ModelConfig, LoadError> {
    Checkpoint::from_static(BUNDLED_NAME, BUNDLED_WEIGHTS)?
        .stored_config()?
        .ok_or_else(|| LoadError::NoConfig {
            path: BUNDLED_NAME.into(),
        })
}

/// Loads a checkpoint held in memory through the same strict loader as files (config from its
/// metadata).
pub fn load_from_bytes(bytes: &'static [u8], device: &Device) -> Result<Dept3r, LoadError> {
    let ckpt = Arc::new(Checkpoint::from_static(BUNDLED_NAME, bytes)?);
    Dept3r::from_checkpoint(ckpt, None, &LoadOptions::default(), device)
}

/// The default model (embedded in the binary).
pub fn load_bundled(device: &Device) -> Result<Dept3r, LoadError> {
    tracing::info!("no --weights given: using the {BUNDLED_NAME}");
    load_from_bytes(BUNDLED_WEIGHTS, device)
}
