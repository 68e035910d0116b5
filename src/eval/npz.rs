//! Reading arrays out of NumPy `.npz` files (stored or deflated, as `np.savez` and
//! `np.savez_compressed` write them) with errors that name the file and the array.
//! Format facts relied on: an `.npz` is a zip of `NAME.npy` members; `.npy` holds a
//! little-endian C-order array (candle's reader parses the header; Fortran order, big-endian
//! and object (pickled) arrays are refused).

use anyhow::{anyhow, Context};
use candle_core::npy::NpzTensors;
use candle_core::DType;
use std::path::{Path, PathBuf};

/// An opened `.npz` file.
pub struct Npz {
    path: PathBuf,
    inner: NpzTensors,
}

/// An array converted to `T` with its shape.
#[derive(Debug, Clone)]
pub struct Array<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl Npz {
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        if !path.is_file() {
            anyhow::bail!("{}: file not found", path.display());
        }
        let inner = NpzTensors::new(path)
            .map_err(|e| anyhow!("{}: not a readable .npz (zip) file: {e}", path.display()))?;
        Ok(Self {
            path: path.to_owned(),
            inner,
        })
    }

    pub fn has(&self, key: &str) -> bool {
        self.inner.names().iter().any(|n| n.as_str() == key)
    }

    fn tensor(&self, key: &str) -> anyhow::Result<candle_core::Tensor> {
        let mut names: Vec<&String> = self.inner.names();
        names.sort();
        match self.inner.get(key) {
            Ok(Some(t)) => Ok(t),
            Ok(None) => Err(anyhow!(
                "{}: missing array '{key}' (the file has: {})",
                self.path.display(),
                names
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
            Err(e) => Err(anyhow!(
                "{}: cannot read array '{key}': {e}",
                self.path.display()
            )),
        }
    }

    fn checked<T>(
        &self,
        key: &str,
        t: candle_core::Tensor,
        rank: &[usize],
    ) -> anyhow::Result<Array<T>>
    where
        T: candle_core::WithDType,
    {
        let shape = t.dims().to_vec();
        if !rank.contains(&shape.len()) {
            anyhow::bail!(
                "{}: array '{key}' has shape {shape:?}, expected {} dimensions",
                self.path.display(),
                rank.iter()
                    .map(|r| r.to_string())
                    .collect::<Vec<_>>()
                    .join(" or ")
            );
        }
        let data = t
            .flatten_all()
            .and_then(|t| t.to_vec1::<T>())
            .with_context(|| format!("{}: converting array '{key}'", self.path.display()))?;
        Ok(Array { shape, data })
    }

    /// A numeric array as f32 with one of the given ranks.
    pub fn f32(&self, key: &str, rank: &[usize]) -> anyhow::Result<Array<f32>> {
        let t = self.tensor(key)?;
        let t = t
            .to_dtype(DType::F32)
            .with_context(|| format!("{}: array '{key}' is not numeric", self.path.display()))?;
        self.checked(key, t, rank)
    }

    /// A bool (or 0/1 integer) array.
    pub fn bool(&self, key: &str, rank: &[usize]) -> anyhow::Result<Array<bool>> {
        let t = self.tensor(key)?;
        let t = t
            .to_dtype(DType::F32)
            .with_context(|| format!("{}: array '{key}' is not boolean", self.path.display()))?;
        let a: Array<f32> = self.checked(key, t, rank)?;
        Ok(Array {
            shape: a.shape,
            data: a.data.into_iter().map(|v| v != 0.0).collect(),
        })
    }

    /// A uint8 array (images).
    pub fn u8(&self, key: &str, rank: &[usize]) -> anyhow::Result<Array<u8>> {
        let t = self.tensor(key)?;
        if t.dtype() != DType::U8 {
            anyhow::bail!(
                "{}: array '{key}' has dtype {:?}, expected uint8",
                self.path.display(),
                t.dtype()
            );
        }
        self.checked(key, t, rank)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}
