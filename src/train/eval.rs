//! The paper's evaluation protocol (section 3.1): for each test season and each of its test
//! days, draw k support images with a seeded generator, adapt (the method's own procedure; for
//! non-MAML plain SGD at each fine-tuning rate, and no fine-tuning), measure the metric on the
//! day's other images; combine days weighted by their measured image counts; repeat over seeds;
//! report the mean and the standard deviation over seeds.

use super::adapt::{adapt, batch_tensors, measure, Adaptation, Measured};
use super::config::Method;
use super::data::RunData;
use super::dist::{gather_f64, owns, Alone, Collective};
use super::run::draw_support;
use super::state::RunState;
use crate::data::sampler::mix;
use crate::data::Season;
use crate::error::Result;
use rand::rngs::StdRng;
use rand::SeedableRng;

/// Salt of the k-shot draws at test time.
const EVAL_SALT: u64 = 0x6576_616c_0000_0003;

/// One test day under one procedure and seed.
#[derive(Clone, Debug)]
pub struct DayResult {
    /// The day's name.
    pub day: String,
    /// Its season.
    pub season: Season,
    /// The seed index (0..seeds).
    pub seed: usize,
    /// Loss and metric sums over the day's measured images.
    pub measured: Measured,
}

/// One row of the table: a procedure, per season the mean and std over seeds.
#[derive(Clone, Debug)]
pub struct EvalRow {
    /// The row's label, as in the paper's Table 2 (`Non-MAML @ lr=0.1`, `MAML++`, ...).
    pub label: String,
    /// The adaptation used.
    pub adaptation: Adaptation,
    /// Per season (in [`Season::ALL`] order, where the dataset has test days): the per-seed
    /// day-weighted metrics.
    pub per_seed: Vec<(Season, Vec<f64>)>,
    /// Every day's result.
    pub days: Vec<DayResult>,
}

impl EvalRow {
    /// Mean and standard deviation (over seeds, n - 1 in the denominator; 0 for one seed) of
    /// the metric for a season.
    pub fn stats(&self, season: Season) -> Option<(f64, f64)> {
        let v = &self.per_seed.iter().find(|(s, _)| *s == season)?.1;
        Some(mean_std(v))
    }
}

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// Options of the protocol.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Seeds of the k-shot draw (the paper: 3).
    pub seeds: usize,
    /// Support images per test day (the paper: 5).
    pub k: usize,
    /// Base seed of the draws.
    pub seed: u64,
}

/// The procedures evaluated for a method: non-MAML without fine-tuning and at each rate; the
/// MAML family with its own inner loop.
pub fn procedures(state: &RunState) -> Vec<(String, Adaptation)> {
    let c = &state.config;
    match c.method {
        Method::NonMaml => {
            let mut v = vec![("Non-MAML w/o finetune".to_string(), Adaptation::None)];
            for &lr in &c.finetune_lrs {
                v.push((
                    format!("Non-MAML @ lr={lr}"),
                    Adaptation::Sgd { lr, steps: c.steps },
                ));
            }
            v
        }
        m => vec![(m.label().to_string(), Adaptation::Learned)],
    }
}

/// Runs the protocol on the test days of `data`; `progress(done, total)` after each day.
pub fn evaluate(
    state: &RunState,
    data: &RunData,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<EvalRow>> {
    evaluate_on(state, data, opts, progress, &Alone)
}

/// [`evaluate`] with its (procedure, seed, day) items spread over ranks (item i on rank
/// i mod P, in the loop order of one process) and every item's sums gathered on every rank:
/// each item is computed as one process computes it, so the rows are one process's.
/// `progress` counts this rank's items.
pub fn evaluate_on(
    state: &RunState,
    data: &RunData,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize),
    comm: &dyn Collective,
) -> Result<Vec<EvalRow>> {
    let procs = procedures(state);
    let per_proc = opts.seeds * data.test_days.len();
    let total = procs.len() * per_proc;
    let mine = (0..total).filter(|&i| owns(comm, i)).count();
    let mut done = 0;
    let mut own = std::collections::BTreeMap::new();
    let mut item = 0;
    for (label, how) in &procs {
        for seed in 0..opts.seeds {
            for &d in &data.test_days {
                item += 1;
                if !owns(comm, item - 1) {
                    continue;
                }
                let day = &data.index.days[d];
                let mut rng = StdRng::seed_from_u64(mix(
                    mix(opts.seed ^ EVAL_SALT, seed as u64),
                    name_hash(&day.name),
                ));
                let (support, rest) = draw_support(day.images.len(), d, opts.k, &mut rng);
                let (x, t) = batch_tensors(&data.cache, &support, state.config.sigma)?;
                let model = adapt(state, *how, &x, &t).map_err(|e| {
                    crate::Error::Numeric(format!("{label}, test day `{}`: {e}", day.name))
                })?;
                let m = measure(state, &model, &data.cache, &rest)?;
                own.insert(item - 1, vec![m.loss_sum, m.metric_sum, m.images as f64]);
                done += 1;
                progress(done, mine);
            }
        }
    }
    let all = gather_f64(comm, "the evaluation's gather", total, 3, &own)?;
    let mut rows = Vec::new();
    for (p, (label, how)) in procs.into_iter().enumerate() {
        let mut days = Vec::new();
        for seed in 0..opts.seeds {
            for (j, &d) in data.test_days.iter().enumerate() {
                let v = &all[p * per_proc + seed * data.test_days.len() + j];
                let day = &data.index.days[d];
                days.push(DayResult {
                    day: day.name.clone(),
                    season: day.season,
                    seed,
                    measured: Measured {
                        loss_sum: v[0],
                        metric_sum: v[1],
                        images: v[2] as usize,
                    },
                });
            }
        }
        let mut per_seed = Vec::new();
        for season in Season::ALL {
            if !days.iter().any(|r| r.season == season) {
                continue;
            }
            let v = (0..opts.seeds)
                .map(|s| {
                    let mut m = Measured::default();
                    for r in days.iter().filter(|r| r.season == season && r.seed == s) {
                        m.add(&r.measured);
                    }
                    m.metric()
                })
                .collect();
            per_seed.push((season, v));
        }
        rows.push(EvalRow {
            label,
            adaptation: how,
            per_seed,
            days,
        });
    }
    Ok(rows)
}

/// A stable hash of a day's name (FNV-1a), so a day's draws do not depend on its position.
fn name_hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// The markdown table of rows: one column per season, `mean +- std`.
pub fn markdown_table(rows: &[EvalRow]) -> String {
    let seasons: Vec<Season> = Season::ALL
        .into_iter()
        .filter(|s| rows.iter().any(|r| r.stats(*s).is_some()))
        .collect();
    let mut s = String::from("| model |");
    for se in &seasons {
        s.push_str(&format!(" {se} |"));
    }
    s.push_str("\n|---|");
    for _ in &seasons {
        s.push_str("---:|");
    }
    s.push('\n');
    for r in rows {
        s.push_str(&format!("| {} |", r.label));
        for se in &seasons {
            match r.stats(*se) {
                Some((m, sd)) => s.push_str(&format!(" {m:.2} +- {sd:.2} |")),
                None => s.push_str(" - |"),
            }
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_std() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
        assert_eq!(mean_std(&[4.0]), (4.0, 0.0));
    }
}
