//! Reductions (sum, mean, max, argmax) and their adjoints (expand, sum_to).

use crate::autograd::Keep;
use crate::error::{Error, Result};
use crate::tensor::shape::{broadcast_strides, norm_axis, numel, strides, RunPlan};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use rayon::prelude::*;

/// Sorted, de-duplicated axes, each checked against the rank.
fn norm_axes(op: &'static str, axes: &[isize], rank: usize) -> Result<Vec<usize>> {
    let mut v = axes
        .iter()
        .map(|&a| norm_axis(op, a, rank))
        .collect::<Result<Vec<_>>>()?;
    v.sort_unstable();
    v.dedup();
    Ok(v)
}

/// The shape with reduced axes set to 1.
fn keep_shape(shape: &[usize], axes: &[usize]) -> Vec<usize> {
    shape
        .iter()
        .enumerate()
        .map(|(i, &d)| if axes.contains(&i) { 1 } else { d })
        .collect()
}

/// The shape with reduced axes removed.
fn drop_shape(shape: &[usize], axes: &[usize]) -> Vec<usize> {
    shape
        .iter()
        .enumerate()
        .filter(|(i, _)| !axes.contains(i))
        .map(|(_, &d)| d)
        .collect()
}

/// Sum of a slice, accumulated in f64 in eight interleaved partial sums (which the compiler
/// vectorises; a single running sum is bound by the add latency, ~8x slower on long rows),
/// combined at the end. f64 accumulation keeps an f32 sum of n terms within about one f32
/// rounding of the exact sum, where f32 accumulation drifts by up to n/8 roundings: the
/// batch-norm formula's means over n*h*w values and the softmax backward's lane sums feed the
/// second-order meta-gradient.
fn lane_sum<T: Float>(v: &[T]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x.to_f64();
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for &x in rest {
        s += x.to_f64();
    }
    s
}

impl<T: Float> Tensor<T> {
    /// Sum over `axes` (negative counts from the end); `keepdim` keeps them as size 1.
    pub fn sum(&self, axes: &[isize], keepdim: bool) -> Result<Tensor<T>> {
        let ax = norm_axes("sum", axes, self.rank())?;
        let ks = keep_shape(self.shape(), &ax);
        // Accumulated in f64 whatever T is, rounded to T once at the end.
        let mut acc = vec![0.0f64; numel(&ks)];
        let d = self.data();
        if ax.len() == 1 && ax[0] == self.rank() - 1 {
            // The common case: contiguous rows.
            let w = self.shape()[ax[0]].max(1);
            if d.len() >= super::PAR_MIN && acc.len() > 1 {
                let min_rows = (super::PAR_MIN / 4).div_ceil(w);
                acc.par_iter_mut()
                    .zip(d.par_chunks(w))
                    .with_min_len(min_rows)
                    .for_each(|(o, row)| *o = lane_sum(row));
            } else {
                for (o, row) in acc.iter_mut().zip(d.chunks(w)) {
                    *o = lane_sum(row);
                }
            }
        } else {
            // Runs over the input: a reduced inner axis sums a slice into one output, a kept
            // one adds a slice onto a row of outputs.
            let os = broadcast_strides(&ks, self.shape());
            let plan = RunPlan::new(self.shape(), &strides(self.shape()), &os);
            let sum_range = |r0: usize, r1: usize, acc: &mut [f64]| {
                plan.for_range(r0, r1, |i, o, len, li, lo| match (li, lo) {
                    (1, 0) => acc[o] += lane_sum(&d[i..i + len]),
                    (1, 1) => acc[o..o + len]
                        .iter_mut()
                        .zip(&d[i..i + len])
                        .for_each(|(a, &v)| *a += v.to_f64()),
                    _ => (0..len).for_each(|j| acc[o + j * lo] += d[i + j * li].to_f64()),
                })
            };
            // Large inputs with a small result: one private result per thread, summed after.
            let parts = rayon::current_num_threads().min(plan.runs);
            if d.len() >= super::PAR_MIN && parts > 1 && acc.len() * parts <= d.len() {
                let per = plan.runs.div_ceil(parts);
                let partial: Vec<Vec<f64>> = (0..parts)
                    .into_par_iter()
                    .map(|t| {
                        let mut a = vec![0.0f64; acc.len()];
                        sum_range(t * per, ((t + 1) * per).min(plan.runs), &mut a);
                        a
                    })
                    .collect();
                for p in partial {
                    acc.iter_mut().zip(&p).for_each(|(a, &v)| *a += v);
                }
            } else {
                sum_range(0, plan.runs, &mut acc);
            }
        }
        let out_shape = if keepdim {
            ks.clone()
        } else {
            drop_shape(self.shape(), &ax)
        };
        let acc: Vec<T> = acc.into_iter().map(T::from_f64).collect();
        Ok(Tensor::from_op_keep(
            acc,
            out_shape,
            "sum",
            &[self],
            Keep::NONE,
            move |g, ps, _| Ok(vec![Some(g.reshape(&ks)?.expand(ps[0].shape())?)]),
        ))
    }

    /// Sum of every element, as a scalar.
    pub fn sum_all(&self) -> Result<Tensor<T>> {
        let axes: Vec<isize> = (0..self.rank() as isize).collect();
        self.sum(&axes, false)
    }

