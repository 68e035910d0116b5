//! The kinds of checkpoint-loading failure, so that callers can tell them apart (a checkpoint
//! of another config, a damaged file, a missing file, ...). Every message names the file and
//! the offending tensor or value.

use std::path::PathBuf;

/// Why a checkpoint could not be opened or turned into a model. (candle's errors are boxed:
/// they would make every `Result` of the loaders several times larger.)
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("weights file {} does not exist", .path.display())]
    NotFound { path: PathBuf },
    #[error("cannot read weights file {}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} is not a valid safetensors file (truncated or corrupt?)", .path.display())]
    Safetensors {
        path: PathBuf,
        #[source]
        source: safetensors::SafeTensorError,
    },
    #[error("cannot read PyTorch checkpoint {} (truncated or corrupt?)", .path.display())]
    Pickle {
        path: PathBuf,
        #[source]
        source: Box<candle_core::Error>,
    },
    /// A floating tensor holds NaN or an infinity: a diverged run or a corrupt file, whose
    /// outputs would be NaN everywhere without any other error.
    #[error(
        "tensor {name} in {} holds a non-finite value ({value} at element {index}): \
         a diverged or corrupt checkpoint",
        .path.display()
    )]
    NonFinite {
        path: PathBuf,
        name: String,
        index: usize,
        value: String,
    },
    #[error("PyTorch checkpoint {} holds no tensors", .path.display())]
    NoTensors { path: PathBuf },
    #[error("tensor {name} in {}: unsupported dtype {dtype}", .path.display())]
    UnsupportedDtype {
        path: PathBuf,
        name: String,
        dtype: String,
    },
    /// A tensor the model needs is not in the checkpoint. `needed_for` names the model tensor
    /// when it is initialised from another one (the motion head from the point head).
    #[error(
        "tensor {name}{}{} is missing from {}",
        .shape.as_ref().map(|s| format!(" (shape {s:?})")).unwrap_or_default(),
        .needed_for.as_ref().map(|n| format!(" (needed for {n})")).unwrap_or_default(),
        .path.display()
    )]
    MissingTensor {
        path: PathBuf,
        name: String,
        shape: Option<Vec<usize>>,
        needed_for: Option<String>,
    },
    /// Tensors the model does not use (with their shapes); the message shows the first 8.
    #[error(
        "{} holds {} tensor(s) the model config does not use (is this a checkpoint of another config?): {}",
        .path.display(),
        .tensors.len(),
        list_tensors(.tensors)
    )]
    UnexpectedTensors {
        path: PathBuf,
        tensors: Vec<(String, Vec<usize>)>,
    },
    #[error(
        "tensor {name}: {} has shape {found:?} but the model config expects {expected:?} \
         (is this a checkpoint of another config?)",
        .path.display()
    )]
    ShapeMismatch {
        path: PathBuf,
        name: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    /// A model config that cannot be parsed or is inconsistent; `what` says where it came from.
    #[error("{what}")]
    BadConfig {
        what: String,
        #[source]
        source: anyhow::Error,
    },
    #[error(
        "{} carries no model config and its shapes match no preset; pass one with --config (a preset: {} or a JSON file)",
        .path.display(),
        crate::model::config::PRESETS.join(", ")
    )]
    NoConfig { path: PathBuf },
    #[error("cannot read tensor {name} from {}", .path.display())]
    Tensor {
        path: PathBuf,
        name: String,
        #[source]
        source: Box<candle_core::Error>,
    },
    /// The network could not be built from the checkpoint for a reason other than the above.
    #[error("loading {}", .path.display())]
    Build {
        path: PathBuf,
        #[source]
        source: anyhow::Error,
    },
}

fn list_tensors(tensors: &[(String, Vec<usize>)]) -> String {
    let shown: Vec<String> = tensors
        .iter()
        .take(8)
        .map(|(n, s)| format!("{n} {s:?}"))
        .collect();
    let more = if tensors.len() > 8 { ", ..." } else { "" };
    format!("{}{more}", shown.join(", "))
}
