//! Checkpoint loading and saving.
//!
//! - `.safetensors` files are memory-mapped; each tensor is copied out once and its pages are
//!   released right away (`MADV_DONTNEED`), so loading VGGT-1B (5 GB) never holds the file and
//!   the weights resident at the same time.
//! - PyTorch `.pt` / `.pth` files (zip pickles) go through candle's pickle reader, with or
//!   without a `state_dict` / `model` wrapper.
//! - Loading is strict: a missing tensor, an unexpected one (apart from [`IGNORED_PREFIXES`]:
//!   `track_head.*` when the config has no track head) or a mis-shaped one is an error that
//!   names the tensor and both shapes. Inference ([`strict_var_builder`]) and training
//!   ([`Checkpoint::fill_varmap`]) resolve names through the same rules. Failures are
//!   [`LoadError`]s, one variant per kind.
//! - The DePT3R additions to VGGT ([`Addition`]) and their initialisation from a VGGT
//!   checkpoint ([`vggt_init`]) are defined here once.
//! - Checkpoints this project saves carry their [`ModelConfig`] as JSON under the safetensors
//!   metadata key [`CONFIG_METADATA_KEY`].

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{VarBuilder, VarMap};

use super::config::ModelConfig;

mod error;
pub use error::LoadError;

/// Safetensors metadata key holding the model config (JSON).
pub const CONFIG_METADATA_KEY: &str = "dept3r_config";

/// Prefixes of checkpoint tensors that are allowed to be present but unused when the config
/// does not build them: VGGT's track head (the released VGGT-1B checkpoint holds 394 such
/// tensors), which DePT3R's models replace with the motion head. A config with a
/// `track_head` section uses, and so requires, every one of them.
pub const IGNORED_PREFIXES: &[&str] = &["track_head."];

/// Whether a checkpoint tensor is one the loaders skip ([`IGNORED_PREFIXES`]).
pub fn is_ignored(name: &str) -> bool {
    IGNORED_PREFIXES.iter().any(|p| name.starts_with(p))
}

/// Safetensors metadata key that marks a training checkpoint (`dept3r train` writes its run's
/// options under it).
pub const TRAINING_OPTIONS_METADATA_KEY: &str = "dept3r_train_options";
/// Name prefix of the optimiser state a training checkpoint carries beside the weights. The
/// inference loaders skip these tensors in a file marked as a training checkpoint, so a run can
/// be evaluated or replayed mid-way without exporting its weights first.
pub const TRAINING_STATE_PREFIX: &str = "adam.";

/// Checkpoint-name prefix of the motion head.
pub const MOTION_HEAD_PREFIX: &str = "motion_head.";
/// Checkpoint name of the query embedding.
pub const QUERY_EMBED: &str = "aggregator.query_embed";
/// Checkpoint-name prefix of the intrinsic embedding.
pub const INTRINSIC_EMBED_PREFIX: &str = "aggregator.intrinsic_embed.";
/// Checkpoint-name prefix of the point head (the motion head's initialisation).
const POINT_HEAD_PREFIX: &str = "point_head.";

/// The parts DePT3R adds to VGGT, recognised by their tensor names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Addition {
    MotionHead,
    QueryEmbed,
    IntrinsicEmbed,
}

impl Addition {
    /// The addition a checkpoint tensor belongs to, if any.
    pub fn of(name: &str) -> Option<Self> {
        if name.starts_with(MOTION_HEAD_PREFIX) {
            Some(Self::MotionHead)
        } else if name == QUERY_EMBED {
            Some(Self::QueryEmbed)
        } else if name.starts_with(INTRINSIC_EMBED_PREFIX) {
            Some(Self::IntrinsicEmbed)
        } else {
            None
        }
    }
}

/// Whether a checkpoint tensor belongs to one of the DePT3R additions.
pub fn is_addition(name: &str) -> bool {
    Addition::of(name).is_some()
}

/// The paper's initialisation of a DePT3R addition that a VGGT checkpoint lacks: the motion
/// head is a copy of the point head, the query and intrinsic embeddings are zero (so a VGGT
/// checkpoint starts out predicting exactly what VGGT does). `None` for other tensors.
pub fn vggt_init(name: &str) -> Option<Substitute> {
    match Addition::of(name)? {
        Addition::MotionHead => {
            let rest = &name[MOTION_HEAD_PREFIX.len()..];
            Some(Substitute::Rename(format!("{POINT_HEAD_PREFIX}{rest}")))
        }
        Addition::QueryEmbed | Addition::IntrinsicEmbed => Some(Substitute::Zeros),
    }
}