    /// Mean over `axes`.
    pub fn mean(&self, axes: &[isize], keepdim: bool) -> Result<Tensor<T>> {
        let ax = norm_axes("mean", axes, self.rank())?;
        let n: usize = ax.iter().map(|&a| self.shape()[a]).product();
        self.sum(axes, keepdim)?
            .mul_scalar(T::ONE / T::from_usize(n.max(1)))
    }

    /// Mean of every element, as a scalar.
    pub fn mean_all(&self) -> Result<Tensor<T>> {
        self.sum_all()?
            .mul_scalar(T::ONE / T::from_usize(self.numel().max(1)))
    }

    /// Maximum over one axis; the gradient goes to the first maximal element.
    pub fn max(&self, axis: isize, keepdim: bool) -> Result<Tensor<T>> {
        let a = norm_axis("max", axis, self.rank())?;
        if self.shape()[a] == 0 {
            return Err(Error::shape(
                "max",
                format!("cannot take max over empty axis {a} of {:?}", self.shape()),
            ));
        }
        let (vals, _) = self.max_with_index(a);
        let ks = keep_shape(self.shape(), &[a]);
        let out_shape = if keepdim {
            ks.clone()
        } else {
            drop_shape(self.shape(), &[a])
        };
        Ok(Tensor::from_op(
            vals,
            out_shape,
            "max",
            &[self],
            move |g, ps, _| {
                let mask = ps[0].argmax_mask(a);
                Ok(vec![Some(
                    g.reshape(&ks)?.expand(ps[0].shape())?.mul(&mask)?,
                )])
            },
        ))
    }

    /// Values and flat indices along the axis of the (first) maximum of each lane.
    fn max_with_index(&self, a: usize) -> (Vec<T>, Vec<usize>) {
        let shp = self.shape();
        let outer: usize = shp[..a].iter().product();
        let len = shp[a];
        let inner: usize = shp[a + 1..].iter().product();
        let d = self.data();
        let mut vals = vec![T::neg_infinity(); outer * inner];
        let mut idx = vec![0usize; outer * inner];
        for o in 0..outer {
            for k in 0..len {
                let base = (o * len + k) * inner;
                for i in 0..inner {
                    let v = d[base + i];
                    let slot = o * inner + i;
                    if k == 0 || v > vals[slot] {
                        vals[slot] = v;
                        idx[slot] = k;
                    }
                }
            }
        }
        (vals, idx)
    }

    /// A constant one-hot mask of the first maximum along `axis`.
    fn argmax_mask(&self, axis: usize) -> Tensor<T> {
        let shp = self.shape();
        let len = shp[axis];
        let inner: usize = shp[axis + 1..].iter().product();
        let (_, idx) = self.max_with_index(axis);
        let mut m = vec![T::ZERO; self.numel()];
        for (slot, &k) in idx.iter().enumerate() {
            let (o, i) = (slot / inner.max(1), slot % inner.max(1));
            m[(o * len + k) * inner + i] = T::ONE;
        }
        Tensor::raw(m, shp.to_vec())
    }

    /// Index of the (first) maximum along `axis`, with that axis removed (no gradient).
    pub fn argmax(&self, axis: isize) -> Result<ndarray::ArrayD<usize>> {
        let a = norm_axis("argmax", axis, self.rank())?;
        if self.shape()[a] == 0 {
            return Err(Error::shape(
                "argmax",
                format!("empty axis {a} of {:?}", self.shape()),
            ));
        }
        let (_, idx) = self.max_with_index(a);
        let s = drop_shape(self.shape(), &[a]);
        Ok(ndarray::ArrayD::from_shape_vec(ndarray::IxDyn(&s), idx).expect("argmax shape"))
    }

    /// Broadcasts to `shape` (NumPy rules), materialising the copy.
    pub fn expand(&self, shape: &[usize]) -> Result<Tensor<T>> {
        if self.shape() == shape {
            return Ok(self.clone());
        }
        let ok = self.rank() <= shape.len()
            && self
                .shape()
                .iter()
                .rev()
                .zip(shape.iter().rev())
                .all(|(&a, &b)| a == b || a == 1);
        if !ok {
            return Err(Error::shape(
                "expand",
                format!("cannot broadcast shape {:?} to {shape:?}", self.shape()),
            ));
        }
        let st = broadcast_strides(self.shape(), shape);
        let v = super::gather_strided(self.data(), shape, &st);
        Ok(Tensor::from_op_keep(
            v,
            shape.to_vec(),
            "expand",
            &[self],
            Keep::NONE,
            |g, ps, _| Ok(vec![Some(g.sum_to(ps[0].shape())?)]),
        ))
    }

    /// Sums broadcast axes away so the result has `shape` (the adjoint of [`expand`](Self::expand)).
    pub fn sum_to(&self, shape: &[usize]) -> Result<Tensor<T>> {
        if self.shape() == shape {
            return Ok(self.clone());
        }
        let r = self.rank();
        if shape.len() > r {
            return Err(Error::shape(
                "sum_to",
                format!("cannot reduce {:?} to {shape:?}", self.shape()),
            ));
        }
        let off = r - shape.len();
        let mut axes = Vec::new();
        for i in 0..r {
            if i < off || (shape[i - off] == 1 && self.shape()[i] != 1) {
                axes.push(i as isize);
            } else if shape[i - off] != self.shape()[i] {
                return Err(Error::shape(
                    "sum_to",
                    format!("cannot reduce {:?} to {shape:?}", self.shape()),
                ));
            }
        }
        let s = if axes.is_empty() {
            self.clone()
        } else {
            self.sum(&axes, true)?
        };
        s.reshape(shape)
    }
}
