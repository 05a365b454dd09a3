//! Neural-network ops on NCHW tensors: conv2d, batch norm, max-pool and bilinear upsampling.
//!
//! The forward passes call `furrow-kernels`. Each backward is again made of ops from this file
//! or the engine, so every op here is differentiable twice and more:
//! - conv2d's input gradient and weight gradient are ops ([`Tensor::conv2d_input_grad`],
//!   [`Tensor::conv2d_weight_grad`]) whose own derivatives are convolutions;
//! - batch norm's backward is three ops (input, scale and shift gradients, in `norm_grad`) whose
//!   own backward is made of ops, with one fused kernel pass when no graph is being recorded;
//! - max-pool's backward scatters by the saved argmax indices, and that scatter's adjoint is a
//!   gather by the same indices (both linear in their input);
//! - the bilinear upsample's adjoint is an op whose derivative is the upsample.

use super::norm_grad::{bn_input_grad, bn_weight_grad, BnStats};
use super::want;
use crate::autograd::{is_grad_enabled, Keep};
use crate::error::{Error, Result};
use crate::tensor::{Storage, Tensor};
use furrow_kernels::conv::{
    conv2d_backward_input, conv2d_backward_weight, conv2d_forward, Conv2dGeom, ConvDirection,
};
use furrow_kernels::norm::{batch_norm_apply, batch_norm_backward, batch_norm_stats};
use furrow_kernels::pool::{max_pool2d_forward, max_pool2d_gather, max_pool2d_scatter, Pool2dGeom};
use furrow_kernels::resize::{upsample_bilinear2d, upsample_bilinear2d_adjoint};
use furrow_kernels::Float;
use std::sync::Arc;

/// `[n, c, h, w]` of a rank-4 tensor, or an error naming the op.
fn nchw<T: Float>(op: &'static str, x: &Tensor<T>) -> Result<[usize; 4]> {
    match *x.shape() {
        [n, c, h, w] => Ok([n, c, h, w]),
        _ => Err(Error::shape(
            op,
            format!(
                "expected an NCHW tensor of rank 4, got shape {:?}",
                x.shape()
            ),
        )),
    }
}

/// Reshapes a per-channel vector `[c]` to `[1, c, 1, 1]` for broadcasting over NCHW.
fn per_channel<T: Float>(v: &Tensor<T>) -> Result<Tensor<T>> {
    v.reshape(&[1, v.numel(), 1, 1])
}

/// Batch statistics from a training-mode batch norm, for the caller's running-statistics update.
#[derive(Clone, Debug)]
pub struct BatchStats<T: Float> {
    /// Per-channel batch mean.
    pub mean: Vec<T>,
    /// Per-channel biased batch variance (the one used to normalise).
    pub var: Vec<T>,
    /// Elements per channel (n h w), to turn `var` into the unbiased variance.
    pub count: usize,
}

