//! safetensors files: typed reading with errors that name the file and tensor, atomic writing.

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::{DType, Float};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The values of one tensor as stored in a file.
#[derive(Clone, Debug, PartialEq)]
pub enum RawData {
    /// 32-bit floats.
    F32(Vec<f32>),
    /// 64-bit floats.
    F64(Vec<f64>),
    /// 64-bit integers (PyTorch's `num_batches_tracked`).
    I64(Vec<i64>),
}

/// One stored tensor: shape and values.
#[derive(Clone, Debug, PartialEq)]
pub struct RawTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: RawData,
}

impl RawTensor {
    /// Stores a float tensor in its own element type.
    pub fn from_tensor<T: Float>(t: &Tensor<T>) -> Self {
        let data = match T::DTYPE {
            DType::F32 => RawData::F32(t.data().iter().map(|v| v.to_f64() as f32).collect()),
            DType::F64 => RawData::F64(t.data().iter().map(|v| v.to_f64()).collect()),
        };
        RawTensor {
            shape: t.shape().to_vec(),
            data,
        }
    }

    /// Stores a float vector with a shape.
    pub fn from_slice<T: Float>(v: &[T], shape: &[usize]) -> Self {
        let data = match T::DTYPE {
            DType::F32 => RawData::F32(v.iter().map(|x| x.to_f64() as f32).collect()),
            DType::F64 => RawData::F64(v.iter().map(|x| x.to_f64()).collect()),
        };
        RawTensor {
            shape: shape.to_vec(),
            data,
        }
    }

    /// The element type's name as safetensors spells it.
    pub fn dtype_name(&self) -> &'static str {
        match self.data {
            RawData::F32(_) => "F32",
            RawData::F64(_) => "F64",
            RawData::I64(_) => "I64",
        }
    }

    /// The float values as `T`; with `allow_cast`, f32 and f64 convert into each other,
    /// otherwise the stored type must be `T`'s.
    pub fn floats<T: Float>(&self, allow_cast: bool) -> std::result::Result<Vec<T>, String> {
        match (&self.data, T::DTYPE) {
            (RawData::F32(v), DType::F32) => Ok(v.iter().map(|&x| T::from_f64(x as f64)).collect()),
            (RawData::F64(v), DType::F64) => Ok(v.iter().map(|&x| T::from_f64(x)).collect()),
            (RawData::F32(v), _) if allow_cast => {
                Ok(v.iter().map(|&x| T::from_f64(x as f64)).collect())
            }
            (RawData::F64(v), _) if allow_cast => Ok(v.iter().map(|&x| T::from_f64(x)).collect()),
            (d, want) => Err(format!(
                "has dtype {} but {want} was expected",
                match d {
                    RawData::F32(_) => "F32",
                    RawData::F64(_) => "F64",
                    RawData::I64(_) => "I64",
                }
            )),
        }
    }
}

/// A whole safetensors file: tensors by name and the header's metadata.
#[derive(Clone, Debug, Default)]
pub struct TensorFile {
    /// The file it came from (empty for one built in memory).
    pub path: PathBuf,
    /// Tensors by name.
    pub tensors: BTreeMap<String, RawTensor>,
    /// The `__metadata__` strings.
    pub metadata: BTreeMap<String, String>,
}

