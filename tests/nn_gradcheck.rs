//! First- and second-order gradient checks (f64) for conv2d, batch norm, max-pool and bilinear
//! upsampling, at odd sizes, stride 2, padding, batch 1, one channel and non-square shapes.

use furrow::check::{gradcheck, gradcheck_order, gradgradcheck, CheckOptions};
use furrow::{grad, GradOptions, Result, Tensor};
use furrow_kernels::conv::Conv2dGeom;

type T = Tensor<f64>;

fn rnd(shape: &[usize], seed: u64) -> T {
    T::randn(shape, 0.0, 1.0, seed).requires_grad_()
}

fn both(f: impl Fn(&[T]) -> Result<T>, xs: &[T]) {
    let o = CheckOptions::default();
    if let Err(e) = gradcheck(&f, xs, &o) {
        panic!("gradcheck: {e}");
    }
    if let Err(e) = gradgradcheck(&f, xs, &o) {
        panic!("gradgradcheck: {e}");
    }
}

#[test]
fn conv2d_shapes() {
    // (x shape, weight shape, stride, pad, bias)
    type Case<'a> = (&'a [usize], &'a [usize], usize, usize, bool);
    let cases: &[Case] = &[
        (&[1, 1, 5, 5], &[1, 1, 3, 3], 1, 1, false),
        (&[2, 3, 5, 6], &[4, 3, 3, 3], 1, 1, true),
        (&[2, 2, 7, 5], &[3, 2, 3, 3], 2, 1, false),
        (&[1, 3, 9, 8], &[2, 3, 7, 7], 2, 3, false),
        (&[2, 4, 4, 3], &[3, 4, 1, 1], 1, 0, true),
        (&[1, 3, 5, 7], &[2, 3, 1, 1], 2, 0, false),
        (&[1, 2, 6, 4], &[2, 2, 2, 3], 1, 0, true),
    ];
    for (i, &(xs, ws, s, p, b)) in cases.iter().enumerate() {
        let (x, w) = (rnd(xs, i as u64), rnd(ws, 100 + i as u64));
        if b {
            let bias = rnd(&[ws[0]], 200 + i as u64);
            both(
                move |t| t[0].conv2d(&t[1], Some(&t[2]), s, p),
                &[x, w, bias],
            );
        } else {
            both(move |t| t[0].conv2d(&t[1], None, s, p), &[x, w]);
        }
    }
}

#[test]
fn conv2d_gradient_ops_are_themselves_differentiable() {
    let g = Conv2dGeom {
        n: 2,
        c_in: 2,
        h: 5,
        w: 4,
        c_out: 3,
        kh: 3,
        kw: 3,
        stride: 2,
        pad: 1,
    };
    let gy = rnd(&[2, 3, g.out_h(), g.out_w()], 1);
    let w = rnd(&[3, 2, 3, 3], 2);
    let x = rnd(&[2, 2, 5, 4], 3);
    both(move |t| t[0].conv2d_input_grad(&t[1], &g), &[gy.clone(), w]);
    both(move |t| t[0].conv2d_weight_grad(&t[1], &g), &[x, gy]);
}

#[test]
fn conv2d_third_order_through_a_nonlinearity() {
    let x = rnd(&[1, 2, 4, 4], 5);
    let w = rnd(&[2, 2, 3, 3], 6);
    gradcheck_order(
        |t: &[T]| t[0].conv2d(&t[1], None, 1, 1)?.powf(2.0),
        &[x, w],
        3,
        &CheckOptions::default(),
    )
    .unwrap();
}

#[test]
fn batch_norm_train_and_eval() {
    for (i, s) in [
        &[2usize, 3, 3, 2][..],
        &[1, 1, 4, 3],
        &[3, 2, 1, 1],
        &[2, 1, 5, 1],
    ]
    .iter()
    .enumerate()
    {
        let c = s[1];
        let x = rnd(s, 10 + i as u64);
        let gm = T::randn(&[c], 1.0, 0.2, 20 + i as u64).requires_grad_();
        let bt = rnd(&[c], 30 + i as u64);
        let wgt = T::randn(s, 0.0, 1.0, 40 + i as u64);
        both(
            |t| t[0].batch_norm_train(&t[1], &t[2], 1e-5)?.0.mul(&t[3]),
            &[x.clone(), gm.clone(), bt.clone(), wgt.clone()],
        );
        both(
            |t| t[0].batch_norm_train_relu(&t[1], &t[2], 1e-5)?.0.mul(&t[3]),
            &[x.clone(), gm.clone(), bt.clone(), wgt.clone()],
        );
        let mean: Vec<f64> = (0..c).map(|k| 0.1 * k as f64).collect();
        let var: Vec<f64> = (0..c).map(|k| 1.0 + 0.3 * k as f64).collect();
        both(
            |t| {
                t[0].batch_norm_eval(&t[1], &t[2], &mean, &var, 1e-5)?
                    .square()
            },
            &[x.clone(), gm.clone(), bt.clone()],
        );
        both(
            |t| {
                t[0].batch_norm_eval_relu(&t[1], &t[2], &mean, &var, 1e-5)?
                    .mul(&t[3])
            },
            &[x, gm, bt, wgt],
        );
    }
}

