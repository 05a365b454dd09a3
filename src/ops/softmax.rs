//! softmax and log_softmax over one axis.

use crate::autograd::Keep;
use crate::error::Result;
use crate::tensor::shape::norm_axis;
use crate::tensor::Tensor;
use furrow_kernels::Float;

/// (outer, len, inner) of a tensor around `axis`.
fn lanes(shape: &[usize], a: usize) -> (usize, usize, usize) {
    (
        shape[..a].iter().product(),
        shape[a],
        shape[a + 1..].iter().product(),
    )
}

/// Numerically stable (log-)softmax of every lane along the axis, computed in f64 and rounded
/// once: in f32, `exp(x - max - log(sum))` would carry the rounding of the log-sum, relative
/// `|log softmax|` roundings, into every output.
fn softmax_lanes<T: Float>(d: &[T], outer: usize, len: usize, inner: usize, log: bool) -> Vec<T> {
    let mut out = super::zeros_vec(d.len());
    for o in 0..outer {
        for i in 0..inner {
            let at = |k: usize| (o * len + k) * inner + i;
            let mut mx = f64::NEG_INFINITY;
            for k in 0..len {
                mx = mx.max(d[at(k)].to_f64());
            }
            let mut s = 0.0f64;
            for k in 0..len {
                s += (d[at(k)].to_f64() - mx).exp();
            }
            let ls = s.ln();
            for k in 0..len {
                let z = d[at(k)].to_f64() - mx;
                out[at(k)] = T::from_f64(if log { z - ls } else { (z - ls).exp() });
            }
        }
    }
    out
}

impl<T: Float> Tensor<T> {
    /// softmax along `axis`: exp(x) / sum(exp(x)).
    pub fn softmax(&self, axis: isize) -> Result<Tensor<T>> {
        let a = norm_axis("softmax", axis, self.rank())?;
        let (o, l, i) = lanes(self.shape(), a);
        let v = softmax_lanes(self.data(), o, l, i, false);
        let ax = a as isize;
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "softmax",
            &[self],
            Keep::NONE.and_out(),
            move |g, _, y| {
                // dx = y * (g - sum(g * y))
                let s = g.mul(y)?.sum(&[ax], true)?;
                Ok(vec![Some(y.mul(&g.sub(&s)?)?)])
            },
        ))
    }

    /// log(softmax(x)) along `axis`, computed stably.
    pub fn log_softmax(&self, axis: isize) -> Result<Tensor<T>> {
        let a = norm_axis("log_softmax", axis, self.rank())?;
        let (o, l, i) = lanes(self.shape(), a);
        let v = softmax_lanes(self.data(), o, l, i, true);
        let ax = a as isize;
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "log_softmax",
            &[self],
            Keep::NONE.and_out(),
            move |g, _, y| {
                // dx = g - softmax(x) * sum(g)
                let s = g.sum(&[ax], true)?;
                Ok(vec![Some(g.sub(&y.exp()?.mul(&s)?)?)])
            },
        ))
    }
}
