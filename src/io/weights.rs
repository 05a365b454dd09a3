//! Keypoint-net weights and checkpoints in safetensors, under torchvision names.
//!
//! A checkpoint holds every parameter (`layer1.0.conv1.weight`, ...), every batch-norm buffer
//! (`layer1.0.bn1.running_mean`, `.running_var`, `.num_batches_tracked`), any learner state under
//! names starting with `learner.` (learned rates, per-step statistics, optimiser moments), and
//! metadata (`format = furrow-checkpoint`, `width`, `dtype`, plus the learner's own keys).
//! Loading is strict: a missing tensor, a wrong shape, an unexpected name or a wrong dtype is an
//! error naming the file and the tensor.

use super::safetensors_file::{RawData, RawTensor, TensorFile};
use crate::error::{Error, Result};
use crate::model::{BnState, KeypointNet, ParamMap, RunningStats};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Names under this prefix are learner state, kept beside the model's tensors.
pub const LEARNER_PREFIX: &str = "learner.";

/// Everything a checkpoint holds.
#[derive(Clone, Debug)]
pub struct Checkpoint<T: Float = f32> {
    /// The model parameters.
    pub params: ParamMap<T>,
    /// The batch-norm running statistics.
    pub bn: BnState<T>,
    /// Learner state, by full name (`learner.lslr.conv1.weight`, ...).
    pub extra: BTreeMap<String, Tensor<T>>,
    /// Header metadata.
    pub metadata: BTreeMap<String, String>,
}

/// Puts a model's parameters and statistics into a [`TensorFile`] (in memory).
fn model_tensors<T: Float>(params: &ParamMap<T>, bn: &BnState<T>) -> BTreeMap<String, RawTensor> {
    let mut out = BTreeMap::new();
    for (k, v) in &params.tensors {
        out.insert(k.clone(), RawTensor::from_tensor(v));
    }
    for (layer, s) in &bn.layers {
        out.insert(
            format!("{layer}.running_mean"),
            RawTensor::from_slice(&s.mean, &[s.mean.len()]),
        );
        out.insert(
            format!("{layer}.running_var"),
            RawTensor::from_slice(&s.var, &[s.var.len()]),
        );
        out.insert(
            format!("{layer}.num_batches_tracked"),
            RawTensor {
                shape: vec![],
                data: RawData::I64(vec![s.num_batches_tracked]),
            },
        );
    }
    out
}

/// Writes a checkpoint atomically (a crash leaves the previous file whole).
pub fn save_checkpoint<T: Float>(
    path: impl AsRef<Path>,
    net: &KeypointNet,
    params: &ParamMap<T>,
    bn: &BnState<T>,
    extra: &BTreeMap<String, Tensor<T>>,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let mut tensors = model_tensors(params, bn);
    for (k, v) in extra {
        if !k.starts_with(LEARNER_PREFIX) {
            return Err(Error::Invalid(format!(
                "learner tensor `{k}` must be named `{LEARNER_PREFIX}...`"
            )));
        }
        tensors.insert(k.clone(), RawTensor::from_tensor(v));
    }
    let mut meta = metadata.clone();
    meta.insert("format".into(), "furrow-checkpoint".into());
    meta.insert("width".into(), net.width.to_string());
    meta.insert("dtype".into(), T::DTYPE.to_string());
    TensorFile {
        path: path.as_ref().to_path_buf(),
        tensors,
        metadata: meta,
    }
    .write(path)
}

