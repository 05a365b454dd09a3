//! Batch norm's backward as ops of their own, like PyTorch's `native_batch_norm_backward`: each
//! is one fused kernel pass forward, and each backward is again a short formula in ops (these
//! and the engine's), so every one is differentiable to any order.
//!
//! With `create_graph` (second-order MAML) the graph then keeps, per batch-norm layer and inner
//! step, the masked output gradient and the input gradient: two activations, where the same
//! formula written in elementwise ops kept about nine.
//!
//! Notation, per channel over its `m = n h w` values: `M[v]` the mean, `s = 1/sqrt(var + eps)`,
//! `xhat = (x - M[x]) s`, and the projection `P v = v - M[v] - xhat M[v xhat]` (symmetric).
//! - input gradient `gx = gamma s P gy`; scale gradient `sum(gy xhat)`;
//! - `d xhat = s P dx` and `d s = -s^2 M[xhat dx]`, so both adjoints are again `s P` and
//!   `xhat`: the second derivative of `gx` in `x` is
//!   `-gamma s (M[u sPgy] xhat + M[u xhat] sPgy + M[gy xhat] sPu)` for an upstream `u`.

use super::want;
use crate::autograd::{is_grad_enabled, Keep};
use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::norm::{batch_norm_backward, batch_norm_backward_sums, batch_norm_stats};
use furrow_kernels::norm_grad::batch_norm_input_grad_backward;
use furrow_kernels::Float;
use std::sync::Arc;

const AXES: [isize; 3] = [0, 2, 3];

/// Per-channel batch statistics of one tensor `x`: its mean and `1 / sqrt(var + eps)`
/// (biased variance), computed once and shared by the ops below that take that `x`.
#[derive(Clone)]
pub(crate) struct BnStats<T: Float> {
    mean: Arc<Vec<T>>,
    invstd: Arc<Vec<T>>,
}

impl<T: Float> BnStats<T> {
    /// From already computed statistics (a batch norm's forward).
    pub(crate) fn new(mean: Vec<T>, invstd: Vec<T>) -> Self {
        BnStats {
            mean: Arc::new(mean),
            invstd: Arc::new(invstd),
        }
    }

    /// The statistics of `x` (NCHW).
    fn of(x: &Tensor<T>, eps: f64) -> Result<Self> {
        let [n, c, hw] = dims(x)?;
        let (mean, var) = batch_norm_stats(x.data(), n, c, hw);
        let e = T::from_f64(eps);
        Ok(Self::new(
            mean,
            var.iter().map(|&v| T::ONE / (v + e).sqrt()).collect(),
        ))
    }
}

/// `[n, c, h w]` of an NCHW tensor.
fn dims<T: Float>(x: &Tensor<T>) -> Result<[usize; 3]> {
    match *x.shape() {
        [n, c, h, w] => Ok([n, c, h * w]),
        _ => Err(Error::shape(
            "batch_norm_grad",
            format!(
                "expected an NCHW tensor of rank 4, got shape {:?}",
                x.shape()
            ),
        )),
    }
}

fn same_shape<T: Float>(op: &'static str, a: &Tensor<T>, b: &Tensor<T>) -> Result<()> {
    if a.shape() != b.shape() {
        return Err(Error::shape(
            op,
            format!("gradient {:?} and input {:?} differ", a.shape(), b.shape()),
        ));
    }
    Ok(())
}

fn per_channel<T: Float>(v: &Tensor<T>) -> Result<Tensor<T>> {
    v.reshape(&[1, v.numel(), 1, 1])
}

