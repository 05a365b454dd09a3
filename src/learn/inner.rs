//! MAML's inner loop: adapt on the support set with per-layer, per-step learning rates (LSLR),
//! and collect the query loss after each step (for MSL). Second order differentiates through
//! the inner gradients (`create_graph`); first order treats them as constants.

use crate::autograd::{grad, GradOptions};
use crate::error::{Error, Result};
use crate::model::{kl_div_batchmean, BnMode, BnState, KeypointNet, ParamMap};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use std::collections::BTreeMap;

/// Support and query images with their target heatmaps.
pub struct Episode<'a, T: Float> {
    /// Support images `[k, 3, h, w]`.
    pub support_x: &'a Tensor<T>,
    /// Support targets `[k, 3, h/4, w/4]`.
    pub support_t: &'a Tensor<T>,
    /// Query images.
    pub query_x: &'a Tensor<T>,
    /// Query targets.
    pub query_t: &'a Tensor<T>,
}

/// How the inner loop runs.
pub struct InnerLoop<'a> {
    /// Number of inner steps N.
    pub steps: usize,
    /// Differentiate through the inner gradients (second-order MAML) or not (first order).
    pub second_order: bool,
    /// Which parameters adapt (all for MAML, `head.*` for ANIL).
    pub adapt: &'a dyn Fn(&str) -> bool,
}

/// Which batch-norm running statistics the passes of an inner loop update (they always
/// normalise with batch statistics while training).
pub enum BnTrack<'a, T: Float> {
    /// None: every pass normalises with batch statistics and updates nothing.
    Nothing,
    /// MAML++ BNRS: the support pass of step s updates `per_step[s]`; the last step's query pass
    /// updates `query` (the model's own statistics, which test-time predictions use).
    PerStep {
        /// One set per inner step.
        per_step: &'a mut [BnState<T>],
        /// The model's own statistics, updated by the last query pass.
        query: Option<&'a mut BnState<T>>,
    },
    /// Without BNRS: every support pass and the last query pass update the model's own set.
    Shared(&'a mut BnState<T>),
}

/// The result of one inner loop.
pub struct Adapted<T: Float> {
    /// The query loss after each inner step, `query_losses[s]` with the weights after step s+1.
    pub query_losses: Vec<Tensor<T>>,
    /// The adapted (fast) weights after the last step.
    pub fast: ParamMap<T>,
}

impl InnerLoop<'_> {
    /// Adapts `params` on the episode's support set with learning rates `lrs[name][step]`.
    ///
    /// `per_step_bn`, when given (MAML++ BNRS), holds one set of running statistics per step:
    /// the support pass of step s updates set s. Query passes use batch statistics.
    /// With `query_every_step` false only the last step's query loss is computed.
    pub fn run<T: Float>(
        &self,
        net: &KeypointNet,
        params: &ParamMap<T>,
        lrs: &BTreeMap<String, Tensor<T>>,
        ep: &Episode<'_, T>,
        per_step_bn: Option<&mut [BnState<T>]>,
        query_every_step: bool,
    ) -> Result<Adapted<T>> {
        let track = match per_step_bn {
            Some(per_step) => BnTrack::PerStep {
                per_step,
                query: None,
            },
            None => BnTrack::Nothing,
        };
        self.run_tracked(net, params, lrs, ep, track, query_every_step)
    }

    /// [`InnerLoop::run`] with the running statistics that each pass updates given by `track`.
    pub fn run_tracked<T: Float>(
        &self,
        net: &KeypointNet,
        params: &ParamMap<T>,
        lrs: &BTreeMap<String, Tensor<T>>,
        ep: &Episode<'_, T>,
        mut track: BnTrack<'_, T>,
        query_every_step: bool,
    ) -> Result<Adapted<T>> {
        if let BnTrack::PerStep { per_step, .. } = &track {
            if per_step.len() < self.steps {
                return Err(Error::Invalid(format!(
                    "{} per-step BN states for {} steps",
                    per_step.len(),
                    self.steps
                )));
            }
        }
        let names: Vec<String> = params
            .names()
            .into_iter()
            .filter(|n| (self.adapt)(n))
            .collect();
        if names.is_empty() {
            return Err(Error::Invalid("the inner loop adapts no parameter".into()));
        }
        let mut fast = params.clone();
        let mut query_losses = Vec::with_capacity(self.steps);
        for s in 0..self.steps {
            let bn = match &mut track {
                BnTrack::Nothing => BnMode::Train(None),
                BnTrack::PerStep { per_step, .. } => BnMode::Train(Some(&mut per_step[s])),
                BnTrack::Shared(b) => BnMode::Train(Some(&mut **b)),
            };
            let ls = kl_div_batchmean(&net.forward(&fast, ep.support_x, bn)?, ep.support_t)?;
            if !ls.all_finite() {
                return Err(Error::Numeric(format!(
                    "support loss is {} at inner step {s}",
                    ls.item()?
                )));
            }
            let xs: Vec<Tensor<T>> = names
                .iter()
                .map(|n| fast.get(n).cloned())
                .collect::<Result<_>>()?;
            let gs = grad(
                &[ls],
                &xs,
                GradOptions {
                    create_graph: self.second_order,
                    allow_unused: true,
                    grad_outputs: None,
                    // First order: the support graph is not needed after this gradient.
                    release_graph: true,
                },
            )?;
            for ((n, x), g) in names.iter().zip(&xs).zip(gs) {
                let Some(g) = g else { continue };
                if !g.all_finite() {
                    return Err(Error::Numeric(format!(
                        "the inner gradient of `{n}` is not finite at inner step {s}"
                    )));
                }
                let lr = lrs
                    .get(n)
                    .ok_or_else(|| Error::Invalid(format!("no inner learning rate for `{n}`")))?
                    .narrow(0, s, 1)?;
                fast.insert(n.clone(), x.sub_scaled(&g, &lr)?);
            }
            // The previous fast weights' buffers go now: the graph recomputes them.
            drop(xs);
            let last = s + 1 == self.steps;
            if query_every_step || last {
                let bn = match &mut track {
                    BnTrack::PerStep { query: Some(q), .. } if last => {
                        BnMode::Train(Some(&mut **q))
                    }
                    BnTrack::Shared(b) if last => BnMode::Train(Some(&mut **b)),
                    _ => BnMode::Train(None),
                };
                let lq = kl_div_batchmean(&net.forward(&fast, ep.query_x, bn)?, ep.query_t)?;
                if !lq.all_finite() {
                    return Err(Error::Numeric(format!(
                        "query loss is {} after inner step {s}",
                        lq.item()?
                    )));
                }
                query_losses.push(lq);
            }
        }
        Ok(Adapted { query_losses, fast })
    }
}
