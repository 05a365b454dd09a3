//! Samplers: day-as-task sampling for meta-learning, and shuffled batches for plain training.

use super::error::DataError;
use super::index::{DatasetIndex, ImageRef};
use rand::distr::weighted::WeightedIndex;
use rand::distr::Distribution;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;

/// One meta-learning task: a day, with a support set and a query set drawn from it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Task {
    /// Index of the day in the dataset.
    pub day: usize,
    /// k images for adaptation (distinct).
    pub support: Vec<ImageRef>,
    /// k images for the outer loss (distinct, drawn independently of the support set).
    pub query: Vec<ImageRef>,
}

/// Draws tasks: a day with probability proportional to its image count, then support and query
/// sets of k distinct images each, drawn independently from that day (they may overlap).
#[derive(Debug, Clone)]
pub struct TaskSampler {
    days: Vec<usize>,
    counts: Vec<usize>,
    weights: WeightedIndex<f64>,
    k: usize,
    rng: StdRng,
}

impl TaskSampler {
    /// A sampler over `days` of `index`, with k images per set, seeded. Every day needs at
    /// least k images.
    pub fn new(
        index: &DatasetIndex,
        days: &[usize],
        k: usize,
        seed: u64,
    ) -> Result<Self, DataError> {
        if days.is_empty() {
            return Err(DataError::Sampler {
                msg: "no days to sample from".into(),
            });
        }
        if k == 0 {
            return Err(DataError::Sampler {
                msg: "k must be at least 1".into(),
            });
        }
        let mut counts = Vec::with_capacity(days.len());
        for &d in days {
            let day = index.days.get(d).ok_or_else(|| DataError::Sampler {
                msg: format!("day index {} out of range", d),
            })?;
            if day.images.len() < k {
                return Err(DataError::Sampler {
                    msg: format!(
                        "day `{}` has {} images, fewer than k = {}",
                        day.name,
                        day.images.len(),
                        k
                    ),
                });
            }
            counts.push(day.images.len());
        }
        let weights = WeightedIndex::new(counts.iter().map(|&c| c as f64))
            .map_err(|e| DataError::Sampler { msg: e.to_string() })?;
        Ok(TaskSampler {
            days: days.to_vec(),
            counts,
            weights,
            k,
            rng: StdRng::seed_from_u64(seed),
        })
    }

    /// The probability of drawing each day (in the order given to `new`).
    pub fn day_probabilities(&self) -> Vec<f64> {
        let total: usize = self.counts.iter().sum();
        self.counts
            .iter()
            .map(|&c| c as f64 / total as f64)
            .collect()
    }

    /// Draws the next task.
    pub fn sample(&mut self) -> Task {
        let mut rng = self.rng.clone();
        let t = self.sample_with(&mut rng);
        self.rng = rng;
        t
    }

    /// Draws a task with the caller's generator (the sampler's own is untouched), so a trainer
    /// can seed each episode from (seed, episode) and resume at any episode.
    pub fn sample_with<R: rand::Rng + ?Sized>(&self, rng: &mut R) -> Task {
        let i = self.weights.sample(rng);
        let day = self.days[i];
        let n = self.counts[i];
        let mut draw = || -> Vec<ImageRef> {
            rand::seq::index::sample(rng, n, self.k)
                .into_iter()
                .map(|image| ImageRef { day, image })
                .collect()
        };
        let support = draw();
        let query = draw();
        Task {
            day,
            support,
            query,
        }
    }

    /// Draws a meta-batch of tasks.
    pub fn sample_batch(&mut self, n: usize) -> Vec<Task> {
        (0..n).map(|_| self.sample()).collect()
    }
}

/// Shuffled mini-batches over every image of a set of days, each image equally likely;
/// epoch `e` is shuffled with a generator seeded from (seed, e), so epochs are reproducible
/// independently of each other.
#[derive(Debug, Clone)]
pub struct BatchSampler {
    refs: Vec<ImageRef>,
    batch_size: usize,
    drop_last: bool,
    seed: u64,
}

impl BatchSampler {
    /// A batch sampler over all images of `days`.
    pub fn new(
        index: &DatasetIndex,
        days: &[usize],
        batch_size: usize,
        drop_last: bool,
        seed: u64,
    ) -> Result<Self, DataError> {
        if batch_size == 0 {
            return Err(DataError::Sampler {
                msg: "batch size must be at least 1".into(),
            });
        }
        if let Some(&d) = days.iter().find(|&&d| d >= index.days.len()) {
            return Err(DataError::Sampler {
                msg: format!("day index {} out of range", d),
            });
        }
        let refs = index.refs_of(days);
        if refs.is_empty() || (drop_last && refs.len() < batch_size) {
            return Err(DataError::Sampler {
                msg: format!(
                    "{} images cannot fill a batch of {}",
                    refs.len(),
                    batch_size
                ),
            });
        }
        Ok(BatchSampler {
            refs,
            batch_size,
            drop_last,
            seed,
        })
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.refs.len()
    }

    /// Whether there are no images (never true for a constructed sampler).
    pub fn is_empty(&self) -> bool {
        self.refs.is_empty()
    }

    /// Number of batches per epoch.
    pub fn batches_per_epoch(&self) -> usize {
        if self.drop_last {
            self.refs.len() / self.batch_size
        } else {
            self.refs.len().div_ceil(self.batch_size)
        }
    }

    /// The batches of epoch `epoch`: a permutation of all images cut into batches.
    pub fn epoch(&self, epoch: u64) -> Vec<Vec<ImageRef>> {
        let mut rng = StdRng::seed_from_u64(mix(self.seed, epoch));
        let mut r = self.refs.clone();
        r.shuffle(&mut rng);
        let mut out: Vec<Vec<ImageRef>> = r.chunks(self.batch_size).map(|c| c.to_vec()).collect();
        if self.drop_last && out.last().is_some_and(|b| b.len() < self.batch_size) {
            out.pop();
        }
        out
    }
}

/// Mixes two 64-bit values into one seed (splitmix64 finaliser).
pub fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b
        .wrapping_add(0x9E37_79B9_7F4A_7C15)
        .wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
