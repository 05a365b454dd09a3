//! `furrow demo`: MAML on sine-wave regression with a small MLP, second against first order.

use furrow::{grad, GradOptions, Result, Tensor};
use rand::{Rng, SeedableRng};

type T = Tensor<f32>;

/// Arguments of `furrow demo`.
#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Meta-iterations, 1 to 10000000.
    #[arg(long, default_value_t = 3000, value_parser = super::checks::int_in(1usize, 10_000_000))]
    pub iterations: usize,
    /// Inner SGD steps per task, 1 to 100.
    #[arg(long, default_value_t = 1, value_parser = super::checks::int_in(1usize, 100))]
    pub steps: usize,
    /// Seed for every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn mlp(x: &T, p: &[T]) -> Result<T> {
    x.matmul(&p[0])?
        .add(&p[1])?
        .relu()?
        .matmul(&p[2])?
        .add(&p[3])?
        .relu()?
        .matmul(&p[4])?
        .add(&p[5])
}

fn mse(a: &T, b: &T) -> Result<T> {
    a.sub(b)?.square()?.mean_all()
}

/// A sine task y = A sin(x - phase), sampled at k points.
fn task(rng: &mut impl Rng, k: usize) -> Result<(T, T, T, T)> {
    let (amp, ph) = (
        rng.random_range(0.1..5.0f32),
        rng.random_range(0.0..std::f32::consts::PI),
    );
    let draw = |rng: &mut dyn rand::RngCore| -> Result<(T, T)> {
        let xs: Vec<f32> = (0..k).map(|_| rng.random_range(-5.0..5.0f32)).collect();
        let ys: Vec<f32> = xs.iter().map(|x| amp * (x - ph).sin()).collect();
        Ok((T::from_vec(xs, &[k, 1])?, T::from_vec(ys, &[k, 1])?))
    };
    let (xs, ys) = draw(rng)?;
    let (xq, yq) = draw(rng)?;
    Ok((xs, ys, xq, yq))
}

fn adapt(params: &[T], x: &T, y: &T, steps: usize, second_order: bool) -> Result<Vec<T>> {
    let mut fast = params.to_vec();
    for _ in 0..steps {
        let l = mse(&mlp(x, &fast)?, y)?;
        let g = grad(
            &[l],
            &fast,
            GradOptions {
                create_graph: second_order,
                ..Default::default()
            },
        )?;
        fast = fast
            .iter()
            .zip(g)
            .map(|(p, g)| p.sub(&g.unwrap().mul_scalar(0.01)?))
            .collect::<Result<_>>()?;
    }
    Ok(fast)
}

fn train(args: &DemoArgs, second_order: bool) -> Result<f32> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
    // PyTorch's default Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    let init = |shape: &[usize], fan_in: usize, s: u64| {
        let b = 1.0 / (fan_in as f64).sqrt();
        T::rand_uniform(shape, -b, b, args.seed * 100 + s).requires_grad_()
    };
    let mut params = vec![
        init(&[1, 40], 1, 1),
        T::zeros(&[40]).requires_grad_(),
        init(&[40, 40], 40, 2),
        T::zeros(&[40]).requires_grad_(),
        init(&[40, 1], 40, 3),
        T::zeros(&[1]).requires_grad_(),
    ];
    let bar = indicatif::ProgressBar::new(args.iterations as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>14} {bar:40} {pos}/{len} {elapsed}")
            .unwrap(),
    );
    bar.set_message(if second_order {
        "second order"
    } else {
        "first order"
    });
    for it in 0..args.iterations {
        let (xs, ys, xq, yq) = task(&mut rng, 10)?;
        let fast = adapt(&params, &xs, &ys, args.steps, second_order)?;
        let lq = mse(&mlp(&xq, &fast)?, &yq)?;
        if !lq.all_finite() {
            return Err(furrow::Error::Numeric(format!(
                "query loss became {} at meta-iteration {it}",
                lq.item()?
            )));
        }
        let g = grad(&[lq], &params, GradOptions::default())?;
        params = params
            .iter()
            .zip(g)
            .map(|(p, g)| {
                Ok(p.sub(&g.unwrap().mul_scalar(0.01)?)?
                    .detach()
                    .requires_grad_())
            })
            .collect::<Result<_>>()?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Evaluate: post-adaptation query loss averaged over 100 fresh tasks.
    let mut eval_rng = rand::rngs::StdRng::seed_from_u64(args.seed ^ 0xE7A1);
    let mut total = 0.0;
    for _ in 0..100 {
        let (xs, ys, xq, yq) = task(&mut eval_rng, 10)?;
        let fast = adapt(&params, &xs, &ys, args.steps, false)?;
        total += mse(&mlp(&xq, &fast)?, &yq)?.item()?;
    }
    Ok(total / 100.0)
}

/// Runs the demo and prints one line per meta-gradient order.
pub fn run(args: &DemoArgs) -> std::result::Result<(), Box<dyn std::error::Error>> {
    println!(
        "MAML on sine regression: {} meta-iterations, {} inner step(s), seed {}",
        args.iterations, args.steps, args.seed
    );
    for second in [false, true] {
        let t = std::time::Instant::now();
        let loss = train(args, second)?;
        println!(
            "{:>13} MAML: mean post-adaptation query MSE over 100 new tasks = {loss:.4}  ({:.1} s)",
            if second {
                "second-order"
            } else {
                "first-order"
            },
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
