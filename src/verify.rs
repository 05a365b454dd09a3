//! Checks furrow's keypoint net, loss, gradients and meta-gradients against a PyTorch
//! reference file written by `shared/anchors/pytorch/oracle.py`, in f64 and in f32.

use crate::autograd::{grad, GradOptions};
use crate::error::{Error, Result};
use crate::io::TensorFile;
use crate::learn::{meta_gradient, Episode, InnerLoop};
use crate::model::{kl_div_batchmean, BnMode, BnState, KeypointNet, ParamMap, RunningStats};
use crate::tensor::Tensor;
use furrow_kernels::{DType, Float};
use std::collections::BTreeMap;
use std::path::Path;

/// Tolerance on the relative error (max |error| over max |expected|) in f64.
pub const F64_REL_TOL: f64 = 1e-7;
/// Tolerance on the relative error in f32.
pub const F32_REL_TOL: f64 = 2e-3;
/// In f64, a reference tensor whose largest magnitude is below this fraction of its group's is
/// measured against the group's largest magnitude (it is zero up to rounding).
pub const F64_SCALE_FLOOR: f64 = 1e-8;
/// In f32, a reference tensor smaller than this fraction of its group's largest magnitude is
/// measured against the group's largest magnitude: f32 rounding in a shared computation leaves absolute errors
/// of the group's scale, which a tensor 1e5 times smaller cannot be held to relatively.
pub const F32_SCALE_FLOOR: f64 = 1e-4;

/// Outcome of one tensor group.
#[derive(Clone, Debug, PartialEq)]
pub enum Status {
    /// Within tolerance.
    Pass,
    /// Outside tolerance.
    Fail,
    /// Not computed, with the reason.
    Skipped(String),
}

/// The comparison of one group of tensors (e.g. every `expect.grad.*`) in one dtype.
#[derive(Clone, Debug)]
pub struct GroupReport {
    /// Group name (`logits`, `grad`, `meta_grad2`, ...).
    pub group: String,
    /// The dtype furrow computed in.
    pub dtype: DType,
    /// Tensors compared.
    pub tensors: usize,
    /// Largest absolute error over the group.
    pub max_abs: f64,
    /// Largest per-tensor relative error (max |error| / max |expected|) over the group.
    pub max_rel: f64,
    /// The tensor with the largest relative error.
    pub worst: String,
    /// The tolerance applied to `max_rel`.
    pub tol: f64,
    /// Tensors whose reference is below the scale floor, measured against the floor.
    pub zero_refs: usize,
    /// Pass, fail or skipped.
    pub status: Status,
}

/// Accumulates per-tensor errors into groups.
struct Groups {
    dtype: DType,
    tol: f64,
    floor: f64,
    out: Vec<GroupReport>,
}

impl Groups {
    fn compare<T: Float>(
        &mut self,
        group: &str,
        pairs: Vec<(String, Tensor<T>, Tensor<f64>)>,
    ) -> Result<()> {
        let mut r = GroupReport {
            group: group.into(),
            dtype: self.dtype,
            tensors: pairs.len(),
            max_abs: 0.0,
            max_rel: 0.0,
            worst: String::new(),
            tol: self.tol,
            zero_refs: 0,
            status: Status::Pass,
        };
        let maxabs = |t: &Tensor<f64>| t.data().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let group_scale = pairs
            .iter()
            .map(|(_, _, w)| maxabs(w))
            .fold(0.0f64, f64::max);
        for (name, got, want) in pairs {
            if got.numel() != want.numel() {
                return Err(Error::shape(
                    "verify",
                    format!(
                        "`{name}`: computed {:?}, reference {:?}",
                        got.shape(),
                        want.shape()
                    ),
                ));
            }
            // A reference that is (nearly) zero (head.bias's gradient is exactly 0, since a
            // per-channel shift does not change a softmax) has no magnitude of its own to be
            // relative to: below the floor, measure it against the group's largest magnitude.
            let own = maxabs(&want);
            let below = own < self.floor * group_scale;
            let scale = if below { group_scale } else { own }.max(1e-300);
            r.zero_refs += usize::from(below);
            let abs = got
                .data()
                .iter()
                .zip(want.data())
                .fold(0.0f64, |m, (a, b)| m.max((a.to_f64() - b).abs()));
            let rel = if abs == 0.0 { 0.0 } else { abs / scale };
            r.max_abs = r.max_abs.max(abs);
            if rel > r.max_rel || r.worst.is_empty() {
                r.max_rel = rel.max(r.max_rel);
                r.worst = name;
            }
        }
        if r.max_rel.is_nan() || r.max_rel > self.tol {
            r.status = Status::Fail;
        }
        self.out.push(r);
        Ok(())
    }
}

