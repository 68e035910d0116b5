//! The default model embedded in the binaries: `assets/dept3r-tiny.safetensors`, a
//! `dept3r-tiny` network trained by `dept3r train` on synthetic scenes (README, "Training and
//! the bundled model"). It is loaded from the embedded bytes with the same strictness as a
//! file: every tensor the config asks for must be there with its shape, and nothing else.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use super::loading::CONFIG_METADATA_KEY;
use super::{Dept3r, ModelConfig};

/// The embedded checkpoint.
pub static BUNDLED_WEIGHTS: &[u8] = include_bytes!("../../assets/dept3r-tiny.safetensors");

/// A name for logs and errors.
pub const BUNDLED_NAME: &str = "bundled dept3r-tiny (assets/dept3r-tiny.safetensors)";

struct BytesBackend {
    tensors: HashMap<String, Tensor>,
    requested: Arc<Mutex<BTreeSet<String>>>,
}

impl SimpleBackend for BytesBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.requested
            .lock()
            .expect("requested lock")
            .insert(name.to_string());
        let t = self.tensors.get(name).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "tensor {name} (shape {:?}) is missing from the {BUNDLED_NAME}",
                s.dims()
            ))
        })?;
        if t.dims() != s.dims() {
            return Err(candle_core::Error::Msg(format!(
                "tensor {name}: the {BUNDLED_NAME} has shape {:?}, the config expects {:?}",
                t.dims(),
                s.dims()
            )));
        }
        t.to_dtype(dtype)?.to_device(dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => Err(candle_core::Error::Msg(format!(
                "tensor {name} is missing from the {BUNDLED_NAME}"
            ))),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

/// The config stored in the embedded checkpoint.
pub fn bundled_config() -> anyhow::Result<ModelConfig> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(BUNDLED_WEIGHTS)
        .map_err(|e| anyhow::anyhow!("the {BUNDLED_NAME} is not valid safetensors: {e}"))?;
    let text = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(CONFIG_METADATA_KEY))
        .with_context(|| format!("the {BUNDLED_NAME} carries no config"))?;
    ModelConfig::from_json(text)
}

/// Loads a checkpoint held in memory (strictly, config from its metadata).
pub fn load_from_bytes(bytes: &[u8], device: &Device) -> anyhow::Result<Dept3r> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| anyhow::anyhow!("the {BUNDLED_NAME} is not valid safetensors: {e}"))?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        let dtype = match view.dtype() {
            safetensors::Dtype::F32 => DType::F32,
            safetensors::Dtype::F16 => DType::F16,
            safetensors::Dtype::BF16 => DType::BF16,
            d => bail!("tensor {name} of the {BUNDLED_NAME} has unsupported dtype {d:?}"),
        };
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?;
        tensors.insert(name, t);
    }
    let config = bundled_config()?;
    let requested = Arc::new(Mutex::new(BTreeSet::new()));
    let names: BTreeSet<String> = tensors.keys().cloned().collect();
    let backend = BytesBackend {
        tensors,
        requested: requested.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
    let model = Dept3r::new(vb, &config).with_context(|| format!("loading the {BUNDLED_NAME}"))?;
    let used = requested.lock().expect("requested lock");
    let unused: Vec<&String> = names.iter().filter(|n| !used.contains(*n)).collect();
    if !unused.is_empty() {
        bail!(
            "the {BUNDLED_NAME} holds {} tensor(s) its config does not use, e.g. {}",
            unused.len(),
            unused[0]
        );
    }
    Ok(model)
}

/// The default model (embedded in the binary).
pub fn load_bundled(device: &Device) -> anyhow::Result<Dept3r> {
    tracing::info!("no --weights given: using the {BUNDLED_NAME}");
    load_from_bytes(BUNDLED_WEIGHTS, device)
}