impl<T: Float> Tensor<T> {
    /// 2-D convolution: `x [n, c_in, h, w]`, `weight [c_out, c_in, kh, kw]`, optional `bias [c_out]`,
    /// square stride and zero padding (groups 1, dilation 1).
    pub fn conv2d(
        &self,
        weight: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: usize,
        pad: usize,
    ) -> Result<Tensor<T>> {
        let [n, c, h, w] = nchw("conv2d", self)?;
        let [co, ci, kh, kw] = match *weight.shape() {
            [a, b, c, d] => [a, b, c, d],
            _ => {
                return Err(Error::shape(
                    "conv2d",
                    format!(
                        "weight must be [c_out, c_in, kh, kw], got {:?}",
                        weight.shape()
                    ),
                ))
            }
        };
        if ci != c {
            return Err(Error::shape(
                "conv2d",
                format!(
                    "input {:?} has {c} channels but weight {:?} expects {ci}",
                    self.shape(),
                    weight.shape()
                ),
            ));
        }
        if stride == 0 {
            return Err(Error::Invalid("conv2d: stride must be positive".into()));
        }
        if let Some(b) = bias {
            if b.shape() != [co] {
                return Err(Error::shape(
                    "conv2d",
                    format!("bias {:?} does not match {co} output channels", b.shape()),
                ));
            }
        }
        let g = Conv2dGeom {
            n,
            c_in: c,
            h,
            w,
            c_out: co,
            kh,
            kw,
            stride,
            pad,
        };
        if g.out_h() == 0 || g.out_w() == 0 {
            return Err(Error::shape(
                "conv2d",
                format!(
                    "kernel {kh}x{kw} (stride {stride}, pad {pad}) does not fit input {:?}",
                    self.shape()
                ),
            ));
        }
        let mut y = super::zeros_aligned(g.y_len());
        crate::profile::conv(&g, ConvDirection::Forward, || {
            conv2d_forward(
                self.data(),
                weight.data(),
                bias.map(|b| b.data()),
                &g,
                y.as_mut_slice(),
            )
        });
        let shape = vec![n, co, g.out_h(), g.out_w()];
        let mut parents = vec![self, weight];
        if let Some(b) = bias {
            parents.push(b);
        }
        Ok(Tensor::from_op_keeping(
            Arc::new(Storage::from_aligned(y)),
            shape,
            "conv2d",
            &parents,
            Keep::parents(&[0, 1]),
            move |gy, ps, _| {
                let gx = want(ps, 0, || gy.conv2d_input_grad(&ps[1], &g))?;
                let gw = want(ps, 1, || ps[0].conv2d_weight_grad(gy, &g))?;
                let mut out = vec![gx, gw];
                if ps.len() == 3 {
                    out.push(want(ps, 2, || gy.sum(&[0, 2, 3], false))?);
                }
                Ok(out)
            },
        ))
    }

    /// The input gradient of a convolution (a transposed convolution of `self` = dL/dy by `weight`).
    pub fn conv2d_input_grad(&self, weight: &Tensor<T>, g: &Conv2dGeom) -> Result<Tensor<T>> {
        let want_y = [g.n, g.c_out, g.out_h(), g.out_w()];
        if self.shape() != want_y || weight.numel() != g.w_len() {
            return Err(Error::shape(
                "conv2d_input_grad",
                format!(
                    "gy {:?} / weight {:?} do not match {g:?}",
                    self.shape(),
                    weight.shape()
                ),
            ));
        }
        let mut gx = super::zeros_aligned(g.x_len());
        crate::profile::conv(g, ConvDirection::BackwardInput, || {
            conv2d_backward_input(self.data(), weight.data(), g, gx.as_mut_slice())
        });
        let g = *g;
        Ok(Tensor::from_op_keeping(
            Arc::new(Storage::from_aligned(gx)),
            vec![g.n, g.c_in, g.h, g.w],
            "conv2d_input_grad",
            &[self, weight],
            Keep::parents(&[0, 1]),
            move |gg, ps, _| {
                // gx = C_w^T(gy): d/dgy = C_w(gg), d/dw = weight_grad(input gg, output grad gy).
                let dgy = want(ps, 0, || gg.conv2d(&ps[1], None, g.stride, g.pad))?;
                let dw = want(ps, 1, || gg.conv2d_weight_grad(&ps[0], &g))?;
                Ok(vec![dgy, dw])
            },
        ))
    }

    /// The weight gradient of a convolution, from its input `self` and output gradient `gy`.
    pub fn conv2d_weight_grad(&self, gy: &Tensor<T>, g: &Conv2dGeom) -> Result<Tensor<T>> {
        let want_y = [g.n, g.c_out, g.out_h(), g.out_w()];
        if self.shape() != [g.n, g.c_in, g.h, g.w] || gy.shape() != want_y {
            return Err(Error::shape(
                "conv2d_weight_grad",
                format!(
                    "x {:?} / gy {:?} do not match {g:?}",
                    self.shape(),
                    gy.shape()
                ),
            ));
        }
        let mut gw = super::zeros_aligned(g.w_len());
        crate::profile::conv(g, ConvDirection::BackwardWeight, || {
            conv2d_backward_weight(self.data(), gy.data(), g, gw.as_mut_slice())
        });
        let g = *g;
        Ok(Tensor::from_op_keeping(
            Arc::new(Storage::from_aligned(gw)),
            vec![g.c_out, g.c_in, g.kh, g.kw],
            "conv2d_weight_grad",
            &[self, gy],
            Keep::parents(&[0, 1]),
            move |gg, ps, _| {
                // gw = <gy, C(x, .)>: d/dx = C_gg^T(gy), d/dgy = C(x, gg).
                let dx = want(ps, 0, || ps[1].conv2d_input_grad(gg, &g))?;
                let dgy = want(ps, 1, || ps[0].conv2d(gg, None, g.stride, g.pad))?;
                Ok(vec![dx, dgy])
            },
        ))
    }