/// The reference file's contents, read once.
pub struct Reference {
    /// The file.
    pub file: TensorFile,
    /// The net it describes.
    pub net: KeypointNet,
    /// Inner steps.
    pub steps: usize,
}

impl Reference {
    /// Reads and checks a reference file.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let file = TensorFile::read(path)?;
        let width = file.meta_usize("width")?;
        let steps = file.meta_usize("steps")?;
        for key in [
            "input.support_x",
            "input.support_t",
            "expect.logits",
            "expect.support_loss",
        ] {
            if !file.tensors.contains_key(key) {
                return Err(Error::Format {
                    path: file.path.clone(),
                    msg: format!(
                        "tensor `{key}` is missing: not a reference file written by oracle.py"
                    ),
                });
            }
        }
        Ok(Reference {
            file,
            net: KeypointNet::new(width),
            steps,
        })
    }

    fn t<T: Float>(&self, name: &str) -> Result<Tensor<T>> {
        self.file.tensor::<T>(name, None, true)
    }

    fn expected(&self, name: &str) -> Result<Tensor<f64>> {
        self.file.tensor::<f64>(name, None, true)
    }

    fn params<T: Float>(&self) -> Result<ParamMap<T>> {
        let mut p = ParamMap::default();
        for s in self.net.param_specs() {
            p.insert(
                s.name.clone(),
                self.file
                    .tensor::<T>(&format!("param.{}", s.name), Some(&s.shape), true)?
                    .requires_grad_(),
            );
        }
        Ok(p)
    }

    fn buffers<T: Float>(&self) -> Result<BnState<T>> {
        let mut bn = BnState::default();
        for (layer, c) in self.net.bn_layers() {
            let mean = self
                .file
                .tensor::<T>(&format!("buffer.{layer}.running_mean"), Some(&[c]), true)?
                .to_vec();
            let var = self
                .file
                .tensor::<T>(&format!("buffer.{layer}.running_var"), Some(&[c]), true)?
                .to_vec();
            bn.layers.insert(
                layer,
                RunningStats {
                    mean,
                    var,
                    num_batches_tracked: 0,
                },
            );
        }
        Ok(bn)
    }

    /// Recomputes every expected group in `T` and compares.
    pub fn check<T: Float>(&self) -> Result<Vec<GroupReport>> {
        let (tol, floor) = match T::DTYPE {
            DType::F64 => (F64_REL_TOL, F64_SCALE_FLOOR),
            DType::F32 => (F32_REL_TOL, F32_SCALE_FLOOR),
        };
        let mut g = Groups {
            dtype: T::DTYPE,
            tol,
            floor,
            out: Vec::new(),
        };
        let net = &self.net;
        let params = self.params::<T>()?;
        let buffers = self.buffers::<T>()?;
        let (xs, ts) = (
            self.t::<T>("input.support_x")?,
            self.t::<T>("input.support_t")?,
        );

        // Train-mode forward (batch statistics) with the running-statistics update.
        let mut bufs = buffers.clone();
        let logits = net.forward(&params, &xs, BnMode::Train(Some(&mut bufs)))?;
        g.compare(
            "logits",
            vec![(
                "expect.logits".into(),
                logits.clone(),
                self.expected("expect.logits")?,
            )],
        )?;
        let mut means = Vec::new();
        let mut vars = Vec::new();
        for (layer, s) in &bufs.layers {
            let c = s.mean.len();
            means.push((
                layer.clone(),
                Tensor::from_vec(s.mean.clone(), &[c])?,
                self.expected(&format!("expect.running_mean.{layer}"))?,
            ));
            vars.push((
                layer.clone(),
                Tensor::from_vec(s.var.clone(), &[c])?,
                self.expected(&format!("expect.running_var.{layer}"))?,
            ));
        }
        g.compare("running_mean", means)?;
        g.compare("running_var", vars)?;

        let eval = net.forward(&params, &xs, BnMode::Eval(&buffers))?;
        g.compare(
            "logits_eval",
            vec![(
                "expect.logits_eval".into(),
                eval,
                self.expected("expect.logits_eval")?,
            )],
        )?;

        let loss = kl_div_batchmean(&logits, &ts)?;
        g.compare(
            "support_loss",
            vec![(
                "expect.support_loss".into(),
                loss.reshape(&[1])?,
                self.expected("expect.support_loss")?,
            )],
        )?;
        let names = params.names();
        let leaves: Vec<Tensor<T>> = names
            .iter()
            .map(|n| params.get(n).cloned())
            .collect::<Result<_>>()?;
        let grads = grad(&[loss], &leaves, GradOptions::default())?;
        let pairs = names
            .iter()
            .zip(grads)
            .map(|(n, gr)| {
                Ok((
                    n.clone(),
                    gr.expect("every parameter is used"),
                    self.expected(&format!("expect.grad.{n}"))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        g.compare("grad", pairs)?;

        // Meta-gradients through the inner loop (LSLR rates, MSL weights).
        if !self.file.tensors.contains_key("expect.meta_loss") {
            for grp in [
                "query_losses",
                "meta_loss",
                "meta_grad2",
                "meta_grad2_lslr",
                "meta_grad1",
                "meta_grad1_lslr",
                "anil_meta_grad2",
            ] {
                g.out
                    .push(skipped(grp, T::DTYPE, tol, "not in the reference file"));
            }
            return Ok(g.out);
        }
        let episode_x = (self.t::<T>("input.query_x")?, self.t::<T>("input.query_t")?);
        let ep = Episode {
            support_x: &xs,
            support_t: &ts,
            query_x: &episode_x.0,
            query_t: &episode_x.1,
        };
        let lrs: BTreeMap<String, Tensor<T>> = names
            .iter()
            .map(|n| {
                Ok((
                    n.clone(),
                    self.t::<T>(&format!("lslr.{n}"))?.requires_grad_(),
                ))
            })
            .collect::<Result<_>>()?;
        let msl: Vec<f64> = self
            .t::<T>("msl_weights")?
            .data()
            .iter()
            .map(|v| v.to_f64())
            .collect();
        let all = |_: &str| true;
        let head = |n: &str| n.starts_with("head");
        for (pname, lname, second, adapt) in [
            (
                "meta_grad2",
                Some("meta_grad2_lslr"),
                true,
                &all as &dyn Fn(&str) -> bool,
            ),
            ("meta_grad1", Some("meta_grad1_lslr"), false, &all),
            ("anil_meta_grad2", None, true, &head),
        ] {
            let inner = InnerLoop {
                steps: self.steps,
                second_order: second,
                adapt,
            };
            let mg = meta_gradient(
                net,
                &params,
                &lrs,
                std::slice::from_ref(&ep),
                &inner,
                &msl,
                None,
            )?;
            if pname == "meta_grad2" {
                let ql = Tensor::<T>::from_vec(
                    mg.query_losses.iter().map(|&v| T::from_f64(v)).collect(),
                    &[self.steps],
                )?;
                g.compare(
                    "query_losses",
                    vec![(
                        "expect.query_losses".into(),
                        ql,
                        self.expected("expect.query_losses")?,
                    )],
                )?;
                let ml = Tensor::<T>::from_vec(vec![T::from_f64(mg.loss)], &[1])?;
                g.compare(
                    "meta_loss",
                    vec![(
                        "expect.meta_loss".into(),
                        ml,
                        self.expected("expect.meta_loss")?,
                    )],
                )?;
            }
            // An unused gradient (a parameter the loss does not reach) is zero.
            let pick = |map: &BTreeMap<String, Tensor<T>>,
                        group: &str,
                        n: &String|
             -> Result<(String, Tensor<T>, Tensor<f64>)> {
                let want = self.expected(&format!("expect.{group}.{n}"))?;
                Ok((
                    n.clone(),
                    map.get(n)
                        .cloned()
                        .unwrap_or_else(|| Tensor::zeros(want.shape())),
                    want,
                ))
            };
            let pairs = names
                .iter()
                .map(|n| pick(&mg.params, pname, n))
                .collect::<Result<Vec<_>>>()?;
            g.compare(pname, pairs)?;
            if let Some(lname) = lname {
                let pairs = names
                    .iter()
                    .filter(|n| adapt(n))
                    .map(|n| pick(&mg.lrs, lname, n))
                    .collect::<Result<Vec<_>>>()?;
                g.compare(lname, pairs)?;
            }
        }
        Ok(g.out)
    }
}

fn skipped(group: &str, dtype: DType, tol: f64, why: &str) -> GroupReport {
    GroupReport {
        group: group.into(),
        dtype,
        tensors: 0,
        max_abs: f64::NAN,
        max_rel: f64::NAN,
        worst: String::new(),
        tol,
        zero_refs: 0,
        status: Status::Skipped(why.into()),
    }
}