#[test]
fn batch_norm_fast_backward_matches_the_differentiable_formula() {
    let x = rnd(&[3, 4, 5, 6], 50);
    let gm = T::randn(&[4], 1.0, 0.2, 51).requires_grad_();
    let bt = rnd(&[4], 52);
    let w = T::randn(&[3, 4, 5, 6], 0.0, 1.0, 53);
    let ps = [x, gm, bt];
    let loss = || {
        ps[0]
            .batch_norm_train(&ps[1], &ps[2], 1e-5)
            .unwrap()
            .0
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let fast = grad(&[loss()], &ps, GradOptions::default()).unwrap();
    let slow = grad(&[loss()], &ps, GradOptions::create_graph()).unwrap();
    for (f, s) in fast.iter().zip(&slow) {
        let (f, s) = (f.as_ref().unwrap().to_vec(), s.as_ref().unwrap().to_vec());
        for (a, b) in f.iter().zip(&s) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }
}

#[test]
fn batch_norm_statistics() {
    let x = T::from_vec((0..16).map(|v| v as f64).collect(), &[2, 2, 2, 2]).unwrap();
    let (y, st) = x
        .batch_norm_train(&T::ones(&[2]), &T::zeros(&[2]), 1e-5)
        .unwrap();
    // channel 0 holds 0..4 and 8..12: mean 5.5, biased variance 17.25
    assert!(
        (st.mean[0] - 5.5).abs() < 1e-12 && (st.var[0] - 17.25).abs() < 1e-12,
        "{st:?}"
    );
    assert_eq!(st.count, 8);
    let m: f64 = y
        .narrow(1, 0, 1)
        .unwrap()
        .mean_all()
        .unwrap()
        .item()
        .unwrap();
    assert!(m.abs() < 1e-12);
    assert!(T::zeros(&[1, 2, 1, 1])
        .batch_norm_train(&T::ones(&[2]), &T::zeros(&[2]), 1e-5)
        .is_err());
    let e = T::zeros(&[2, 3, 2, 2])
        .batch_norm_train(&T::ones(&[2]), &T::zeros(&[2]), 1e-5)
        .unwrap_err();
    assert!(e.to_string().contains("[2]"), "{e}");
}

#[test]
fn max_pool_and_its_scatter_gather() {
    for (i, &(s, k, st, p)) in [
        (&[1usize, 1, 5, 5][..], 3usize, 2usize, 1usize),
        (&[2, 2, 6, 7], 3, 2, 1),
        (&[1, 3, 4, 4], 2, 2, 0),
        (&[2, 1, 5, 3], 3, 1, 1),
    ]
    .iter()
    .enumerate()
    {
        // Distinct values so no ties sit within eps of each other.
        let n: usize = s.iter().product();
        let mut v: Vec<f64> = (0..n).map(|j| ((j * 37 + 11) % n) as f64 * 0.1).collect();
        v.iter_mut().for_each(|x| *x += 0.01 * ((i + 1) as f64));
        let x = T::from_vec(v, s).unwrap().requires_grad_();
        both(move |t| t[0].max_pool2d(k, st, p)?.square(), &[x]);
    }
}

#[test]
fn bilinear_upsample_and_adjoint() {
    for (i, &(s, oh, ow, ac)) in [
        (&[1usize, 1, 2, 3][..], 4usize, 6usize, true),
        (&[2, 2, 3, 3], 6, 6, true),
        (&[1, 2, 3, 4], 6, 8, false),
        (&[1, 1, 4, 3], 5, 7, false),
        (&[1, 1, 1, 2], 2, 4, true),
    ]
    .iter()
    .enumerate()
    {
        let x = rnd(s, 70 + i as u64);
        both(
            move |t| t[0].upsample_bilinear2d(oh, ow, ac)?.square(),
            &[x],
        );
        let gy = rnd(&[s[0], s[1], oh, ow], 80 + i as u64);
        let (h, w) = (s[2], s[3]);
        both(
            move |t| t[0].upsample_bilinear2d_adjoint(h, w, ac)?.square(),
            &[gy],
        );
    }
}

#[test]
fn upsample_concat_is_concat_of_skip_and_upsample_and_twice_differentiable() {
    for (i, &(cs, xs, ac)) in [
        (&[1usize, 2, 4, 6][..], &[1usize, 3, 2, 3][..], true),
        (&[2, 1, 5, 4], &[2, 2, 3, 2], false),
    ]
    .iter()
    .enumerate()
    {
        let (skip, x) = (rnd(cs, 60 + i as u64), rnd(xs, 65 + i as u64));
        let (oh, ow) = (cs[2], cs[3]);
        let fused = skip.upsample_concat(&x, oh, ow, ac).unwrap();
        let up = x.upsample_bilinear2d(oh, ow, ac).unwrap();
        let plain = T::concat(&[skip.clone(), up], 1).unwrap();
        assert_eq!(fused.shape(), plain.shape());
        assert_eq!(fused.to_vec(), plain.to_vec());
        // Squared: square's backward reads the output, which the graph recomputes.
        both(
            move |t| t[0].upsample_concat(&t[1], oh, ow, ac)?.square(),
            &[skip, x],
        );
    }
    let e = rnd(&[1, 2, 4, 6], 1)
        .upsample_concat(&rnd(&[2, 3, 2, 3], 2), 4, 6, true)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("upsample_concat") && e.contains("[1, 2, 4, 6]") && e.contains("[2, 3, 2, 3]"),
        "{e}"
    );
}