impl TensorFile {
    /// Reads and validates a safetensors file (F32, F64 and I64 tensors).
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| Error::Io {
            path: path.clone(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses and validates the bytes of a safetensors file; `path` names it in errors. Every
    /// tensor's byte range must lie inside the file (an error names the tensor otherwise).
    pub fn from_bytes(bytes: &[u8], path: PathBuf) -> Result<Self> {
        let fmt = |msg: String| Error::Format {
            path: path.clone(),
            msg,
        };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| match past_end(bytes) {
            Some(m) => fmt(m),
            None => fmt(format!("bad header: {e}")),
        })?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| fmt(format!("not a valid safetensors file: {e}")))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let shape = view.shape().to_vec();
            let d = view.data();
            let data = match view.dtype() {
                Dtype::F32 => RawData::F32(d.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()),
                Dtype::F64 => RawData::F64(d.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()),
                Dtype::I64 => RawData::I64(d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()),
                other => return Err(fmt(format!("tensor `{name}` has unsupported dtype {other:?} (furrow reads F32, F64 and I64)"))),
            };
            tensors.insert(name, RawTensor { shape, data });
        }
        let metadata = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        Ok(TensorFile {
            path,
            tensors,
            metadata,
        })
    }

    /// Writes the file atomically: to a temporary file beside it, synced, then renamed.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes: Vec<Vec<u8>> = self
            .tensors
            .values()
            .map(|t| match &t.data {
                RawData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                RawData::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                RawData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            })
            .collect();
        let views = self
            .tensors
            .iter()
            .zip(&bytes)
            .map(|((name, t), b)| {
                let dt = match t.data {
                    RawData::F32(_) => Dtype::F32,
                    RawData::F64(_) => Dtype::F64,
                    RawData::I64(_) => Dtype::I64,
                };
                TensorView::new(dt, t.shape.clone(), b)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| Error::Format {
                        path: path.to_path_buf(),
                        msg: format!("tensor `{name}`: {e}"),
                    })
            })
            .collect::<Result<Vec<_>>>()?;
        let meta: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        let buf = safetensors::serialize(views, Some(meta)).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            msg: format!("cannot serialise: {e}"),
        })?;
        write_atomic(path, &buf)
    }

    /// The float tensor `name` as `Tensor<T>`, checking its shape if `shape` is given.
    pub fn tensor<T: Float>(
        &self,
        name: &str,
        shape: Option<&[usize]>,
        allow_cast: bool,
    ) -> Result<Tensor<T>> {
        let fmt = |msg: String| Error::Format {
            path: self.path.clone(),
            msg,
        };
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| fmt(format!("tensor `{name}` is missing")))?;
        if let Some(s) = shape {
            if t.shape != s {
                return Err(fmt(format!(
                    "tensor `{name}` has shape {:?}, expected {s:?}",
                    t.shape
                )));
            }
        }
        let v = t
            .floats::<T>(allow_cast)
            .map_err(|m| fmt(format!("tensor `{name}` {m}")))?;
        Tensor::from_vec(v, &t.shape)
    }

    /// As [`TensorFile::tensor`], and every value must be finite: weights and statistics with a
    /// NaN or an infinity (or an f64 too large for `T`) are refused, naming the tensor.
    pub fn finite_tensor<T: Float>(
        &self,
        name: &str,
        shape: Option<&[usize]>,
        allow_cast: bool,
    ) -> Result<Tensor<T>> {
        let t = self.tensor::<T>(name, shape, allow_cast)?;
        let data = t.data();
        let bad = data.iter().filter(|v| !v.to_f64().is_finite()).count();
        if let Some(i) = data.iter().position(|v| !v.to_f64().is_finite()) {
            return Err(Error::Format {
                path: self.path.clone(),
                msg: format!(
                    "tensor `{name}` has {bad} non-finite value(s) (the first, at flat index {i}, \
                     is {}): weights must be finite numbers",
                    data[i].to_f64()
                ),
            });
        }
        Ok(t)
    }

    /// A metadata value parsed as a number, with an error naming the key.
    pub fn meta_usize(&self, key: &str) -> Result<usize> {
        let v = self.metadata.get(key).ok_or_else(|| Error::Format {
            path: self.path.clone(),
            msg: format!("metadata `{key}` is missing"),
        })?;
        v.parse().map_err(|_| Error::Format {
            path: self.path.clone(),
            msg: format!("metadata `{key}` = {v:?} is not a number"),
        })
    }
}

/// Which tensor's byte range reaches past the end of the file, read from the JSON header
/// (the safetensors crate's own error for this names no tensor).
fn past_end(bytes: &[u8]) -> Option<String> {
    let n = usize::try_from(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?)).ok()?;
    let header = bytes.get(8..8usize.checked_add(n)?)?;
    let data_len = bytes.len() - 8 - n;
    let v: serde_json::Value = serde_json::from_slice(header).ok()?;
    let mut worst: Option<(&str, u64, u64)> = None;
    for (name, info) in v.as_object()? {
        let off = info.get("data_offsets").and_then(|o| o.as_array());
        let (Some(s), Some(e)) = (
            off.and_then(|o| o.first()?.as_u64()),
            off.and_then(|o| o.get(1)?.as_u64()),
        ) else {
            continue;
        };
        if e > data_len as u64 && worst.is_none_or(|w| e > w.2) {
            worst = Some((name, s, e));
        }
    }
    let (name, s, e) = worst?;
    Some(format!(
        "tensor `{name}` has data offsets [{s}, {e}) but the file holds only {data_len} bytes of \
         tensor data (truncated, or a bad header)"
    ))
}

/// Writes `bytes` to `path` so that a crash leaves either the old file or the new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    // One implementation for every output (issue 32): a new temporary file, never through a
    // symlink, and a replaced file keeps its permission bits.
    super::output::write_atomic(path, bytes).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })
}
