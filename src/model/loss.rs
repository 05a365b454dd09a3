//! The training loss (KL divergence, batchmean) and the test metric (argmax L1).

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use std::sync::Arc;

/// `[b, c, h, w]` of two tensors that must share that shape.
fn same_bchw<T: Float>(
    op: &'static str,
    logits: &Tensor<T>,
    target: &Tensor<T>,
) -> Result<[usize; 4]> {
    match *logits.shape() {
        [b, c, h, w] if logits.shape() == target.shape() => Ok([b, c, h, w]),
        _ => Err(Error::shape(
            op,
            format!(
                "logits {:?} and target {:?} must be the same [b, c, h, w]",
                logits.shape(),
                target.shape()
            ),
        )),
    }
}

/// `KLDivLoss(reduction='batchmean')` of target heatmaps against the logits' per-channel
/// softmax over all cells: `sum(t * (log t - log_softmax(logits))) / batch`.
///
/// `logits` and `target` are `[b, c, h, w]`; the target is a constant (no gradient).
///
/// The value is computed in f64 from the stored logits and targets, element by element as
/// `t (log t - log_softmax)` (PyTorch's pointwise form): the two halves `sum t log t` and
/// `sum t log_softmax` are each about `b c log(h w)` in size while their difference, the loss,
/// is a small fraction of that, so subtracting the two sums in f32 (as an earlier version did)
/// left 25-90 times PyTorch's float32 error in the loss. The gradient w.r.t. the logits,
/// `(softmax(logits) sum(t) - t) / b`, is likewise formed in f64 and rounded once (the two
/// terms nearly cancel on the nearly flat targets), by an op whose own derivative is made of
/// engine ops, so the loss can be differentiated to any order.
pub fn kl_div_batchmean<T: Float>(logits: &Tensor<T>, target: &Tensor<T>) -> Result<Tensor<T>> {
    let [b, c, h, w] = same_bchw("kl_div_batchmean", logits, target)?;
    let (lanes, hw) = (b * c, h * w);
    let x = logits.reshape(&[b, c, hw])?;
    let t = target.detach().reshape(&[b, c, hw])?;
    let inv_b = 1.0 / b.max(1) as f64;
    let mut total = 0.0f64;
    let mut tsum = vec![0.0f64; lanes];
    for (lane, (xs, ts)) in x
        .data()
        .chunks(hw.max(1))
        .zip(t.data().chunks(hw.max(1)))
        .enumerate()
    {
        let lse = log_sum_exp(xs);
        let mut s = 0.0f64;
        for (&xv, &tv) in xs.iter().zip(ts) {
            let tv = tv.to_f64();
            s += tv;
            // xlogy(t, t) - t * log_softmax: 0 where t is 0 (PyTorch's convention).
            if tv != 0.0 {
                total += tv * (tv.ln() - (xv.to_f64() - lse));
            }
        }
        tsum[lane] = s;
    }
    let tsum = Arc::new(tsum);
    Ok(Tensor::from_op(
        vec![T::from_f64(total * inv_b)],
        vec![],
        "kl_div_batchmean",
        &[&x],
        move |g, ps, _| {
            let r = kl_residual(&ps[0], &t, &tsum, inv_b)?;
            Ok(vec![Some(r.mul(g)?)])
        },
    ))
}

/// `log(sum(exp(x)))` of one lane, in f64.
fn log_sum_exp<T: Float>(xs: &[T]) -> f64 {
    let mx = xs.iter().fold(f64::NEG_INFINITY, |m, v| m.max(v.to_f64()));
    if !mx.is_finite() {
        return mx;
    }
    mx + xs.iter().map(|v| (v.to_f64() - mx).exp()).sum::<f64>().ln()
}

