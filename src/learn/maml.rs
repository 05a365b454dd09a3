//! The MAML / MAML++ meta-gradient over a meta-batch of tasks, and MAML++'s schedules
//! (MSL weights, derivative-order annealing, cosine annealing of the outer learning rate).

use super::inner::{BnTrack, Episode, InnerLoop};
use crate::autograd::{grad, GradOptions};
use crate::error::{Error, Result};
use crate::model::{BnState, KeypointNet, ParamMap};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use std::collections::BTreeMap;

/// The meta-gradient of one meta-batch.
pub struct MetaGrads<T: Float> {
    /// The meta-loss, summed over tasks: `sum_tasks sum_s w_s * L_query(theta_{s+1})`.
    pub loss: f64,
    /// Query loss after each inner step, summed over tasks.
    pub query_losses: Vec<f64>,
    /// d loss / d initial weights, by parameter name.
    pub params: BTreeMap<String, Tensor<T>>,
    /// d loss / d learned inner learning rates (LSLR), by parameter name.
    pub lrs: BTreeMap<String, Tensor<T>>,
}

/// MSL, multi-step loss weights for `steps` inner steps at `episode` of `msl_episodes`
/// (MAML++'s code): earlier steps decay to `0.03 / N`, the last grows to take the rest; after
/// `msl_episodes` only the last step counts.
pub fn msl_weights(steps: usize, episode: usize, msl_episodes: usize) -> Vec<f64> {
    let n = steps as f64;
    if steps == 0 {
        return vec![];
    }
    let mut w = vec![0.0; steps];
    if msl_episodes == 0 || episode >= msl_episodes {
        w[steps - 1] = 1.0;
        return w;
    }
    let (e, big_e) = (episode as f64, msl_episodes as f64);
    for wi in w.iter_mut().take(steps - 1) {
        *wi = (1.0 / n - e / (n * big_e)).max(0.03 / n);
    }
    w[steps - 1] = (1.0 / n + e * (n - 1.0) / (n * big_e)).min(1.0 - (n - 1.0) * 0.03 / n);
    w
}

/// DA, derivative-order annealing: first order for the first `first_order_fraction` of the
/// episodes, second order after.
pub fn second_order_at(episode: usize, episodes: usize, first_order_fraction: f64) -> bool {
    (episode as f64) >= first_order_fraction * episodes as f64
}

/// CA, cosine annealing of the outer learning rate from `beta` to `beta_min` over `episodes`.
pub fn cosine_lr(beta: f64, beta_min: f64, episode: usize, episodes: usize) -> f64 {
    let t = (episode as f64 / episodes.max(1) as f64).min(1.0);
    beta_min + 0.5 * (beta - beta_min) * (1.0 + (std::f64::consts::PI * t).cos())
}

