//! Shape arithmetic: element counts, strides and NumPy broadcasting.

use crate::error::{Error, Result};

/// Number of elements of a shape (1 for a scalar `[]`).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Row-major (C-order) strides of a contiguous shape.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// The NumPy broadcast of two shapes, or an error naming `op` and both shapes.
pub fn broadcast_shapes(op: &'static str, a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        out[i] = if da == db || db == 1 {
            da
        } else if da == 1 {
            db
        } else {
            return Err(Error::shape(
                op,
                format!("shapes {a:?} and {b:?} cannot be broadcast together"),
            ));
        };
    }
    Ok(out)
}

/// Strides for reading a tensor of `shape` as if broadcast to `target` (0 on broadcast axes).
pub fn broadcast_strides(shape: &[usize], target: &[usize]) -> Vec<usize> {
    let st = strides(shape);
    let off = target.len() - shape.len();
    (0..target.len())
        .map(|i| {
            if i < off || shape[i - off] == 1 {
                0
            } else {
                st[i - off]
            }
        })
        .collect()
}

/// Resolves a possibly negative axis against a rank.
pub fn norm_axis(op: &'static str, axis: isize, rank: usize) -> Result<usize> {
    let r = rank as isize;
    let a = if axis < 0 { axis + r } else { axis };
    if a < 0 || a >= r.max(1) {
        return Err(Error::shape(
            op,
            format!("axis {axis} is out of range for a tensor of rank {rank}"),
        ));
    }
    Ok(a as usize)
}

/// Drops size-1 axes and merges neighbouring axes that every stride set walks contiguously
/// (`s[i] == s[i+1] * shape[i+1]`), so the loops over the result run as long as possible.
/// Row-major order of the elements is unchanged.
pub fn coalesce<const K: usize>(
    shape: &[usize],
    strides: [&[usize]; K],
) -> (Vec<usize>, [Vec<usize>; K]) {
    let mut sh: Vec<usize> = Vec::with_capacity(shape.len());
    let mut st: [Vec<usize>; K] = std::array::from_fn(|_| Vec::with_capacity(shape.len()));
    for (i, &d) in shape.iter().enumerate() {
        if d == 1 {
            continue;
        }
        let merge = !sh.is_empty() && (0..K).all(|k| st[k][st[k].len() - 1] == strides[k][i] * d);
        if merge {
            *sh.last_mut().unwrap() *= d;
            for k in 0..K {
                *st[k].last_mut().unwrap() = strides[k][i];
            }
        } else {
            sh.push(d);
            for k in 0..K {
                st[k].push(strides[k][i]);
            }
        }
    }
    if sh.is_empty() {
        sh.push(1);
        for v in st.iter_mut() {
            v.push(0);
        }
    }
    (sh, st)
}

/// Walks `shape` in row-major order as runs along its (coalesced) last axis: calls
/// `f(start_a, start_b, len, step_a, step_b)` once per run, for two stride sets.
pub fn for_each_run(
    shape: &[usize],
    sa: &[usize],
    sb: &[usize],
    f: impl FnMut(usize, usize, usize, usize, usize),
) {
    if numel(shape) == 0 {
        return;
    }
    let plan = RunPlan::new(shape, sa, sb);
    plan.for_range(0, plan.runs, f);
}

/// A walk over `shape` as runs along its coalesced last axis (see [`for_each_run`]), which can
/// be cut into ranges of runs: the unit of parallel work for strided and broadcast ops.
#[derive(Clone, Debug)]
pub struct RunPlan {
    shape: Vec<usize>,
    sa: Vec<usize>,
    sb: Vec<usize>,
    /// Number of runs.
    pub runs: usize,
    /// Elements per run.
    pub len: usize,
}

impl RunPlan {
    /// The runs of `shape` read through the stride sets `sa` and `sb` (shape must be non-empty).
    pub fn new(shape: &[usize], sa: &[usize], sb: &[usize]) -> Self {
        let (shape, [sa, sb]) = coalesce(shape, [sa, sb]);
        let len = shape[shape.len() - 1];
        let runs = numel(&shape) / len.max(1);
        RunPlan {
            shape,
            sa,
            sb,
            runs,
            len,
        }
    }

    /// Calls `f(start_a, start_b, len, step_a, step_b)` for runs `r0..r1`, in order.
    pub fn for_range(
        &self,
        r0: usize,
        r1: usize,
        mut f: impl FnMut(usize, usize, usize, usize, usize),
    ) {
        if r0 >= r1 {
            return;
        }
        let rank = self.shape.len();
        let (sh, sa, sb) = (&self.shape, &self.sa, &self.sb);
        let (la, lb) = (sa[rank - 1], sb[rank - 1]);
        // Multi-index of run r0 over the outer axes, and its offsets.
        let mut idx = vec![0usize; rank];
        let (mut ba, mut bb) = (0usize, 0usize);
        let mut rest = r0;
        for ax in (0..rank - 1).rev() {
            idx[ax] = rest % sh[ax];
            rest /= sh[ax];
            ba += idx[ax] * sa[ax];
            bb += idx[ax] * sb[ax];
        }
        for r in r0..r1 {
            f(ba, bb, self.len, la, lb);
            if r + 1 == r1 {
                return;
            }
            let mut ax = rank - 1;
            loop {
                ax -= 1;
                idx[ax] += 1;
                ba += sa[ax];
                bb += sb[ax];
                if idx[ax] < sh[ax] {
                    break;
                }
                ba -= sa[ax] * sh[ax];
                bb -= sb[ax] * sh[ax];
                idx[ax] = 0;
            }
        }
    }
}

/// Calls `f(offset_a, offset_b)` for each element of `shape` in row-major order, reading two
/// tensors through their strides (0 on broadcast axes).
pub fn for_each_offset2(
    shape: &[usize],
    sa: &[usize],
    sb: &[usize],
    mut f: impl FnMut(usize, usize),
) {
    for_each_run(shape, sa, sb, |ba, bb, len, la, lb| match (la, lb) {
        (1, 1) => (0..len).for_each(|j| f(ba + j, bb + j)),
        (1, 0) => (0..len).for_each(|j| f(ba + j, bb)),
        (0, 1) => (0..len).for_each(|j| f(ba, bb + j)),
        _ => (0..len).for_each(|j| f(ba + j * la, bb + j * lb)),
    })
}
