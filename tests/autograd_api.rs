//! The autodiff API: create_graph, allow_unused, grad_outputs, no_grad, detach, several paths,
//! intermediate inputs, and conversions.

use furrow::{grad, grad_or_zeros, no_grad, GradOptions, Tensor};

type T = Tensor<f64>;

fn v(data: &[f64], shape: &[usize]) -> T {
    T::from_vec(data.to_vec(), shape).unwrap()
}

#[test]
fn gradients_from_several_paths_are_summed() {
    let x = v(&[2.0], &[1]).requires_grad_();
    // y = x*x + 3x -> dy/dx = 2x + 3 = 7
    let y = x
        .mul(&x)
        .unwrap()
        .add(&x.mul_scalar(3.0).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
    let g = grad(&[y], &[x], GradOptions::default()).unwrap();
    assert_eq!(g[0].as_ref().unwrap().to_vec(), vec![7.0]);
}

/// Gradients summed over several paths without a graph are summed into the earlier sum's
/// buffer where nothing else holds it: the sums are right, and a tensor the caller (or the
/// graph) still holds is never written.
#[test]
fn summing_gradients_leaves_held_tensors_unchanged() {
    let x = v(&[1.0, 2.0, 3.0], &[3]).requires_grad_();
    let (a, b, c) = (
        v(&[1.0, 10.0, 100.0], &[3]),
        v(&[2.0, 20.0, 200.0], &[3]),
        v(&[3.0, 30.0, 300.0], &[3]),
    );
    // Three paths, each giving a fresh gradient buffer: d/dx = a + b + c.
    let y = x
        .mul(&a)
        .unwrap()
        .add(&x.mul(&b).unwrap())
        .unwrap()
        .add(&x.mul(&c).unwrap())
        .unwrap();
    let seed = v(&[1.0, 1.0, 1.0], &[3]);
    let opts = |s: &T| GradOptions {
        grad_outputs: Some(vec![s.clone()]),
        ..Default::default()
    };
    let g = grad(&[y], &[x.clone()], opts(&seed)).unwrap();
    assert_eq!(g[0].as_ref().unwrap().to_vec(), vec![6.0, 60.0, 600.0]);
    // x + x + x: add's backward hands the seed itself to both parents, so every sum reads
    // the caller's seed, which must stay as it was.
    let z = x.add(&x).unwrap().add(&x).unwrap();
    let g = grad(&[z], &[x], opts(&seed)).unwrap();
    assert_eq!(g[0].as_ref().unwrap().to_vec(), vec![3.0, 3.0, 3.0]);
    assert_eq!(seed.to_vec(), vec![1.0, 1.0, 1.0]);
    assert_eq!(a.to_vec(), vec![1.0, 10.0, 100.0]);
}

#[test]
fn without_create_graph_gradients_are_constants() {
    let x = v(&[1.0, 2.0], &[2]).requires_grad_();
    let y = x.powf(3.0).unwrap().sum_all().unwrap();
    let g = grad(&[y.clone()], &[x.clone()], GradOptions::default()).unwrap()[0]
        .clone()
        .unwrap();
    assert!(!g.requires_grad());
    let g2 = grad(&[y], &[x], GradOptions::create_graph()).unwrap()[0]
        .clone()
        .unwrap();
    assert!(g2.requires_grad());
}

#[test]
fn unused_inputs_error_or_none() {
    let x = v(&[1.0], &[1]).requires_grad_();
    let z = v(&[1.0], &[1]).requires_grad_();
    let y = x.exp().unwrap().sum_all().unwrap();
    let err = grad(
        &[y.clone()],
        &[x.clone(), z.clone()],
        GradOptions::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("input 1"), "{err}");
    let g = grad(
        &[y.clone()],
        &[x.clone(), z.clone()],
        GradOptions {
            allow_unused: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(g[0].is_some() && g[1].is_none());
    let g = grad_or_zeros(&[y], &[x, z], false).unwrap();
    assert_eq!(g[1].to_vec(), vec![0.0]);
}

#[test]
fn inputs_that_do_not_require_grad_are_rejected() {
    let x = v(&[1.0], &[1]);
    let y = x.exp().unwrap();
    assert!(grad(&[y], &[x], GradOptions::default())
        .unwrap_err()
        .to_string()
        .contains("requires_grad"));
}

#[test]
fn grad_outputs_give_vector_jacobian_products() {
    let x = v(&[1.0, 2.0, 3.0], &[3]).requires_grad_();
    let y = x.square().unwrap();
    let u = v(&[1.0, 0.5, -1.0], &[3]);
    let g = grad(
        &[y.clone()],
        &[x.clone()],
        GradOptions {
            grad_outputs: Some(vec![u]),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(g[0].as_ref().unwrap().to_vec(), vec![2.0, 2.0, -6.0]);
    // A non-scalar output without grad_outputs is an error.
    assert!(grad(&[y.clone()], &[x.clone()], GradOptions::default()).is_err());
    // A grad_output of the wrong shape names both shapes.
    let e = grad(
        &[y],
        &[x],
        GradOptions {
            grad_outputs: Some(vec![T::zeros(&[2])]),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("[2]") && e.to_string().contains("[3]"),
        "{e}"
    );
}

#[test]
fn gradient_with_respect_to_an_intermediate_tensor() {
    let x = v(&[1.5], &[1]).requires_grad_();
    let h = x.mul_scalar(2.0).unwrap(); // an intermediate, like MAML's fast weights
    let y = h.square().unwrap().sum_all().unwrap();
    let g = grad(&[y], &[h, x], GradOptions::default()).unwrap();
    assert_eq!(g[0].as_ref().unwrap().to_vec(), vec![6.0]);
    assert_eq!(g[1].as_ref().unwrap().to_vec(), vec![12.0]);
}

#[test]
fn no_grad_and_detach_stop_history() {
    let x = v(&[1.0], &[1]).requires_grad_();
    let y = no_grad(|| x.exp().unwrap());
    assert!(!y.requires_grad() && !y.has_grad_fn());
    assert!(furrow::is_grad_enabled());
    let d = x.exp().unwrap().detach();
    assert!(!d.requires_grad());
    assert!(x.exp().unwrap().has_grad_fn());
}

#[test]
fn second_order_through_an_inner_step_matches_hand_derivation() {
    // theta' = theta - a * dL/dtheta with L = theta^2 (so theta' = theta (1 - 2a));
    // outer loss M = theta'^2 => dM/dtheta = 2 theta (1-2a)^2 with second order,
    // and 2 theta (1-2a) with first order (inner gradient treated as a constant).
    let a = 0.1;
    let th = v(&[3.0], &[1]).requires_grad_();
    for (create, expect) in [
        (true, 2.0 * 3.0 * (1.0f64 - 2.0 * a).powi(2)),
        (false, 2.0 * 3.0 * (1.0 - 2.0 * a)),
    ] {
        let l = th.square().unwrap().sum_all().unwrap();
        let gi = grad(
            &[l],
            &[th.clone()],
            GradOptions {
                create_graph: create,
                ..Default::default()
            },
        )
        .unwrap()[0]
            .clone()
            .unwrap();
        let fast = th.sub(&gi.mul_scalar(a).unwrap()).unwrap();
        let m = fast.square().unwrap().sum_all().unwrap();
        let g = grad(&[m], &[th.clone()], GradOptions::default()).unwrap()[0]
            .clone()
            .unwrap();
        assert!(
            (g.to_vec()[0] - expect).abs() < 1e-12,
            "create_graph={create}: {} vs {expect}",
            g.to_vec()[0]
        );
    }
}

#[test]
fn ndarray_round_trip_and_access() {
    let a = ndarray::Array::from_shape_vec((2, 3), vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
    let t = Tensor::<f32>::from_ndarray(&a);
    assert_eq!(t.shape(), &[2, 3]);
    assert_eq!(t.get(&[1, 2]).unwrap(), 6.0);
    assert!(t.get(&[2, 0]).is_err());
    assert_eq!(
        t.to_ndarray()
            .into_dimensionality::<ndarray::Ix2>()
            .unwrap(),
        a
    );
    let tt = Tensor::<f32>::from_ndarray(&a.t());
    assert_eq!(tt.to_vec(), vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
    assert_eq!(t.cast::<f64>().to_vec(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    assert!(Tensor::<f32>::from_vec(vec![1.0; 5], &[2, 3]).is_err());
    assert_eq!(Tensor::<f32>::scalar(2.5).item().unwrap(), 2.5);
}

#[test]
fn seeded_random_tensors_are_reproducible() {
    assert_eq!(
        T::randn(&[10], 0.0, 1.0, 3).to_vec(),
        T::randn(&[10], 0.0, 1.0, 3).to_vec()
    );
    assert_ne!(
        T::randn(&[10], 0.0, 1.0, 3).to_vec(),
        T::randn(&[10], 0.0, 1.0, 4).to_vec()
    );
    let u = T::rand_uniform(&[1000], -2.0, 3.0, 5);
    assert!(u.to_vec().iter().all(|&x| (-2.0..3.0).contains(&x)));
    let n = T::randn(&[20000], 1.0, 2.0, 6).to_vec();
    let mean = n.iter().sum::<f64>() / n.len() as f64;
    let var = n.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n.len() as f64;
    assert!(
        (mean - 1.0).abs() < 0.05 && (var.sqrt() - 2.0).abs() < 0.05,
        "{mean} {var}"
    );
}

#[test]
fn f32_and_f64_share_one_implementation() {
    let a = Tensor::<f32>::from_vec(vec![1.0, 2.0], &[2])
        .unwrap()
        .requires_grad_();
    let y = a.exp().unwrap().sum_all().unwrap();
    let g = grad(&[y], &[a], GradOptions::default()).unwrap()[0]
        .clone()
        .unwrap();
    assert!((g.to_vec()[1] - 2.0f32.exp()).abs() < 1e-5);
    assert_eq!(furrow::Float::to_f64(g.to_vec()[0]) as f32, 1.0f32.exp());
}
