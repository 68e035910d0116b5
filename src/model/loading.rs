//! Checkpoint loading and saving.
//!
//! - `.safetensors` files are memory-mapped; each tensor is copied out once and its pages are
//!   released right away (`MADV_DONTNEED`), so loading VGGT-1B (5 GB) never holds the file and
//!   the weights resident at the same time.
//! - PyTorch `.pt` / `.pth` files (zip pickles) go through candle's pickle reader, with or
//!   without a `state_dict` / `model` wrapper.
//! - Loading is strict: a missing tensor, an unexpected one (apart from `track_head.*`, which
//!   this project does not port) or a mis-shaped one is an error that names the tensor and both
//!   shapes.
//! - Checkpoints this project saves carry their [`ModelConfig`] as JSON under the safetensors
//!   metadata key [`CONFIG_METADATA_KEY`].

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use super::config::ModelConfig;

/// Safetensors metadata key holding the model config (JSON).
pub const CONFIG_METADATA_KEY: &str = "dept3r_config";

/// Prefixes of checkpoint tensors that are allowed to be present but unused.
const IGNORED_PREFIXES: &[&str] = &["track_head."];

fn to_candle_dtype(d: safetensors::Dtype) -> anyhow::Result<DType> {
    Ok(match d {
        safetensors::Dtype::F32 => DType::F32,
        safetensors::Dtype::F16 => DType::F16,
        safetensors::Dtype::BF16 => DType::BF16,
        safetensors::Dtype::F64 => DType::F64,
        other => bail!("unsupported tensor dtype {other:?} in checkpoint"),
    })
}

/// dtype, shape and byte range of one tensor inside the data section.
type TensorEntry = (DType, Vec<usize>, (usize, usize));

/// The bytes of a safetensors checkpoint: a memory-mapped file, or bytes embedded in the
/// binary (the bundled model).
enum Bytes {
    Mapped(memmap2::Mmap),
    Static(&'static [u8]),
}

impl Bytes {
    fn as_slice(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Static(b) => b,
        }
    }
}

struct MmapSafetensors {
    mmap: Bytes,
    data_start: usize,
    infos: HashMap<String, TensorEntry>,
}

enum Source {
    Safetensors(MmapSafetensors),
    Pth(candle_core::pickle::PthTensors),
}

/// An opened checkpoint: its tensor names and shapes, its metadata, and lazy access to data.
pub struct Checkpoint {
    path: PathBuf,
    shapes: BTreeMap<String, Vec<usize>>,
    metadata: HashMap<String, String>,
    source: Source,
}

impl Checkpoint {
    /// Opens `.safetensors`, `.pt`, `.pth` or `.bin` (a PyTorch zip pickle).
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        if !path.exists() {
            bail!("weights file {} does not exist", path.display());
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        match ext.as_str() {
            "safetensors" => Self::open_safetensors(path),
            "pt" | "pth" | "bin" | "ckpt" => Self::open_pth(path),
            _ => {
                // Sniff: safetensors starts with a little-endian header length, a zip with "PK".
                let mut head = [0u8; 2];
                use std::io::Read;
                std::fs::File::open(path)
                    .and_then(|mut f| f.read_exact(&mut head))
                    .with_context(|| format!("cannot read weights file {}", path.display()))?;
                if &head == b"PK" {
                    Self::open_pth(path)
                } else {
                    Self::open_safetensors(path)
                }
            }
        }
    }

    fn open_safetensors(path: &Path) -> anyhow::Result<Self> {
        let file = std::fs::File::open(path)
            .with_context(|| format!("cannot open weights file {}", path.display()))?;
        // SAFETY: the file is opened read-only; a concurrent writer could change the bytes
        // under us, which at worst gives wrong weights, never memory unsafety in safe code that
        // copies the bytes out.
        let mmap = unsafe { memmap2::MmapOptions::new().map(&file) }
            .with_context(|| format!("cannot memory-map {}", path.display()))?;
        Self::from_safetensors_bytes(path.to_path_buf(), Bytes::Mapped(mmap))
    }

    /// A checkpoint embedded in the binary; `label` names it in errors.
    pub fn from_static(label: &str, bytes: &'static [u8]) -> anyhow::Result<Self> {
        Self::from_safetensors_bytes(PathBuf::from(label), Bytes::Static(bytes))
    }

    fn from_safetensors_bytes(path: PathBuf, bytes: Bytes) -> anyhow::Result<Self> {
        let (header_len, meta) = safetensors::SafeTensors::read_metadata(bytes.as_slice())
            .map_err(|e| {
                anyhow::anyhow!(
                    "{} is not a valid safetensors file (truncated or corrupt?): {e}",
                    path.display()
                )
            })?;
        let mut infos = HashMap::new();
        let mut shapes = BTreeMap::new();
        for (name, info) in meta.tensors() {
            let dtype = to_candle_dtype(info.dtype)
                .with_context(|| format!("tensor {name} in {}", path.display()))?;
            shapes.insert(name.clone(), info.shape.clone());
            infos.insert(name, (dtype, info.shape.clone(), info.data_offsets));
        }
        let metadata = meta.metadata().clone().unwrap_or_default();
        Ok(Self {
            path,
            shapes,
            metadata,
            source: Source::Safetensors(MmapSafetensors {
                mmap: bytes,
                data_start: 8 + header_len,
                infos,
            }),
        })
    }

