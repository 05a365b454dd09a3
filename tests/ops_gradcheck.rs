//! First- and second-order gradient checks (f64, central differences) for every engine op,
//! on several shapes including broadcasting, size-1 axes and non-square matrices; third order
//! for a few; and proof that the checker catches a wrong derivative.

use furrow::check::{gradcheck, gradcheck_order, gradgradcheck, CheckError, CheckOptions};
use furrow::{Result, Tensor};

type T = Tensor<f64>;

fn rnd(shape: &[usize], seed: u64) -> T {
    T::randn(shape, 0.0, 1.0, seed).requires_grad_()
}

/// Values bounded away from zero (for abs, relu and friends whose kinks break finite differences).
fn away(shape: &[usize], seed: u64) -> T {
    let v: Vec<f64> = T::randn(shape, 0.0, 1.0, seed)
        .to_vec()
        .into_iter()
        .map(|x| if x >= 0.0 { x + 0.2 } else { x - 0.2 })
        .collect();
    T::from_vec(v, shape).unwrap().requires_grad_()
}

fn positive(shape: &[usize], seed: u64) -> T {
    let v: Vec<f64> = T::rand_uniform(shape, 0.5, 2.0, seed).to_vec();
    T::from_vec(v, shape).unwrap().requires_grad_()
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

const BIN_SHAPES: &[(&[usize], &[usize])] = &[
    (&[3], &[3]),
    (&[2, 3], &[2, 3]),
    (&[2, 3], &[3]),
    (&[2, 1, 4], &[3, 1]),
    (&[1], &[2, 3]),
    (&[], &[2, 2]),
    (&[2, 1], &[1, 5]),
];

#[test]
fn add_sub_mul_broadcasting() {
    for (i, (a, b)) in BIN_SHAPES.iter().enumerate() {
        let (x, y) = (rnd(a, i as u64), rnd(b, 100 + i as u64));
        both(|t| t[0].add(&t[1]), &[x.clone(), y.clone()]);
        both(|t| t[0].sub(&t[1]), &[x.clone(), y.clone()]);
        both(|t| t[0].mul(&t[1]), &[x.clone(), y.clone()]);
    }
}

#[test]
fn div_broadcasting() {
    for (i, (a, b)) in BIN_SHAPES.iter().enumerate() {
        both(
            |t| t[0].div(&t[1]),
            &[rnd(a, i as u64), positive(b, 50 + i as u64)],
        );
    }
}

#[test]
fn only_one_side_requires_grad() {
    let x = rnd(&[2, 3], 1);
    let c = T::randn(&[3], 0.0, 1.0, 2);
    both(|t| t[0].mul(&t[1])?.mul(&t[0]), &[x, c]);
}

#[test]
fn unary_ops() {
    for (i, s) in [&[4usize][..], &[2, 3], &[1, 3, 1]].iter().enumerate() {
        let sd = i as u64 * 10;
        both(|t| t[0].neg(), &[rnd(s, sd)]);
        both(|t| t[0].exp(), &[rnd(s, sd + 1)]);
        both(|t| t[0].log(), &[positive(s, sd + 2)]);
        both(|t| t[0].sqrt(), &[positive(s, sd + 3)]);
        both(|t| t[0].powf(2.5), &[positive(s, sd + 4)]);
        both(|t| t[0].powf(-1.5), &[positive(s, sd + 5)]);
        both(|t| t[0].abs(), &[away(s, sd + 6)]);
        both(|t| t[0].relu(), &[away(s, sd + 7)]);
        both(
            |t| t[0].add_scalar(3.0)?.mul_scalar(-0.5),
            &[rnd(s, sd + 8)],
        );
        both(|t| t[0].square(), &[rnd(s, sd + 9)]);
    }
}

#[test]
fn relu_then_smooth_has_correct_second_derivative() {
    // relu'' = 0 away from the kink, so this checks the mask is a constant in the graph.
    both(|t| t[0].relu()?.powf(3.0), &[away(&[2, 5], 3)]);
}

#[test]
fn sum_mean_max() {
    let x = rnd(&[2, 3, 4], 5);
    for axes in [&[0isize][..], &[1], &[2], &[-1], &[0, 2], &[0, 1, 2]] {
        for keep in [false, true] {
            both(|t| t[0].sum(axes, keep), &[x.clone()]);
            both(|t| t[0].mean(axes, keep)?.square(), &[x.clone()]);
        }
    }
    both(|t| t[0].sum_all(), &[rnd(&[1, 1], 6)]);
    both(|t| t[0].mean_all(), &[rnd(&[3, 1, 2], 6)]);
    for axis in [0isize, 1, 2, -1] {
        for keep in [false, true] {
            both(|t| t[0].max(axis, keep)?.square(), &[x.clone()]);
        }
    }
    both(|t| t[0].max(0, false), &[rnd(&[1, 4], 7)]);
}

#[test]
fn shape_ops() {
    let x = rnd(&[2, 3, 4], 8);
    both(|t| t[0].reshape(&[4, 6])?.square(), &[x.clone()]);
    both(
        |t| {
            t[0].permute(&[2, 0, 1])?
                .mul(&t[0].permute(&[2, 0, 1])?.exp()?)
        },
        &[x.clone()],
    );
    both(|t| t[0].transpose(0, -1)?.square(), &[x.clone()]);
    both(|t| t[0].narrow(1, 1, 2)?.square(), &[x.clone()]);
    both(|t| t[0].narrow(-1, 0, 1)?.exp(), &[x.clone()]);
    both(
        |t| t[0].unsqueeze(1)?.expand(&[2, 5, 3, 4])?.square(),
        &[x.clone()],
    );
    both(|t| t[0].expand(&[3, 2, 3, 4])?.square(), &[x.clone()]);
    let y = rnd(&[2, 1, 4], 9);
    both(
        |t| T::concat(&[t[0].clone(), t[1].clone()], 1)?.square(),
        &[x.clone(), y.clone()],
    );
    let z = rnd(&[2, 3, 4], 10);
    both(
        |t| T::stack(&[t[0].clone(), t[1].clone()], 0)?.square(),
        &[x.clone(), z.clone()],
    );
    both(
        |t| T::stack(&[t[0].clone(), t[1].clone()], 3)?.exp(),
        &[x, z],
    );
    both(|t| t[0].sum_to(&[1, 4])?.square(), &[rnd(&[3, 2, 4], 11)]);
}

#[test]
fn matmul_2d_and_batched() {
    let cases: &[(&[usize], &[usize])] = &[
        (&[3, 4], &[4, 2]),
        (&[1, 5], &[5, 1]),
        (&[2, 3, 4], &[2, 4, 5]),
        (&[2, 3, 4], &[4, 2]),
        (&[3, 1, 2, 3], &[4, 3, 2]),
    ];
    for (i, (a, b)) in cases.iter().enumerate() {
        both(
            |t| t[0].matmul(&t[1]),
            &[rnd(a, 20 + i as u64), rnd(b, 30 + i as u64)],
        );
    }
    // Non-linear use so the second derivative is not trivially zero.
    both(
        |t| t[0].matmul(&t[0].transpose(0, 1)?)?.square(),
        &[rnd(&[3, 2], 40)],
    );
}

#[test]
fn softmax_and_log_softmax() {
    for (i, s) in [&[5usize][..], &[2, 3], &[2, 3, 4], &[3, 1]]
        .iter()
        .enumerate()
    {
        for axis in 0..s.len() as isize {
            let x = rnd(s, 60 + i as u64);
            // Weighted so the check is not of a constant (softmax sums to one).
            let w = T::randn(s, 0.0, 1.0, 70 + i as u64);
            both(|t| t[0].softmax(axis)?.mul(&t[1]), &[x.clone(), w.clone()]);
            both(
                |t| t[0].log_softmax(axis)?.mul(&t[1]),
                &[x.clone(), w.clone()],
            );
        }
    }
}

#[test]
fn where_selects_and_routes_gradients() {
    let c = T::from_vec(vec![1.0, 0.0, 0.0, 1.0, 1.0, 0.0], &[2, 3]).unwrap();
    both(
        |t| T::where_cond(&t[0], &t[1], &t[2])?.square(),
        &[c.clone(), rnd(&[2, 3], 80), rnd(&[3], 81)],
    );
    both(|t| t[1].mul(&t[0])?.exp(), &[c, rnd(&[2, 3], 82)]);
}

#[test]
fn third_order_for_exp_polynomial_softmax() {
    let o = CheckOptions::default();
    let x = rnd(&[3], 90);
    gradcheck_order(|t: &[T]| t[0].exp()?.mul(&t[0]), &[x.clone()], 3, &o).unwrap();
    gradcheck_order(
        |t: &[T]| t[0].powf(4.0)?.add(&t[0].powf(3.0)?.mul_scalar(-2.0)?),
        &[positive(&[4], 91)],
        3,
        &o,
    )
    .unwrap();
    let w = T::randn(&[2, 3], 0.0, 1.0, 92);
    gradcheck_order(
        |t: &[T]| t[0].softmax(1)?.mul(&t[1]),
        &[rnd(&[2, 3], 93), w],
        3,
        &o,
    )
    .unwrap();
    gradcheck_order(
        |t: &[T]| t[0].log_softmax(0)?.sum_all(),
        &[rnd(&[4], 94)],
        3,
        &o,
    )
    .unwrap();
}

#[test]
fn checker_catches_a_wrong_derivative() {
    // An op whose backward is deliberately wrong (2x instead of 3x^2 for x^3) must fail, and
    // the report must name the worst element.
    let x = positive(&[3], 95);
    let wrong = |t: &[T]| -> Result<T> {
        // x^3 forward, but the gradient flows through x^2 * 2x/x ... built as detach tricks:
        // y = x^3 (value) with gradient 2x: y = x.detach()^3 - x.detach()^2 + x^2
        let d = t[0].detach();
        d.powf(3.0)?.sub(&d.powf(2.0)?)?.add(&t[0].powf(2.0)?)
    };
    let err = gradcheck(wrong, &[x], &CheckOptions::default()).unwrap_err();
    match &err {
        CheckError::Mismatch {
            analytical,
            numerical,
            failures,
            ..
        } => {
            assert!((analytical - numerical).abs() > 0.1, "{err}");
            assert_eq!(*failures, 3, "{err}");
        }
        other => panic!("expected a mismatch, got {other}"),
    }
    assert!(err.to_string().contains("analytical"));
    // A wrong second derivative only: f(x) = 3 x0^2 x - 2 x0^3 with x0 = x detached has the
    // right value and gradient 3x^2 at every point, but its recorded gradient is constant in x,
    // so its recorded second derivative is 0 instead of 6x. gradcheck passes, gradgradcheck fails.
    let y = positive(&[2], 96);
    let wrong2 = |t: &[T]| -> Result<T> {
        let d = t[0].detach();
        d.powf(2.0)?
            .mul_scalar(3.0)?
            .mul(&t[0])?
            .add(&d.powf(3.0)?.mul_scalar(-2.0)?)
    };
    gradcheck(wrong2, &[y.clone()], &CheckOptions::default()).unwrap();
    match gradgradcheck(wrong2, &[y], &CheckOptions::default()) {
        Err(CheckError::Mismatch {
            order: 2,
            analytical,
            numerical,
            ..
        }) => {
            assert!((analytical - numerical).abs() > 0.1)
        }
        other => panic!("expected an order-2 mismatch, got {other:?}"),
    }
}

#[test]
fn shape_errors_name_op_and_shapes() {
    let a = T::zeros(&[2, 3]);
    let b = T::zeros(&[4]);
    let e = a.add(&b).unwrap_err().to_string();
    assert!(
        e.contains("add") && e.contains("[2, 3]") && e.contains("[4]"),
        "{e}"
    );
    let e = a.matmul(&T::zeros(&[2, 3])).unwrap_err().to_string();
    assert!(e.contains("matmul") && e.contains("[2, 3]"), "{e}");
    let e = a.reshape(&[7]).unwrap_err().to_string();
    assert!(e.contains("reshape") && e.contains("[7]"), "{e}");
    let e = a.narrow(1, 2, 2).unwrap_err().to_string();
    assert!(e.contains("narrow"), "{e}");
    let e = T::concat(&[a.clone(), b], 0).unwrap_err().to_string();
    assert!(e.contains("concat"), "{e}");
    assert!(a.sum(&[2], false).is_err());
}

#[test]
fn sub_scaled_is_the_lslr_update() {
    let (x, g) = (rnd(&[3, 4], 1), rnd(&[3, 4], 2));
    let lr = rnd(&[1], 3);
    // Squared so that the second derivative in lr and g is not zero.
    both(
        |t| t[0].sub_scaled(&t[1], &t[2])?.square(),
        &[x.clone(), g.clone(), lr.clone()],
    );
    let want: Vec<f64> = x
        .to_vec()
        .iter()
        .zip(g.to_vec())
        .map(|(x, g)| x - lr.to_vec()[0] * g)
        .collect();
    assert_eq!(x.sub_scaled(&g, &lr).unwrap().to_vec(), want);
    let e = x.sub_scaled(&g, &rnd(&[2], 4)).unwrap_err().to_string();
    assert!(e.contains("[2]"), "{e}");
}
