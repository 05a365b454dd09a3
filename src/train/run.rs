//! The training loop: episodes of tasks (MAML, MAML++, ANIL++) or epochs of mini-batches
//! (non-MAML), validation on the split's own season, atomic checkpoints (`last`, `best`),
//! `metrics.csv`, and the NaN guard.
//!
//! Every random choice of episode `e` comes from a generator seeded by (seed, e), so a run
//! resumed from a checkpoint at episode e draws what an uninterrupted run draws.

use super::adapt::{adapt, batch_tensors, measure, Adaptation, Measured};
use super::config::{Method, TaskReduction};
use super::data::RunData;
use super::dist::{
    apply_bn_terms, gather_f64, owns, sum_grads, zeroed, Alone, Collective, Parallel,
};
use super::state::RunState;
use crate::autograd::{grad, GradOptions};
use crate::data::sampler::mix;
use crate::data::{BatchSampler, ImageRef, TaskSampler};
use crate::error::{Error, Result};
use crate::learn::{
    cosine_lr, meta_gradient_tracked, msl_weights, second_order_at, Episode, InnerLoop, MetaGrads,
};
use crate::model::{kl_div_batchmean, BnMode, BnState};
use crate::tensor::Tensor;
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Salts that keep the generators of training, validation and evaluation apart.
const TRAIN_SALT: u64 = 0x7472_6169_6e00_0001;
const VAL_SALT: u64 = 0x7661_6c00_0000_0002;

/// One row of `metrics.csv`.
#[derive(Clone, Debug, Default)]
pub struct MetricsRow {
    /// Units done after this row (episodes, or epochs for non-MAML).
    pub unit: usize,
    /// The outer learning rate used.
    pub outer_lr: f64,
    /// The meta-loss (MSL-weighted query losses, reduced over tasks) or the mean batch loss.
    pub loss: f64,
    /// The query loss after each inner step, averaged over tasks.
    pub query_losses: Vec<f64>,
    /// MSL weights used.
    pub msl: Vec<f64>,
    /// Meta-gradient order used (2 or 1; 0 for non-MAML).
    pub order: u8,
    /// Validation loss where a validation ran.
    pub val_loss: Option<f64>,
    /// Validation metric (keypoint L1, heatmap pixels) where a validation ran.
    pub val_metric: Option<f64>,
    /// Cosine between second- and first-order meta-gradients, where probed.
    pub probe_cos: Option<f64>,
    /// Norm of the first-order meta-gradient over the second-order one, where probed.
    pub probe_norm_ratio: Option<f64>,
    /// Seconds since the run (or its resumption) started.
    pub seconds: f64,
    /// Peak resident memory of the process so far, MiB.
    pub peak_rss_mib: Option<f64>,
}

/// The header of `metrics.csv` for `steps` inner steps.
pub fn metrics_header(steps: usize) -> String {
    let mut h = vec!["episode".to_string(), "outer_lr".into(), "loss".into()];
    h.extend((0..steps).map(|s| format!("query_loss_{s}")));
    h.extend((0..steps).map(|s| format!("msl_w{s}")));
    h.extend(
        [
            "order",
            "val_loss",
            "val_metric",
            "probe_cos",
            "probe_norm_ratio",
            "seconds",
            "peak_rss_mib",
        ]
        .map(String::from),
    );
    h.join(",")
}

impl MetricsRow {
    /// The CSV line (empty fields where nothing was measured).
    pub fn csv(&self, steps: usize) -> String {
        let o = |v: Option<f64>| v.map(|x| format!("{x:.6e}")).unwrap_or_default();
        let mut f = vec![
            self.unit.to_string(),
            format!("{:.6e}", self.outer_lr),
            format!("{:.6e}", self.loss),
        ];
        for s in 0..steps {
            f.push(
                self.query_losses
                    .get(s)
                    .map(|v| format!("{v:.6e}"))
                    .unwrap_or_default(),
            );
        }
        for s in 0..steps {
            f.push(
                self.msl
                    .get(s)
                    .map(|v| format!("{v:.4}"))
                    .unwrap_or_default(),
            );
        }
        f.push(self.order.to_string());
        f.push(o(self.val_loss));
        f.push(o(self.val_metric));
        f.push(o(self.probe_cos));
        f.push(o(self.probe_norm_ratio));
        f.push(format!("{:.3}", self.seconds));
        f.push(
            self.peak_rss_mib
                .map(|v| format!("{v:.1}"))
                .unwrap_or_default(),
        );
        f.join(",")
    }
}