    /// Training-mode batch norm over NCHW: normalise with the batch mean and biased variance,
    /// then scale by `gamma` and shift by `beta` (both `[c]`). Returns the batch statistics too,
    /// so the caller can update its own running statistics (see [`BatchStats`]).
    pub fn batch_norm_train(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        eps: f64,
    ) -> Result<(Tensor<T>, BatchStats<T>)> {
        self.bn_train(gamma, beta, eps, false)
    }

    /// [`batch_norm_train`](Self::batch_norm_train) followed by ReLU, in one pass over memory.
    pub fn batch_norm_train_relu(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        eps: f64,
    ) -> Result<(Tensor<T>, BatchStats<T>)> {
        self.bn_train(gamma, beta, eps, true)
    }

    fn bn_train(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        eps: f64,
        relu: bool,
    ) -> Result<(Tensor<T>, BatchStats<T>)> {
        let [n, c, h, w] = nchw("batch_norm", self)?;
        check_affine("batch_norm", c, gamma, beta)?;
        if n * h * w < 2 {
            return Err(Error::shape(
                "batch_norm",
                format!(
                    "training mode needs more than one value per channel, got input {:?}",
                    self.shape()
                ),
            ));
        }
        let hw = h * w;
        let (mean, var) = batch_norm_stats(self.data(), n, c, hw);
        let e = T::from_f64(eps);
        let invstd: Vec<T> = var.iter().map(|&v| T::ONE / (v + e).sqrt()).collect();
        let mut y = super::zeros_vec(self.numel());
        batch_norm_apply(
            self.data(),
            n,
            c,
            hw,
            &mean,
            &invstd,
            gamma.data(),
            beta.data(),
            relu,
            &mut y,
        );
        let saved = Arc::new((mean.clone(), invstd.clone()));
        let apply_stats = saved.clone();
        let stats = BnStats::new(mean.clone(), invstd);
        let op = if relu {
            "batch_norm_train_relu"
        } else {
            "batch_norm_train"
        };
        let backward = move |gy: &Tensor<T>, ps: &[Tensor<T>], out: &Tensor<T>| {
            // ReLU's derivative is a constant mask (its second derivative is zero).
            let masked;
            let gy = if relu {
                masked = gy.relu_backward(out)?;
                &masked
            } else {
                gy
            };
            if !is_grad_enabled() {
                // No graph is being recorded: one fused pass for all three gradients.
                return Ok(bn_train_backward_fast(gy, ps, &saved.0, &saved.1));
            }
            let (x, gamma) = (&ps[0], &ps[1]);
            let gx = want(ps, 0, || bn_input_grad(gy, x, gamma, &stats))?;
            let gg = want(ps, 1, || bn_weight_grad(gy, x, &stats))?;
            let gb = want(ps, 2, || gy.sum(&[0, 2, 3], false))?;
            Ok(vec![gx, gg, gb])
        };
        let (shape, parents) = (self.shape().to_vec(), [self, gamma, beta]);
        let out = if relu {
            // The output (the next conv's input, and this op's ReLU mask) is recomputed from
            // x and the batch statistics, one pass, rather than kept: 369 MiB of the 224x320
            // MAML++ graph. x is kept anyway, for the gradients.
            let apply = move |ps: &[Tensor<T>]| -> Result<Vec<T>> {
                let mut y = super::zeros_vec(ps[0].numel());
                let (mean, invstd) = (&apply_stats.0, &apply_stats.1);
                let (g, b) = (ps[1].data(), ps[2].data());
                batch_norm_apply(ps[0].data(), n, c, hw, mean, invstd, g, b, true, &mut y);
                Ok(y)
            };
            let reads = Keep::parents(&[0, 1]).and_out();
            Tensor::from_op_remat(y, shape, op, &parents, reads, backward, Box::new(apply))
        } else {
            Tensor::from_op_keep(y, shape, op, &parents, Keep::parents(&[0, 1]), backward)
        };
        Ok((
            out,
            BatchStats {
                mean,
                var,
                count: n * hw,
            },
        ))
    }