/// What a loader does about a DePT3R addition the config asks for and the checkpoint lacks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MissingAdditions {
    /// A missing tensor like any other.
    Refuse,
    /// The paper's initialisation ([`vggt_init`]).
    InitFromVggt,
}

impl MissingAdditions {
    fn substitute(self, name: &str) -> Option<Substitute> {
        match self {
            Self::Refuse => None,
            Self::InitFromVggt => vggt_init(name),
        }
    }
}

fn to_candle_dtype(d: safetensors::Dtype) -> Option<DType> {
    match d {
        safetensors::Dtype::F32 => Some(DType::F32),
        safetensors::Dtype::F16 => Some(DType::F16),
        safetensors::Dtype::BF16 => Some(DType::BF16),
        safetensors::Dtype::F64 => Some(DType::F64),
        _ => None,
    }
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
    pub fn open(path: &Path) -> Result<Self, LoadError> {
        if !path.exists() {
            return Err(LoadError::NotFound {
                path: path.to_path_buf(),
            });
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
                    .map_err(|source| LoadError::Io {
                        path: path.to_path_buf(),
                        source,
                    })?;
                if &head == b"PK" {
                    Self::open_pth(path)
                } else {
                    Self::open_safetensors(path)
                }
            }
        }
    }

    fn open_safetensors(path: &Path) -> Result<Self, LoadError> {
        let io = |source| LoadError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        // SAFETY: the file is opened read-only; a concurrent writer could change the bytes
        // under us, which at worst gives wrong weights, never memory unsafety in safe code that
        // copies the bytes out.
        let mmap = unsafe { memmap2::MmapOptions::new().map(&file) }.map_err(io)?;
        Self::from_safetensors_bytes(path.to_path_buf(), Bytes::Mapped(mmap))
    }

    /// A checkpoint embedded in the binary; `label` names it in errors.
    pub fn from_static(label: &str, bytes: &'static [u8]) -> Result<Self, LoadError> {
        Self::from_safetensors_bytes(PathBuf::from(label), Bytes::Static(bytes))
    }

    fn from_safetensors_bytes(path: PathBuf, bytes: Bytes) -> Result<Self, LoadError> {
        let (header_len, meta) = match safetensors::SafeTensors::read_metadata(bytes.as_slice()) {
            Ok(m) => m,
            Err(source) => return Err(LoadError::Safetensors { path, source }),
        };
        let mut infos = HashMap::new();
        let mut shapes = BTreeMap::new();
        for (name, info) in meta.tensors() {
            let Some(dtype) = to_candle_dtype(info.dtype) else {
                return Err(LoadError::UnsupportedDtype {
                    path,
                    name,
                    dtype: format!("{:?}", info.dtype),
                });
            };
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

    fn open_pth(path: &Path) -> Result<Self, LoadError> {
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
        let path = path.to_path_buf();
        Err(match last_err {
            Some(source) => LoadError::Pickle {
                path,
                source: Box::new(source),
            },
            None => LoadError::NoTensors { path },
        })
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

    /// Whether this is a training checkpoint ([`TRAINING_OPTIONS_METADATA_KEY`] in its
    /// metadata): its optimiser state ([`TRAINING_STATE_PREFIX`]) is not part of the model.
    pub fn is_training_checkpoint(&self) -> bool {
        self.metadata.contains_key(TRAINING_OPTIONS_METADATA_KEY)
    }

    /// The config stored by [`save_checkpoint`], if any.
    pub fn stored_config(&self) -> Result<Option<ModelConfig>, LoadError> {
        match self.metadata.get(CONFIG_METADATA_KEY) {
            None => Ok(None),
            Some(text) => {
                ModelConfig::from_json(text)
                    .map(Some)
                    .map_err(|source| LoadError::BadConfig {
                        what: format!("model config stored in {}", self.path.display()),
                        source,
                    })
            }
        }
    }

    fn missing(&self, name: &str) -> LoadError {
        LoadError::MissingTensor {
            path: self.path.clone(),
            name: name.to_string(),
            shape: None,
            needed_for: None,
        }
    }

    fn non_finite(&self, name: &str, index: usize, value: String) -> LoadError {
        LoadError::NonFinite {
            path: self.path.clone(),
            name: name.to_string(),
            index,
            value,
        }
    }

    fn tensor_error(&self, name: &str, source: candle_core::Error) -> LoadError {
        LoadError::Tensor {
            path: self.path.clone(),
            name: name.to_string(),
            source: Box::new(source),
        }
    }

    /// Reads one tensor (in the file's dtype) onto `dev`.
    pub fn tensor(&self, name: &str, dev: &Device) -> Result<Tensor, LoadError> {
        match &self.source {
            Source::Safetensors(st) => {
                let (dtype, shape, (lo, hi)) =
                    st.infos.get(name).ok_or_else(|| self.missing(name))?;
                let (start, end) = (st.data_start + lo, st.data_start + hi);
                let raw = &st.mmap.as_slice()[start..end];
                if let Some((index, value)) = first_non_finite(raw, *dtype) {
                    return Err(self.non_finite(name, index, value));
                }
                let t = Tensor::from_raw_buffer(raw, *dtype, shape, dev)
                    .map_err(|e| self.tensor_error(name, e))?;
                if let Bytes::Mapped(m) = &st.mmap {
                    release_pages(m, start, end);
                }
                Ok(t)
            }
            Source::Pth(p) => {
                let t = p
                    .get(name)
                    .map_err(|e| self.tensor_error(name, e))?
                    .ok_or_else(|| self.missing(name))?;
                if t.dtype().is_float() {
                    // A pickle's tensors are already in memory; one f64 copy at a time is
                    // the simplest exact scan.
                    let v = t
                        .flatten_all()
                        .and_then(|f| f.to_dtype(DType::F64))
                        .and_then(|f| f.to_vec1::<f64>())
                        .map_err(|e| self.tensor_error(name, e))?;
                    if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                        return Err(self.non_finite(name, index, v[index].to_string()));
                    }
                }
                Ok(t)
            }
        }
    }
}

/// The index and value of the first NaN or infinity in little-endian `raw` data of `dtype`,
/// read from the bits (an all-ones exponent) so no tensor is built for the check: it runs at
/// memory speed, ~1 s for VGGT-1B's 5 GB, on pages the load reads anyway.
pub fn first_non_finite(raw: &[u8], dtype: DType) -> Option<(usize, String)> {
    fn scan<const N: usize>(raw: &[u8], bad: impl Fn([u8; N]) -> bool) -> Option<usize> {
        raw.chunks_exact(N).position(|c| {
            let mut a = [0u8; N];
            a.copy_from_slice(c);
            bad(a)
        })
    }
    let describe = |bits_nan: bool| if bits_nan { "NaN" } else { "an infinity" }.to_string();
    match dtype {
        DType::F32 => {
            let i = scan::<4>(raw, |b| u32::from_le_bytes(b) & 0x7f80_0000 == 0x7f80_0000)?;
            let v =
                u32::from_le_bytes([raw[4 * i], raw[4 * i + 1], raw[4 * i + 2], raw[4 * i + 3]]);
            Some((i, describe(v & 0x007f_ffff != 0)))
        }
        DType::F16 => {
            let i = scan::<2>(raw, |b| u16::from_le_bytes(b) & 0x7c00 == 0x7c00)?;
            let v = u16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]);
            Some((i, describe(v & 0x03ff != 0)))
        }
        DType::BF16 => {
            let i = scan::<2>(raw, |b| u16::from_le_bytes(b) & 0x7f80 == 0x7f80)?;
            let v = u16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]);
            Some((i, describe(v & 0x007f != 0)))
        }
        DType::F64 => {
            let i = scan::<8>(raw, |b| {
                f64::from_le_bytes(b).is_infinite() || f64::from_le_bytes(b).is_nan()
            })?;
            let mut a = [0u8; 8];
            a.copy_from_slice(&raw[8 * i..8 * i + 8]);
            Some((i, describe(f64::from_le_bytes(a).is_nan())))
        }
        _ => None,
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
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Substitute {
    /// Copy of another tensor of the checkpoint (motion head <- point head).
    Rename(String),
    Zeros,
}