impl<T: Float> Tensor<T> {
    /// ReLU's backward: `self` (an output gradient) where `x > 0`, zero elsewhere.
    ///
    /// One op saving `x` (which the graph keeps anyway) instead of a mask and a product; its
    /// derivative in `self` is itself, in `x` zero (almost everywhere).
    pub fn relu_backward(&self, x: &Tensor<T>) -> Result<Tensor<T>> {
        same_shape("relu_backward", self, x)?;
        let v = super::map2(
            self.data(),
            x.data(),
            |g, v| if v > T::ZERO { g } else { T::ZERO },
        );
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "relu_backward",
            &[self, x],
            Keep::parents(&[1]),
            |gg, ps, _| Ok(vec![want(ps, 0, || gg.relu_backward(&ps[1]))?, None]),
        ))
    }

    /// Training-mode batch norm's input gradient for the output gradient `self`:
    /// `gamma s P(self)` with `x`'s batch statistics (see the module notes). Differentiable.
    pub fn batch_norm_input_grad(
        &self,
        x: &Tensor<T>,
        gamma: &Tensor<T>,
        eps: f64,
    ) -> Result<Tensor<T>> {
        bn_input_grad(self, x, gamma, &BnStats::of(x, eps)?)
    }

    /// Training-mode batch norm's scale gradient for the output gradient `self`:
    /// `sum(self * xhat)` per channel, `[c]`. Differentiable.
    pub fn batch_norm_weight_grad(&self, x: &Tensor<T>, eps: f64) -> Result<Tensor<T>> {
        bn_weight_grad(self, x, &BnStats::of(x, eps)?)
    }

    /// `xhat`, `x` normalised by its own batch statistics (batch norm with unit scale and zero
    /// shift). Differentiable.
    pub fn batch_norm_normalize(&self, eps: f64) -> Result<Tensor<T>> {
        bn_normalize(self, &BnStats::of(self, eps)?)
    }

    /// `1 / sqrt(var + eps)` of `x`'s channels, `[1, c, 1, 1]`. Differentiable.
    pub fn batch_norm_invstd(&self, eps: f64) -> Result<Tensor<T>> {
        bn_invstd(self, &BnStats::of(self, eps)?)
    }
}

/// `gamma s P gy`, in one kernel pass; `st` are `x`'s statistics.
pub(crate) fn bn_input_grad<T: Float>(
    gy: &Tensor<T>,
    x: &Tensor<T>,
    gamma: &Tensor<T>,
    st: &BnStats<T>,
) -> Result<Tensor<T>> {
    same_shape("batch_norm_input_grad", gy, x)?;
    let [n, c, hw] = dims(x)?;
    if gamma.shape() != [c] {
        return Err(Error::shape(
            "batch_norm_input_grad",
            format!("weight {:?} for {c} channels", gamma.shape()),
        ));
    }
    let mut out = super::zeros_vec(x.numel());
    batch_norm_backward(
        x.data(),
        gy.data(),
        n,
        c,
        hw,
        &st.mean,
        &st.invstd,
        gamma.data(),
        Some(&mut out),
    );
    let st = st.clone();
    Ok(Tensor::from_op_keep(
        out,
        x.shape().to_vec(),
        "batch_norm_input_grad",
        &[gy, x, gamma],
        Keep::parents(&[0, 1, 2]),
        move |u, ps, _| {
            if !is_grad_enabled() {
                return Ok(input_grad_backward_fast(u, ps, &st));
            }
            let (gy, x, gamma) = (&ps[0], &ps[1], &ps[2]);
            let ones = Tensor::ones(&[gamma.numel()]);
            // P is symmetric, so the adjoint in gy is the op itself.
            let d_gy = want(ps, 0, || bn_input_grad(u, x, gamma, &st))?;
            let d_gamma = want(ps, 2, || {
                bn_input_grad(gy, x, &ones, &st)?.mul(u)?.sum(&AXES, false)
            })?;
            let d_x = want(ps, 1, || {
                let spg = bn_input_grad(gy, x, &ones, &st)?;
                let spu = bn_input_grad(u, x, &ones, &st)?;
                let xh = bn_normalize(x, &st)?;
                let inner = xh
                    .mul(&u.mul(&spg)?.mean(&AXES, true)?)?
                    .add(&spg.mul(&u.mul(&xh)?.mean(&AXES, true)?)?)?
                    .add(&spu.mul(&gy.mul(&xh)?.mean(&AXES, true)?)?)?;
                let k = bn_invstd(x, &st)?.mul(&per_channel(gamma)?)?;
                inner.mul(&k)?.neg()
            })?;
            Ok(vec![d_gy, d_x, d_gamma])
        },
    ))
}