    fn open_pth(path: &Path) -> anyhow::Result<Self> {
        let mut last_err = None;
        for key in [None, Some("state_dict"), Some("model")] {
            match candle_core::pickle::PthTensors::new(path, key) {
                Ok(p) if !p.tensor_infos().is_empty() => {
                    let shapes = p
                        .tensor_infos()
                        .iter()
                        .map(|(n, i)| (n.clone(), i.layout.dims().to_vec()))
                        .collect();
                    return Ok(Self {
                        path: path.to_path_buf(),
                        shapes,
                        metadata: HashMap::new(),
                        source: Source::Pth(p),
                    });
                }
                Ok(_) => {}
                Err(e) => last_err = Some(e),
            }
        }
        match last_err {
            Some(e) => bail!(
                "cannot read PyTorch checkpoint {} (truncated or corrupt?): {e}",
                path.display()
            ),
            None => bail!("PyTorch checkpoint {} holds no tensors", path.display()),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Tensor names and shapes.
    pub fn shapes(&self) -> &BTreeMap<String, Vec<usize>> {
        &self.shapes
    }

    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// The config stored by [`save_checkpoint`], if any.
    pub fn stored_config(&self) -> anyhow::Result<Option<ModelConfig>> {
        match self.metadata.get(CONFIG_METADATA_KEY) {
            None => Ok(None),
            Some(text) => ModelConfig::from_json(text)
                .map(Some)
                .with_context(|| format!("model config stored in {}", self.path.display())),
        }
    }

    /// Reads one tensor (in the file's dtype) onto `dev`.
    pub fn tensor(&self, name: &str, dev: &Device) -> anyhow::Result<Tensor> {
        match &self.source {
            Source::Safetensors(st) => {
                let (dtype, shape, (lo, hi)) = st
                    .infos
                    .get(name)
                    .with_context(|| format!("tensor {name} not in {}", self.path.display()))?;
                let (start, end) = (st.data_start + lo, st.data_start + hi);
                let t =
                    Tensor::from_raw_buffer(&st.mmap.as_slice()[start..end], *dtype, shape, dev)?;
                if let Bytes::Mapped(m) = &st.mmap {
                    release_pages(m, start, end);
                }
                Ok(t)
            }
            Source::Pth(p) => p
                .get(name)?
                .with_context(|| format!("tensor {name} not in {}", self.path.display())),
        }
    }
}

/// Drops the mapped pages of `[start, end)` from this process's resident set. The mapping is
/// read-only and file-backed, so this only means a later access re-reads the file.
fn release_pages(mmap: &memmap2::Mmap, start: usize, end: usize) {
    #[cfg(unix)]
    {
        const PAGE: usize = 4096;
        let lo = start / PAGE * PAGE;
        let hi = end.div_ceil(PAGE) * PAGE;
        let hi = hi.min(mmap.len());
        if hi > lo {
            // SAFETY: MADV_DONTNEED on a private read-only file mapping cannot lose data: the
            // pages are re-read from the file on the next access. No slice into them is alive
            // here (the tensor owns a copy).
            unsafe {
                let _ =
                    mmap.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, lo, hi - lo);
            }
        }
    }
}

/// Where a tensor the model asks for comes from when it is not in the checkpoint under its own
/// name (DePT3R initialisation from a VGGT checkpoint).
#[derive(Clone, Debug)]
pub enum Substitute {
    /// Copy of another tensor of the checkpoint (motion head <- point head).
    Rename(String),
    Zeros,
}

type Requested = Arc<Mutex<BTreeMap<String, Vec<usize>>>>;

/// Maps a tensor name the checkpoint lacks to where it comes from instead (or `None`: missing).
pub type SubstituteFn = Arc<dyn Fn(&str) -> Option<Substitute> + Send + Sync>;

/// A strict `VarBuilder` backend over a checkpoint that records every tensor the model asks for.
pub struct StrictBackend {
    ckpt: Arc<Checkpoint>,
    substitute: SubstituteFn,
    requested: Requested,
}

impl StrictBackend {
    fn shape_error(&self, name: &str, file: &[usize], want: &Shape) -> candle_core::Error {
        candle_core::Error::Msg(format!(
            "tensor {name}: {} has shape {file:?} but the model config expects {:?} \
             (is this a checkpoint of another config?)",
            self.ckpt.path.display(),
            want.dims()
        ))
    }
}

impl SimpleBackend for StrictBackend {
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
            .expect("requested-set lock")
            .insert(name.to_string(), s.dims().to_vec());
        let source_name = match self.ckpt.shapes.get(name) {
            Some(_) => name.to_string(),
            None => match (self.substitute)(name) {
                Some(Substitute::Zeros) => return Tensor::zeros(s, dtype, dev),
                Some(Substitute::Rename(other)) => other,
                None => {
                    return Err(candle_core::Error::Msg(format!(
                        "tensor {name} (shape {:?}) is missing from {}",
                        s.dims(),
                        self.ckpt.path.display()
                    )))
                }
            },
        };
        let file_shape = self.ckpt.shapes.get(&source_name).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "tensor {source_name} (needed for {name}) is missing from {}",
                self.ckpt.path.display()
            ))
        })?;
        if file_shape.as_slice() != s.dims() {
            return Err(self.shape_error(&source_name, file_shape, &s));
        }
        let t = self
            .ckpt
            .tensor(&source_name, dev)
            .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        t.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self
            .ckpt
            .tensor(name, dev)
            .map_err(|e| candle_core::Error::Msg(format!("{e:#}")))?;
        t.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.ckpt.shapes.contains_key(name)
    }
}

