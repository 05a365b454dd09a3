//! Differentiable ops on [`Tensor`], one file per family.
//!
//! Each op's forward sits next to its backward rule, and every backward rule is a short
//! formula in other differentiable ops (as in PyTorch's `derivatives.yaml`), which is what
//! makes gradients of gradients work with no extra code per op.

pub mod elementwise;
pub mod matmul;
pub mod nn;
pub mod norm_grad;
pub mod reduce;
pub mod shape_ops;
pub mod softmax;

use crate::error::Result;
use crate::tensor::Tensor;
use furrow_kernels::Float;
use rayon::prelude::*;

/// Below this many elements, elementwise work stays on one thread.
pub(crate) const PAR_MIN: usize = 1 << 15;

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

/// `dst += src` elementwise, in parallel when long.
pub(crate) fn add_assign<T: Float>(dst: &mut [T], src: &[T]) {
    debug_assert_eq!(dst.len(), src.len());
    if dst.len() >= PAR_MIN {
        dst.par_iter_mut()
            .zip(src.par_iter())
            .with_min_len(PAR_MIN / 4)
            .for_each(|(d, &s)| *d += s);
    } else {
        dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
    }
}

/// `n` zeros on a 64-byte boundary, written in parallel: the output buffer of a convolution
/// (its vector stores no longer split cache lines: A/B +2.6-4.1 % on seven of 69 conv rows,
/// +-1.5 % on the rest).
pub(crate) fn zeros_aligned<T: Float>(n: usize) -> crate::tensor::Aligned<T> {
    crate::tensor::Aligned::filled(n, T::ZERO, PAR_MIN)
}

/// `n` zeros, written in parallel when `n` is large: the output buffer of a kernel. (A serial
/// `vec!` of a reused heap block is a memset on one core, a few percent of a convolution.)
pub(crate) fn zeros_vec<T: Float>(n: usize) -> Vec<T> {
    if n < PAR_MIN {
        return vec![T::ZERO; n];
    }
    let mut v: Vec<T> = Vec::with_capacity(n);
    v.spare_capacity_mut()[..n]
        .par_chunks_mut(PAR_MIN)
        .for_each(|c| {
            for x in c {
                x.write(T::ZERO);
            }
        });
    // SAFETY: all n elements were written above.
    unsafe { v.set_len(n) };
    v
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
    use crate::tensor::shape::strides;
    // SAFETY: every arm writes all of dst.
    unsafe {
        fill_runs(shape, &strides(shape), read, |_, o, _, lo, dst| match lo {
            0 => dst.iter_mut().for_each(|x| {
                x.write(d[o]);
            }),
            1 => {
                let src = &d[o..o + dst.len()];
                dst.iter_mut().zip(src).for_each(|(x, &v)| {
                    x.write(v);
                })
            }
            _ => dst.iter_mut().enumerate().for_each(|(j, x)| {
                x.write(d[o + j * lo]);
            }),
        })
    }
}

/// A new vector of `numel(shape)` elements, written run by run (see [`RunPlan`]): `fill(start_a,
/// start_b, step_a, step_b, dst)` must write every element of `dst`, the run's output. Large
/// outputs are filled in parallel over ranges of runs.
///
/// # Safety
/// `fill` must write every element of each `dst` it is given: the result is returned as
/// initialised without another look.
///
/// [`RunPlan`]: crate::tensor::shape::RunPlan
pub(crate) unsafe fn fill_runs<T: Float>(
    shape: &[usize],
    sa: &[usize],
    sb: &[usize],
    fill: impl Fn(usize, usize, usize, usize, &mut [std::mem::MaybeUninit<T>]) + Sync,
) -> Vec<T> {
    use crate::tensor::shape::{numel, RunPlan};
    let n = numel(shape);
    let mut v: Vec<T> = Vec::with_capacity(n);
    if n == 0 {
        return v;
    }
    let plan = RunPlan::new(shape, sa, sb);
    let len = plan.len;
    let out = &mut v.spare_capacity_mut()[..n];
    let fill_range = |r0: usize, r1: usize, out: &mut [std::mem::MaybeUninit<T>]| {
        let mut pos = 0;
        plan.for_range(r0, r1, |a, b, len, la, lb| {
            fill(a, b, la, lb, &mut out[pos..pos + len]);
            pos += len;
        });
    };
    // Runs per parallel chunk: at least PAR_MIN / 4 elements each.
    let chunk = (PAR_MIN / 4).div_ceil(len.max(1)).max(1);
    if n >= PAR_MIN && plan.runs > chunk {
        out.par_chunks_mut(chunk * len)
            .enumerate()
            .for_each(|(ci, o)| fill_range(ci * chunk, (ci * chunk + chunk).min(plan.runs), o));
    } else {
        fill_range(0, plan.runs, out);
    }
    // SAFETY: the runs tile 0..n, and `fill` wrote every element of each run (the contract).
    unsafe { v.set_len(n) };
    v
}