/// What the loop tells its caller (a progress bar, log lines).
pub trait Observer {
    /// Progress within the run: `done` of `total` units (fractional inside an epoch).
    fn progress(&mut self, done: f64, total: usize, loss: f64, last_val: Option<f64>);
    /// A finished unit's metrics.
    fn row(&mut self, row: &MetricsRow);
    /// A message worth a line (validation, a new best, a checkpoint).
    fn note(&mut self, msg: &str);
}

/// An observer that says nothing.
pub struct Quiet;

impl Observer for Quiet {
    fn progress(&mut self, _: f64, _: usize, _: f64, _: Option<f64>) {}
    fn row(&mut self, _: &MetricsRow) {}
    fn note(&mut self, _: &str) {}
}

/// The files of a run folder.
#[derive(Clone, Debug)]
pub struct RunFiles {
    /// The folder.
    pub dir: PathBuf,
}

impl RunFiles {
    /// `last.safetensors`: the latest checkpoint.
    pub fn last(&self) -> PathBuf {
        self.dir.join("last.safetensors")
    }
    /// `best.safetensors`: the checkpoint with the lowest in-domain validation loss.
    pub fn best(&self) -> PathBuf {
        self.dir.join("best.safetensors")
    }
    /// `config.txt`: the recipe.
    pub fn config(&self) -> PathBuf {
        self.dir.join("config.txt")
    }
    /// `metrics.csv`.
    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.csv")
    }
}

/// Validates on the split's validation days with the method's own test-time procedure: adapt
/// on k images of each day (drawn with the same seeded generator at every validation), measure
/// on the day's other images; days weighted by their image counts.
pub fn validate(state: &RunState, data: &RunData) -> Result<Measured> {
    validate_on(state, data, &Alone)
}

/// [`validate`] with the days spread over ranks (day i on rank i mod P) and the per-day sums
/// gathered, so every rank gets one process's result, added in the same order.
pub fn validate_on(state: &RunState, data: &RunData, comm: &dyn Collective) -> Result<Measured> {
    let c = &state.config;
    let how = match c.method {
        Method::NonMaml => match c.finetune_lrs.first() {
            Some(&lr) => Adaptation::Sgd { lr, steps: c.steps },
            None => Adaptation::None,
        },
        _ => Adaptation::Learned,
    };
    let mut own = BTreeMap::new();
    for (i, &d) in data.val_days.iter().enumerate() {
        if !owns(comm, i) {
            continue;
        }
        let mut rng = StdRng::seed_from_u64(mix(c.seed ^ VAL_SALT, d as u64));
        let (support, rest) = draw_support(data.index.days[d].images.len(), d, c.k, &mut rng);
        let (x, t) = batch_tensors(&data.cache, &support, c.sigma)?;
        let model = adapt(state, how, &x, &t)?;
        let m = measure(state, &model, &data.cache, &rest)?;
        own.insert(i, vec![m.loss_sum, m.metric_sum, m.images as f64]);
    }
    let days = gather_f64(comm, "validation", data.val_days.len(), 3, &own)?;
    let mut total = Measured::default();
    for v in days {
        total.add(&Measured {
            loss_sum: v[0],
            metric_sum: v[1],
            images: v[2] as usize,
        });
    }
    Ok(total)
}

/// Draws k support images of a day of `n` images; the rest are measured.
pub fn draw_support(
    n: usize,
    day: usize,
    k: usize,
    rng: &mut StdRng,
) -> (Vec<ImageRef>, Vec<ImageRef>) {
    let picked = rand::seq::index::sample(rng, n, k.min(n)).into_vec();
    let support: Vec<ImageRef> = picked
        .iter()
        .map(|&image| ImageRef { day, image })
        .collect();
    let rest = (0..n)
        .filter(|i| !picked.contains(i))
        .map(|image| ImageRef { day, image })
        .collect();
    (support, rest)
}

