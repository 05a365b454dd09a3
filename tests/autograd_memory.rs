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

fn census_ops(t: &T) -> Vec<(&'static str, usize)> {
    let mut v: Vec<_> = furrow::graph_census(std::slice::from_ref(t))
        .into_iter()
        .map(|r| (r.op, r.buffers))
        .collect();
    v.sort();
    v
}

#[test]
fn a_graph_keeps_only_the_data_its_backward_rules_read() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let x = T::randn(&[4, 5], 0.0, 1.0, 1).requires_grad_();
    // mul_scalar and add_scalar read nothing; exp reads its output; mul reads both inputs.
    let e = x
        .mul_scalar(2.0)
        .unwrap()
        .add_scalar(1.0)
        .unwrap()
        .exp()
        .unwrap();
    assert_eq!(census_ops(&e), vec![("exp", 1)]);
    let m = e.mul(&x).unwrap().sum_all().unwrap();
    // sum reads nothing, so the product is not held (the census counts the output itself).
    assert_eq!(census_ops(&m), vec![("exp", 1), ("leaf", 1), ("sum", 1)]);
    let before = furrow::live_buffers().0;
    drop(e);
    assert_eq!(
        furrow::live_buffers().0,
        before,
        "exp's output is still held by mul's node"
    );
    let g = grad(
        std::slice::from_ref(&m),
        std::slice::from_ref(&x),
        GradOptions::default(),
    )
    .unwrap();
    let want: Vec<f64> = x
        .to_vec()
        .iter()
        .map(|v| (2.0 * v + 1.0f64).exp() * (1.0 + 2.0 * v))
        .collect();
    for (a, b) in g[0].as_ref().unwrap().to_vec().iter().zip(&want) {
        assert!((a - b).abs() < 1e-12 * b.abs().max(1.0));
    }
}

#[test]
fn release_graph_frees_the_saved_data_and_refuses_a_second_pass() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let x = T::randn(&[64, 64], 0.0, 1.0, 2).requires_grad_();
    let loss = x.exp().unwrap().mul(&x).unwrap().sum_all().unwrap();
    assert_eq!(census_ops(&loss), vec![("exp", 1), ("leaf", 1), ("sum", 1)]);
    let held = furrow::live_buffers();
    let opts = || GradOptions {
        release_graph: true,
        ..Default::default()
    };
    let g = grad(
        std::slice::from_ref(&loss),
        std::slice::from_ref(&x),
        opts(),
    )
    .unwrap();
    // The exp output was freed as its node ran, and the gradient was made.
    assert_eq!(census_ops(&loss), vec![("sum", 1)]);
    let after = furrow::live_buffers();
    assert_eq!(
        after, held,
        "{held:?} -> {after:?}: one 64x64 buffer out, one in"
    );
    drop(g);
    let e = grad(
        std::slice::from_ref(&loss),
        std::slice::from_ref(&x),
        opts(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("already freed") && e.contains("sum"), "{e}");
}

#[test]
fn second_order_batch_norm_keeps_two_activations_per_layer() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let x = T::randn(&[2, 3, 6, 5], 0.0, 1.0, 3);
    let w = T::randn(&[4, 3, 3, 3], 0.0, 0.3, 4).requires_grad_();
    let (gm, bt) = (
        T::ones(&[4]).requires_grad_(),
        T::zeros(&[4]).requires_grad_(),
    );
    let support = |w: &T| -> Result<T> {
        let h = x.conv2d(w, None, 1, 1)?;
        h.batch_norm_train_relu(&gm, &bt, 1e-5)?
            .0
            .square()?
            .mean_all()
    };
    let ls = support(&w).unwrap();
    let gw = grad(&[ls], std::slice::from_ref(&w), GradOptions::create_graph()).unwrap();
    let lr = T::full(&[1], 0.1).requires_grad_();
    let fast = w.sub_scaled(gw[0].as_ref().unwrap(), &lr).unwrap();
    let lq = support(&fast).unwrap();
    let ops: Vec<&str> = census_ops(&lq).into_iter().map(|(op, _)| op).collect();
    // The inner backward is one op per gradient, with no elementwise formula kept.
    for op in [
        "batch_norm_input_grad",
        "relu_backward",
        "conv2d_weight_grad",
    ] {
        assert!(ops.contains(&op), "{op} missing from {ops:?}");
    }
    // Nor the batch norm's output (recomputed from the conv output when read), nor the fast
    // weight (recomputed from w, g and lr).
    for op in [
        "add",
        "sub",
        "mul",
        "neg",
        "expand",
        "batch_norm_train_relu",
        "sub_scaled",
    ] {
        assert!(!ops.contains(&op), "{op} is kept: {ops:?}");
    }
    let mg = grad(&[lq], &[w.clone(), lr], GradOptions::default()).unwrap();
    assert!(mg.iter().all(|g| g.as_ref().unwrap().all_finite()));
}

