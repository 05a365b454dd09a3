//! The training loss (KL divergence, batchmean) and the test metric (argmax L1).

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::Float;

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
pub fn kl_div_batchmean<T: Float>(logits: &Tensor<T>, target: &Tensor<T>) -> Result<Tensor<T>> {
    let [b, c, h, w] = same_bchw("kl_div_batchmean", logits, target)?;
    let lp = logits.reshape(&[b, c, h * w])?.log_softmax(-1)?;
    let t = target.detach().reshape(&[b, c, h * w])?;
    // sum t log t, with 0 log 0 = 0 (PyTorch's xlogy).
    let tlogt: f64 = t
        .data()
        .iter()
        .filter(|v| **v > T::ZERO)
        .map(|v| v.to_f64() * v.to_f64().ln())
        .sum();
    t.mul(&lp)?
        .sum_all()?
        .neg()?
        .add_scalar(T::from_f64(tlogt))?
        .mul_scalar(T::ONE / T::from_usize(b.max(1)))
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
