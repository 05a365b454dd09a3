//! Elementwise ops: arithmetic with NumPy broadcasting, scalar ops and unary functions.

use super::{fill_runs, map1, map2, want};
use crate::autograd::Keep;
use crate::error::{Error, Result};
use crate::tensor::shape::{broadcast_shapes, broadcast_strides};
use crate::tensor::Tensor;
use furrow_kernels::Float;

/// Applies `f` to `a` and `b` broadcast together; returns the values and the result shape.
fn broadcast_map<T: Float>(
    op: &'static str,
    a: &Tensor<T>,
    b: &Tensor<T>,
    f: impl Fn(T, T) -> T + Sync + Send,
) -> Result<(Vec<T>, Vec<usize>)> {
    if a.shape() == b.shape() {
        return Ok((map2(a.data(), b.data(), f), a.shape().to_vec()));
    }
    let out = broadcast_shapes(op, a.shape(), b.shape())?;
    if b.numel() == 1 && out == a.shape() {
        let bv = b.data()[0];
        return Ok((map1(a.data(), |x| f(x, bv)), out));
    }
    if a.numel() == 1 && out == b.shape() {
        let av = a.data()[0];
        return Ok((map1(b.data(), |y| f(av, y)), out));
    }
    let sa = broadcast_strides(a.shape(), &out);
    let sb = broadcast_strides(b.shape(), &out);
    let (da, db) = (a.data(), b.data());
    // SAFETY: every arm below writes all of dst.
    let v = unsafe {
        fill_runs(&out, &sa, &sb, |oa, ob, la, lb, dst| {
            let len = dst.len();
            match (la, lb) {
                (1, 1) => {
                    for ((d, &x), &y) in
                        dst.iter_mut().zip(&da[oa..oa + len]).zip(&db[ob..ob + len])
                    {
                        d.write(f(x, y));
                    }
                }
                (1, 0) => {
                    let y = db[ob];
                    for (d, &x) in dst.iter_mut().zip(&da[oa..oa + len]) {
                        d.write(f(x, y));
                    }
                }
                (0, 1) => {
                    let x = da[oa];
                    for (d, &y) in dst.iter_mut().zip(&db[ob..ob + len]) {
                        d.write(f(x, y));
                    }
                }
                _ => {
                    for (j, d) in dst.iter_mut().enumerate() {
                        d.write(f(da[oa + j * la], db[ob + j * lb]));
                    }
                }
            }
        })
    };
    Ok((v, out))
}

impl<T: Float> Tensor<T> {
    /// `self + other`, broadcasting.
    pub fn add(&self, other: &Tensor<T>) -> Result<Tensor<T>> {
        let (v, s) = broadcast_map("add", self, other, |x, y| x + y)?;
        Ok(Tensor::from_op_keep(
            v,
            s,
            "add",
            &[self, other],
            Keep::NONE,
            |g, ps, _| {
                Ok(vec![
                    want(ps, 0, || g.sum_to(ps[0].shape()))?,
                    want(ps, 1, || g.sum_to(ps[1].shape()))?,
                ])
            },
        ))
    }

    /// `self - other`, broadcasting.
    pub fn sub(&self, other: &Tensor<T>) -> Result<Tensor<T>> {
        let (v, s) = broadcast_map("sub", self, other, |x, y| x - y)?;
        Ok(Tensor::from_op_keep(
            v,
            s,
            "sub",
            &[self, other],
            Keep::NONE,
            |g, ps, _| {
                Ok(vec![
                    want(ps, 0, || g.sum_to(ps[0].shape()))?,
                    want(ps, 1, || g.neg()?.sum_to(ps[1].shape()))?,
                ])
            },
        ))
    }

