//! Deployment latency: single-image predict and one adaptation on k images, as a robot runs
//! them (`furrow bench predict`).

use super::{Label, LabelledImage, Model, Result};
use crate::data::keypoints::Point;
use crate::train::config::{Method, TrainConfig};
use crate::train::RunState;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

/// What to time.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// A trained checkpoint (its recipe and size); `None`: the paper's MAML++ model (random
    /// weights) at `h` x `w`, `width`, `k`, `steps`.
    pub checkpoint: Option<PathBuf>,
    /// Input height (without a checkpoint).
    pub h: usize,
    /// Input width (without a checkpoint).
    pub w: usize,
    /// Encoder width (without a checkpoint).
    pub width: usize,
    /// Adaptation images (without a checkpoint: also the recipe's k).
    pub k: usize,
    /// Adaptation steps (without a checkpoint).
    pub steps: usize,
    /// Keep timing predict for at least this many seconds (and at least 5 calls).
    pub min_time: f64,
    /// Timed adaptations (median).
    pub adapt_reps: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            checkpoint: None,
            h: 224,
            w: 320,
            width: 64,
            k: 5,
            steps: 3,
            min_time: 3.0,
            adapt_reps: 3,
        }
    }
}

/// Timings of one configuration (one thread count: the caller's pool).
#[derive(Clone, Debug)]
pub struct BenchResult {
    /// The model's input (W, H).
    pub input_size: (u32, u32),
    /// Encoder width.
    pub width: usize,
    /// Adaptation images and steps.
    pub k: usize,
    /// Adaptation steps.
    pub steps: usize,
    /// Threads of the pool it ran on.
    pub threads: usize,
    /// Median and fastest single-image predict, seconds, and the number of calls.
    pub predict_median_s: f64,
    /// Fastest predict.
    pub predict_min_s: f64,
    /// Predict calls timed.
    pub predict_reps: usize,
    /// Peak RSS after the predicts (MiB, Linux).
    pub predict_peak_rss_mib: Option<f64>,
    /// Median and fastest adaptation, seconds.
    pub adapt_median_s: f64,
    /// Fastest adaptation.
    pub adapt_min_s: f64,
    /// Median whole `Model::adapt` call (with its loss measurement before and after), seconds.
    pub adapt_call_median_s: f64,
    /// Adaptations timed.
    pub adapt_reps: usize,
    /// Peak RSS after the adaptations (MiB, Linux).
    pub adapt_peak_rss_mib: Option<f64>,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Times predict (one image at the model's input size) and adapt (k images) on the current
/// rayon pool. Run each thread count in a fresh process for a peak RSS of its own.
pub fn bench_predict(o: &BenchOptions) -> Result<BenchResult> {
    let mut model = match &o.checkpoint {
        Some(p) => Model::load(p)?,
        None => {
            let mut c = TrainConfig::paper(Method::MamlPlusPlus);
            c.input_h = o.h;
            c.input_w = o.w;
            c.width = o.width;
            c.k = o.k;
            c.steps = o.steps;
            Model::from_state(RunState::new(&c)?)?
        }
    };
    let (w, h) = model.input_size();
    let k = match &o.checkpoint {
        Some(_) => model.recipe().k,
        None => o.k,
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut image = || {
        let mut img = RgbImage::new(w, h);
        img.pixels_mut()
            .for_each(|p| p.0 = [rng.random(), rng.random(), rng.random()]);
        img
    };
    let label = Label::new(
        Point::new(w as f32 * 0.5, h as f32 * 0.3),
        Point::new(w as f32 * 0.15, h as f32 - 1.0),
        Point::new(w as f32 * 0.85, h as f32 - 1.0),
        (w, h),
    )?;
    let one = image();
    let support: Vec<LabelledImage> = (0..k)
        .map(|i| LabelledImage {
            name: format!("random-{i}"),
            image: image(),
            label,
        })
        .collect();
    model.predict(&one)?;
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < 5 || start.elapsed().as_secs_f64() < o.min_time {
        let t = Instant::now();
        model.predict(&one)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let predict_min_s = times.iter().cloned().fold(f64::INFINITY, f64::min);
    let predict_reps = times.len();
    let predict_median_s = median(&mut times);
    let predict_peak_rss_mib = crate::bench::peak_rss_mib();
    let (mut at, mut calls) = (Vec::new(), Vec::new());
    for _ in 0..o.adapt_reps.max(1) {
        let t = Instant::now();
        let r = model.adapt(&support)?;
        calls.push(t.elapsed().as_secs_f64());
        at.push(r.seconds);
    }
    let adapt_min_s = at.iter().cloned().fold(f64::INFINITY, f64::min);
    let adapt_reps = at.len();
    let recipe = model.recipe();
    Ok(BenchResult {
        input_size: (w, h),
        width: recipe.width,
        k,
        steps: recipe.steps,
        threads: rayon::current_num_threads(),
        predict_median_s,
        predict_min_s,
        predict_reps,
        predict_peak_rss_mib,
        adapt_median_s: median(&mut at),
        adapt_min_s,
        adapt_call_median_s: median(&mut calls),
        adapt_reps,
        adapt_peak_rss_mib: crate::bench::peak_rss_mib(),
    })
}