type Requested = Arc<Mutex<BTreeMap<String, Vec<usize>>>>;

/// Options of [`Checkpoint::fill_varmap`].
#[derive(Clone, Copy, Debug)]
pub struct FillOptions<'a> {
    pub missing_additions: MissingAdditions,
    /// Prefixes of further tensors the checkpoint may hold besides the model's (a training
    /// checkpoint's optimiser moments), skipped like [`IGNORED_PREFIXES`].
    pub also_ignored: &'a [&'a str],
}

/// What [`Checkpoint::fill_varmap`] did besides reading tensors under their own names.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// Variables set by [`vggt_init`] because the checkpoint lacks them, sorted.
    pub initialised: Vec<String>,
    /// Checkpoint tensors skipped (ignored prefixes), sorted.
    pub ignored: Vec<String>,
}

impl LoadReport {
    /// Whether the motion head was copied from the point head (a VGGT checkpoint).
    pub fn initialised_motion_head(&self) -> bool {
        self.initialised
            .iter()
            .any(|n| Addition::of(n) == Some(Addition::MotionHead))
    }
}

impl Checkpoint {
    /// The tensor the model's `name` of shape `want` gets, and the checkpoint tensor it was read
    /// from (`None`: zeros). The one place that decides where a model tensor comes from.
    fn load_for(
        &self,
        name: &str,
        want: &Shape,
        missing: MissingAdditions,
        dtype: DType,
        dev: &Device,
    ) -> Result<(Tensor, Option<String>), LoadError> {
        let source = if self.shapes.contains_key(name) {
            name.to_string()
        } else {
            match missing.substitute(name) {
                Some(Substitute::Zeros) => {
                    let zeros =
                        Tensor::zeros(want, dtype, dev).map_err(|e| self.tensor_error(name, e))?;
                    return Ok((zeros, None));
                }
                Some(Substitute::Rename(other)) => other,
                None => {
                    return Err(LoadError::MissingTensor {
                        path: self.path.clone(),
                        name: name.to_string(),
                        shape: Some(want.dims().to_vec()),
                        needed_for: None,
                    })
                }
            }
        };
        let Some(file_shape) = self.shapes.get(&source) else {
            return Err(LoadError::MissingTensor {
                path: self.path.clone(),
                name: source,
                shape: Some(want.dims().to_vec()),
                needed_for: Some(name.to_string()),
            });
        };
        if file_shape.as_slice() != want.dims() {
            return Err(LoadError::ShapeMismatch {
                path: self.path.clone(),
                name: source,
                found: file_shape.clone(),
                expected: want.dims().to_vec(),
            });
        }
        let t = self
            .tensor(&source, dev)?
            .to_dtype(dtype)
            .map_err(|e| self.tensor_error(&source, e))?;
        Ok((t, Some(source)))
    }