/// Trains `state` to the end of its recipe, writing checkpoints and metrics into `files.dir`.
///
/// On a NaN or infinite loss or gradient the run stops with an error naming the episode (and
/// the inner step and task where the inner loop found it); the last good checkpoint stays.
pub fn train(
    state: &mut RunState,
    data: &RunData,
    files: &RunFiles,
    obs: &mut dyn Observer,
) -> Result<()> {
    train_on(state, data, files, obs, Parallel::alone())
}

/// [`train`] as one of the ranks of `par`: each rank computes its share of every meta-batch
/// (task i on rank i mod P) or mini-batch, the sums make the Adam step the same on every rank,
/// and rank 0 alone writes the run folder (docs/distributed.md).
pub fn train_on(
    state: &mut RunState,
    data: &RunData,
    files: &RunFiles,
    obs: &mut dyn Observer,
    par: Parallel<'_>,
) -> Result<()> {
    let writer = par.comm.rank() == 0;
    let mut metrics = if writer {
        std::fs::create_dir_all(&files.dir).map_err(|e| Error::Io {
            path: files.dir.clone(),
            source: e,
        })?;
        let config_text = state.config.to_text();
        crate::io::safetensors_file::write_atomic(&files.config(), config_text.as_bytes())?;
        let m = open_metrics(&files.metrics(), state.config.steps, state.done)?;
        if state.done == 0 && !files.last().exists() {
            state.save(&files.last())?;
        }
        Some(m)
    } else {
        None
    };
    let start = Instant::now();
    let mut last_val = state.best.map(|b| b.0);
    let total = state.config.units();
    while state.done < total {
        let unit = state.done;
        let mut row = if state.config.method.is_meta() {
            meta_episode(state, data, obs, last_val, par.comm)
        } else {
            epoch(state, data, obs, last_val, par)
        }
        .map_err(|e| at_unit(e, state.config.method, unit))?;
        state.done += 1;
        let mut checkpoint = None;
        if state.done.is_multiple_of(state.config.val_every) || state.done == total {
            let v = validate_on(state, data, par.comm).map_err(|e| {
                at_unit(
                    Error::Numeric(format!("validation failed: {e}")),
                    state.config.method,
                    unit,
                )
            })?;
            row.val_loss = Some(v.loss());
            row.val_metric = Some(v.metric());
            last_val = Some(v.metric());
            let better = state.best.is_none_or(|(b, _)| v.loss() < b);
            if better {
                state.best = Some((v.loss(), state.done));
            }
            checkpoint = Some((v, better));
        }
        row.seconds = start.elapsed().as_secs_f64();
        row.peak_rss_mib = crate::bench::peak_rss_mib();
        // The row goes out before the checkpoint: a kill between the two leaves a row that a
        // resumed run drops and writes again, never a checkpoint without its row.
        if let Some(metrics) = metrics.as_mut() {
            writeln!(metrics, "{}", row.csv(state.config.steps)).map_err(|e| Error::Io {
                path: files.metrics(),
                source: e,
            })?;
            metrics.flush().map_err(|e| Error::Io {
                path: files.metrics(),
                source: e,
            })?;
        }
        if let Some((v, better)) = checkpoint {
            if writer {
                state.save(&files.last())?;
                if better {
                    state.save(&files.best())?;
                }
            }
            obs.note(&format!(
                "{} {}: validation loss {:.5}, metric {:.3}{}",
                unit_name(state.config.method),
                state.done,
                v.loss(),
                v.metric(),
                if better { " (best so far)" } else { "" }
            ));
        }
        obs.row(&row);
        obs.progress(state.done as f64, total, row.loss, last_val);
    }
    Ok(())
}

/// "episode" or "epoch".
pub fn unit_name(m: Method) -> &'static str {
    if m.is_meta() {
        "episode"
    } else {
        "epoch"
    }
}

fn at_unit(e: Error, m: Method, unit: usize) -> Error {
    match e {
        Error::Numeric(msg) => Error::Numeric(format!(
            "{} {unit}: {msg}; the run stopped, the last good checkpoint is kept",
            unit_name(m)
        )),
        e => e,
    }
}