    /// `self * other` elementwise, broadcasting.
    pub fn mul(&self, other: &Tensor<T>) -> Result<Tensor<T>> {
        let (v, s) = broadcast_map("mul", self, other, |x, y| x * y)?;
        Ok(Tensor::from_op_keep(
            v,
            s,
            "mul",
            &[self, other],
            Keep::parents(&[0, 1]),
            |g, ps, _| {
                Ok(vec![
                    want(ps, 0, || g.mul(&ps[1])?.sum_to(ps[0].shape()))?,
                    want(ps, 1, || g.mul(&ps[0])?.sum_to(ps[1].shape()))?,
                ])
            },
        ))
    }

    /// `self / other` elementwise, broadcasting.
    pub fn div(&self, other: &Tensor<T>) -> Result<Tensor<T>> {
        let (v, s) = broadcast_map("div", self, other, |x, y| x / y)?;
        Ok(Tensor::from_op_keep(
            v,
            s,
            "div",
            &[self, other],
            Keep::ALL,
            |g, ps, out| {
                Ok(vec![
                    // d(a/b)/da = 1/b ; d(a/b)/db = -a/b^2 = -out/b
                    want(ps, 0, || g.div(&ps[1])?.sum_to(ps[0].shape()))?,
                    want(ps, 1, || {
                        g.mul(out)?.div(&ps[1])?.neg()?.sum_to(ps[1].shape())
                    })?,
                ])
            },
        ))
    }

    /// `self - lr * g` for a one-element `lr`, in one op: the LSLR inner update. It saves `g`
    /// and `lr` (for their gradients) but no `lr * g` product, which a second-order graph
    /// would otherwise keep for every parameter and step.
    pub fn sub_scaled(&self, g: &Tensor<T>, lr: &Tensor<T>) -> Result<Tensor<T>> {
        if self.shape() != g.shape() || lr.numel() != 1 {
            return Err(Error::shape(
                "sub_scaled",
                format!(
                    "x {:?} and g {:?} must match and lr {:?} have one element",
                    self.shape(),
                    g.shape(),
                    lr.shape()
                ),
            ));
        }
        fn forward<T: Float>(ps: &[Tensor<T>]) -> Result<Vec<T>> {
            let a = ps[2].data()[0];
            Ok(map2(ps[0].data(), ps[1].data(), |x, g| x - a * g))
        }
        let v = forward(&[self.clone(), g.clone(), lr.clone()])?;
        let backward = |u: &Tensor<T>, ps: &[Tensor<T>], _: &Tensor<T>| {
            Ok(vec![
                want(ps, 0, || Ok(u.clone()))?,
                want(ps, 1, || u.mul(&ps[2].neg()?))?,
                want(ps, 2, || {
                    u.mul(&ps[1])?.sum_all()?.neg()?.reshape(ps[2].shape())
                })?,
            ])
        };
        let (shape, parents) = (self.shape().to_vec(), [self, g, lr]);
        let reads = Keep::parents(&[1, 2]);
        // The fast weights are recomputed in the outer backward rather than kept (each step's
        // copy of every weight, 163 MiB at 128x160): from `self` when it is a leaf (the
        // weights themselves) or recomputed in turn (the previous step's fast weights).
        Ok(if !self.has_grad_fn() || self.is_rematerialized() {
            let forward = Box::new(forward);
            Tensor::from_op_remat(v, shape, "sub_scaled", &parents, reads, backward, forward)
        } else {
            Tensor::from_op_keep(v, shape, "sub_scaled", &parents, reads, backward)
        })
    }

