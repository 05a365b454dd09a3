//! Data parallelism across processes: the ranks of a run ([`Collective`]: its rank, how many,
//! and a sum across them), which work items a rank owns, and the reductions the trainer and
//! the evaluation need (gradient maps, batch-norm running statistics, per-item results).
//!
//! The library knows no transport: `furrow` built with the `mpi` feature implements
//! [`Collective`] on MPI (docs/distributed.md); [`Alone`] is the one-process case, whose sums
//! are the identity. Every rank runs the same code on the same state, draws every random choice
//! itself (the generators are seeded by (seed, episode), not by rank), computes its share of the
//! items (item i belongs to rank i mod P), and the sums make the results whole on every rank.

use crate::error::{Error, Result};
use crate::model::keypoint_net::BN_MOMENTUM;
use crate::model::{BnState, RunningStats};
use crate::tensor::Tensor;
use std::collections::BTreeMap;

/// The ranks of a data-parallel run, as seen from one of them.
pub trait Collective: Sync {
    /// This process's rank, `0..size()`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn size(&self) -> usize;
    /// Sums `buf` elementwise over the ranks, in place, on every rank; `what` names the
    /// operation in the message of a timeout.
    fn sum_f32(&self, what: &str, buf: &mut [f32]) -> Result<()>;
    /// [`Collective::sum_f32`] in f64.
    fn sum_f64(&self, what: &str, buf: &mut [f64]) -> Result<()>;
}

/// One process alone: rank 0 of 1, sums are the identity.
#[derive(Clone, Copy, Debug, Default)]
pub struct Alone;

impl Collective for Alone {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn sum_f32(&self, _: &str, _: &mut [f32]) -> Result<()> {
        Ok(())
    }
    fn sum_f64(&self, _: &str, _: &mut [f64]) -> Result<()> {
        Ok(())
    }
}

/// How a training run spreads over ranks.
#[derive(Clone, Copy)]
pub struct Parallel<'a> {
    /// The ranks.
    pub comm: &'a dyn Collective,
    /// Non-MAML: the shares each mini-batch is split into, batch norm normalising over each
    /// share; 0 means one per rank. A single process with `batch_shares` P computes what P
    /// ranks compute (the reference the MPI tests compare with).
    pub batch_shares: usize,
}

impl Parallel<'_> {
    /// One process, whole mini-batches.
    pub fn alone() -> Parallel<'static> {
        Parallel {
            comm: &Alone,
            batch_shares: 0,
        }
    }

    /// The shares of a non-MAML mini-batch.
    pub fn shares(&self) -> usize {
        if self.batch_shares == 0 {
            self.comm.size()
        } else {
            self.batch_shares
        }
    }
}

/// Whether item `i` is this rank's (items go round-robin: i mod P).
pub fn owns(comm: &dyn Collective, i: usize) -> bool {
    i % comm.size() == comm.rank()
}

/// Sums per-rank gradient maps: `local` holds this rank's sum over its items (possibly none);
/// the result has every tensor that some rank has, in `shapes` (name, shape) order, one
/// all-reduce of all of them and a presence flag each.
pub fn sum_grads(
    comm: &dyn Collective,
    what: &str,
    shapes: &[(String, Vec<usize>)],
    local: BTreeMap<String, Tensor<f32>>,
) -> Result<BTreeMap<String, Tensor<f32>>> {
    if comm.size() == 1 {
        return Ok(local);
    }
    let total: usize = shapes
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    let mut buf = Vec::with_capacity(total + shapes.len());
    for (n, s) in shapes {
        match local.get(n) {
            Some(g) if g.shape() == &s[..] => buf.extend_from_slice(&g.to_vec()),
            Some(g) => {
                return Err(Error::Invalid(format!(
                    "{what}: the gradient of `{n}` has shape {:?}, expected {s:?}",
                    g.shape()
                )))
            }
            None => buf.resize(buf.len() + s.iter().product::<usize>(), 0.0),
        }
    }
    buf.extend(
        shapes
            .iter()
            .map(|(n, _)| local.contains_key(n) as u8 as f32),
    );
    comm.sum_f32(what, &mut buf)?;
    let mut out = BTreeMap::new();
    let mut at = 0;
    for (i, (n, s)) in shapes.iter().enumerate() {
        let len: usize = s.iter().product();
        if buf[total + i] > 0.0 {
            out.insert(n.clone(), Tensor::from_vec(buf[at..at + len].to_vec(), s)?);
        }
        at += len;
    }
    Ok(out)
}

/// A copy of `b` with every statistic zero and no batch counted: a pass that updates it holds
/// afterwards the update's own term (the running update is affine, `r = (1 - m) r + m s`).
pub fn zeroed(b: &BnState<f32>) -> BnState<f32> {
    BnState {
        layers: b
            .layers
            .iter()
            .map(|(k, r)| (k.clone(), RunningStats::zeros(r.mean.len())))
            .collect(),
    }
}