#[test]
fn a_small_conv_net_is_twice_differentiable() {
    // conv -> BN -> relu -> maxpool -> upsample -> concat skip -> conv, as in the keypoint net.
    let x = rnd(&[2, 2, 4, 4], 90);
    let w1 = rnd(&[3, 2, 3, 3], 91);
    let g1 = T::randn(&[3], 1.0, 0.1, 92).requires_grad_();
    let b1 = rnd(&[3], 93);
    let w2 = rnd(&[2, 5, 3, 3], 94);
    let f = |t: &[T]| -> Result<T> {
        let h = t[0].conv2d(&t[1], None, 1, 1)?;
        let h = h.batch_norm_train(&t[2], &t[3], 1e-5)?.0.relu()?;
        let p = h.max_pool2d(3, 2, 1)?.upsample_bilinear2d(4, 4, true)?;
        let cat = T::concat(&[t[0].clone(), p], 1)?;
        cat.conv2d(&t[4], None, 1, 1)?.square()?.mean_all()
    };
    let o = CheckOptions {
        atol: 1e-4,
        ..Default::default()
    };
    gradcheck(
        f,
        &[x.clone(), w1.clone(), g1.clone(), b1.clone(), w2.clone()],
        &o,
    )
    .unwrap();
    gradgradcheck(f, &[x, w1, g1, b1, w2], &o).unwrap();
}

#[test]
fn nn_shape_errors_are_clear() {
    let x = T::zeros(&[1, 3, 8, 8]);
    let e = x
        .conv2d(&T::zeros(&[4, 2, 3, 3]), None, 1, 1)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("conv2d") && e.contains("[1, 3, 8, 8]") && e.contains("[4, 2, 3, 3]"),
        "{e}"
    );
    assert!(x.conv2d(&T::zeros(&[4, 3, 9, 9]), None, 1, 0).is_err());
    assert!(T::zeros(&[3, 8, 8])
        .conv2d(&T::zeros(&[4, 3, 3, 3]), None, 1, 1)
        .is_err());
    assert!(x.max_pool2d(3, 2, 2).is_err());
    assert!(T::zeros(&[8, 8]).upsample_bilinear2d(16, 16, true).is_err());
}

