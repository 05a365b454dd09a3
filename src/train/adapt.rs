//! Test-time procedures: adapt a trained model on k labelled images of a day (the method's own
//! inner loop with its learned rates and per-step statistics, plain SGD fine-tuning, or
//! nothing), then measure the loss and the keypoint metric on other images.

use super::config::TestBn;
use super::state::RunState;
use crate::autograd::{grad, set_grad_enabled, GradOptions};
use crate::data::{HeatmapKind, ImageCache, ImageRef};
use crate::error::{Error, Result};
use crate::model::keypoint_net::BN_MOMENTUM;
use crate::model::{keypoint_l1_per_image, kl_div_batchmean, BnMode, BnState, ParamMap};
use crate::tensor::Tensor;

/// How a model adapts to a new day before it predicts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Adaptation {
    /// No adaptation (non-MAML "w/o finetune").
    None,
    /// Plain SGD on every parameter for `steps` steps at `lr`, batch norm in training mode
    /// (non-MAML "finetune", as a PyTorch `model.train()` loop would run it).
    Sgd {
        /// Learning rate.
        lr: f64,
        /// Steps.
        steps: usize,
    },
    /// The MAML family's inner loop: the learned (or fixed) per-step rates on the adapted
    /// parameters, first order (no graph is kept at test time); batch norm as the recipe's
    /// `test_bn` says ([`crate::train::config::TestBn`]).
    Learned,
}

/// A model ready to predict: weights and the running statistics it normalises with.
#[derive(Clone, Debug)]
pub struct AdaptedModel {
    /// Weights after adaptation.
    pub params: ParamMap<f32>,
    /// Running statistics for eval-mode predictions.
    pub bn: BnState<f32>,
}

/// Adapts `state`'s model on support images `x [k, 3, h, w]` with targets `t`.
pub fn adapt(
    state: &RunState,
    how: Adaptation,
    x: &Tensor<f32>,
    t: &Tensor<f32>,
) -> Result<AdaptedModel> {
    // Its steps need gradients whatever the calling thread's grad mode: a rayon worker that
    // takes this job while inside another caller's no-grad section has recording off.
    let _grad = set_grad_enabled(true);
    let net = &state.net;
    let mut fast = state.params.leaves();
    let mut bn = state.bn.clone();
    match how {
        Adaptation::None => {}
        Adaptation::Sgd { lr, steps } => {
            let names = fast.names();
            for s in 0..steps {
                let loss =
                    kl_div_batchmean(&net.forward(&fast, x, BnMode::Train(Some(&mut bn)))?, t)?;
                step(&mut fast, &names, |_| Ok(lr as f32), s, &loss)?;
            }
        }
        Adaptation::Learned => {
            let names: Vec<String> = fast
                .names()
                .into_iter()
                .filter(|n| state.lrs.contains_key(n))
                .collect();
            if names.is_empty() {
                return Err(Error::Invalid(
                    "this checkpoint has no inner learning rates: it was not meta-trained".into(),
                ));
            }
            let running = state.config.test_bn == TestBn::Running;
            for s in 0..state.config.steps {
                let mode = match (running, state.step_bn.get(s)) {
                    (false, _) => BnMode::Train(None),
                    (true, Some(b)) => BnMode::Eval(b),
                    (true, None) => BnMode::Eval(&state.bn),
                };
                let loss = kl_div_batchmean(&net.forward(&fast, x, mode)?, t)?;
                let lr_of = |n: &str| -> Result<f32> { state.lrs[n].get(&[s]) };
                step(&mut fast, &names, lr_of, s, &loss)?;
            }
            if !running {
                bn = recalibrate(state, &fast, x)?;
            }
        }
    }
    Ok(AdaptedModel { params: fast, bn })
}

/// Running statistics re-estimated on `x` by `params`: one training-mode pass from zeroed
/// statistics moves them by the momentum, so dividing by it gives the batch's own statistics.
pub fn recalibrate(
    state: &RunState,
    params: &ParamMap<f32>,
    x: &Tensor<f32>,
) -> Result<BnState<f32>> {
    let mut bn = state.bn.clone();
    for r in bn.layers.values_mut() {
        r.mean.iter_mut().for_each(|v| *v = 0.0);
        r.var.iter_mut().for_each(|v| *v = 0.0);
    }
    crate::no_grad(|| state.net.forward(params, x, BnMode::Train(Some(&mut bn))))?;
    let scale = (1.0 / BN_MOMENTUM) as f32;
    for r in bn.layers.values_mut() {
        r.mean.iter_mut().for_each(|v| *v *= scale);
        r.var.iter_mut().for_each(|v| *v *= scale);
        r.num_batches_tracked -= 1;
    }
    Ok(bn)
}