/// Opens `metrics.csv` for appending, keeping only rows up to `done` (a resumed run rewrites
/// the rows after its checkpoint).
fn open_metrics(path: &Path, steps: usize, done: usize) -> Result<std::fs::File> {
    let io = |e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let header = metrics_header(steps);
    let mut keep = vec![header.clone()];
    if done > 0 {
        if let Ok(text) = std::fs::read_to_string(path) {
            keep.extend(
                text.lines()
                    .skip(1)
                    .filter(|l| {
                        l.split(',')
                            .next()
                            .and_then(|u| u.parse::<usize>().ok())
                            .is_some_and(|u| u <= done)
                    })
                    .map(String::from),
            );
        }
    }
    let mut text = keep.join("\n");
    text.push('\n');
    crate::io::safetensors_file::write_atomic(path, text.as_bytes())?;
    std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .map_err(io)
}

/// One task's support images and targets, then its query images and targets.
pub type TaskTensors = (Tensor<f32>, Tensor<f32>, Tensor<f32>, Tensor<f32>);

/// Draws and assembles the meta-batch of episode `e`.
pub fn episode_tasks(state: &RunState, data: &RunData, e: usize) -> Result<Vec<TaskTensors>> {
    Ok(episode_tasks_on(state, data, e, &Alone)?
        .into_iter()
        .map(|(_, t)| t)
        .collect())
}

/// This rank's tasks of the meta-batch of episode `e`, with their indices in it: every rank
/// draws the whole meta-batch from the (seed, episode) generator and assembles task i where
/// i mod P is its rank, so the ranks' tasks together are the one-process meta-batch.
pub fn episode_tasks_on(
    state: &RunState,
    data: &RunData,
    e: usize,
    comm: &dyn Collective,
) -> Result<Vec<(usize, TaskTensors)>> {
    let c = &state.config;
    let sampler = TaskSampler::new(&data.index, &data.train_days, c.k, c.seed)
        .map_err(|e| Error::Invalid(e.to_string()))?;
    let mut rng = StdRng::seed_from_u64(mix(c.seed ^ TRAIN_SALT, e as u64));
    let mut out = Vec::new();
    for i in 0..c.meta_batch {
        let t = sampler.sample_with(&mut rng);
        if owns(comm, i) {
            let (sx, st) = batch_tensors(&data.cache, &t.support, c.sigma)?;
            let (qx, qt) = batch_tensors(&data.cache, &t.query, c.sigma)?;
            out.push((i, (sx, st, qx, qt)));
        }
    }
    Ok(out)
}

/// MSL weights at episode `e` (last step only without MSL).
pub fn msl_at(state: &RunState, e: usize) -> Vec<f64> {
    let c = &state.config;
    if c.msl {
        let msl_episodes = (c.msl_fraction * c.episodes as f64).round() as usize;
        msl_weights(c.steps, e, msl_episodes)
    } else {
        let mut w = vec![0.0; c.steps];
        w[c.steps - 1] = 1.0;
        w
    }
}

/// The meta-gradient of a meta-batch at an order, reduced over tasks as the recipe says;
/// `track_bn` updates the run's running statistics (off for probes and comparisons).
pub fn meta_grads(
    state: &mut RunState,
    tasks: &[TaskTensors],
    msl: &[f64],
    second_order: bool,
    track_bn: bool,
) -> Result<MetaGrads<f32>> {
    let c = state.config.clone();
    let adapt = |n: &str| c.adapts(n);
    let inner = InnerLoop {
        steps: c.steps,
        second_order,
        adapt: &adapt,
    };
    let eps: Vec<Episode<f32>> = tasks
        .iter()
        .map(|(sx, st, qx, qt)| Episode {
            support_x: sx,
            support_t: st,
            query_x: qx,
            query_t: qt,
        })
        .collect();
    let (mut step_bn, mut bn) = (state.step_bn.clone(), state.bn.clone());
    let per_step = if step_bn.is_empty() {
        None
    } else {
        Some(&mut step_bn[..])
    };
    let mut g = meta_gradient_tracked(
        &state.net,
        &state.params,
        &state.lrs,
        &eps,
        &inner,
        msl,
        per_step,
        Some(&mut bn),
    )?;
    if track_bn {
        state.step_bn = step_bn;
        state.bn = bn;
    }
    if c.task_reduction == TaskReduction::Mean {
        let s = 1.0 / tasks.len() as f32;
        for t in g.params.values_mut().chain(g.lrs.values_mut()) {
            *t = t.mul_scalar(s)?;
        }
        g.loss /= tasks.len() as f64;
    }
    for q in &mut g.query_losses {
        *q /= tasks.len() as f64;
    }
    Ok(g)
}