/// The loss's gradient w.r.t. the logits `x [b, c, hw]`: `(softmax(x) tsum - t) * inv_b` per
/// lane, formed in f64 and rounded once. Its derivative is the softmax's Jacobian applied to
/// `g tsum inv_b`, written with [`Tensor::softmax`], so it is differentiable again.
fn kl_residual<T: Float>(
    x: &Tensor<T>,
    t: &Tensor<T>,
    tsum: &Arc<Vec<f64>>,
    inv_b: f64,
) -> Result<Tensor<T>> {
    let shape = x.shape().to_vec();
    let hw = shape[2].max(1);
    let mut out = Vec::with_capacity(x.numel());
    for (lane, (xs, ts)) in x.data().chunks(hw).zip(t.data().chunks(hw)).enumerate() {
        let lse = log_sum_exp(xs);
        let k = tsum[lane];
        out.extend(
            xs.iter().zip(ts).map(|(&xv, &tv)| {
                T::from_f64(((xv.to_f64() - lse).exp() * k - tv.to_f64()) * inv_b)
            }),
        );
    }
    let scale = Tensor::from_vec(
        tsum.iter().map(|&s| T::from_f64(s * inv_b)).collect(),
        &[shape[0], shape[1], 1],
    )?;
    Ok(Tensor::from_op(
        out,
        shape,
        "kl_div_residual",
        &[x],
        move |g, ps, _| {
            // d/dx of (softmax(x) k - t) inv_b, applied to g: y (h - sum(h y)), h = g k inv_b.
            let y = ps[0].softmax(-1)?;
            let hh = g.mul(&scale)?;
            let s = hh.mul(&y)?.sum(&[-1], true)?;
            Ok(vec![Some(y.mul(&hh.sub(&s)?)?)])
        },
    ))
}

/// Per image: the sum over keypoints of |drow| + |dcol| between the argmax cells of the
/// predicted and the target heatmaps (the paper's test loss, in heatmap pixels).
pub fn keypoint_l1_per_image<T: Float>(logits: &Tensor<T>, target: &Tensor<T>) -> Result<Vec<f64>> {
    let [b, c, h, w] = same_bchw("keypoint_l1", logits, target)?;
    let am = |t: &Tensor<T>| t.reshape(&[b, c, h * w]).and_then(|r| r.argmax(-1));
    let (p, q) = (am(logits)?, am(target)?);
    Ok((0..b)
        .map(|i| {
            (0..c)
                .map(|k| {
                    let (a, e) = (p[[i, k]], q[[i, k]]);
                    ((a / w) as f64 - (e / w) as f64).abs()
                        + ((a % w) as f64 - (e % w) as f64).abs()
                })
                .sum()
        })
        .collect())
}

