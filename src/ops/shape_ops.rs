//! Shape ops: reshape, permute/transpose, narrow and its adjoint, concat, stack.

use crate::autograd::Keep;
use crate::error::{Error, Result};
use crate::tensor::shape::{norm_axis, numel, strides};
use crate::tensor::Tensor;
use furrow_kernels::Float;

impl<T: Float> Tensor<T> {
    /// The same elements under a new shape (shares storage).
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor<T>> {
        if numel(shape) != self.numel() {
            return Err(Error::shape(
                "reshape",
                format!(
                    "cannot reshape {:?} ({} elements) to {shape:?}",
                    self.shape(),
                    self.numel()
                ),
            ));
        }
        if shape == self.shape() {
            return Ok(self.clone());
        }
        Ok(Tensor::from_op_keeping(
            self.storage().clone(),
            shape.to_vec(),
            "reshape",
            &[self],
            Keep::NONE,
            |g, ps, _| Ok(vec![Some(g.reshape(ps[0].shape())?)]),
        ))
    }

    /// Flattens to one axis.
    pub fn flatten(&self) -> Result<Tensor<T>> {
        self.reshape(&[self.numel()])
    }

    /// Inserts a size-1 axis at `axis`.
    pub fn unsqueeze(&self, axis: usize) -> Result<Tensor<T>> {
        if axis > self.rank() {
            return Err(Error::shape(
                "unsqueeze",
                format!("axis {axis} for shape {:?}", self.shape()),
            ));
        }
        let mut s = self.shape().to_vec();
        s.insert(axis, 1);
        self.reshape(&s)
    }

    /// Reorders the axes: result axis `i` is input axis `dims[i]`.
    pub fn permute(&self, dims: &[usize]) -> Result<Tensor<T>> {
        let r = self.rank();
        let mut seen = vec![false; r];
        if dims.len() != r
            || dims
                .iter()
                .any(|&d| d >= r || std::mem::replace(&mut seen[d], true))
        {
            return Err(Error::shape(
                "permute",
                format!(
                    "{dims:?} is not a permutation of the axes of {:?}",
                    self.shape()
                ),
            ));
        }
        if dims.iter().enumerate().all(|(i, &d)| i == d) {
            return Ok(self.clone());
        }
        let st = strides(self.shape());
        let out_shape: Vec<usize> = dims.iter().map(|&d| self.shape()[d]).collect();
        let read: Vec<usize> = dims.iter().map(|&d| st[d]).collect();
        let v = super::gather_strided(self.data(), &out_shape, &read);
        let mut inv = vec![0; r];
        for (i, &dd) in dims.iter().enumerate() {
            inv[dd] = i;
        }
        Ok(Tensor::from_op_keep(
            v,
            out_shape,
            "permute",
            &[self],
            Keep::NONE,
            move |g, _, _| Ok(vec![Some(g.permute(&inv)?)]),
        ))
    }

    /// Swaps two axes (negative counts from the end).
    pub fn transpose(&self, a: isize, b: isize) -> Result<Tensor<T>> {
        let (a, b) = (
            norm_axis("transpose", a, self.rank())?,
            norm_axis("transpose", b, self.rank())?,
        );
        let mut dims: Vec<usize> = (0..self.rank()).collect();
        dims.swap(a, b);
        self.permute(&dims)
    }

    /// The slice `start..start+len` along `axis`.
    pub fn narrow(&self, axis: isize, start: usize, len: usize) -> Result<Tensor<T>> {
        let a = norm_axis("narrow", axis, self.rank())?;
        let full = self.shape()[a];
        if start + len > full {
            return Err(Error::shape(
                "narrow",
                format!(
                    "range {start}..{} is outside axis {a} (size {full}) of {:?}",
                    start + len,
                    self.shape()
                ),
            ));
        }
        if start == 0 && len == full {
            return Ok(self.clone());
        }
        let outer: usize = self.shape()[..a].iter().product();
        let inner: usize = self.shape()[a + 1..].iter().product();
        let d = self.data();
        let mut v = Vec::with_capacity(outer * len * inner);
        for o in 0..outer {
            let base = (o * full + start) * inner;
            v.extend_from_slice(&d[base..base + len * inner]);
        }
        let mut s = self.shape().to_vec();
        s[a] = len;
        Ok(Tensor::from_op_keep(
            v,
            s,
            "narrow",
            &[self],
            Keep::NONE,
            move |g, _, _| Ok(vec![Some(g.pad_axis(a, start, full)?)]),
        ))
    }