/// The flat length of one set of statistics (means, variances, the batch count).
fn bn_len(b: &BnState<f32>) -> usize {
    b.layers.values().map(|r| 2 * r.mean.len()).sum::<usize>() + 1
}

fn bn_write(b: &BnState<f32>, out: &mut [f32]) {
    let mut at = 0;
    for r in b.layers.values() {
        out[at..at + r.mean.len()].copy_from_slice(&r.mean);
        at += r.mean.len();
        out[at..at + r.var.len()].copy_from_slice(&r.var);
        at += r.var.len();
    }
    out[at] = b
        .layers
        .values()
        .next()
        .map_or(0, |r| r.num_batches_tracked) as f32;
}

/// Makes the running statistics of `sets` what one process would have after updating them with
/// every item in order: `deltas[i]`, where this rank owns item i, holds the item's zero-started
/// copies of `sets` ([`zeroed`], updated by the item's passes); the terms of all items are
/// gathered with one sum (each item's slot is non-zero on one rank only, so the sum is exact)
/// and every rank applies item after item, `r = (1 - m)^k r + d`, k the item's update count.
///
/// With one update per item (BNRS, and the model's set under BNRS) this is bit for bit the
/// sequential update; with k > 1 it differs from it by float32 rounding. `weights`, where
/// given, fold all items into one update (non-MAML shares of one batch: `r = (1 - m) r +
/// sum_i w_i d_i`).
pub fn apply_bn_terms(
    comm: &dyn Collective,
    what: &str,
    sets: &mut [&mut BnState<f32>],
    items: usize,
    deltas: &BTreeMap<usize, Vec<BnState<f32>>>,
    weights: Option<&[f32]>,
) -> Result<()> {
    let lens: Vec<usize> = sets.iter().map(|b| bn_len(b)).collect();
    let per_item: usize = lens.iter().sum();
    let mut buf = vec![0.0f32; per_item * items];
    for (&i, ds) in deltas {
        if ds.len() != sets.len() || i >= items {
            return Err(Error::Invalid(format!(
                "{what}: item {i} has {} statistic sets, expected {}",
                ds.len(),
                sets.len()
            )));
        }
        let mut at = i * per_item;
        for (d, &len) in ds.iter().zip(&lens) {
            bn_write(d, &mut buf[at..at + len]);
            at += len;
        }
    }
    comm.sum_f32(what, &mut buf)?;
    let keep = 1.0f32 - BN_MOMENTUM as f32;
    let mut fold: Vec<Vec<f32>> = lens.iter().map(|&l| vec![0.0; l]).collect();
    for i in 0..items {
        let mut at = i * per_item;
        for (j, set) in sets.iter_mut().enumerate() {
            let item = &buf[at..at + lens[j]];
            at += lens[j];
            if let Some(w) = weights {
                for (f, x) in fold[j].iter_mut().zip(item) {
                    *f += w[i] * x;
                }
                continue;
            }
            apply_one(set, item, item[lens[j] - 1] as usize, keep);
        }
    }
    if weights.is_some() {
        for (set, f) in sets.iter_mut().zip(&fold) {
            // One update from the folded term (its count is a weighted count: one batch).
            apply_one(set, f, 1, keep);
        }
    }
    Ok(())
}

fn apply_one(set: &mut BnState<f32>, item: &[f32], k: usize, keep: f32) {
    if k == 0 {
        return;
    }
    let mut at = 0;
    for r in set.layers.values_mut() {
        for v in [&mut r.mean, &mut r.var] {
            for (x, d) in v.iter_mut().zip(&item[at..]) {
                let mut y = *x;
                for _ in 0..k {
                    y *= keep;
                }
                *x = y + d;
            }
            at += v.len();
        }
        r.num_batches_tracked += k as i64;
    }
}

/// What one meta-learning episode of `state`'s recipe sums over the ranks, in values: the f32
/// meta-gradient (weights, learned rates, a presence flag per tensor), the f32 batch-norm terms
/// (per task, every set of running statistics), and the f64 losses.
pub fn episode_sum_sizes(state: &crate::train::RunState) -> (usize, usize, usize) {
    let learned = state.lrs.values().filter(|t| t.requires_grad());
    let grads = state
        .params
        .tensors
        .values()
        .chain(learned)
        .map(|t| t.numel() + 1)
        .sum();
    let sets = state.step_bn.len() + 1;
    let bn = state.config.meta_batch * sets * bn_len(&state.bn);
    (grads, bn, 1 + state.config.steps)
}