/// A strict var builder over `ckpt`, and the log of what the model asked for (for
/// [`check_unexpected`]).
pub fn strict_var_builder(
    ckpt: Arc<Checkpoint>,
    substitute: SubstituteFn,
    dtype: DType,
    dev: &Device,
) -> (VarBuilder<'static>, Requested) {
    let requested: Requested = Arc::default();
    let backend = StrictBackend {
        ckpt,
        substitute,
        requested: requested.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, dev.clone());
    (vb, requested)
}

/// Fails when the checkpoint holds tensors the model did not use (apart from the ignored
/// prefixes), naming them.
pub fn check_unexpected(ckpt: &Checkpoint, requested: &Requested) -> anyhow::Result<()> {
    let used = requested.lock().expect("requested-set lock");
    let unexpected: Vec<&String> = ckpt
        .shapes
        .keys()
        .filter(|n| !used.contains_key(*n))
        .filter(|n| !IGNORED_PREFIXES.iter().any(|p| n.starts_with(p)))
        .collect();
    if unexpected.is_empty() {
        return Ok(());
    }
    let shown: Vec<String> = unexpected
        .iter()
        .take(8)
        .map(|n| format!("{n} {:?}", ckpt.shapes[*n]))
        .collect();
    bail!(
        "{} holds {} tensor(s) the model config does not use (is this a checkpoint of another config?): {}{}",
        ckpt.path.display(),
        unexpected.len(),
        shown.join(", "),
        if unexpected.len() > 8 { ", ..." } else { "" }
    )
}

/// A backend that hands out a zero-cost broadcast zero of the asked shape and records the name:
/// lets tests check what a config asks for (VGGT-1B's 5 GB) without allocating it.
pub struct RecordingBackend {
    pub requested: Requested,
}

impl SimpleBackend for RecordingBackend {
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
            .expect("requested-set lock")
            .insert(name.to_string(), s.dims().to_vec());
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::Msg(format!(
            "recording backend cannot serve unchecked tensor {name}"
        )))
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// A backend of random weights (uniform in ±scale/sqrt(fan_in) for matrices, small for
/// vectors): for benchmarks and smoke tests of configs that have no checkpoint here.
pub struct RandomBackend {
    pub seed: u64,
}

impl SimpleBackend for RandomBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let dims = s.dims();
        let fan_in: usize = dims.iter().skip(1).product::<usize>().max(1);
        let bound = if dims.len() >= 2 {
            1.0 / (fan_in as f64).sqrt()
        } else if name.ends_with("gamma") {
            0.1
        } else if name.ends_with("weight") && dims.len() == 1 {
            // LayerNorm weights near one keep activations in range.
            return (Tensor::rand(-0.05f32, 0.05, s, dev)? + 1.0)?.to_dtype(dtype);
        } else {
            0.02
        };
        let _ = self.seed; // candle's CPU RNG is global; the seed documents intent only.
        Tensor::rand(-bound as f32, bound as f32, s, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        Err(candle_core::Error::Msg(format!(
            "random backend cannot serve unchecked tensor {name}"
        )))
    }

    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// Writes `tensors` to `path` as safetensors with `config` in the metadata. The file is written
/// next to the target and renamed into place, so a crash never leaves a half-written checkpoint.
pub fn save_checkpoint(
    path: &Path,
    tensors: &[(String, Tensor)],
    config: &ModelConfig,
    extra_metadata: &[(String, String)],
) -> anyhow::Result<()> {
    let mut names = BTreeSet::new();
    for (n, _) in tensors {
        if !names.insert(n) {
            bail!("tensor {n} listed twice when saving {}", path.display());
        }
    }
    let mut metadata = HashMap::new();
    metadata.insert("format".to_string(), "pt".to_string());
    metadata.insert(CONFIG_METADATA_KEY.to_string(), config.to_json());
    for (k, v) in extra_metadata {
        metadata.insert(k.clone(), v.clone());
    }
    let data: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.contiguous()?.to_device(&Device::Cpu)?)))
        .collect::<anyhow::Result<_>>()?;
    let tmp = path.with_extension("safetensors.partial");
    safetensors::serialize_to_file(data, Some(metadata), &tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    Ok(())
}
