//! What a run keeps: the model (weights, BN running statistics), the learner's state (LSLR
//! rates, BNRS per-step statistics, Adam's moments), the recipe and the counters, and how it
//! is written to and read from a checkpoint (safetensors, atomically).
//!
//! Checkpoint layout, beside the model's torchvision-named tensors:
//! - `learner.lslr.<param>`: the `[steps]` inner rates of each adapted parameter;
//! - `learner.bnrs.<step>.<layer>.running_mean` / `.running_var`: per-step statistics;
//! - `learner.adam.m.<name>` / `learner.adam.v.<name>`: Adam's moments (`<name>` is a
//!   parameter or `lslr.<param>`);
//! - metadata `config.<key>` (the [`TrainConfig`]), `episode`, `adam_t`, `best_val`,
//!   `best_episode`, `kind` (`furrow-run`).

use super::config::TrainConfig;
use crate::error::{Error, Result};
use crate::io::weights::{load_checkpoint, save_checkpoint};
use crate::model::{BnState, KeypointNet, ParamMap, RunningStats};
use crate::optim::Adam;
use crate::tensor::Tensor;
use std::collections::BTreeMap;
use std::path::Path;

/// The full state of a training run (f32, as training runs).
#[derive(Clone, Debug)]
pub struct RunState {
    /// The recipe.
    pub config: TrainConfig,
    /// The network.
    pub net: KeypointNet,
    /// The (meta-)learned initial weights.
    pub params: ParamMap<f32>,
    /// The model's own BN running statistics (test-time predictions use them).
    pub bn: BnState<f32>,
    /// Inner learning rates `[steps]` per adapted parameter (LSLR learns them; else all alpha).
    pub lrs: BTreeMap<String, Tensor<f32>>,
    /// BNRS: one set of running statistics per inner step (empty without BNRS).
    pub step_bn: Vec<BnState<f32>>,
    /// The outer optimiser.
    pub adam: Adam<f32>,
    /// Units done: episodes (MAML family) or epochs (non-MAML).
    pub done: usize,
    /// The lowest validation loss so far and when (units done) it was measured.
    pub best: Option<(f64, usize)>,
}

impl RunState {
    /// A fresh run: weights from `config.seed` (and the encoder file, if given), rates alpha.
    pub fn new(config: &TrainConfig) -> Result<RunState> {
        config.validate()?;
        let net = KeypointNet::try_new(config.width)?;
        config.check_memory()?;
        let (mut params, mut bn) = net.try_init::<f32>(config.seed)?;
        if !config.encoder.is_empty() {
            crate::io::weights::load_torchvision_encoder(
                &config.encoder,
                &net,
                &mut params,
                &mut bn,
            )?;
        }
        let mut lrs = BTreeMap::new();
        if config.method.is_meta() {
            for n in params.names().into_iter().filter(|n| config.adapts(n)) {
                let t = Tensor::full(&[config.steps], config.alpha as f32);
                lrs.insert(n, if config.lslr { t.requires_grad_() } else { t });
            }
        }
        let step_bn = if config.method.is_meta() && config.bnrs {
            (0..config.steps).map(|_| net.fresh_bn_state()).collect()
        } else {
            Vec::new()
        };
        let lr = if config.method.is_meta() {
            config.beta
        } else {
            config.lr
        };
        Ok(RunState {
            config: config.clone(),
            net,
            params,
            bn,
            lrs,
            step_bn,
            adam: Adam::new(lr),
            done: 0,
            best: None,
        })
    }

