//! Differentiable ops on [`Tensor`], one file per family.
//!
//! Each op's forward sits next to its backward rule, and every backward rule is a short
//! formula in other differentiable ops (as in PyTorch's `derivatives.yaml`), which is what
//! makes gradients of gradients work with no extra code per op.

pub mod elementwise;
pub mod matmul;
pub mod nn;
pub mod reduce;
pub mod shape_ops;
pub mod softmax;

use crate::error::Result;
use crate::tensor::Tensor;
use furrow_kernels::Float;
use rayon::prelude::*;

/// Below this many elements, elementwise work stays on one thread.
const PAR_MIN: usize = 1 << 15;

/// `f` applied to each element, in parallel for large inputs.
pub(crate) fn map1<T: Float>(x: &[T], f: impl Fn(T) -> T + Sync + Send) -> Vec<T> {
    if x.len() >= PAR_MIN {
        x.par_iter()
            .with_min_len(PAR_MIN / 4)
            .map(|&v| f(v))
            .collect()
    } else {
        x.iter().map(|&v| f(v)).collect()
    }
}

/// `f` applied pairwise to two equal-length slices, in parallel for large inputs.
pub(crate) fn map2<T: Float>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync + Send) -> Vec<T> {
    debug_assert_eq!(a.len(), b.len());
    if a.len() >= PAR_MIN {
        a.par_iter()
            .zip(b.par_iter())
            .with_min_len(PAR_MIN / 4)
            .map(|(&x, &y)| f(x, y))
            .collect()
    } else {
        a.iter().zip(b).map(|(&x, &y)| f(x, y)).collect()
    }
}

/// Gradient for parent `i` only if it requires one.
pub(crate) fn want<T: Float>(
    ps: &[Tensor<T>],
    i: usize,
    f: impl FnOnce() -> Result<Tensor<T>>,
) -> Result<Option<Tensor<T>>> {
    if ps[i].requires_grad() {
        f().map(Some)
    } else {
        Ok(None)
    }
}

/// The elements of `shape`, in row-major order, read from `d` through `read` strides
/// (0 on broadcast axes): the copy behind expand and permute.
pub(crate) fn gather_strided<T: Float>(d: &[T], shape: &[usize], read: &[usize]) -> Vec<T> {
    use crate::tensor::shape::{for_each_run, numel, strides};
    let mut v = Vec::with_capacity(numel(shape));
    for_each_run(shape, &strides(shape), read, |_, o, len, _, lo| match lo {
        0 => v.extend(std::iter::repeat_n(d[o], len)),
        1 => v.extend_from_slice(&d[o..o + len]),
        _ => v.extend((0..len).map(|j| d[o + j * lo])),
    });
    v
}