/// [`meta_grads`] of a meta-batch of `total` tasks spread over ranks: `tasks` are this rank's
/// (index in the meta-batch, tensors). Each rank sums its tasks' meta-gradients (weights and
/// learned rates) and losses, one sum over ranks makes them the meta-batch's on every rank, and
/// with `track_bn` the running statistics take every task's update in task order
/// ([`apply_bn_terms`]). The result equals [`meta_grads`] up to the order of the float32 sums.
#[allow(clippy::too_many_arguments)]
pub fn meta_grads_across(
    state: &mut RunState,
    tasks: &[(usize, TaskTensors)],
    total: usize,
    msl: &[f64],
    second_order: bool,
    track_bn: bool,
    comm: &dyn Collective,
    what: &str,
) -> Result<MetaGrads<f32>> {
    let c = state.config.clone();
    let adapt = |n: &str| c.adapts(n);
    let inner = InnerLoop {
        steps: c.steps,
        second_order,
        adapt: &adapt,
    };
    let mut local: BTreeMap<String, Tensor<f32>> = BTreeMap::new();
    let mut losses = vec![0.0f64; 1 + c.steps];
    let mut terms: BTreeMap<usize, Vec<BnState<f32>>> = BTreeMap::new();
    for (i, (sx, st, qx, qt)) in tasks {
        let ep = [Episode {
            support_x: sx,
            support_t: st,
            query_x: qx,
            query_t: qt,
        }];
        let mut step_bn: Vec<BnState<f32>> = state.step_bn.iter().map(zeroed).collect();
        let mut bn = zeroed(&state.bn);
        let per_step = if step_bn.is_empty() || !track_bn {
            None
        } else {
            Some(&mut step_bn[..])
        };
        let model_bn = if track_bn { Some(&mut bn) } else { None };
        let g = meta_gradient_tracked(
            &state.net,
            &state.params,
            &state.lrs,
            &ep,
            &inner,
            msl,
            per_step,
            model_bn,
        )
        .map_err(|e| match e {
            // The one-task call numbers its task 0; the meta-batch's number is i.
            Error::Numeric(m) => Error::Numeric(match m.strip_prefix("task 0: ") {
                Some(rest) => format!("task {i}: {rest}"),
                None => m,
            }),
            e => e,
        })?;
        losses[0] += g.loss;
        for (l, q) in losses[1..].iter_mut().zip(&g.query_losses) {
            *l += q;
        }
        let named = g
            .params
            .into_iter()
            .chain(g.lrs.into_iter().map(|(k, v)| (format!("lslr.{k}"), v)));
        for (n, t) in named {
            let v = match local.remove(&n) {
                Some(prev) => prev.add(&t)?,
                None => t,
            };
            local.insert(n, v);
        }
        step_bn.push(bn);
        terms.insert(*i, step_bn);
    }
    let mut shapes: Vec<(String, Vec<usize>)> = state
        .params
        .names()
        .into_iter()
        .map(|n| {
            let s = state.params.get(&n).map(|t| t.shape().to_vec());
            s.map(|s| (n, s))
        })
        .collect::<Result<_>>()?;
    for (n, t) in &state.lrs {
        if t.requires_grad() {
            shapes.push((format!("lslr.{n}"), t.shape().to_vec()));
        }
    }
    let summed = sum_grads(comm, what, &shapes, local)?;
    comm.sum_f64(what, &mut losses)?;
    if track_bn {
        let RunState { step_bn, bn, .. } = state;
        let mut sets: Vec<&mut BnState<f32>> = step_bn.iter_mut().collect();
        sets.push(bn);
        apply_bn_terms(comm, what, &mut sets, total, &terms, None)?;
    }
    let mut g = MetaGrads {
        loss: losses[0],
        query_losses: losses[1..].to_vec(),
        params: BTreeMap::new(),
        lrs: BTreeMap::new(),
    };
    for (n, t) in summed {
        match n.strip_prefix("lslr.") {
            Some(p) => g.lrs.insert(p.to_string(), t),
            None => g.params.insert(n, t),
        };
    }
    if c.task_reduction == TaskReduction::Mean {
        let s = 1.0 / total as f32;
        for t in g.params.values_mut().chain(g.lrs.values_mut()) {
            *t = t.mul_scalar(s)?;
        }
        g.loss /= total as f64;
    }
    for q in &mut g.query_losses {
        *q /= total as f64;
    }
    Ok(g)
}