    /// Writes the state to `path` atomically (a kill at any moment leaves the old file whole).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut extra: BTreeMap<String, Tensor<f32>> = BTreeMap::new();
        for (n, t) in &self.lrs {
            extra.insert(format!("learner.lslr.{n}"), t.detach());
        }
        for (s, st) in self.step_bn.iter().enumerate() {
            for (layer, r) in &st.layers {
                let c = r.mean.len();
                extra.insert(
                    format!("learner.bnrs.{s}.{layer}.running_mean"),
                    Tensor::from_vec(r.mean.clone(), &[c])?,
                );
                extra.insert(
                    format!("learner.bnrs.{s}.{layer}.running_var"),
                    Tensor::from_vec(r.var.clone(), &[c])?,
                );
            }
        }
        for (name, m, v) in self.adam.moments() {
            extra.insert(
                format!("learner.adam.m.{name}"),
                Tensor::from_vec(m.to_vec(), &[m.len()])?,
            );
            extra.insert(
                format!("learner.adam.v.{name}"),
                Tensor::from_vec(v.to_vec(), &[v.len()])?,
            );
        }
        let mut meta = BTreeMap::new();
        meta.insert("kind".to_string(), "furrow-run".to_string());
        for (k, v) in self.config.pairs() {
            meta.insert(format!("config.{k}"), v);
        }
        meta.insert("done".into(), self.done.to_string());
        meta.insert("adam_t".into(), self.adam.t.to_string());
        meta.insert("adam_lr".into(), format!("{:?}", self.adam.lr));
        if let Some((v, e)) = self.best {
            meta.insert("best_val".into(), format!("{v:?}"));
            meta.insert("best_done".into(), e.to_string());
        }
        let detached = self.params.detached();
        save_checkpoint(path, &self.net, &detached, &self.bn, &extra, &meta)
    }

    /// Reads a run checkpoint written by [`RunState::save`], strictly: a plain weights file, a
    /// file of another width, or a missing learner tensor is an error naming the file.
    pub fn load(path: &Path) -> Result<RunState> {
        let fmt = |msg: String| Error::Format {
            path: path.to_path_buf(),
            msg,
        };
        let header = crate::io::safetensors_file::TensorFile::read(path)?;
        if header.metadata.get("kind").map(String::as_str) != Some("furrow-run") {
            return Err(fmt(
                "not a furrow training checkpoint (no `kind = furrow-run` metadata): \
                 a plain weights file cannot be resumed or evaluated with its recipe"
                    .into(),
            ));
        }
        let mut config = TrainConfig::paper(crate::train::Method::parse(
            header
                .metadata
                .get("config.method")
                .ok_or_else(|| fmt("metadata `config.method` is missing".into()))?,
        )?);
        for (k, v) in &header.metadata {
            if let Some(key) = k.strip_prefix("config.") {
                config
                    .set(key, v)
                    .map_err(|e| fmt(format!("recipe metadata: {e}")))?;
            }
        }
        config
            .validate()
            .map_err(|e| fmt(format!("recipe metadata: {e}")))?;
        drop(header);
        let mut fresh = RunState::new(&TrainConfig {
            encoder: String::new(),
            ..config.clone()
        })?;
        fresh.config = config;
        let ck = load_checkpoint::<f32>(path, &fresh.net, false)?;
        let meta_usize = |k: &str| -> Result<usize> {
            ck.metadata
                .get(k)
                .ok_or_else(|| fmt(format!("metadata `{k}` is missing")))?
                .parse()
                .map_err(|_| fmt(format!("metadata `{k}` is not a number")))
        };
        fresh.params = ck.params.leaves();
        fresh.bn = ck.bn;
        fresh.done = meta_usize("done")?;
        fresh.adam.t = meta_usize("adam_t")? as u64;
        let mut extra = ck.extra;
        let mut take = |name: String, shape: &[usize]| -> Result<Tensor<f32>> {
            let t = extra
                .remove(&name)
                .ok_or_else(|| fmt(format!("tensor `{name}` is missing")))?;
            if t.shape() != shape {
                return Err(fmt(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.shape()
                )));
            }
            Ok(t)
        };
        let lslr = fresh.config.lslr;
        for (n, t) in fresh.lrs.iter_mut() {
            let v = take(format!("learner.lslr.{n}"), &[fresh.config.steps])?;
            *t = if lslr { v.requires_grad_() } else { v };
        }
        for (s, st) in fresh.step_bn.iter_mut().enumerate() {
            for (layer, r) in st.layers.iter_mut() {
                let c = r.mean.len();
                let mean = take(format!("learner.bnrs.{s}.{layer}.running_mean"), &[c])?;
                let var = take(format!("learner.bnrs.{s}.{layer}.running_var"), &[c])?;
                *r = RunningStats {
                    mean: mean.to_vec(),
                    var: var.to_vec(),
                    num_batches_tracked: 0,
                };
            }
        }
        let adam_names: Vec<String> = extra
            .keys()
            .filter_map(|k| k.strip_prefix("learner.adam.m.").map(str::to_string))
            .collect();
        for name in adam_names {
            let m = extra.remove(&format!("learner.adam.m.{name}")).unwrap();
            let v = extra
                .remove(&format!("learner.adam.v.{name}"))
                .ok_or_else(|| fmt(format!("tensor `learner.adam.v.{name}` is missing")))?;
            fresh.adam.set_moments(&name, m.to_vec(), v.to_vec())?;
        }
        if let Some(k) = extra.keys().next() {
            return Err(fmt(format!("unexpected learner tensor `{k}`")));
        }
        if let (Some(v), Some(e)) = (ck.metadata.get("best_val"), ck.metadata.get("best_done")) {
            let v: f64 = v
                .parse()
                .map_err(|_| fmt("metadata `best_val` is not a number".into()))?;
            let e: usize = e
                .parse()
                .map_err(|_| fmt("metadata `best_done` is not a number".into()))?;
            fresh.best = Some((v, e));
        }
        Ok(fresh)
    }

    /// All values finite (weights, statistics, rates)? Names the first tensor that is not.
    pub fn check_finite(&self) -> Result<()> {
        for (n, t) in self.params.tensors.iter().chain(&self.lrs) {
            if !t.all_finite() {
                return Err(Error::Numeric(format!("`{n}` is not finite")));
            }
        }
        Ok(())
    }
}