    /// Fails when the checkpoint holds tensors that are neither `used` nor ignored
    /// ([`IGNORED_PREFIXES`], `also_ignored`), naming them; returns the ignored ones.
    fn check_unused(
        &self,
        used: &dyn Fn(&str) -> bool,
        also_ignored: &[&str],
    ) -> Result<Vec<String>, LoadError> {
        let mut ignored = Vec::new();
        let mut unexpected = Vec::new();
        let training_state =
            |name: &str| self.is_training_checkpoint() && name.starts_with(TRAINING_STATE_PREFIX);
        for (name, shape) in self.shapes.iter().filter(|(n, _)| !used(n)) {
            if training_state(name) {
                continue;
            }
            if is_ignored(name) || also_ignored.iter().any(|p| name.starts_with(p)) {
                ignored.push(name.clone());
            } else {
                unexpected.push((name.clone(), shape.clone()));
            }
        }
        if unexpected.is_empty() {
            return Ok(ignored);
        }
        Err(LoadError::UnexpectedTensors {
            path: self.path.clone(),
            tensors: unexpected,
        })
    }

    /// Sets every variable of `varmap` (a model built over `VarBuilder::from_varmap`) from the
    /// checkpoint, by the rules of inference loading: each variable must be in the checkpoint
    /// with its shape (or be an addition `opts.missing_additions` initialises), and every
    /// checkpoint tensor must be used or ignored.
    pub fn fill_varmap(
        &self,
        varmap: &VarMap,
        opts: &FillOptions,
    ) -> Result<LoadReport, LoadError> {
        let vars = {
            let data = varmap.data().lock().expect("varmap lock");
            let mut vars: Vec<(String, candle_core::Var)> =
                data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            vars
        };
        let mut used = BTreeSet::new();
        let mut initialised = Vec::new();
        for (name, var) in &vars {
            let t = var.as_tensor();
            let (value, source) = self.load_for(
                name,
                t.shape(),
                opts.missing_additions,
                t.dtype(),
                t.device(),
            )?;
            if source.as_deref() != Some(name.as_str()) {
                initialised.push(name.clone());
            }
            used.insert(name.clone());
            used.extend(source);
            var.set(&value).map_err(|e| self.tensor_error(name, e))?;
        }
        let ignored = self.check_unused(&|n| used.contains(n), opts.also_ignored)?;
        Ok(LoadReport {
            initialised,
            ignored,
        })
    }
}