#[test]
fn batch_norm_gradient_ops_are_differentiable_twice() {
    for (i, s) in [&[2usize, 3, 3, 2][..], &[1, 2, 4, 3], &[3, 1, 2, 1]]
        .iter()
        .enumerate()
    {
        let c = s[1];
        let (gy, x) = (rnd(s, 60 + i as u64), rnd(s, 70 + i as u64));
        let gm = T::randn(&[c], 1.0, 0.2, 80 + i as u64).requires_grad_();
        let w = T::randn(s, 0.0, 1.0, 90 + i as u64);
        both(
            |t| t[0].batch_norm_input_grad(&t[1], &t[2], 1e-5)?.mul(&t[3]),
            &[gy.clone(), x.clone(), gm.clone(), w.clone()],
        );
        both(
            |t| t[0].batch_norm_weight_grad(&t[1], 1e-5)?.mul(&t[2]),
            &[gy.clone(), x.clone(), T::randn(&[c], 0.0, 1.0, 5)],
        );
        both(
            |t| t[0].batch_norm_normalize(1e-5)?.mul(&t[1]),
            &[x.clone(), w.clone()],
        );
        both(|t| t[0].batch_norm_invstd(1e-5)?.square(), &[x.clone()]);
        both(|t| t[0].relu_backward(&t[1])?.mul(&t[2]), &[gy, x, w]);
    }
}

#[test]
fn batch_norm_third_order() {
    let x = rnd(&[2, 2, 3, 2], 11);
    let gm = T::randn(&[2], 1.0, 0.2, 12).requires_grad_();
    let bt = rnd(&[2], 13);
    let w = T::randn(&[2, 2, 3, 2], 0.0, 1.0, 14);
    gradcheck_order(
        |t| t[0].batch_norm_train(&t[1], &t[2], 1e-5)?.0.mul(&t[3]),
        &[x, gm, bt, w],
        3,
        &CheckOptions::default(),
    )
    .unwrap();
}

#[test]
fn recomputed_outputs_third_order() {
    // The three ops whose outputs the graph recomputes rather than keeps, chained: a fast
    // batch-norm scale (sub_scaled), batch norm + ReLU, then upsample_concat; each pass of
    // the check recomputes them under create_graph.
    let x = rnd(&[2, 2, 3, 2], 21);
    let gm = T::randn(&[2], 1.0, 0.2, 22).requires_grad_();
    let g = rnd(&[2], 23);
    let lr = T::full(&[1], 0.1).requires_grad_();
    let bt = rnd(&[2], 24);
    let skip = rnd(&[2, 1, 6, 4], 25);
    let w = T::randn(&[2, 3, 6, 4], 0.0, 1.0, 26);
    gradcheck_order(
        |t| {
            let fast = t[1].sub_scaled(&t[2], &t[3])?;
            let y = t[0].batch_norm_train_relu(&fast, &t[4], 1e-5)?.0;
            t[5].upsample_concat(&y, 6, 4, true)?.mul(&t[6])
        },
        &[x, gm, g, lr, bt, skip, w],
        3,
        &CheckOptions::default(),
    )
    .unwrap();
}

#[test]
fn batch_norm_input_grad_rejects_mismatched_shapes() {
    let e = T::ones(&[2, 3, 2, 2])
        .batch_norm_input_grad(&T::ones(&[2, 3, 2, 1]), &T::ones(&[3]), 1e-5)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("[2, 3, 2, 2]") && e.contains("[2, 3, 2, 1]"),
        "{e}"
    );
    let e = T::ones(&[2, 3, 2, 2])
        .batch_norm_input_grad(&T::ones(&[2, 3, 2, 2]), &T::ones(&[2]), 1e-5)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[2]") && e.contains("3 channels"), "{e}");
}

#[test]
fn batch_norm_input_grad_fast_backward_matches_its_formula() {
    let s = [3usize, 4, 5, 6];
    let ps = [
        rnd(&s, 1),
        rnd(&s, 2),
        T::randn(&[4], 1.0, 0.3, 3).requires_grad_(),
    ];
    let w = T::randn(&s, 0.0, 1.0, 4);
    let loss = || {
        ps[0]
            .batch_norm_input_grad(&ps[1], &ps[2], 1e-5)
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let fast = grad(&[loss()], &ps, GradOptions::default()).unwrap();
    let slow = grad(&[loss()], &ps, GradOptions::create_graph()).unwrap();
    for (f, s) in fast.iter().zip(&slow) {
        let (f, s) = (f.as_ref().unwrap().to_vec(), s.as_ref().unwrap().to_vec());
        assert_eq!(f.len(), s.len());
        for (a, b) in f.iter().zip(&s) {
            assert!((a - b).abs() < 1e-10 * (1.0 + b.abs()), "{a} vs {b}");
        }
    }
}
