//! Optimisers over named tensors: Adam (the paper's outer optimiser) and plain SGD.

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Adam (Kingma & Ba) with PyTorch's defaults (betas 0.9, 0.999; eps 1e-8; no weight decay).
///
/// State is kept per tensor name, so the same optimiser serves model weights and learned
/// learning rates alike. Updated tensors are fresh leaves that require gradients.
#[derive(Clone, Debug)]
pub struct Adam<T: Float = f32> {
    /// Learning rate (change it between steps for a schedule such as cosine annealing).
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Steps taken.
    pub t: u64,
    m: BTreeMap<String, Vec<T>>,
    v: BTreeMap<String, Vec<T>>,
}

impl<T: Float> Adam<T> {
    /// Adam with learning rate `lr` and PyTorch's other defaults.
    pub fn new(lr: f64) -> Self {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
        }
    }

    /// The first and second moments kept for each tensor name (for checkpoints).
    pub fn moments(&self) -> impl Iterator<Item = (&str, &[T], &[T])> {
        self.m.iter().filter_map(|(k, m)| {
            self.v
                .get(k)
                .map(|v| (k.as_str(), m.as_slice(), v.as_slice()))
        })
    }

    /// Restores the moments of one tensor (from a checkpoint); both must have one length.
    pub fn set_moments(&mut self, name: &str, m: Vec<T>, v: Vec<T>) -> Result<()> {
        if m.len() != v.len() {
            return Err(Error::Invalid(format!(
                "Adam: moments of `{name}` have {} and {} elements",
                m.len(),
                v.len()
            )));
        }
        self.m.insert(name.to_string(), m);
        self.v.insert(name.to_string(), v);
        Ok(())
    }

    /// One step: every tensor in `params` with a gradient in `grads` moves; others stay.
    pub fn step(
        &mut self,
        params: &mut BTreeMap<String, Tensor<T>>,
        grads: &BTreeMap<String, Tensor<T>>,
    ) -> Result<()> {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let bc1 = 1.0 - b1.powi(self.t as i32);
        let bc2 = 1.0 - b2.powi(self.t as i32);
        let step = self.lr / bc1;
        for (name, g) in grads {
            let p = params.get(name).ok_or_else(|| {
                Error::Invalid(format!("Adam: gradient for unknown tensor `{name}`"))
            })?;
            if p.shape() != g.shape() {
                return Err(Error::shape(
                    "Adam::step",
                    format!(
                        "`{name}`: parameter {:?}, gradient {:?}",
                        p.shape(),
                        g.shape()
                    ),
                ));
            }
            if !g.all_finite() {
                return Err(Error::Numeric(format!(
                    "Adam: the gradient of `{name}` is not finite"
                )));
            }
            let n = p.numel();
            let m = self
                .m
                .entry(name.clone())
                .or_insert_with(|| vec![T::ZERO; n]);
            let v = self
                .v
                .entry(name.clone())
                .or_insert_with(|| vec![T::ZERO; n]);
            if m.len() != n || v.len() != n {
                return Err(Error::shape(
                    "Adam::step",
                    format!(
                        "`{name}` has {n} elements, its moments from earlier steps {}",
                        m.len()
                    ),
                ));
            }
            let (gd, pd, eps) = (g.data(), p.data(), self.eps);
            let mut out: Vec<T> = Vec::with_capacity(n);
            // Chunks of the moments, the gradient, the parameter and the result, in parallel.
            const CHUNK: usize = 1 << 14;
            out.spare_capacity_mut()[..n]
                .par_chunks_mut(CHUNK)
                .zip(m.par_chunks_mut(CHUNK))
                .zip(v.par_chunks_mut(CHUNK))
                .zip(gd.par_chunks(CHUNK).zip(pd.par_chunks(CHUNK)))
                .for_each(|(((o, mc), vc), (gc, pc))| {
                    for ((((o, m), v), &g), &p) in o.iter_mut().zip(mc).zip(vc).zip(gc).zip(pc) {
                        let gi = g.to_f64();
                        let mi = b1 * m.to_f64() + (1.0 - b1) * gi;
                        let vi = b2 * v.to_f64() + (1.0 - b2) * gi * gi;
                        *m = T::from_f64(mi);
                        *v = T::from_f64(vi);
                        let denom = (vi / bc2).sqrt() + eps;
                        o.write(T::from_f64(p.to_f64() - step * mi / denom));
                    }
                });
            // SAFETY: the chunks cover 0..n (m, v, g and p all hold n elements, checked above)
            // and every element was written.
            unsafe { out.set_len(n) };
            params.insert(
                name.clone(),
                Tensor::from_vec(out, p.shape())?.requires_grad_(),
            );
        }
        Ok(())
    }
}

/// One plain SGD step `p - lr * g` on every tensor with a gradient (fresh leaves).
pub fn sgd_step<T: Float>(
    params: &mut BTreeMap<String, Tensor<T>>,
    grads: &BTreeMap<String, Tensor<T>>,
    lr: f64,
) -> Result<()> {
    for (name, g) in grads {
        let p = params
            .get(name)
            .ok_or_else(|| Error::Invalid(format!("SGD: gradient for unknown tensor `{name}`")))?;
        let np = crate::no_grad(|| p.sub(&g.mul_scalar(T::from_f64(lr))?))?;
        params.insert(name.clone(), np.requires_grad_());
    }
    Ok(())
}