    /// `-self`.
    pub fn neg(&self) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| -x);
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "neg",
            &[self],
            Keep::NONE,
            |g, _, _| Ok(vec![Some(g.neg()?)]),
        ))
    }

    /// `self + c` for a scalar `c`.
    pub fn add_scalar(&self, c: T) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x + c);
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "add_scalar",
            &[self],
            Keep::NONE,
            |g, _, _| Ok(vec![Some(g.clone())]),
        ))
    }

    /// `self * c` for a scalar `c`.
    pub fn mul_scalar(&self, c: T) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x * c);
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "mul_scalar",
            &[self],
            Keep::NONE,
            move |g, _, _| Ok(vec![Some(g.mul_scalar(c)?)]),
        ))
    }

    /// `e^self`.
    pub fn exp(&self) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x.exp());
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "exp",
            &[self],
            Keep::NONE.and_out(),
            |g, _, out| Ok(vec![Some(g.mul(out)?)]),
        ))
    }

    /// Natural logarithm.
    pub fn log(&self) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x.ln());
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "log",
            &[self],
            Keep::parents(&[0]),
            |g, ps, _| Ok(vec![Some(g.div(&ps[0])?)]),
        ))
    }

    /// Square root.
    pub fn sqrt(&self) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x.sqrt());
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "sqrt",
            &[self],
            Keep::NONE.and_out(),
            |g, _, out| Ok(vec![Some(g.div(out)?.mul_scalar(T::from_f64(0.5))?)]),
        ))
    }

    /// `self^p` for a real exponent `p`.
    pub fn powf(&self, p: T) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x.powf(p));
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "powf",
            &[self],
            Keep::parents(&[0]),
            move |g, ps, _| Ok(vec![Some(g.mul(&ps[0].powf(p - T::ONE)?)?.mul_scalar(p)?)]),
        ))
    }

    /// `self * self`.
    pub fn square(&self) -> Result<Tensor<T>> {
        self.mul(self)
    }

    /// Absolute value (its derivative at 0 is taken as 0).
    pub fn abs(&self) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| x.abs());
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "abs",
            &[self],
            Keep::parents(&[0]),
            |g, ps, _| Ok(vec![Some(g.mul(&ps[0].sign())?)]),
        ))
    }

    /// max(self, 0).
    pub fn relu(&self) -> Result<Tensor<T>> {
        let v = map1(self.data(), |x| if x > T::ZERO { x } else { T::ZERO });
        Ok(Tensor::from_op_keep(
            v,
            self.shape().to_vec(),
            "relu",
            &[self],
            // The mask from the output (out > 0 exactly where x > 0): the next layer keeps
            // the output anyway, and the input (a residual sum) need not stay alive.
            Keep::NONE.and_out(),
            |g, _, out| Ok(vec![Some(g.relu_backward(out)?)]),
        ))
    }

    /// -1, 0 or 1 by sign, as a constant.
    pub fn sign(&self) -> Tensor<T> {
        let v = map1(self.data(), |x| {
            if x > T::ZERO {
                T::ONE
            } else if x < T::ZERO {
                -T::ONE
            } else {
                T::ZERO
            }
        });
        Tensor::raw(v, self.shape().to_vec())
    }

    /// A constant mask: 1 where `self > c`, else 0.
    pub fn gt_scalar(&self, c: T) -> Tensor<T> {
        Tensor::raw(
            map1(self.data(), |x| if x > c { T::ONE } else { T::ZERO }),
            self.shape().to_vec(),
        )
    }

    /// Picks `a` where `cond` is non-zero and `b` elsewhere, broadcasting all three.
    ///
    /// `cond` is a constant mask (no gradient flows to it).
    pub fn where_cond(cond: &Tensor<T>, a: &Tensor<T>, b: &Tensor<T>) -> Result<Tensor<T>> {
        let s = broadcast_shapes("where", cond.shape(), a.shape())?;
        let s = broadcast_shapes("where", &s, b.shape())?;
        let c = cond.detach().expand(&s)?;
        let (a, b) = (a.expand(&s)?, b.expand(&s)?);
        let v: Vec<T> = c
            .data()
            .iter()
            .zip(a.data().iter().zip(b.data()))
            .map(|(&c, (&x, &y))| if c != T::ZERO { x } else { y })
            .collect();
        Ok(Tensor::from_op(v, s, "where", &[&c, &a, &b], |g, ps, _| {
            let z = g.zeros_like();
            Ok(vec![
                None,
                want(ps, 1, || Tensor::where_cond(&ps[0], g, &z))?,
                want(ps, 2, || Tensor::where_cond(&ps[0], &z, g))?,
            ])
        }))
    }
}