/// Gathers `width` f64 values per item: this rank fills the slots of the items it owns, and
/// after the sum every rank holds every item's values (exactly: one non-zero term per slot).
pub fn gather_f64(
    comm: &dyn Collective,
    what: &str,
    items: usize,
    width: usize,
    own: &BTreeMap<usize, Vec<f64>>,
) -> Result<Vec<Vec<f64>>> {
    let mut buf = vec![0.0f64; items * width];
    for (&i, v) in own {
        if v.len() != width || i >= items {
            return Err(Error::Invalid(format!(
                "{what}: item {i} has {} values, expected {width}",
                v.len()
            )));
        }
        buf[i * width..(i + 1) * width].copy_from_slice(v);
    }
    comm.sum_f64(what, &mut buf)?;
    Ok(buf.chunks(width.max(1)).map(|c| c.to_vec()).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::nn::BatchStats;

    /// Two "ranks" simulated in one process: each sum adds the other rank's buffer, recorded
    /// beforehand.
    struct Pair {
        rank: usize,
        other: std::sync::Mutex<Vec<Vec<f32>>>,
    }

    impl Collective for Pair {
        fn rank(&self) -> usize {
            self.rank
        }
        fn size(&self) -> usize {
            2
        }
        fn sum_f32(&self, _: &str, buf: &mut [f32]) -> Result<()> {
            let o = self.other.lock().unwrap().remove(0);
            for (b, x) in buf.iter_mut().zip(o) {
                *b += x;
            }
            Ok(())
        }
        fn sum_f64(&self, _: &str, _: &mut [f64]) -> Result<()> {
            unimplemented!()
        }
    }

    fn stats(seed: f32) -> BatchStats<f32> {
        BatchStats {
            mean: vec![seed, -2.0 * seed, 0.3],
            var: vec![seed * seed + 0.5, 1.25, 0.7],
            count: 12,
        }
    }

    #[test]
    fn gathered_bn_terms_equal_the_sequential_update_bit_for_bit() {
        let mut start = BnState::default();
        start.layers.insert("a".into(), RunningStats::new(3));
        start.layers.get_mut("a").unwrap().mean = vec![0.1, 0.2, -0.7];
        // One process: items 0..4 update the set in order.
        let mut seq = start.clone();
        for i in 0..4 {
            seq.layers
                .get_mut("a")
                .unwrap()
                .update(&stats(i as f32 + 0.5), BN_MOMENTUM);
        }
        // Rank r owns items r, r + 2; each side writes its terms, "the other" is recorded.
        let terms = |rank: usize| -> BTreeMap<usize, Vec<BnState<f32>>> {
            (0..4)
                .filter(|i| i % 2 == rank)
                .map(|i| {
                    let mut z = zeroed(&start);
                    z.layers
                        .get_mut("a")
                        .unwrap()
                        .update(&stats(i as f32 + 0.5), BN_MOMENTUM);
                    (i, vec![z])
                })
                .collect()
        };
        let flat = |rank: usize| {
            let mut buf = vec![0.0; 4 * bn_len(&start)];
            for (i, d) in terms(rank) {
                let l = bn_len(&start);
                bn_write(&d[0], &mut buf[i * l..(i + 1) * l]);
            }
            buf
        };
        for rank in 0..2 {
            let comm = Pair {
                rank,
                other: std::sync::Mutex::new(vec![flat(1 - rank)]),
            };
            let mut mine = start.clone();
            apply_bn_terms(&comm, "test", &mut [&mut mine], 4, &terms(rank), None).unwrap();
            assert_eq!(mine.layers["a"].mean, seq.layers["a"].mean);
            assert_eq!(mine.layers["a"].var, seq.layers["a"].var);
            assert_eq!(mine.layers["a"].num_batches_tracked, 4);
        }
    }

    #[test]
    fn the_paper_preset_sums_57_8_megabytes_an_episode() {
        use crate::train::{Method, Preset, RunState, TrainConfig};
        let st = RunState::new(&TrainConfig::preset(Preset::Paper, Method::MamlPlusPlus)).unwrap();
        let weights: usize = st.params.tensors.values().map(|t| t.numel()).sum();
        let (g, bn, losses) = episode_sum_sizes(&st);
        eprintln!(
            "paper preset MAML++: {weights} weights in {} tensors, {} learned rates; per episode \
             {g} f32 of meta-gradient, {bn} f32 of BN terms, {losses} f64: {:.1} MB",
            st.params.tensors.len(),
            st.lrs.values().map(|t| t.numel()).sum::<usize>(),
            (4 * (g + bn) + 8 * losses) as f64 / 1e6
        );
        // The figures docs/distributed.md computes its cost model from.
        assert_eq!(
            (weights, g, bn, losses),
            (14_275_075, 14_275_475, 182_288, 4)
        );
    }

    #[test]
    fn grads_absent_everywhere_stay_absent_and_present_ones_sum() {
        let shapes = vec![("w".to_string(), vec![2]), ("u".to_string(), vec![1])];
        let mine: BTreeMap<_, _> = [(
            "w".to_string(),
            Tensor::from_vec(vec![1.0, 2.0], &[2]).unwrap(),
        )]
        .into();
        let comm = Pair {
            rank: 0,
            other: std::sync::Mutex::new(vec![vec![0.5, 0.25, 0.0, 1.0, 0.0]]),
        };
        let out = sum_grads(&comm, "test", &shapes, mine).unwrap();
        assert_eq!(out["w"].to_vec(), vec![1.5, 2.25]);
        assert!(!out.contains_key("u"));
    }
}
