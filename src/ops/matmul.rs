//! Matrix products, 2-D and batched with broadcasting over the batch axes.

use super::want;
use crate::error::{Error, Result};
use crate::tensor::shape::{broadcast_shapes, broadcast_strides, numel};
use crate::tensor::Tensor;
use furrow_kernels::gemm::gemm;
use furrow_kernels::Float;

impl<T: Float> Tensor<T> {
    /// Matrix product of the last two axes: `[..., m, k] x [..., k, n] -> [..., m, n]`.
    ///
    /// Batch axes broadcast (NumPy rules). Both operands need rank 2 or more.
    pub fn matmul(&self, other: &Tensor<T>) -> Result<Tensor<T>> {
        let (a, b) = (self, other);
        if a.rank() < 2 || b.rank() < 2 {
            return Err(Error::shape(
                "matmul",
                format!(
                    "operands need rank >= 2, got {:?} and {:?}",
                    a.shape(),
                    b.shape()
                ),
            ));
        }
        let (ra, rb) = (a.rank(), b.rank());
        let (m, k) = (a.shape()[ra - 2], a.shape()[ra - 1]);
        let (k2, n) = (b.shape()[rb - 2], b.shape()[rb - 1]);
        if k != k2 {
            return Err(Error::shape(
                "matmul",
                format!(
                    "inner sizes differ: {:?} x {:?} ({k} vs {k2})",
                    a.shape(),
                    b.shape()
                ),
            ));
        }
        let batch = broadcast_shapes("matmul", &a.shape()[..ra - 2], &b.shape()[..rb - 2])?;
        let nb = numel(&batch);
        let sa = broadcast_strides(&a.shape()[..ra - 2], &batch);
        let sb = broadcast_strides(&b.shape()[..rb - 2], &batch);
        let mut out = super::zeros_vec(nb * m * n);
        let (da, db) = (a.data(), b.data());
        let mut bi = 0;
        let mut run = |oa: usize, ob: usize| {
            let c = &mut out[bi * m * n..(bi + 1) * m * n];
            gemm(
                m,
                k,
                n,
                T::ONE,
                &da[oa * m * k..(oa + 1) * m * k],
                false,
                &db[ob * k * n..(ob + 1) * k * n],
                false,
                T::ZERO,
                c,
            );
            bi += 1;
        };
        if batch.is_empty() {
            run(0, 0);
        } else {
            crate::tensor::shape::for_each_offset2(&batch, &sa, &sb, &mut run);
        }
        let mut shape = batch;
        shape.extend([m, n]);
        Ok(Tensor::from_op(
            out,
            shape,
            "matmul",
            &[a, b],
            |g, ps, _| {
                let ga = want(ps, 0, || {
                    g.matmul(&ps[1].transpose(-1, -2)?)?.sum_to(ps[0].shape())
                })?;
                let gb = want(ps, 1, || {
                    ps[0].transpose(-1, -2)?.matmul(g)?.sum_to(ps[1].shape())
                })?;
                Ok(vec![ga, gb])
            },
        ))
    }
}