/// The backward of [`bn_input_grad`] when no graph is recorded: one fused kernel for the
/// derivatives in `gy`, `x` and `gamma` (shapes were checked by the forward).
fn input_grad_backward_fast<T: Float>(
    u: &Tensor<T>,
    ps: &[Tensor<T>],
    st: &BnStats<T>,
) -> Vec<Option<Tensor<T>>> {
    let (gy, x, gamma) = (&ps[0], &ps[1], &ps[2]);
    let (shape, c) = (x.shape().to_vec(), gamma.numel());
    let (n, hw) = (shape[0], shape[2] * shape[3]);
    let mut d_gy = gy.requires_grad().then(|| super::zeros_vec(x.numel()));
    let mut d_x = x.requires_grad().then(|| super::zeros_vec(x.numel()));
    let d_gamma = batch_norm_input_grad_backward(
        x.data(),
        gy.data(),
        u.data(),
        n,
        c,
        hw,
        &st.mean,
        &st.invstd,
        gamma.data(),
        d_x.as_deref_mut(),
        d_gy.as_deref_mut(),
    );
    vec![
        d_gy.map(|v| Tensor::raw(v, shape.clone())),
        d_x.map(|v| Tensor::raw(v, shape.clone())),
        gamma.requires_grad().then(|| Tensor::raw(d_gamma, vec![c])),
    ]
}

/// `sum(gy xhat)` per channel, `[c]`; `st` are `x`'s statistics.
pub(crate) fn bn_weight_grad<T: Float>(
    gy: &Tensor<T>,
    x: &Tensor<T>,
    st: &BnStats<T>,
) -> Result<Tensor<T>> {
    same_shape("batch_norm_weight_grad", gy, x)?;
    let [n, c, hw] = dims(x)?;
    let (_, sum_gx) = batch_norm_backward_sums(x.data(), gy.data(), n, c, hw, &st.mean, &st.invstd);
    let st = st.clone();
    Ok(Tensor::from_op_keep(
        sum_gx,
        vec![c],
        "batch_norm_weight_grad",
        &[gy, x],
        Keep::parents(&[0, 1]),
        move |v, ps, _| {
            let (gy, x) = (&ps[0], &ps[1]);
            let d_gy = want(ps, 0, || bn_normalize(x, &st)?.mul(&per_channel(v)?))?;
            // v s P gy is the input gradient with v as the scale: one kernel pass.
            let d_x = want(ps, 1, || bn_input_grad(gy, x, v, &st))?;
            Ok(vec![d_gy, d_x])
        },
    ))
}

/// `xhat = (x - mean) s`; its adjoint is `s P`.
pub(crate) fn bn_normalize<T: Float>(x: &Tensor<T>, st: &BnStats<T>) -> Result<Tensor<T>> {
    let [_, c, hw] = dims(x)?;
    let (mean, invstd) = (st.mean.clone(), st.invstd.clone());
    let v: Vec<T> = x
        .data()
        .chunks(hw)
        .enumerate()
        .flat_map(|(p, plane)| {
            let (m, s) = (mean[p % c], invstd[p % c]);
            plane.iter().map(move |&v| (v - m) * s)
        })
        .collect();
    let st = st.clone();
    Ok(Tensor::from_op_keep(
        v,
        x.shape().to_vec(),
        "batch_norm_normalize",
        &[x],
        Keep::parents(&[0]),
        move |g, ps, _| {
            let ones = Tensor::ones(&[c]);
            Ok(vec![Some(bn_input_grad(g, &ps[0], &ones, &st)?)])
        },
    ))
}

/// `s` as `[1, c, 1, 1]`; `d s = -s^2 M[xhat dx]`.
pub(crate) fn bn_invstd<T: Float>(x: &Tensor<T>, st: &BnStats<T>) -> Result<Tensor<T>> {
    let [n, c, hw] = dims(x)?;
    let st2 = st.clone();
    Ok(Tensor::from_op_keep(
        st.invstd.to_vec(),
        vec![1, c, 1, 1],
        "batch_norm_invstd",
        &[x],
        Keep::parents(&[0]).and_out(),
        move |g, ps, s| {
            let k = g
                .mul(&s.square()?)?
                .mul_scalar(T::from_f64(-1.0 / (n * hw) as f64))?;
            Ok(vec![Some(bn_normalize(&ps[0], &st2)?.mul(&k)?)])
        },
    ))
}
