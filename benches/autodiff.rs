//! Autodiff overhead: building and differentiating a graph of ~10k small ops, and the cost of
//! second- against first-order MAML meta-gradients of a small MLP.

use criterion::{criterion_group, criterion_main, Criterion};
use furrow::{grad, GradOptions, Result, Tensor};
use std::hint::black_box;

type T = Tensor<f32>;

/// 10,000 ops on [16]-element tensors: a chain of mul/add/exp/… with a scalar loss.
fn chain_10k(x: &T) -> Result<T> {
    let mut y = x.clone();
    for i in 0..2500 {
        y = y.mul_scalar(0.999)?;
        y = y.add(x)?;
        y = if i % 2 == 0 { y.relu()? } else { y.neg()? };
        y = y.add_scalar(0.001)?;
    }
    y.sum_all()
}

fn mlp(x: &T, p: &[T]) -> Result<T> {
    x.matmul(&p[0])?
        .relu()?
        .matmul(&p[1])?
        .relu()?
        .matmul(&p[2])
}

fn mse(a: &T, b: &T) -> Result<T> {
    a.sub(b)?.square()?.mean_all()
}

/// One MAML meta-gradient: `steps` inner SGD steps on a support batch, then the query loss's
/// gradient w.r.t. the initial parameters, with or without differentiating the inner steps.
fn meta_grad(params: &[T], second_order: bool, steps: usize) -> Result<Vec<Option<T>>> {
    let (xs, ys) = (
        T::randn(&[10, 32], 0.0, 1.0, 1),
        T::randn(&[10, 1], 0.0, 1.0, 2),
    );
    let (xq, yq) = (
        T::randn(&[10, 32], 0.0, 1.0, 3),
        T::randn(&[10, 1], 0.0, 1.0, 4),
    );
    let mut fast = params.to_vec();
    for _ in 0..steps {
        let l = mse(&mlp(&xs, &fast)?, &ys)?;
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
            .map(|(p, g)| p.sub(&g.unwrap().mul_scalar(0.1)?))
            .collect::<Result<_>>()?;
    }
    let lq = mse(&mlp(&xq, &fast)?, &yq)?;
    grad(&[lq], params, GradOptions::default())
}

fn bench(c: &mut Criterion) {
    let x = T::randn(&[16], 0.0, 1.0, 0).requires_grad_();
    c.bench_function("graph_10k_ops_forward", |b| {
        b.iter(|| black_box(chain_10k(&x).unwrap()))
    });
    c.bench_function("graph_10k_ops_forward_backward", |b| {
        b.iter(|| {
            let y = chain_10k(&x).unwrap();
            black_box(grad(&[y], std::slice::from_ref(&x), GradOptions::default()).unwrap())
        })
    });
    let params = vec![
        T::randn(&[32, 64], 0.0, 0.2, 5).requires_grad_(),
        T::randn(&[64, 64], 0.0, 0.2, 6).requires_grad_(),
        T::randn(&[64, 1], 0.0, 0.2, 7).requires_grad_(),
    ];
    let mut g = c.benchmark_group("mlp_maml_meta_grad_3_steps");
    g.bench_function("first_order", |b| {
        b.iter(|| black_box(meta_grad(&params, false, 3).unwrap()))
    });
    g.bench_function("second_order", |b| {
        b.iter(|| black_box(meta_grad(&params, true, 3).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