/// A three-step LSLR inner loop with MSL (a query loss after every step), second or first
/// order, its fast weights made by `sub_scaled` (`fused`) or by `sub` and `mul`. Returns the
/// meta-gradient of `w` and `lr`, the bytes of fast weights the graph held before the outer
/// backward, and whether the live buffers came back to where they started.
fn lslr_loop(fused: bool, second_order: bool) -> (Vec<f64>, Vec<f64>, usize, bool) {
    let start = live_buffers();
    let (gw, glr, held) = lslr_loop_body(fused, second_order);
    (gw, glr, held, live_buffers() == start)
}

fn lslr_loop_body(fused: bool, second_order: bool) -> (Vec<f64>, Vec<f64>, usize) {
    let x = T::randn(&[2, 3, 6, 5], 0.0, 1.0, 3);
    let w = T::randn(&[4, 3, 3, 3], 0.0, 0.3, 4).requires_grad_();
    let lr = T::full(&[3], 0.1).requires_grad_();
    let loss = |w: &T| -> Result<T> { x.conv2d(w, None, 1, 1)?.relu()?.square()?.mean_all() };
    let mut fast = w.clone();
    let mut total: Option<T> = None;
    for s in 0..3 {
        let ls = loss(&fast).unwrap();
        let opts = GradOptions {
            create_graph: second_order,
            ..Default::default()
        };
        let g = grad(&[ls], std::slice::from_ref(&fast), opts).unwrap()[0]
            .clone()
            .unwrap();
        let lr_s = lr.narrow(0, s, 1).unwrap();
        fast = if fused {
            fast.sub_scaled(&g, &lr_s).unwrap()
        } else {
            fast.sub(&g.mul(&lr_s).unwrap()).unwrap()
        };
        let q = loss(&fast).unwrap();
        total = Some(match total {
            Some(t) => t.add(&q).unwrap(),
            None => q,
        });
    }
    drop(fast);
    let total = total.unwrap();
    let held = furrow::graph_census(std::slice::from_ref(&total))
        .iter()
        .filter(|r| r.op == "sub_scaled" || r.op == "sub")
        .map(|r| r.bytes)
        .sum();
    let opts = GradOptions {
        release_graph: true,
        ..Default::default()
    };
    let mg = grad(&[total], &[w.clone(), lr.clone()], opts).unwrap();
    let (gw, glr) = (
        mg[0].as_ref().unwrap().to_vec(),
        mg[1].as_ref().unwrap().to_vec(),
    );
    (gw, glr, held)
}

#[test]
fn lslr_fast_weights_are_recomputed_in_the_outer_backward_not_kept() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for second_order in [true, false] {
        let (gw, glr, held, clean) = lslr_loop(true, second_order);
        let (rw, rlr, ref_held, ref_clean) = lslr_loop(false, second_order);
        // Written with sub and mul, a second-order graph holds the three fast weights
        // (4x3x3x3 f64; the inner backward's input gradients read them).
        if second_order {
            assert_eq!(ref_held, 3 * 108 * 8);
        }
        assert_eq!(
            held, 0,
            "sub_scaled's fast weights are kept (order 2: {second_order})"
        );
        assert!(clean && ref_clean, "the loop leaked buffers");
        // x - lr g is the same arithmetic either way: equal meta-gradients.
        for (a, b) in gw.iter().chain(&glr).zip(rw.iter().chain(&rlr)) {
            assert!((a - b).abs() <= 1e-12 * b.abs().max(1e-3), "{a} vs {b}");
        }
        assert!(glr.iter().all(|v| *v != 0.0), "lr gradient {glr:?}");
    }
}

#[test]
fn a_fast_weight_whose_readers_are_far_apart_gets_the_same_gradients() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // Two readers of one fast weight, each under a chain of 600 ops, so that more than the
    // reuse reach (256 nodes) lies between them: its buffer is dropped and made again.
    let x = T::randn(&[1, 2, 5, 5], 0.0, 1.0, 7);
    let w = T::randn(&[3, 2, 3, 3], 0.0, 0.3, 8).requires_grad_();
    let lr = T::full(&[1], 0.2).requires_grad_();
    let g = T::randn(&[3, 2, 3, 3], 0.0, 1.0, 9);
    let branch = |f: &T, c: f64| -> T {
        let mut y = x.conv2d(f, None, 1, 1).unwrap().square().unwrap();
        for _ in 0..300 {
            y = y.mul_scalar(c).unwrap().add_scalar(0.01).unwrap();
        }
        y.mean_all().unwrap()
    };
    let value = |fused: bool| {
        let f = if fused {
            w.sub_scaled(&g, &lr).unwrap()
        } else {
            w.sub(&g.mul(&lr).unwrap()).unwrap()
        };
        let l = branch(&f, 1.001).add(&branch(&f, 0.999)).unwrap();
        drop(f);
        let mg = grad(&[l], &[w.clone(), lr.clone()], GradOptions::default()).unwrap();
        (mg.into_iter().flat_map(|g| g.unwrap().to_vec())).collect::<Vec<f64>>()
    };
    let (got, want) = (value(true), value(false));
    for (a, b) in got.iter().zip(&want) {
        assert!((a - b).abs() <= 1e-12 * b.abs().max(1e-3), "{a} vs {b}");
    }
}