/// The mean over images of [`keypoint_l1_per_image`].
pub fn keypoint_l1<T: Float>(logits: &Tensor<T>, target: &Tensor<T>) -> Result<f64> {
    let v = keypoint_l1_per_image(logits, target)?;
    Ok(v.iter().sum::<f64>() / v.len().max(1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::check::{gradcheck_order, CheckOptions};

    /// The textbook form, `sum(t (log t - log_softmax)) / b`, in engine ops.
    fn kl_reference(logits: &Tensor<f64>, target: &Tensor<f64>) -> Result<Tensor<f64>> {
        let [b, c, h, w] = same_bchw("kl", logits, target)?;
        let lp = logits.reshape(&[b, c, h * w])?.log_softmax(-1)?;
        let t = target.reshape(&[b, c, h * w])?;
        let logt = Tensor::from_vec(
            t.data()
                .iter()
                .map(|&v| if v > 0.0 { v.ln() } else { 0.0 })
                .collect(),
            t.shape(),
        )?;
        t.mul(&logt.sub(&lp)?)?
            .sum_all()?
            .mul_scalar(1.0 / b as f64)
    }

    /// Softmax-of-Gaussian targets like the paper's (nearly flat: peak about 2.3x uniform).
    fn targets(b: usize, h: usize, w: usize, seed: u64) -> Tensor<f64> {
        let c = Tensor::<f64>::rand_uniform(&[b, 3, 2], 0.0, 1.0, seed);
        let mut v = Vec::with_capacity(b * 3 * h * w);
        for k in 0..b * 3 {
            let (cy, cx) = (c.data()[2 * k] * h as f64, c.data()[2 * k + 1] * w as f64);
            for y in 0..h {
                for x in 0..w {
                    let d2 = (y as f64 - cy).powi(2) + (x as f64 - cx).powi(2);
                    v.push(-0.5 * d2 / 100.0);
                }
            }
        }
        Tensor::from_vec(v, &[b, 3, h * w])
            .unwrap()
            .softmax(-1)
            .unwrap()
            .reshape(&[b, 3, h, w])
            .unwrap()
    }

    #[test]
    fn matches_the_textbook_form_and_zero_targets() {
        let x = Tensor::<f64>::randn(&[2, 3, 4, 5], 0.0, 2.0, 3);
        let mut t = targets(2, 4, 5, 4).to_vec();
        t[7] = 0.0; // a zero target cell: 0 log 0 = 0
        let t = Tensor::from_vec(t, &[2, 3, 4, 5]).unwrap();
        let a = kl_div_batchmean(&x, &t).unwrap().item().unwrap();
        let b = kl_reference(&x, &t).unwrap().item().unwrap();
        assert!((a - b).abs() <= 1e-14 * b.abs(), "{a} vs {b}");
        assert_eq!(kl_div_batchmean(&x, &t).unwrap().shape(), &[] as &[usize]);
    }

    #[test]
    fn differentiable_to_third_order() {
        let t = targets(2, 3, 4, 5);
        let x = Tensor::<f64>::randn(&[2, 3, 3, 4], 0.0, 1.0, 6).requires_grad_();
        let f = |xs: &[Tensor<f64>]| kl_div_batchmean(&xs[0], &t);
        for order in 1..=3 {
            gradcheck_order(f, &[x.clone()], order, &CheckOptions::default())
                .unwrap_or_else(|e| panic!("order {order}: {e}"));
        }
        // The gradient itself against the textbook form's.
        let g = |l: Tensor<f64>| {
            crate::grad(&[l], &[x.clone()], Default::default()).unwrap()[0]
                .clone()
                .unwrap()
                .to_vec()
        };
        let (a, b) = (
            g(kl_div_batchmean(&x, &t).unwrap()),
            g(kl_reference(&x, &t).unwrap()),
        );
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-15, "{p} vs {q}");
        }
    }

    #[test]
    fn f32_loss_and_gradient_are_rounded_once() {
        // The paper's nearly flat targets on a 16x24 map: the loss is ~0.3 while each of its
        // two halves is ~b c log(h w) = 57; the old form (two f32 sums subtracted) was 1e-5 off.
        let (b, h, w) = (3, 16, 24);
        let t = targets(b, h, w, 7);
        let x = Tensor::<f64>::randn(&[b, 3, h, w], 0.0, 0.3, 8);
        let (t32, x32) = (t.cast::<f32>(), x.cast::<f32>().requires_grad_());
        // The f64 truth on the f32-rounded inputs.
        let (t64, x64) = (t32.cast::<f64>(), x32.cast::<f64>().requires_grad_());
        let l32 = kl_div_batchmean(&x32, &t32).unwrap();
        let l64 = kl_div_batchmean(&x64, &t64).unwrap();
        let (a, e) = (l32.item().unwrap() as f64, l64.item().unwrap());
        assert!((a - e).abs() <= 1.2e-7 * e, "f32 loss {a} vs {e}");
        let g32 = crate::grad(&[l32], &[x32], Default::default()).unwrap()[0]
            .clone()
            .unwrap();
        let g64 = crate::grad(&[l64], &[x64], Default::default()).unwrap()[0]
            .clone()
            .unwrap();
        for (p, q) in g32.data().iter().zip(g64.data()) {
            // One rounding of each element (half an ulp, relative 6e-8).
            assert!(
                (*p as f64 - q).abs() <= 6e-8 * q.abs() + 1e-30,
                "{p} vs {q}"
            );
        }
    }
}
