//! Gradient checks against central finite differences, in f64, for first and higher orders.
//!
//! These are the checks furrow's own tests run on every op, and they are public so users can
//! check their own ops and models the same way. Defaults follow PyTorch's `gradcheck`:
//! `eps = 1e-6`, `atol = 1e-5`, `rtol = 1e-3`; an element passes when
//! `|analytical - numerical| <= atol + rtol * |numerical|`.
//!
//! ```
//! use furrow::check::{gradcheck, gradgradcheck, CheckOptions};
//! use furrow::Tensor;
//! let x = Tensor::<f64>::randn(&[3, 4], 0.0, 1.0, 7).requires_grad_();
//! let f = |xs: &[Tensor<f64>]| xs[0].exp()?.mul(&xs[0])?.sum(&[1], false);
//! gradcheck(f, &[x.clone()], &CheckOptions::default()).unwrap();
//! gradgradcheck(f, &[x], &CheckOptions::default()).unwrap();
//! ```

use crate::autograd::{grad, GradOptions};
use crate::tensor::Tensor;
use std::fmt;

/// Tolerances and step of a gradient check.
#[derive(Clone, Debug)]
pub struct CheckOptions {
    /// Finite-difference step.
    pub eps: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Relative tolerance (relative to the numerical value).
    pub rtol: f64,
    /// Seed of the random output gradients used by higher-order checks.
    pub seed: u64,
}

impl Default for CheckOptions {
    fn default() -> Self {
        CheckOptions {
            eps: 1e-6,
            atol: 1e-5,
            rtol: 1e-3,
            seed: 0,
        }
    }
}

/// Why a gradient check failed: the worst element, or an error while evaluating.
#[derive(Debug)]
pub enum CheckError {
    /// Analytical and numerical derivatives disagree.
    Mismatch {
        /// Order of the derivative being checked (1 for gradcheck, 2 for gradgradcheck, ...).
        order: usize,
        /// Which input (index into the checked function's inputs).
        input: usize,
        /// Element of that input (multi-index).
        input_index: Vec<usize>,
        /// Flat index of the output element.
        output_index: usize,
        /// The autodiff value of d output / d input there.
        analytical: f64,
        /// The central-difference value.
        numerical: f64,
        /// How many Jacobian entries failed in all.
        failures: usize,
        /// How many entries were compared.
        compared: usize,
    },
    /// The function or autodiff returned an error.
    Eval(crate::Error),
}

impl fmt::Display for CheckError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CheckError::Mismatch { order, input, input_index, output_index, analytical, numerical, failures, compared } => write!(
                f,
                "order-{order} gradient check failed on {failures} of {compared} Jacobian entries; worst: \
                 d output[{output_index}] / d input{input}{input_index:?}: analytical {analytical:.10e}, \
                 numerical {numerical:.10e}, abs error {:.3e}",
                (analytical - numerical).abs()
            ),
            CheckError::Eval(e) => write!(f, "gradient check could not evaluate: {e}"),
        }
    }
}

impl std::error::Error for CheckError {}

impl From<crate::Error> for CheckError {
    fn from(e: crate::Error) -> Self {
        CheckError::Eval(e)
    }
}

/// A function under test: inputs in, one tensor out.
pub type CheckFn<'a> = Box<dyn Fn(&[Tensor<f64>]) -> crate::Result<Tensor<f64>> + 'a>;

/// Checks first derivatives of `f` w.r.t. every input that requires gradients.
pub fn gradcheck<F>(f: F, inputs: &[Tensor<f64>], opts: &CheckOptions) -> Result<(), CheckError>
where
    F: Fn(&[Tensor<f64>]) -> crate::Result<Tensor<f64>>,
{
    check_jacobian(&f, inputs, opts, 1)
}

/// Checks second derivatives: the gradient of `<v, f(x)>` w.r.t. x (with a random `v`) is
/// itself checked against finite differences w.r.t. x and v, like PyTorch's `gradgradcheck`.
pub fn gradgradcheck<F>(f: F, inputs: &[Tensor<f64>], opts: &CheckOptions) -> Result<(), CheckError>
where
    F: Fn(&[Tensor<f64>]) -> crate::Result<Tensor<f64>>,
{
    gradcheck_order(f, inputs, 2, opts)
}

/// Checks derivatives of order `order` (1 = gradcheck, 2 = gradgradcheck, 3, ...).
pub fn gradcheck_order<F>(
    f: F,
    inputs: &[Tensor<f64>],
    order: usize,
    opts: &CheckOptions,
) -> Result<(), CheckError>
where
    F: Fn(&[Tensor<f64>]) -> crate::Result<Tensor<f64>>,
{
    assert!(order >= 1, "gradcheck_order needs order >= 1");
    let mut func: CheckFn = Box::new(f);
    let mut xs: Vec<Tensor<f64>> = inputs.to_vec();
    for level in 1..order {
        let out = func(&xs)?;
        let v = Tensor::<f64>::randn(out.shape(), 0.0, 1.0, opts.seed.wrapping_add(level as u64))
            .requires_grad_();
        let n = xs.len();
        xs.push(v);
        func = Box::new(vjp_fn(func, n));
    }
    check_jacobian(&*func, &xs, opts, order)
}