/// Reads a checkpoint for `net`, strictly. With `allow_cast`, f32 files load into f64 and back.
pub fn load_checkpoint<T: Float>(
    path: impl AsRef<Path>,
    net: &KeypointNet,
    allow_cast: bool,
) -> Result<Checkpoint<T>> {
    let file = TensorFile::read(path)?;
    let (params, bn, used) = take_model(&file, net, allow_cast, |_| true)?;
    let mut extra = BTreeMap::new();
    let mut unexpected = Vec::new();
    for name in file.tensors.keys() {
        if used.contains(name) {
            continue;
        }
        if name.starts_with(LEARNER_PREFIX) {
            extra.insert(
                name.clone(),
                file.finite_tensor::<T>(name, None, allow_cast)?,
            );
        } else {
            unexpected.push(name.clone());
        }
    }
    if !unexpected.is_empty() {
        return Err(Error::Format {
            path: file.path.clone(),
            msg: format!(
                "unexpected tensors for a width-{} keypoint net: {}",
                net.width,
                unexpected
                    .iter()
                    .take(8)
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        });
    }
    Ok(Checkpoint {
        params,
        bn,
        extra,
        metadata: file.metadata.clone(),
    })
}

/// Reads the parameters and statistics that `select(name)` accepts; returns the names used.
fn take_model<T: Float>(
    file: &TensorFile,
    net: &KeypointNet,
    allow_cast: bool,
    select: impl Fn(&str) -> bool,
) -> Result<(ParamMap<T>, BnState<T>, BTreeSet<String>)> {
    let mut used = BTreeSet::new();
    let mut params = ParamMap::default();
    for spec in net.param_specs().into_iter().filter(|s| select(&s.name)) {
        let t = file.finite_tensor::<T>(&spec.name, Some(&spec.shape), allow_cast)?;
        params.insert(spec.name.clone(), t.requires_grad_());
        used.insert(spec.name);
    }
    let mut bn = BnState::default();
    for (layer, c) in net.bn_layers().into_iter().filter(|(l, _)| select(l)) {
        let mean = file
            .finite_tensor::<T>(&format!("{layer}.running_mean"), Some(&[c]), allow_cast)?
            .to_vec();
        let var = file
            .finite_tensor::<T>(&format!("{layer}.running_var"), Some(&[c]), allow_cast)?
            .to_vec();
        let nbt_name = format!("{layer}.num_batches_tracked");
        let num_batches_tracked = match file.tensors.get(&nbt_name) {
            Some(RawTensor {
                data: RawData::I64(v),
                ..
            }) if v.len() == 1 => v[0],
            Some(other) => {
                return Err(Error::Format {
                    path: file.path.clone(),
                    msg: format!(
                        "tensor `{nbt_name}` must be one I64, got {} {:?}",
                        other.dtype_name(),
                        other.shape
                    ),
                })
            }
            None => {
                return Err(Error::Format {
                    path: file.path.clone(),
                    msg: format!("tensor `{nbt_name}` is missing"),
                })
            }
        };
        used.extend([
            format!("{layer}.running_mean"),
            format!("{layer}.running_var"),
            nbt_name,
        ]);
        bn.layers.insert(
            layer,
            RunningStats {
                mean,
                var,
                num_batches_tracked,
            },
        );
    }
    Ok((params, bn, used))
}

/// True for names in the ResNet-18 encoder (what torchvision's `resnet18` holds, less `fc`).
pub fn is_encoder_name(name: &str) -> bool {
    name.starts_with("conv1.") || name.starts_with("bn1") || name.starts_with("layer")
}

/// Fills the encoder of `params`/`bn` from a torchvision ResNet-18 `state_dict` exported to
/// safetensors (the decoder and head keep their values). `fc.*` is ignored; anything else
/// unexpected, missing or misshapen is an error. Returns how many tensors were loaded.
pub fn load_torchvision_encoder<T: Float>(
    path: impl AsRef<Path>,
    net: &KeypointNet,
    params: &mut ParamMap<T>,
    bn: &mut BnState<T>,
) -> Result<usize> {
    let file = TensorFile::read(path)?;
    let (p, b, used) = take_model::<T>(&file, net, true, is_encoder_name)?;
    let unexpected: Vec<&String> = file
        .tensors
        .keys()
        .filter(|k| !used.contains(*k) && !k.starts_with("fc."))
        .collect();
    if !unexpected.is_empty() {
        return Err(Error::Format {
            path: file.path.clone(),
            msg: format!(
                "not a torchvision ResNet-18 state_dict: unexpected tensors {unexpected:?}"
            ),
        });
    }
    params.tensors.extend(p.tensors);
    bn.layers.extend(b.layers);
    Ok(used.len())
}