/// Cosine similarity and norm ratio (`|a| / |b|`) of two gradient maps over their shared names.
pub fn cosine_and_ratio(
    a: &BTreeMap<String, Tensor<f32>>,
    b: &BTreeMap<String, Tensor<f32>>,
    select: impl Fn(&str) -> bool,
) -> (f64, f64) {
    let (mut dot, mut na, mut nb) = (0.0f64, 0.0f64, 0.0f64);
    for (n, ta) in a.iter().filter(|(n, _)| select(n)) {
        let Some(tb) = b.get(n) else { continue };
        for (x, y) in ta.data().iter().zip(tb.data()) {
            let (x, y) = (*x as f64, *y as f64);
            dot += x * y;
            na += x * x;
            nb += y * y;
        }
    }
    let cos = dot / (na.sqrt() * nb.sqrt()).max(1e-300);
    (cos, na.sqrt() / nb.sqrt().max(1e-300))
}

/// One meta-learning episode: draw the tasks, the meta-gradient, one Adam step.
fn meta_episode(
    state: &mut RunState,
    data: &RunData,
    obs: &mut dyn Observer,
    last_val: Option<f64>,
    comm: &dyn Collective,
) -> Result<MetricsRow> {
    let c = state.config.clone();
    let e = state.done;
    let msl = msl_at(state, e);
    let second = second_order_at(e, c.episodes, c.first_order_fraction);
    // One process keeps the one-process code (bit for bit what it always computed).
    let alone = comm.size() == 1;
    let tasks = episode_tasks_on(state, data, e, comm)?;
    let what = format!("the meta-gradient sum of episode {}", e + 1);
    let grads_at = |state: &mut RunState, second: bool, track: bool| {
        if alone {
            let t: Vec<TaskTensors> = tasks.iter().map(|(_, t)| t.clone()).collect();
            meta_grads(state, &t, &msl, second, track)
        } else {
            meta_grads_across(
                state,
                &tasks,
                c.meta_batch,
                &msl,
                second,
                track,
                comm,
                &what,
            )
        }
    };
    let mut probe = (None, None);
    if c.probe_order_every > 0 && e.is_multiple_of(c.probe_order_every) {
        let g2 = grads_at(state, true, false)?;
        let g1 = grads_at(state, false, false)?;
        let (cos, ratio) = cosine_and_ratio(&g1.params, &g2.params, |_| true);
        probe = (Some(cos), Some(ratio));
    }
    let g = grads_at(state, second, true)?;
    if !g.loss.is_finite() {
        return Err(Error::Numeric(format!("meta-loss is {}", g.loss)));
    }
    let lr = if c.ca {
        cosine_lr(c.beta, c.beta_min, e, c.episodes)
    } else {
        c.beta
    };
    let mut grads = g.params;
    if c.lslr {
        grads.extend(g.lrs.into_iter().map(|(k, v)| (format!("lslr.{k}"), v)));
    }
    outer_step(state, &grads, lr)?;
    obs.progress(e as f64 + 1.0, c.episodes, g.loss, last_val);
    Ok(MetricsRow {
        unit: e + 1,
        outer_lr: lr,
        loss: g.loss,
        query_losses: g.query_losses,
        msl,
        order: if second { 2 } else { 1 },
        probe_cos: probe.0,
        probe_norm_ratio: probe.1,
        ..MetricsRow::default()
    })
}

/// One Adam step on the weights and (under `lslr.`) the inner rates.
fn outer_step(state: &mut RunState, grads: &BTreeMap<String, Tensor<f32>>, lr: f64) -> Result<()> {
    for (n, g) in grads {
        if !g.all_finite() {
            return Err(Error::Numeric(format!(
                "the meta-gradient of `{n}` is not finite"
            )));
        }
    }
    let mut all: BTreeMap<String, Tensor<f32>> = state.params.tensors.clone();
    for (n, t) in &state.lrs {
        all.insert(format!("lslr.{n}"), t.clone());
    }
    state.adam.lr = lr;
    state.adam.step(&mut all, grads)?;
    for (n, t) in all {
        match n.strip_prefix("lslr.") {
            Some(p) => {
                state.lrs.insert(p.to_string(), t);
            }
            None => state.params.insert(n, t),
        }
    }
    Ok(())
}