    /// Eval-mode batch norm: normalise with given statistics (`mean`, `var`, `[c]`, constants).
    pub fn batch_norm_eval(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        mean: &[T],
        var: &[T],
        eps: f64,
    ) -> Result<Tensor<T>> {
        self.bn_eval(gamma, beta, mean, var, eps, false)
    }

    /// [`batch_norm_eval`](Self::batch_norm_eval) followed by ReLU, in one pass over memory.
    pub fn batch_norm_eval_relu(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        mean: &[T],
        var: &[T],
        eps: f64,
    ) -> Result<Tensor<T>> {
        self.bn_eval(gamma, beta, mean, var, eps, true)
    }

    fn bn_eval(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        mean: &[T],
        var: &[T],
        eps: f64,
        relu: bool,
    ) -> Result<Tensor<T>> {
        let [n, c, h, w] = nchw("batch_norm_eval", self)?;
        check_affine("batch_norm_eval", c, gamma, beta)?;
        if mean.len() != c || var.len() != c {
            return Err(Error::shape(
                "batch_norm_eval",
                format!(
                    "running statistics have {} / {} entries for {c} channels",
                    mean.len(),
                    var.len()
                ),
            ));
        }
        let e = T::from_f64(eps);
        let invstd: Vec<T> = var.iter().map(|&v| T::ONE / (v + e).sqrt()).collect();
        let mut y = super::zeros_vec(self.numel());
        batch_norm_apply(
            self.data(),
            n,
            c,
            h * w,
            mean,
            &invstd,
            gamma.data(),
            beta.data(),
            relu,
            &mut y,
        );
        let m = Tensor::raw(mean.to_vec(), vec![1, c, 1, 1]);
        let s = Tensor::raw(invstd, vec![1, c, 1, 1]);
        let op = if relu {
            "batch_norm_eval_relu"
        } else {
            "batch_norm_eval"
        };
        Ok(Tensor::from_op_keep(
            y,
            self.shape().to_vec(),
            op,
            &[self, gamma, beta],
            if relu {
                Keep::parents(&[0, 1]).and_out()
            } else {
                Keep::parents(&[0, 1])
            },
            move |gy, ps, out| {
                let masked;
                let gy = if relu {
                    masked = gy.relu_backward(out)?;
                    &masked
                } else {
                    gy
                };
                let axes = [0isize, 2, 3];
                let gx = want(ps, 0, || gy.mul(&s.mul(&per_channel(&ps[1])?)?))?;
                let gg = want(ps, 1, || {
                    gy.mul(&ps[0].sub(&m)?.mul(&s)?)?.sum(&axes, false)
                })?;
                let gb = want(ps, 2, || gy.sum(&axes, false))?;
                Ok(vec![gx, gg, gb])
            },
        ))
    }

    /// Max pooling with a square window; padding counts as -infinity (PyTorch semantics).
    pub fn max_pool2d(&self, k: usize, stride: usize, pad: usize) -> Result<Tensor<T>> {
        let [n, c, h, w] = nchw("max_pool2d", self)?;
        let g = Pool2dGeom {
            n,
            c,
            h,
            w,
            k,
            stride,
            pad,
        };
        if k == 0 || stride == 0 || pad * 2 > k || g.out_h() == 0 || g.out_w() == 0 {
            return Err(Error::shape(
                "max_pool2d",
                format!("window {k} stride {stride} pad {pad} does not fit input {:?} (pad must be at most k/2)", self.shape()),
            ));
        }
        let mut y = super::zeros_vec(g.y_len());
        let mut idx = vec![0u32; g.y_len()];
        max_pool2d_forward(self.data(), &g, &mut y, &mut idx);
        let idx = Arc::new(idx);
        Ok(Tensor::from_op_keep(
            y,
            vec![n, c, g.out_h(), g.out_w()],
            "max_pool2d",
            &[self],
            Keep::NONE,
            move |gy, _, _| Ok(vec![Some(gy.max_pool2d_scatter(&idx, &g)?)]),
        ))
    }