/// One gradient step `x - lr * d loss / dx` on `names`, refusing non-finite losses or results.
fn step(
    fast: &mut ParamMap<f32>,
    names: &[String],
    lr_of: impl Fn(&str) -> Result<f32>,
    s: usize,
    loss: &Tensor<f32>,
) -> Result<()> {
    if !loss.all_finite() {
        return Err(Error::Numeric(format!(
            "adaptation loss is {} at step {s}",
            loss.item()?
        )));
    }
    let xs: Vec<Tensor<f32>> = names
        .iter()
        .map(|n| fast.get(n).cloned())
        .collect::<Result<_>>()?;
    let gs = grad(
        &[loss.clone()],
        &xs,
        GradOptions {
            allow_unused: true,
            ..Default::default()
        },
    )?;
    if gs.iter().all(Option::is_none) {
        return Err(Error::Invalid(format!(
            "adaptation step {s}: no gradient reached the adapted weights"
        )));
    }
    for ((n, x), g) in names.iter().zip(&xs).zip(gs) {
        let Some(g) = g else { continue };
        let lr = lr_of(n)?;
        let nx = crate::no_grad(|| x.sub(&g.mul_scalar(lr)?))?;
        if !nx.all_finite() {
            return Err(Error::Numeric(format!(
                "`{n}` is not finite after adaptation step {s}"
            )));
        }
        fast.insert(n.clone(), nx.requires_grad_());
    }
    Ok(())
}

/// Sums over measured images: loss (KL, per image), metric (keypoint L1) and the count.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Measured {
    /// Sum over images of the KL loss.
    pub loss_sum: f64,
    /// Sum over images of the keypoint L1 metric (heatmap pixels).
    pub metric_sum: f64,
    /// Images measured.
    pub images: usize,
}

impl Measured {
    /// Mean loss per image.
    pub fn loss(&self) -> f64 {
        self.loss_sum / self.images.max(1) as f64
    }

    /// Mean metric per image.
    pub fn metric(&self) -> f64 {
        self.metric_sum / self.images.max(1) as f64
    }

    /// Adds another day's sums (days weighted by their image counts).
    pub fn add(&mut self, o: &Measured) {
        self.loss_sum += o.loss_sum;
        self.metric_sum += o.metric_sum;
        self.images += o.images;
    }
}

/// Images per forward pass when measuring.
const MEASURE_CHUNK: usize = 8;

/// Predicts `refs` with `model` in eval mode (no graph) and sums the loss and metric.
pub fn measure(
    state: &RunState,
    model: &AdaptedModel,
    cache: &ImageCache,
    refs: &[ImageRef],
) -> Result<Measured> {
    let mut out = Measured::default();
    for chunk in refs.chunks(MEASURE_CHUNK) {
        let (x, t) = batch_tensors(cache, chunk, state.config.sigma)?;
        let logits = crate::no_grad(|| {
            state
                .net
                .forward(&model.params, &x, BnMode::Eval(&model.bn))
        })?;
        let loss = kl_div_batchmean(&logits, &t)?.item()? as f64;
        if !loss.is_finite() {
            return Err(Error::Numeric(format!("prediction loss is {loss}")));
        }
        out.loss_sum += loss * chunk.len() as f64;
        out.metric_sum += keypoint_l1_per_image(&logits, &t)?.iter().sum::<f64>();
        out.images += chunk.len();
    }
    Ok(out)
}

/// Images and target heatmaps of `refs` as tensors `[b, 3, h, w]` and `[b, 3, h/4, w/4]`.
pub fn batch_tensors(
    cache: &ImageCache,
    refs: &[ImageRef],
    sigma: f64,
) -> Result<(Tensor<f32>, Tensor<f32>)> {
    let b = cache
        .batch_sigma(refs, HeatmapKind::Softmax, sigma as f32)
        .map_err(|e| Error::Invalid(e.to_string()))?;
    Ok((
        Tensor::from_ndarray(&b.images),
        Tensor::from_ndarray(&b.targets),
    ))
}
