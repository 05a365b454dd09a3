//! Parameter maps keyed by torchvision names, and batch-norm running statistics.

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use std::collections::BTreeMap;

/// Model parameters by their torchvision / PyTorch `state_dict` names (`layer1.0.conv1.weight`).
///
/// The network's forward takes one of these, so MAML's fast weights are just another map.
#[derive(Clone, Debug, Default)]
pub struct ParamMap<T: Float = f32> {
    /// The tensors, in name order.
    pub tensors: BTreeMap<String, Tensor<T>>,
}

impl<T: Float> ParamMap<T> {
    /// The parameter `name`, or an error naming it.
    pub fn get(&self, name: &str) -> Result<&Tensor<T>> {
        self.tensors
            .get(name)
            .ok_or_else(|| Error::Invalid(format!("missing parameter `{name}`")))
    }

    /// Inserts or replaces a parameter.
    pub fn insert(&mut self, name: impl Into<String>, t: Tensor<T>) {
        self.tensors.insert(name.into(), t);
    }

    /// Parameter names in order.
    pub fn names(&self) -> Vec<String> {
        self.tensors.keys().cloned().collect()
    }

    /// Number of scalar parameters.
    pub fn numel(&self) -> usize {
        self.tensors.values().map(|t| t.numel()).sum()
    }

    /// Every parameter detached and marked as a leaf that requires gradients.
    pub fn leaves(&self) -> Self {
        ParamMap {
            tensors: self
                .tensors
                .iter()
                .map(|(k, v)| (k.clone(), v.detach().requires_grad_()))
                .collect(),
        }
    }

    /// Every parameter detached (constants).
    pub fn detached(&self) -> Self {
        ParamMap {
            tensors: self
                .tensors
                .iter()
                .map(|(k, v)| (k.clone(), v.detach()))
                .collect(),
        }
    }

    /// The same values in another element type.
    pub fn cast<U: Float>(&self) -> ParamMap<U> {
        ParamMap {
            tensors: self
                .tensors
                .iter()
                .map(|(k, v)| (k.clone(), v.cast()))
                .collect(),
        }
    }
}

/// Running statistics of one batch-norm layer, as PyTorch keeps them.
#[derive(Clone, Debug, PartialEq)]
pub struct RunningStats<T: Float = f32> {
    /// `running_mean`, per channel.
    pub mean: Vec<T>,
    /// `running_var` (unbiased), per channel.
    pub var: Vec<T>,
    /// `num_batches_tracked`.
    pub num_batches_tracked: i64,
}

impl<T: Float> RunningStats<T> {
    /// PyTorch's initial state: mean 0, variance 1.
    pub fn new(channels: usize) -> Self {
        RunningStats {
            mean: vec![T::ZERO; channels],
            var: vec![T::ONE; channels],
            num_batches_tracked: 0,
        }
    }

    /// All zeros (how the MAML++ authors' code starts its per-step statistics).
    pub fn zeros(channels: usize) -> Self {
        RunningStats {
            mean: vec![T::ZERO; channels],
            var: vec![T::ZERO; channels],
            num_batches_tracked: 0,
        }
    }

    /// Momentum update from one batch: `r = (1 - m) r + m s`, with the unbiased batch variance.
    pub fn update(&mut self, batch: &crate::ops::nn::BatchStats<T>, momentum: f64) {
        let m = T::from_f64(momentum);
        let keep = T::ONE - m;
        let n = batch.count as f64;
        let unbias = T::from_f64(if n > 1.0 { n / (n - 1.0) } else { 1.0 });
        for (r, &b) in self.mean.iter_mut().zip(&batch.mean) {
            *r = keep * *r + m * b;
        }
        for (r, &b) in self.var.iter_mut().zip(&batch.var) {
            *r = keep * *r + m * b * unbias;
        }
        self.num_batches_tracked += 1;
    }
}

/// Running statistics of every batch-norm layer, by layer name (`layer1.0.bn1`, `up1.conv.1`).
///
/// Kept outside the parameters so a learner can hold several sets (MAML++'s per-step BNRS).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BnState<T: Float = f32> {
    /// Statistics per layer name.
    pub layers: BTreeMap<String, RunningStats<T>>,
}

impl<T: Float> BnState<T> {
    /// The statistics of layer `name`, or an error naming it.
    pub fn get(&self, name: &str) -> Result<&RunningStats<T>> {
        self.layers.get(name).ok_or_else(|| {
            Error::Invalid(format!(
                "missing running statistics for batch-norm layer `{name}`"
            ))
        })
    }

    /// The same values in another element type.
    pub fn cast<U: Float>(&self) -> BnState<U> {
        BnState {
            layers: self
                .layers
                .iter()
                .map(|(k, s)| {
                    let c = |v: &Vec<T>| v.iter().map(|x| U::from_f64(x.to_f64())).collect();
                    (
                        k.clone(),
                        RunningStats {
                            mean: c(&s.mean),
                            var: c(&s.var),
                            num_batches_tracked: s.num_batches_tracked,
                        },
                    )
                })
                .collect(),
        }
    }
}

/// How batch norm behaves in a forward pass.
pub enum BnMode<'a, T: Float = f32> {
    /// Normalise with batch statistics; if a state is given, update its running statistics
    /// (momentum 0.1, unbiased variance).
    Train(Option<&'a mut BnState<T>>),
    /// Normalise with the given running statistics.
    Eval(&'a BnState<T>),
}
