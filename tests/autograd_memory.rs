//! The graph lives only while something refers to it: 200 iterations of a tiny second-order
//! MAML loop must not grow the number of live tensor buffers or their bytes.
//! (Its own test binary, so no other test allocates tensors concurrently.)

use furrow::{grad, live_buffers, GradOptions, Result, Tensor};

type T = Tensor<f64>;

/// The buffer counter is process-wide: tests in this binary take turns.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn mlp(x: &T, w1: &T, w2: &T) -> Result<T> {
    x.matmul(w1)?.relu()?.matmul(w2)
}

fn mse(p: &T, y: &T) -> Result<T> {
    p.sub(y)?.square()?.mean_all()
}

fn maml_iteration(params: &mut Vec<T>, step: u64) -> Result<f64> {
    let (xs, ys) = (
        T::randn(&[5, 4], 0.0, 1.0, step),
        T::randn(&[5, 1], 0.0, 1.0, step + 1000),
    );
    let (xq, yq) = (
        T::randn(&[5, 4], 0.0, 1.0, step + 2000),
        T::randn(&[5, 1], 0.0, 1.0, step + 3000),
    );
    let mut fast = params.clone();
    for _ in 0..2 {
        let ls = mse(&mlp(&xs, &fast[0], &fast[1])?, &ys)?;
        let gs = grad(&[ls], &fast, GradOptions::create_graph())?;
        fast = fast
            .iter()
            .zip(gs)
            .map(|(p, g)| p.sub(&g.unwrap().mul_scalar(0.1)?))
            .collect::<Result<_>>()?;
    }
    let lq = mse(&mlp(&xq, &fast[0], &fast[1])?, &yq)?;
    let mg = grad(std::slice::from_ref(&lq), params, GradOptions::default())?;
    *params = params
        .iter()
        .zip(mg)
        .map(|(p, g)| {
            Ok(p.sub(&g.unwrap().mul_scalar(0.01)?)?
                .detach()
                .requires_grad_())
        })
        .collect::<Result<_>>()?;
    lq.item()
}

#[test]
fn maml_loop_does_not_leak_graph_memory() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut params = vec![
        T::randn(&[4, 8], 0.0, 0.5, 1).requires_grad_(),
        T::randn(&[8, 1], 0.0, 0.5, 2).requires_grad_(),
    ];
    let start = live_buffers();
    for i in 0..10 {
        maml_iteration(&mut params, i).unwrap();
    }
    let warm = live_buffers();
    for i in 10..200 {
        let l = maml_iteration(&mut params, i).unwrap();
        assert!(l.is_finite());
    }
    let end = live_buffers();
    assert_eq!(
        warm, end,
        "live (buffers, bytes) grew from {warm:?} to {end:?} over 190 iterations"
    );
    // Only the two parameter tensors outlive an iteration.
    assert_eq!(end.0 - start.0, 0, "start {start:?} end {end:?}");
    drop(params);
    assert_eq!(live_buffers().0, start.0 - 2);
}

#[test]
fn dropping_a_deep_chain_does_not_overflow_the_stack() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let before = live_buffers().0;
    {
        let mut y = T::ones(&[2]).requires_grad_();
        for _ in 0..200_000 {
            y = y.add_scalar(1.0).unwrap();
        }
        assert_eq!(y.to_vec(), vec![200_001.0; 2]);
    }
    assert_eq!(live_buffers().0, before);
}