    /// Scatters `self` (pool-output shaped) into zeros of the input's shape at the argmax indices.
    pub fn max_pool2d_scatter(&self, indices: &Arc<Vec<u32>>, g: &Pool2dGeom) -> Result<Tensor<T>> {
        if self.numel() != g.y_len() || indices.len() != g.y_len() {
            return Err(Error::shape(
                "max_pool2d_scatter",
                format!("{:?} does not match {g:?}", self.shape()),
            ));
        }
        let mut gx = super::zeros_vec(g.x_len());
        max_pool2d_scatter(self.data(), indices, g, &mut gx);
        let (idx, g) = (indices.clone(), *g);
        Ok(Tensor::from_op_keep(
            gx,
            vec![g.n, g.c, g.h, g.w],
            "max_pool2d_scatter",
            &[self],
            Keep::NONE,
            move |gg, _, _| Ok(vec![Some(gg.max_pool2d_gather(&idx, &g)?)]),
        ))
    }

    /// Gathers `self` (input shaped) at the argmax indices into the pool output's shape.
    pub fn max_pool2d_gather(&self, indices: &Arc<Vec<u32>>, g: &Pool2dGeom) -> Result<Tensor<T>> {
        if self.numel() != g.x_len() || indices.len() != g.y_len() {
            return Err(Error::shape(
                "max_pool2d_gather",
                format!("{:?} does not match {g:?}", self.shape()),
            ));
        }
        let mut y = super::zeros_vec(g.y_len());
        max_pool2d_gather(self.data(), indices, g, &mut y);
        let (idx, g) = (indices.clone(), *g);
        Ok(Tensor::from_op_keep(
            y,
            vec![g.n, g.c, g.out_h(), g.out_w()],
            "max_pool2d_gather",
            &[self],
            Keep::NONE,
            move |gg, _, _| Ok(vec![Some(gg.max_pool2d_scatter(&idx, &g)?)]),
        ))
    }

    /// Bilinear resize of NCHW maps to `oh x ow` (PyTorch `interpolate(mode="bilinear")`).
    pub fn upsample_bilinear2d(
        &self,
        oh: usize,
        ow: usize,
        align_corners: bool,
    ) -> Result<Tensor<T>> {
        let [n, c, h, w] = nchw("upsample_bilinear2d", self)?;
        if h == 0 || w == 0 || oh == 0 || ow == 0 {
            return Err(Error::shape(
                "upsample_bilinear2d",
                format!("cannot resize {:?} to {oh}x{ow}", self.shape()),
            ));
        }
        let mut y = super::zeros_vec(n * c * oh * ow);
        upsample_bilinear2d(self.data(), n * c, h, w, oh, ow, align_corners, &mut y);
        Ok(Tensor::from_op_keep(
            y,
            vec![n, c, oh, ow],
            "upsample_bilinear2d",
            &[self],
            Keep::NONE,
            move |gy, _, _| {
                Ok(vec![Some(gy.upsample_bilinear2d_adjoint(
                    h,
                    w,
                    align_corners,
                )?)])
            },
        ))
    }