/// What a strict var builder saw: the tensors the model asked for, and the first failure
/// (candle's error type carries only text, so the typed error is kept here).
#[derive(Default)]
pub struct LoadLog {
    requested: Mutex<BTreeMap<String, Vec<usize>>>,
    first_error: Mutex<Option<LoadError>>,
}

impl LoadLog {
    /// The tensors asked for so far, with their shapes.
    pub fn requested(&self) -> BTreeMap<String, Vec<usize>> {
        self.requested.lock().expect("load log lock").clone()
    }

    /// The first loading failure, if one happened (taken out of the log).
    pub fn take_error(&self) -> Option<LoadError> {
        self.first_error.lock().expect("load log lock").take()
    }

    fn record_error(&self, e: LoadError) -> candle_core::Error {
        let text = format!("{e}");
        let mut first = self.first_error.lock().expect("load log lock");
        if first.is_none() {
            *first = Some(e);
        }
        candle_core::Error::Msg(text)
    }
}

/// A strict `VarBuilder` backend over a checkpoint that records every tensor the model asks for.
pub struct StrictBackend {
    ckpt: Arc<Checkpoint>,
    missing: MissingAdditions,
    log: Arc<LoadLog>,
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
        self.log
            .requested
            .lock()
            .expect("load log lock")
            .insert(name.to_string(), s.dims().to_vec());
        self.ckpt
            .load_for(name, &s, self.missing, dtype, dev)
            .map(|(t, _)| t)
            .map_err(|e| self.log.record_error(e))
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let t = self
            .ckpt
            .tensor(name, dev)
            .map_err(|e| self.log.record_error(e))?;
        t.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.ckpt.shapes.contains_key(name)
    }
}

/// A strict var builder over `ckpt`, and the log of what the model asked for (for
/// [`check_unexpected`]) and of the first failure.
pub fn strict_var_builder(
    ckpt: Arc<Checkpoint>,
    missing: MissingAdditions,
    dtype: DType,
    dev: &Device,
) -> (VarBuilder<'static>, Arc<LoadLog>) {
    let log = Arc::new(LoadLog::default());
    let backend = StrictBackend {
        ckpt,
        missing,
        log: log.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), dtype, dev.clone());
    (vb, log)
}

/// Fails when the checkpoint holds tensors the model did not use (apart from the ignored
/// prefixes), naming them.
pub fn check_unexpected(ckpt: &Checkpoint, log: &LoadLog) -> Result<(), LoadError> {
    let used = log.requested.lock().expect("load log lock");
    ckpt.check_unused(&|n| used.contains_key(n), &[])?;
    Ok(())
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
    crate::output_file::write_atomically(path, |tmp| {
        safetensors::serialize_to_file(data, Some(metadata), tmp)
            .with_context(|| format!("cannot write {}", tmp.display()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn additions_are_recognised_by_name() {
        assert_eq!(
            Addition::of("motion_head.scratch.output_conv1.weight"),
            Some(Addition::MotionHead)
        );
        assert_eq!(
            Addition::of("aggregator.query_embed"),
            Some(Addition::QueryEmbed)
        );
        assert_eq!(
            Addition::of("aggregator.intrinsic_embed.bias"),
            Some(Addition::IntrinsicEmbed)
        );
        assert_eq!(Addition::of("point_head.scratch.output_conv1.weight"), None);
        assert_eq!(Addition::of("aggregator.query_embed_extra"), None);
        assert!(is_ignored("track_head.tracker.fmap_norm.weight"));
        assert!(!is_ignored("point_head.extra"));
    }

    #[test]
    fn vggt_init_copies_the_point_head_and_zeroes_the_embeddings() {
        assert_eq!(
            vggt_init("motion_head.scratch.output_conv1.weight"),
            Some(Substitute::Rename(
                "point_head.scratch.output_conv1.weight".into()
            ))
        );
        assert_eq!(vggt_init("aggregator.query_embed"), Some(Substitute::Zeros));
        assert_eq!(
            vggt_init("aggregator.intrinsic_embed.weight"),
            Some(Substitute::Zeros)
        );
        assert_eq!(vggt_init("point_head.scratch.output_conv1.weight"), None);
        assert_eq!(
            MissingAdditions::Refuse.substitute("aggregator.query_embed"),
            None
        );
    }
}