/// The meta-gradient of `tasks` (summed over tasks, as the MetaCropFollow authors' code does).
///
/// Each task's graph is built, differentiated and dropped before the next, so memory holds one
/// task at a time. `msl[s]` weighs the query loss after step s; `per_step_bn` (BNRS) is passed
/// to every task's inner loop.
#[allow(clippy::too_many_arguments)]
pub fn meta_gradient<T: Float>(
    net: &KeypointNet,
    params: &ParamMap<T>,
    lrs: &BTreeMap<String, Tensor<T>>,
    tasks: &[Episode<'_, T>],
    inner: &InnerLoop<'_>,
    msl: &[f64],
    per_step_bn: Option<&mut [BnState<T>]>,
) -> Result<MetaGrads<T>> {
    meta_gradient_tracked(net, params, lrs, tasks, inner, msl, per_step_bn, None)
}

/// [`meta_gradient`] that also keeps the model's own running statistics (`model_bn`): with
/// `per_step_bn` (BNRS) the last query pass of each task updates them, without it every
/// support pass and the last query pass do (see [`BnTrack`]).
#[allow(clippy::too_many_arguments)]
pub fn meta_gradient_tracked<T: Float>(
    net: &KeypointNet,
    params: &ParamMap<T>,
    lrs: &BTreeMap<String, Tensor<T>>,
    tasks: &[Episode<'_, T>],
    inner: &InnerLoop<'_>,
    msl: &[f64],
    mut per_step_bn: Option<&mut [BnState<T>]>,
    mut model_bn: Option<&mut BnState<T>>,
) -> Result<MetaGrads<T>> {
    // Gradients whatever the calling thread's grad mode: a rayon worker inside another
    // caller's no-grad section has recording off.
    let _grad = crate::autograd::set_grad_enabled(true);
    if msl.len() != inner.steps {
        return Err(Error::Invalid(format!(
            "{} MSL weights for {} inner steps",
            msl.len(),
            inner.steps
        )));
    }
    let names = params.names();
    let adapted: Vec<String> = names.iter().filter(|n| (inner.adapt)(n)).cloned().collect();
    let mut wrt: Vec<Tensor<T>> = names
        .iter()
        .map(|n| params.get(n).cloned())
        .collect::<Result<_>>()?;
    let mut learned = Vec::with_capacity(adapted.len());
    for n in &adapted {
        let lr = lrs
            .get(n)
            .ok_or_else(|| Error::Invalid(format!("no inner learning rate for `{n}`")))?;
        // Fixed rates (no LSLR, plain MAML) are constants: no meta-gradient for them.
        if lr.requires_grad() {
            wrt.push(lr.clone());
            learned.push(n.clone());
        }
    }
    let mut out = MetaGrads {
        loss: 0.0,
        query_losses: vec![0.0; inner.steps],
        params: BTreeMap::new(),
        lrs: BTreeMap::new(),
    };
    for (task, ep) in tasks.iter().enumerate() {
        let track = match (per_step_bn.as_deref_mut(), model_bn.as_deref_mut()) {
            (Some(per_step), query) => BnTrack::PerStep { per_step, query },
            (None, Some(b)) => BnTrack::Shared(b),
            (None, None) => BnTrack::Nothing,
        };
        // The fast weights are dropped here: the graph keeps what the meta-gradient needs.
        let query_losses = inner
            .run_tracked(net, params, lrs, ep, track, true)
            .map_err(|e| in_task(e, task))?
            .query_losses;
        let mut loss: Option<Tensor<T>> = None;
        for (s, q) in query_losses.iter().enumerate() {
            out.query_losses[s] += q.item()?.to_f64();
            if msl[s] != 0.0 {
                let term = q.mul_scalar(T::from_f64(msl[s]))?;
                loss = Some(match loss {
                    Some(l) => l.add(&term)?,
                    None => term,
                });
            }
        }
        let loss = loss.ok_or_else(|| Error::Invalid("every MSL weight is zero".into()))?;
        let lv = loss.item()?.to_f64();
        if !lv.is_finite() {
            return Err(Error::Numeric(format!("task {task}: meta-loss is {lv}")));
        }
        out.loss += lv;
        if std::env::var_os("FURROW_CENSUS").is_some() {
            let rows = crate::autograd::graph_census(std::slice::from_ref(&loss));
            let total: usize = rows.iter().map(|r| r.bytes).sum();
            eprintln!(
                "graph census before the outer backward: {:.1} MiB in graph, {:.1} MiB live, peak {:.1} MiB",
                total as f64 / 1048576.0,
                crate::tensor::live_buffers().1 as f64 / 1048576.0,
                crate::tensor::peak_live_bytes() as f64 / 1048576.0
            );
            for r in rows.iter().take(25) {
                eprintln!(
                    "  {:<28} {:>6} {:>9.1} MiB",
                    r.op,
                    r.buffers,
                    r.bytes as f64 / 1048576.0
                );
            }
        }
        drop(query_losses);
        let gs = grad(
            &[loss],
            &wrt,
            GradOptions {
                allow_unused: true,
                release_graph: true,
                ..Default::default()
            },
        )?;
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            let (map, name) = if i < names.len() {
                (&mut out.params, &names[i])
            } else {
                (&mut out.lrs, &learned[i - names.len()])
            };
            let v = match map.remove(name) {
                Some(prev) => prev.add(&g)?,
                None => g,
            };
            map.insert(name.clone(), v);
        }
        if std::env::var_os("FURROW_CENSUS").is_some() {
            eprintln!(
                "after the outer backward: peak {:.1} MiB live",
                crate::tensor::peak_live_bytes() as f64 / 1048576.0
            );
        }
    }
    Ok(out)
}

/// Prefixes a numeric error with the task it happened in.
fn in_task(e: Error, task: usize) -> Error {
    match e {
        Error::Numeric(m) => Error::Numeric(format!("task {task}: {m}")),
        e => e,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn msl_weights_follow_maml_plus_plus() {
        let w0 = msl_weights(3, 0, 100);
        assert!(w0.iter().all(|&w| (w - 1.0 / 3.0).abs() < 1e-12));
        let w = msl_weights(3, 50, 100);
        assert!((w[0] - (1.0 / 3.0 - 50.0 / 300.0)).abs() < 1e-12);
        assert!((w[2] - (1.0 / 3.0 + 50.0 * 2.0 / 300.0)).abs() < 1e-12);
        let late = msl_weights(3, 99, 100);
        assert!((late[0] - 0.01).abs() < 1e-12 && (late[2] - (1.0 - 2.0 * 0.01)).abs() < 1e-12);
        assert_eq!(msl_weights(3, 100, 100), vec![0.0, 0.0, 1.0]);
    }

    #[test]
    fn schedules() {
        assert!(!second_order_at(29, 100, 0.3) && second_order_at(30, 100, 0.3));
        assert!((cosine_lr(1e-3, 1e-5, 0, 100) - 1e-3).abs() < 1e-15);
        assert!((cosine_lr(1e-3, 1e-5, 100, 100) - 1e-5).abs() < 1e-15);
        assert!((cosine_lr(1e-3, 1e-5, 50, 100) - (1e-5 + 0.5 * (1e-3 - 1e-5))).abs() < 1e-15);
    }
}
