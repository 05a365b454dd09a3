//! Second- against first-order meta-gradients on the same tasks: their time, peak memory, and
//! per parameter group the cosine similarity and the norm ratio (the premise of DA is that
//! first order approximates second order well early in training).

use super::config::{Method, Preset, TrainConfig};
use super::run::{cosine_and_ratio, episode_tasks, meta_grads, msl_at};
use super::state::RunState;
use crate::error::Result;
use crate::learn::MetaGrads;
use crate::tensor::Tensor;
use std::path::PathBuf;
use std::time::Instant;

/// What to compare on.
#[derive(Clone, Debug)]
pub struct CompareOptions {
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Support (and query) images per task.
    pub k: usize,
    /// Inner steps.
    pub steps: usize,
    /// Encoder base width.
    pub width: usize,
    /// Tasks in the meta-batch.
    pub tasks: usize,
    /// Seed of the random model and data.
    pub seed: u64,
    /// A trained run checkpoint instead of a random model (its width and steps are used).
    pub checkpoint: Option<PathBuf>,
    /// Draw the tasks from this dataset's training split instead of random data.
    pub data: Option<PathBuf>,
    /// Timed repetitions per order (the median is reported).
    pub iters: usize,
}

/// One order's cost.
#[derive(Clone, Debug)]
pub struct OrderCost {
    /// 1 or 2.
    pub order: u8,
    /// Median seconds of one meta-gradient over the meta-batch.
    pub seconds: f64,
    /// Peak resident memory of the process after this order ran, MiB (first order runs first,
    /// so its figure is its own).
    pub peak_rss_mib: Option<f64>,
}

/// One parameter group's comparison.
#[derive(Clone, Debug)]
pub struct GroupComparison {
    /// `stem`, `layer1`..`layer4`, `up1`..`up3`, `head`, `lslr` (the learned rates), or `all`.
    pub group: String,
    /// Cosine between the first- and the second-order meta-gradient.
    pub cosine: f64,
    /// Norm of the first-order meta-gradient over the second-order one.
    pub norm_ratio: f64,
}

/// The group of a parameter name.
pub fn group_of(name: &str) -> String {
    let top = name.split('.').next().unwrap_or(name);
    match top {
        "conv1" | "bn1" => "stem".into(),
        t => t.to_string(),
    }
}

/// Runs both orders on the same tasks and compares them.
pub fn compare_orders(o: &CompareOptions) -> Result<(Vec<OrderCost>, Vec<GroupComparison>)> {
    let mut state = match &o.checkpoint {
        Some(p) => RunState::load(p)?,
        None => {
            let mut c = TrainConfig::preset(Preset::Paper, Method::MamlPlusPlus);
            c.input_h = o.h;
            c.input_w = o.w;
            c.k = o.k;
            c.steps = o.steps;
            c.width = o.width;
            c.seed = o.seed;
            RunState::new(&c)?
        }
    };
    state.config.meta_batch = o.tasks;
    state.config.k = o.k;
    state.config.input_h = o.h;
    state.config.input_w = o.w;
    let tasks = match &o.data {
        Some(dir) => {
            let data = super::data::load(dir, &state.config, super::data::Need::Train, &|_, _| {})?;
            episode_tasks(&state, &data, 0)?
        }
        None => (0..o.tasks)
            .map(|i| {
                let r = |s: u64| random_batch(o, o.seed.wrapping_mul(1000) + 10 * i as u64 + s);
                let ((sx, st), (qx, qt)) = (r(0)?, r(5)?);
                Ok((sx, st, qx, qt))
            })
            .collect::<Result<Vec<_>>>()?,
    };
    // Validation's last-step weighting: what a trained model is judged by.
    let mut msl = msl_at(&state, state.config.episodes);
    if msl.len() != state.config.steps {
        msl = vec![0.0; state.config.steps];
        msl[state.config.steps - 1] = 1.0;
    }
    let mut costs = Vec::new();
    let mut grads: Vec<MetaGrads<f32>> = Vec::new();
    for second in [false, true] {
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..o.iters.max(1) {
            let t0 = Instant::now();
            last = Some(meta_grads(&mut state, &tasks, &msl, second, false)?);
            times.push(t0.elapsed().as_secs_f64());
        }
        times.sort_by(|a, b| a.total_cmp(b));
        costs.push(OrderCost {
            order: if second { 2 } else { 1 },
            seconds: times[times.len() / 2],
            peak_rss_mib: crate::bench::peak_rss_mib(),
        });
        grads.push(last.expect("at least one iteration"));
    }
    let (g1, g2) = (&grads[0], &grads[1]);
    let mut groups: Vec<String> = g2.params.keys().map(|n| group_of(n)).collect();
    groups.dedup();
    let mut out: Vec<GroupComparison> = groups
        .iter()
        .map(|g| {
            let (cosine, norm_ratio) =
                cosine_and_ratio(&g1.params, &g2.params, |n| group_of(n) == *g);
            GroupComparison {
                group: g.clone(),
                cosine,
                norm_ratio,
            }
        })
        .collect();
    if !g2.lrs.is_empty() {
        let (cosine, norm_ratio) = cosine_and_ratio(&g1.lrs, &g2.lrs, |_| true);
        out.push(GroupComparison {
            group: "lslr".into(),
            cosine,
            norm_ratio,
        });
    }
    let (cosine, norm_ratio) = cosine_and_ratio(&g1.params, &g2.params, |_| true);
    out.push(GroupComparison {
        group: "all".into(),
        cosine,
        norm_ratio,
    });
    Ok((costs, out))
}

/// Random images and softmax targets, as the speed anchor uses.
fn random_batch(o: &CompareOptions, seed: u64) -> Result<(Tensor<f32>, Tensor<f32>)> {
    let (oh, ow) = (o.h / 4, o.w / 4);
    let x = Tensor::randn(&[o.k, 3, o.h, o.w], 0.0, 1.0, seed);
    let t = Tensor::randn(&[o.k, 3, oh * ow], 0.0, 1.0, seed + 1)
        .softmax(-1)?
        .reshape(&[o.k, 3, oh, ow])?;
    Ok((x, t))
}