    /// Places `self` at `start` along `axis` in zeros of size `full` (the adjoint of narrow).
    pub fn pad_axis(&self, axis: usize, start: usize, full: usize) -> Result<Tensor<T>> {
        let len = *self.shape().get(axis).ok_or_else(|| {
            Error::shape("pad_axis", format!("axis {axis} for {:?}", self.shape()))
        })?;
        if start + len > full {
            return Err(Error::shape(
                "pad_axis",
                format!("{len} elements at {start} do not fit in {full}"),
            ));
        }
        let outer: usize = self.shape()[..axis].iter().product();
        let inner: usize = self.shape()[axis + 1..].iter().product();
        let d = self.data();
        let mut v = super::zeros_vec(outer * full * inner);
        for o in 0..outer {
            let dst = (o * full + start) * inner;
            v[dst..dst + len * inner].copy_from_slice(&d[o * len * inner..(o + 1) * len * inner]);
        }
        let mut s = self.shape().to_vec();
        s[axis] = full;
        Ok(Tensor::from_op_keep(
            v,
            s,
            "pad_axis",
            &[self],
            Keep::NONE,
            move |g, _, _| Ok(vec![Some(g.narrow(axis as isize, start, len)?)]),
        ))
    }

    /// Joins tensors along an existing axis; all other axes must match.
    pub fn concat(ts: &[Tensor<T>], axis: isize) -> Result<Tensor<T>> {
        let first = ts
            .first()
            .ok_or_else(|| Error::shape("concat", "no tensors given"))?;
        let a = norm_axis("concat", axis, first.rank())?;
        for t in ts {
            let ok = t.rank() == first.rank()
                && t.shape()
                    .iter()
                    .zip(first.shape())
                    .enumerate()
                    .all(|(i, (x, y))| i == a || x == y);
            if !ok {
                return Err(Error::shape(
                    "concat",
                    format!(
                        "shapes {:?} and {:?} differ off axis {a}",
                        first.shape(),
                        t.shape()
                    ),
                ));
            }
        }
        let outer: usize = first.shape()[..a].iter().product();
        let inner: usize = first.shape()[a + 1..].iter().product();
        let lens: Vec<usize> = ts.iter().map(|t| t.shape()[a]).collect();
        let total: usize = lens.iter().sum();
        let mut v = Vec::with_capacity(outer * total * inner);
        for o in 0..outer {
            for (t, &l) in ts.iter().zip(&lens) {
                v.extend_from_slice(&t.data()[o * l * inner..(o + 1) * l * inner]);
            }
        }
        let mut s = first.shape().to_vec();
        s[a] = total;
        let refs: Vec<&Tensor<T>> = ts.iter().collect();
        Ok(Tensor::from_op_keep(
            v,
            s,
            "concat",
            &refs,
            Keep::NONE,
            move |g, ps, _| {
                let mut start = 0;
                let mut out = Vec::with_capacity(lens.len());
                for (p, &l) in ps.iter().zip(&lens) {
                    out.push(if p.requires_grad() {
                        Some(g.narrow(a as isize, start, l)?)
                    } else {
                        None
                    });
                    start += l;
                }
                Ok(out)
            },
        ))
    }

    /// Stacks equal-shaped tensors along a new axis.
    pub fn stack(ts: &[Tensor<T>], axis: usize) -> Result<Tensor<T>> {
        let us = ts
            .iter()
            .map(|t| t.unsqueeze(axis))
            .collect::<Result<Vec<_>>>()?;
        Tensor::concat(&us, axis as isize)
    }
}