/// One non-MAML epoch: Adam over shuffled mini-batches of every training image.
fn epoch(
    state: &mut RunState,
    data: &RunData,
    obs: &mut dyn Observer,
    last_val: Option<f64>,
    par: Parallel<'_>,
) -> Result<MetricsRow> {
    // Gradients whatever the calling thread's grad mode (see `train::adapt::adapt`).
    let _grad = crate::autograd::set_grad_enabled(true);
    let c = state.config.clone();
    let comm = par.comm;
    let sampler = BatchSampler::new(&data.index, &data.train_days, c.batch_size, false, c.seed)
        .map_err(|e| Error::Invalid(e.to_string()))?;
    let batches = sampler.epoch(state.done as u64);
    let names = state.params.names();
    let shapes: Vec<(String, Vec<usize>)> = names
        .iter()
        .map(|n| Ok((n.clone(), state.params.get(n)?.shape().to_vec())))
        .collect::<Result<_>>()?;
    // Image j of a batch is in share j mod S; share s on rank s mod P. Each share's loss is
    // weighted by its fraction of the batch, so the summed gradient is the batch's (batch
    // norm aside: it normalises over the share). With S = 1 this is the one-process epoch.
    let shares = par.shares();
    let mut sum = 0.0;
    for (b, refs) in batches.iter().enumerate() {
        let n = refs.len();
        let mut local: BTreeMap<String, Tensor<f32>> = BTreeMap::new();
        let mut lv = [0.0f64];
        let mut terms = BTreeMap::new();
        let mut weights = vec![0.0f32; shares];
        for (s, w) in weights.iter_mut().enumerate() {
            let part: Vec<ImageRef> = refs.iter().skip(s).step_by(shares).copied().collect();
            *w = part.len() as f32 / n as f32;
            if !owns(comm, s) || part.is_empty() {
                continue;
            }
            let (x, t) = batch_tensors(&data.cache, &part, c.sigma)?;
            let mut bn = zeroed(&state.bn);
            let logits = state
                .net
                .forward(&state.params, &x, BnMode::Train(Some(&mut bn)))?;
            terms.insert(s, vec![bn]);
            let mut loss = kl_div_batchmean(&logits, &t)?;
            if shares > 1 {
                loss = loss.mul_scalar(*w)?;
            }
            lv[0] += loss.item()? as f64;
            let xs: Vec<Tensor<f32>> = names
                .iter()
                .map(|n| state.params.get(n).cloned())
                .collect::<Result<_>>()?;
            let gs = grad(
                &[loss],
                &xs,
                GradOptions {
                    allow_unused: true,
                    ..Default::default()
                },
            )?;
            for (n, g) in names.iter().zip(gs) {
                let Some(g) = g else { continue };
                let v = match local.remove(n) {
                    Some(prev) => prev.add(&g)?,
                    None => g,
                };
                local.insert(n.clone(), v);
            }
        }
        let what = format!(
            "the gradient sum of epoch {} batch {}",
            state.done + 1,
            b + 1
        );
        let grads = sum_grads(comm, &what, &shapes, local)?;
        comm.sum_f64(&what, &mut lv)?;
        let lv = lv[0];
        if !lv.is_finite() {
            return Err(Error::Numeric(format!("batch {b}: training loss is {lv}")));
        }
        apply_bn_terms(
            comm,
            &what,
            &mut [&mut state.bn],
            shares,
            &terms,
            Some(&weights),
        )?;
        outer_step(state, &grads, c.lr).map_err(|e| match e {
            Error::Numeric(m) => Error::Numeric(format!("batch {b}: {m}")),
            e => e,
        })?;
        sum += lv;
        obs.progress(
            state.done as f64 + (b + 1) as f64 / batches.len() as f64,
            c.epochs,
            lv,
            last_val,
        );
    }
    Ok(MetricsRow {
        unit: state.done + 1,
        outer_lr: c.lr,
        loss: sum / batches.len().max(1) as f64,
        ..MetricsRow::default()
    })
}