    /// `concat([self, x upsampled to oh x ow], 1)` in one op (the U-Net's `Up` input: skip,
    /// then the bilinear upsample), which the graph recomputes rather than keeps: its parents
    /// are kept anyway (the skip by the encoder's next conv, `x` by its own batch norm), and
    /// the decoder's convolutions would otherwise keep every concatenation (49 MiB of the
    /// 128x160 MAML++ graph).
    pub fn upsample_concat(
        &self,
        x: &Tensor<T>,
        oh: usize,
        ow: usize,
        align_corners: bool,
    ) -> Result<Tensor<T>> {
        let [n, cs, sh, sw] = nchw("upsample_concat", self)?;
        let [nx, cx, h, w] = nchw("upsample_concat", x)?;
        if nx != n || (sh, sw) != (oh, ow) {
            return Err(Error::shape(
                "upsample_concat",
                format!(
                    "skip {:?} and x {:?} upsampled to {oh}x{ow} do not join on channels",
                    self.shape(),
                    x.shape()
                ),
            ));
        }
        // Image by image: the skip's planes, then x's upsampled straight after them.
        let (a, b) = (cs * oh * ow, cx * oh * ow);
        let forward = move |ps: &[Tensor<T>]| -> Result<Vec<T>> {
            let mut v = super::zeros_vec(n * (a + b));
            let (skip, x) = (ps[0].data(), ps[1].data());
            for (i, d) in v.chunks_mut(a + b).enumerate() {
                d[..a].copy_from_slice(&skip[i * a..][..a]);
                let xi = &x[i * cx * h * w..][..cx * h * w];
                upsample_bilinear2d(xi, cx, h, w, oh, ow, align_corners, &mut d[a..]);
            }
            Ok(v)
        };
        let v = forward(&[self.clone(), x.clone()])?;
        Ok(Tensor::from_op_remat(
            v,
            vec![n, cs + cx, oh, ow],
            "upsample_concat",
            &[self, x],
            Keep::NONE,
            move |g, ps, _| {
                Ok(vec![
                    want(ps, 0, || g.narrow(1, 0, cs))?,
                    want(ps, 1, || {
                        g.narrow(1, cs, cx)?
                            .upsample_bilinear2d_adjoint(h, w, align_corners)
                    })?,
                ])
            },
            Box::new(forward),
        ))
    }

    /// The adjoint of [`upsample_bilinear2d`](Self::upsample_bilinear2d): `self` is `[n, c, oh, ow]`.
    pub fn upsample_bilinear2d_adjoint(
        &self,
        h: usize,
        w: usize,
        align_corners: bool,
    ) -> Result<Tensor<T>> {
        let [n, c, oh, ow] = nchw("upsample_bilinear2d_adjoint", self)?;
        if h == 0 || w == 0 {
            return Err(Error::shape(
                "upsample_bilinear2d_adjoint",
                format!("target size {h}x{w}"),
            ));
        }
        let mut gx = super::zeros_vec(n * c * h * w);
        upsample_bilinear2d_adjoint(self.data(), n * c, h, w, oh, ow, align_corners, &mut gx);
        Ok(Tensor::from_op_keep(
            gx,
            vec![n, c, h, w],
            "upsample_bilinear2d_adjoint",
            &[self],
            Keep::NONE,
            move |gg, _, _| Ok(vec![Some(gg.upsample_bilinear2d(oh, ow, align_corners)?)]),
        ))
    }
}

fn check_affine<T: Float>(
    op: &'static str,
    c: usize,
    gamma: &Tensor<T>,
    beta: &Tensor<T>,
) -> Result<()> {
    if gamma.shape() != [c] || beta.shape() != [c] {
        return Err(Error::shape(
            op,
            format!(
                "weight {:?} and bias {:?} must both be [{c}]",
                gamma.shape(),
                beta.shape()
            ),
        ));
    }
    Ok(())
}

/// Training-mode batch-norm backward with the fused reduction kernel (no graph recorded).
fn bn_train_backward_fast<T: Float>(
    gy: &Tensor<T>,
    ps: &[Tensor<T>],
    mean: &[T],
    invstd: &[T],
) -> Vec<Option<Tensor<T>>> {
    let x = &ps[0];
    let [n, c, h, w] = [x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]];
    let hw = h * w;
    // Sums and input gradient in one pass per channel.
    let mut out = ps[0].requires_grad().then(|| super::zeros_vec(x.numel()));
    let (sum_g, sum_gx) = batch_norm_backward(
        x.data(),
        gy.data(),
        n,
        c,
        hw,
        mean,
        invstd,
        ps[1].data(),
        out.as_deref_mut(),
    );
    let gx = out.map(|o| Tensor::raw(o, x.shape().to_vec()));
    let gg = ps[1]
        .requires_grad()
        .then(|| Tensor::raw(sum_gx.clone(), vec![c]));
    let gb = ps[2]
        .requires_grad()
        .then(|| Tensor::raw(sum_g.clone(), vec![c]));
    vec![gx, gg, gb]
}