/// Wraps `f` into `(x..., v) -> concat(flatten(d<v, f(x)>/dx_i))`, with the graph kept.
fn vjp_fn<'a>(
    f: CheckFn<'a>,
    n: usize,
) -> impl Fn(&[Tensor<f64>]) -> crate::Result<Tensor<f64>> + 'a {
    move |xs: &[Tensor<f64>]| {
        let (x, v) = (&xs[..n], &xs[n]);
        let out = f(x)?;
        let req: Vec<Tensor<f64>> = x.iter().filter(|t| t.requires_grad()).cloned().collect();
        let parts = if out.requires_grad() && !req.is_empty() {
            grad(
                &[out],
                &req,
                GradOptions {
                    create_graph: true,
                    allow_unused: true,
                    grad_outputs: Some(vec![v.clone()]),
                    release_graph: false,
                },
            )?
        } else {
            vec![None; req.len()]
        };
        let flat = parts
            .into_iter()
            .zip(&req)
            .map(|(g, x)| g.unwrap_or_else(|| x.zeros_like()).flatten())
            .collect::<crate::Result<Vec<_>>>()?;
        if flat.is_empty() {
            return Ok(Tensor::zeros(&[0]));
        }
        Tensor::concat(&flat, 0)
    }
}

/// A borrowed function under test.
type CheckFnRef<'a> = &'a dyn Fn(&[Tensor<f64>]) -> crate::Result<Tensor<f64>>;

fn check_jacobian(
    f: CheckFnRef<'_>,
    inputs: &[Tensor<f64>],
    opts: &CheckOptions,
    order: usize,
) -> Result<(), CheckError> {
    let out = f(inputs)?;
    let n_out = out.numel();
    let checked: Vec<usize> = (0..inputs.len())
        .filter(|&i| inputs[i].requires_grad())
        .collect();
    if checked.is_empty() {
        return Err(CheckError::Eval(crate::Error::Autograd(
            "no input requires gradients".into(),
        )));
    }
    // Analytical Jacobian, one row per output element, by vector-Jacobian products.
    let req: Vec<Tensor<f64>> = checked.iter().map(|&i| inputs[i].clone()).collect();
    let mut analytical: Vec<Vec<Vec<f64>>> = vec![Vec::with_capacity(n_out); checked.len()];
    for o in 0..n_out {
        let mut e = vec![0.0; n_out];
        e[o] = 1.0;
        let rows = if out.requires_grad() {
            grad(
                std::slice::from_ref(&out),
                &req,
                GradOptions {
                    create_graph: false,
                    allow_unused: true,
                    grad_outputs: Some(vec![Tensor::from_vec(e, out.shape())?]),
                    release_graph: false,
                },
            )?
        } else {
            vec![None; req.len()]
        };
        for (k, r) in rows.into_iter().enumerate() {
            analytical[k].push(
                r.map(|t| t.to_vec())
                    .unwrap_or_else(|| vec![0.0; req[k].numel()]),
            );
        }
    }
    // Numerical Jacobian, one column per input element, by central differences.
    let mut worst: Option<(f64, CheckError)> = None;
    let (mut failures, mut compared) = (0usize, 0usize);
    for (k, &i) in checked.iter().enumerate() {
        let x = &inputs[i];
        let base = x.to_vec();
        for j in 0..x.numel() {
            let eval = |delta: f64| -> crate::Result<Vec<f64>> {
                let mut d = base.clone();
                d[j] += delta;
                let xp = Tensor::from_vec(d, x.shape())?.requires_grad_();
                let mut args = inputs.to_vec();
                args[i] = xp;
                Ok(f(&args)?.to_vec())
            };
            let (fp, fm) = (eval(opts.eps)?, eval(-opts.eps)?);
            for o in 0..n_out {
                let num = (fp[o] - fm[o]) / (2.0 * opts.eps);
                let ana = analytical[k][o][j];
                let excess = (ana - num).abs() - (opts.atol + opts.rtol * num.abs());
                compared += 1;
                if excess > 0.0 || !ana.is_finite() {
                    failures += 1;
                    if worst.as_ref().is_none_or(|(w, _)| excess > *w) {
                        let idx = unravel(j, x.shape());
                        worst = Some((
                            excess,
                            CheckError::Mismatch {
                                order,
                                input: i,
                                input_index: idx,
                                output_index: o,
                                analytical: ana,
                                numerical: num,
                                failures: 0,
                                compared: 0,
                            },
                        ));
                    }
                }
            }
        }
    }
    match worst {
        None => Ok(()),
        Some((_, mut e)) => {
            if let CheckError::Mismatch {
                failures: fl,
                compared: c,
                ..
            } = &mut e
            {
                *fl = failures;
                *c = compared;
            }
            Err(e)
        }
    }
}

fn unravel(mut j: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for a in (0..shape.len()).rev() {
        idx[a] = j % shape[a].max(1);
        j /= shape[a].max(1);
    }
    idx
}
