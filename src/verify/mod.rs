//! Checks furrow's keypoint net, loss, gradients and meta-gradients against a PyTorch
//! reference file written by `shared/anchors/pytorch/oracle.py`, in f64 and in f32.
//!
//! Every group of tensors (`logits`, `grad`, `meta_grad2`, ...) is measured by its largest
//! per-tensor relative error (max |error| / max |reference|) against the file's float64
//! `expect.*` truth. In f64 the bar is a fixed tolerance. In f32 the bar is float32's own
//! error where the file says what that is: `torch32.*` holds every expectation as PyTorch
//! computes it in float32 from the same float32-rounded inputs, and furrow's f32 error may be
//! at most `max(F32_REL_TOL, F32_TORCH_FACTOR x PyTorch's)`, group by group, with the same error
//! measure. A file without `torch32.*` keeps the fixed f32 tolerance (and the report says so).
//! A NaN or infinity on either side fails its group and names the tensor; shapes must match
//! exactly; a reference whose tensors are not all float64 is refused as a malformed file.

use crate::autograd::{grad, GradOptions};
use crate::error::{Error, Result};
use crate::io::{RawData, TensorFile};
use crate::learn::{meta_gradient, Episode, InnerLoop};
use crate::model::keypoint_net::{BN_EPS, BN_MOMENTUM};
use crate::model::{kl_div_batchmean, BnMode, BnState, KeypointNet, ParamMap, RunningStats};
use crate::tensor::Tensor;
use furrow_kernels::{DType, Float};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Tolerance on the relative error (max |error| over max |expected|) in f64.
pub const F64_REL_TOL: f64 = 1e-7;
/// Tolerance on the relative error in f32: the whole bar for a file without `torch32.*`, the
/// least bar for one with it.
pub const F32_REL_TOL: f64 = 2e-3;
/// With `torch32.*` in the file, furrow's f32 error on a group may be up to this many times
/// PyTorch's own f32 error on it (when that is above [`F32_REL_TOL`]).
pub const F32_TORCH_FACTOR: f64 = 2.0;
/// In f64, a reference tensor whose largest magnitude is below this fraction of its group's is
/// measured against the group's largest magnitude (it is zero up to rounding).
pub const F64_SCALE_FLOOR: f64 = 1e-8;
/// In f32, a reference tensor smaller than this fraction of its group's largest magnitude is
/// measured against the group's largest magnitude: f32 rounding in a shared computation leaves absolute errors
/// of the group's scale, which a tensor 1e5 times smaller cannot be held to relatively.
pub const F32_SCALE_FLOOR: f64 = 1e-4;
/// A training-mode batch-norm channel whose batch variance is below this multiple of its
/// epsilon (1e-5) is "near zero": its normalisation, and every gradient through it, is then
/// dominated by `1 / sqrt(var + eps)` with `var` a difference of nearly equal values, and even
/// two float64 engines disagree (see [`Reference::warnings`]).
pub const BN_VAR_WARN: f64 = 10.0;
/// A training-mode batch-norm layer with at most this many values per channel (batch x height
/// x width) normalises each value against a handful of others; with 2 values every output is
/// +-1 up to eps and its gradient is pure cancellation.
pub const BN_COUNT_WARN: usize = 4;

/// Outcome of one tensor group.
#[derive(Clone, Debug, PartialEq)]
pub enum Status {
    /// Within tolerance.
    Pass,
    /// Outside tolerance, or a NaN or infinity on either side.
    Fail,
    /// Not computed, with the reason.
    Skipped(String),
}

/// PyTorch's own float32 result on a group (`torch32.*`), measured like furrow's.
#[derive(Clone, Debug, PartialEq)]
pub struct TorchF32 {
    /// Largest absolute error of PyTorch's float32 over the group.
    pub max_abs: f64,
    /// Largest per-tensor relative error (same scales and floors as furrow's).
    pub max_rel: f64,
    /// The tensor with PyTorch's largest relative error.
    pub worst: String,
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
    /// The fixed tolerance of this dtype.
    pub tol: f64,
    /// The bar `max_rel` was held to: `tol`, or in f32 with `torch32.*`,
    /// `max(tol, F32_TORCH_FACTOR x torch32.max_rel)`.
    pub limit: f64,
    /// PyTorch's float32 error on the group (f32 groups of a file with `torch32.*` only).
    pub torch32: Option<TorchF32>,
    /// Tensors compared against the group's scale instead of their own (below the floor).
    pub zero_refs: usize,
    /// Tensors holding a NaN or infinity, each as `name (furrow)` or `name (reference)`, or
    /// `name (PyTorch float32)`; any on furrow's or the reference's side fails the group.
    pub nonfinite: Vec<String>,
    /// For an f32 gradient group outside its bar whose forward passes cross a ReLU kink within
    /// float32's error ([`Reference::kinks`]): furrow's error against the float64 truth on
    /// float32's branches. The group passes if that is within `limit`.
    pub branch: Option<BranchCheck>,
    /// Pass, fail or skipped.
    pub status: Status,
}

/// A gradient group measured against the float64 truth on float32's ReLU branches.
#[derive(Clone, Debug)]
pub struct BranchCheck {
    /// The ReLUs in this group's forward passes where float32 and float64 disagree.
    pub kinks: Vec<Kink>,
    /// furrow's largest relative error against the truth on float32's branches.
    pub max_rel: f64,
    /// The tensor with that error.
    pub worst: String,
}

/// One tensor to compare: the reference's name (`expect.grad.conv1.weight`), furrow's value,
/// the reference's value.
type Pair<T> = (String, Tensor<T>, Tensor<f64>);

/// A compared tensor: its reference name, furrow's values, the reference's values.
type Row = (String, Vec<f64>, Vec<f64>);

/// Accumulates per-tensor errors into groups.
struct Groups<'a> {
    dtype: DType,
    tol: f64,
    floor: f64,
    /// The reference file, for `torch32.*` (f32 only, and only when the file has them).
    torch32: Option<&'a TensorFile>,
    path: PathBuf,
    out: Vec<GroupReport>,
    /// Each group's (name, furrow's values, reference values), for the kink check.
    kept: BTreeMap<String, Vec<Row>>,
}

/// Largest magnitude over the finite values.
fn max_abs_finite(v: &[f64]) -> f64 {
    v.iter()
        .filter(|x| x.is_finite())
        .fold(0.0f64, |m, x| m.max(x.abs()))
}

/// Largest |a - b|; NaN if any value is not finite (the caller checks finiteness first).
fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| {
        let d = (x - y).abs();
        if d > m || d.is_nan() {
            d
        } else {
            m
        }
    })
}

/// The name shown for a tensor: without `expect.<group>.`, as the README's tables write it.
fn short_name(key: &str, group: &str) -> String {
    key.strip_prefix(&format!("expect.{group}."))
        .unwrap_or(key)
        .to_string()
}

impl Groups<'_> {
    fn compare<T: Float>(&mut self, group: &str, pairs: Vec<Pair<T>>) -> Result<()> {
        let mut r = GroupReport {
            group: group.into(),
            dtype: self.dtype,
            tensors: pairs.len(),
            max_abs: 0.0,
            max_rel: 0.0,
            worst: String::new(),
            tol: self.tol,
            limit: self.tol,
            torch32: None,
            zero_refs: 0,
            nonfinite: Vec::new(),
            branch: None,
            status: Status::Pass,
        };
        let mut rows = Vec::with_capacity(pairs.len());
        for (key, got, want) in pairs {
            if got.shape() != want.shape() {
                return Err(Error::Format {
                    path: self.path.clone(),
                    msg: format!(
                        "`{key}` has shape {:?}, but furrow computes {:?}",
                        want.shape(),
                        got.shape()
                    ),
                });
            }
            let got: Vec<f64> = got.data().iter().map(|v| v.to_f64()).collect();
            rows.push((key, got, want.to_vec()));
        }
        let group_scale = rows
            .iter()
            .map(|(_, _, w)| max_abs_finite(w))
            .fold(0.0f64, f64::max);
        // PyTorch's float32 values, when the file has all of this group's.
        let torch: Option<Vec<Vec<f64>>> = self.torch32.and_then(|f| {
            rows.iter()
                .map(|(key, _, want)| {
                    let name = format!("torch32.{}", key.strip_prefix("expect.")?);
                    let t = f.tensors.get(&name)?;
                    match &t.data {
                        RawData::F64(v) if v.len() == want.len() => Some(v.clone()),
                        _ => None,
                    }
                })
                .collect()
        });
        let mut t32 = torch.as_ref().map(|_| TorchF32 {
            max_abs: 0.0,
            max_rel: 0.0,
            worst: String::new(),
        });
        for (i, (key, got, want)) in rows.iter().enumerate() {
            let name = short_name(key, group);
            let bad_want = want.iter().any(|v| !v.is_finite());
            let bad_got = got.iter().any(|v| !v.is_finite());
            if bad_want {
                r.nonfinite.push(format!("{key} (reference)"));
            }
            if bad_got {
                r.nonfinite.push(format!("{name} (furrow)"));
            }
            // A reference that is (nearly) zero (head.bias's gradient is exactly 0, since a
            // per-channel shift does not change a softmax) has no magnitude of its own to be
            // relative to: below the floor, measure it against the group's largest magnitude.
            let own = max_abs_finite(want);
            let below = own < self.floor * group_scale;
            let scale = if below { group_scale } else { own }.max(1e-300);
            r.zero_refs += usize::from(below);
            let rel_of = |a: f64| if a == 0.0 { 0.0 } else { a / scale };
            if let (Some(t), Some(tv)) = (t32.as_mut(), torch.as_ref()) {
                let tv = &tv[i];
                if tv.iter().any(|v| !v.is_finite()) {
                    r.nonfinite.push(format!("{key} (PyTorch float32)"));
                }
                let abs = max_abs_diff(tv, want);
                let rel = rel_of(abs);
                t.max_abs = t.max_abs.max(abs);
                if rel > t.max_rel || t.worst.is_empty() || rel.is_nan() {
                    t.max_rel = if rel.is_nan() {
                        rel
                    } else {
                        rel.max(t.max_rel)
                    };
                    t.worst = name.clone();
                }
            }
            if bad_want || bad_got {
                continue;
            }
            let abs = max_abs_diff(got, want);
            let rel = rel_of(abs);
            r.max_abs = r.max_abs.max(abs);
            if rel > r.max_rel || r.worst.is_empty() {
                r.max_rel = rel.max(r.max_rel);
                r.worst = name;
            }
        }
        if let Some(t) = &t32 {
            // PyTorch's own error sets the bar only where it is a number.
            if t.max_rel.is_finite() {
                r.limit = self.tol.max(F32_TORCH_FACTOR * t.max_rel);
            }
        }
        r.torch32 = t32;
        let nonfinite_here = r
            .nonfinite
            .iter()
            .any(|n| !n.ends_with("(PyTorch float32)"));
        if nonfinite_here || r.max_rel.is_nan() || r.max_rel > r.limit {
            r.status = Status::Fail;
        }
        self.out.push(r);
        self.kept.insert(group.into(), rows);
        Ok(())
    }

    /// Re-judges the failed gradient groups whose passes cross ReLU kinks (see
    /// [`Reference::kinks`]) against the float64 truth on float32's branches.
    fn judge_on_branches(&mut self, kinks: &[Kink], truth: &GroupValues) {
        for r in self
            .out
            .iter_mut()
            .filter(|r| r.status == Status::Fail && r.nonfinite.is_empty())
        {
            let Some(values) = truth.get(&r.group) else {
                continue;
            };
            let Some(rows) = self.kept.get(&r.group) else {
                continue;
            };
            let base = r.group.trim_end_matches("_lslr");
            let mine: Vec<Kink> = kinks
                .iter()
                .filter(|k| k.pass.split(':').next() == Some(base))
                .cloned()
                .collect();
            if mine.is_empty() {
                continue;
            }
            let group_scale = rows
                .iter()
                .map(|(_, _, w)| max_abs_finite(w))
                .fold(0.0, f64::max);
            let mut b = BranchCheck {
                kinks: mine,
                max_rel: 0.0,
                worst: String::new(),
            };
            for (key, got, want) in rows {
                let name = short_name(key, &r.group);
                let Some(t) = values.get(&name).filter(|t| t.len() == got.len()) else {
                    b.max_rel = f64::NAN;
                    break;
                };
                let own = max_abs_finite(want);
                let scale = if own < self.floor * group_scale {
                    group_scale
                } else {
                    own
                }
                .max(1e-300);
                let rel = max_abs_diff(got, t) / scale;
                if rel.is_nan() || rel > b.max_rel {
                    b.max_rel = rel;
                    b.worst = name;
                }
            }
            if b.max_rel <= r.limit {
                r.status = Status::Pass;
            }
            r.branch = Some(b);
        }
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

/// Per-layer batch-norm statistics of one train-mode forward pass, in f64.
#[derive(Clone, Debug)]
pub struct BnHealth {
    /// Which pass: `support` or `query`.
    pub pass: &'static str,
    /// Batch-norm layer name.
    pub layer: String,
    /// Values per channel (batch x height x width).
    pub count: usize,
    /// The smallest biased batch variance over the layer's channels.
    pub min_var: f64,
    /// The channel with that variance.
    pub channel: usize,
}

impl Reference {
    /// Reads and checks a reference file: the tensors oracle.py always writes must be there,
    /// and every tensor must be float64 (oracle.py writes nothing else; an f32 tensor means
    /// the file was converted or written by something else, and would be compared wrongly).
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
        let not_f64: Vec<String> = file
            .tensors
            .iter()
            .filter(|(_, t)| !matches!(t.data, RawData::F64(_)))
            .map(|(n, t)| format!("`{n}` ({})", t.dtype_name()))
            .collect();
        if !not_f64.is_empty() {
            return Err(Error::Format {
                path: file.path.clone(),
                msg: format!(
                    "{} tensor(s) are not float64: {}{}; oracle.py writes every tensor of a \
                     reference in float64, so this file was converted or written by something \
                     else (regenerate it with oracle.py)",
                    not_f64.len(),
                    not_f64[..not_f64.len().min(3)].join(", "),
                    if not_f64.len() > 3 { ", ..." } else { "" }
                ),
            });
        }
        Ok(Reference {
            file,
            net: KeypointNet::new(width),
            steps,
        })
    }

    /// Whether the file holds PyTorch's own float32 results (`torch32.*`, oracle.py since
    /// issue 29), which set the f32 bar.
    pub fn has_torch32(&self) -> bool {
        self.file.tensors.keys().any(|k| k.starts_with("torch32."))
    }

    /// The inputs as `T` (the file's f64 rounded).
    fn t<T: Float>(&self, name: &str) -> Result<Tensor<T>> {
        self.file.finite_tensor::<T>(name, None, true)
    }

    /// An expected tensor, which must be stored as f64.
    fn expected(&self, name: &str) -> Result<Tensor<f64>> {
        self.file.tensor::<f64>(name, None, false)
    }

    fn params<T: Float>(&self) -> Result<ParamMap<T>> {
        let mut p = ParamMap::default();
        for s in self.net.param_specs() {
            p.insert(
                s.name.clone(),
                self.file
                    .finite_tensor::<T>(&format!("param.{}", s.name), Some(&s.shape), true)?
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
                .finite_tensor::<T>(&format!("buffer.{layer}.running_mean"), Some(&[c]), true)?
                .to_vec();
            let var = self
                .file
                .finite_tensor::<T>(&format!("buffer.{layer}.running_var"), Some(&[c]), true)?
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

    /// Batch-norm statistics of the train-mode forward passes of the support and the query
    /// images at the file's weights, in f64: per layer, the smallest channel variance.
    pub fn bn_health(&self) -> Result<Vec<BnHealth>> {
        let params = self.params::<f64>()?;
        let mut out = Vec::new();
        for (pass, x) in [("support", "input.support_x"), ("query", "input.query_x")] {
            let Ok(x) = self.t::<f64>(x) else { continue };
            let (n, h, w) = (x.shape()[0], x.shape()[2], x.shape()[3]);
            // Zeroed running statistics after one update hold 0.1 x the batch statistics.
            let mut st = BnState::default();
            for (layer, c) in self.net.bn_layers() {
                st.layers.insert(layer, RunningStats::zeros(c));
            }
            crate::autograd::no_grad(|| {
                self.net.forward(&params, &x, BnMode::Train(Some(&mut st)))
            })?;
            for (layer, s) in &st.layers {
                let count = n * (h / bn_stride(layer)) * (w / bn_stride(layer));
                let unbias = if count > 1 {
                    (count - 1) as f64 / count as f64
                } else {
                    1.0
                };
                let (channel, min_var) = s
                    .var
                    .iter()
                    .map(|v| v / BN_MOMENTUM * unbias)
                    .enumerate()
                    .fold(
                        (0, f64::INFINITY),
                        |a, (i, v)| if v < a.1 { (i, v) } else { a },
                    );
                out.push(BnHealth {
                    pass,
                    layer: layer.clone(),
                    count,
                    min_var,
                    channel,
                });
            }
        }
        Ok(out)
    }

    /// Why the comparison may be meaningless on this configuration, one line per reason
    /// (empty for a well-posed one): batch-norm layers with near-zero batch variance
    /// (below [`BN_VAR_WARN`] x eps) or with at most [`BN_COUNT_WARN`] values per channel.
    /// There the loss is a near-discontinuous function of the weights (1/sqrt(var + eps) of a
    /// variance that is a difference of nearly equal values), its gradients are cancellations,
    /// and float64 engines disagree with each other well beyond the f64 tolerance; no f32
    /// result can be judged against such a truth.
    pub fn warnings(&self) -> Result<Vec<String>> {
        let health = self.bn_health()?;
        let mut out = Vec::new();
        for pass in ["support", "query"] {
            let here: Vec<&BnHealth> = health.iter().filter(|h| h.pass == pass).collect();
            let tiny: Vec<&&BnHealth> = here
                .iter()
                .filter(|h| h.min_var < BN_VAR_WARN * BN_EPS)
                .collect();
            let few: Vec<&&BnHealth> = here.iter().filter(|h| h.count <= BN_COUNT_WARN).collect();
            let mut parts = Vec::new();
            if let Some(w) = tiny.iter().min_by(|a, b| a.min_var.total_cmp(&b.min_var)) {
                parts.push(format!(
                    "near-zero batch-norm variance in {} layer(s), below {BN_VAR_WARN} x eps \
                     (smallest {:.1e} in `{}` channel {})",
                    tiny.len(),
                    w.min_var,
                    w.layer,
                    w.channel
                ));
            }
            if let Some(w) = few.iter().min_by_key(|h| h.count) {
                parts.push(format!(
                    "{} layer(s) normalise only {} values per channel (`{}`{})",
                    few.len(),
                    w.count,
                    w.layer,
                    if few.len() > 1 { ", ..." } else { "" }
                ));
            }
            if !parts.is_empty() {
                out.push(format!("{pass} images: {}", parts.join("; ")));
            }
        }
        Ok(out)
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
            torch32: (T::DTYPE == DType::F32 && self.has_torch32()).then_some(&self.file),
            path: self.file.path.clone(),
            out: Vec::new(),
            kept: BTreeMap::new(),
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
            let (km, kv) = (
                format!("expect.running_mean.{layer}"),
                format!("expect.running_var.{layer}"),
            );
            means.push((
                km.clone(),
                Tensor::from_vec(s.mean.clone(), &[c])?,
                self.expected(&km)?,
            ));
            vars.push((
                kv.clone(),
                Tensor::from_vec(s.var.clone(), &[c])?,
                self.expected(&kv)?,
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
                let key = format!("expect.grad.{n}");
                let want = self.expected(&key)?;
                Ok((key, gr.expect("every parameter is used"), want))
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
                    &[mg.query_losses.len()],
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
            let pick =
                |map: &BTreeMap<String, Tensor<T>>, group: &str, n: &String| -> Result<Pair<T>> {
                    let key = format!("expect.{group}.{n}");
                    let want = self.expected(&key)?;
                    let got = map
                        .get(n)
                        .cloned()
                        .unwrap_or_else(|| Tensor::zeros(want.shape()));
                    Ok((key, got, want))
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
        // An f32 gradient group outside its bar may be so because float32 lands on the other
        // side of a ReLU kink than float64: judge it on float32's branches too.
        let gradient_failed = g.out.iter().any(|r| {
            r.status == Status::Fail && (r.group == "grad" || r.group.contains("meta_grad"))
        });
        if T::DTYPE == DType::F32 && gradient_failed {
            if let (kinks, Some(truth)) = self.kinks()? {
                g.judge_on_branches(&kinks, &truth);
            }
        }
        Ok(g.out)
    }
}

/// The input-to-map stride of a batch-norm layer of the keypoint net, from its name.
fn bn_stride(layer: &str) -> usize {
    match layer.split('.').next().unwrap_or("") {
        "bn1" => 2,
        "layer1" | "up3" => 4,
        "layer2" | "up2" => 8,
        "layer3" | "up1" => 16,
        _ => 32,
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
        limit: tol,
        torch32: None,
        zero_refs: 0,
        nonfinite: Vec::new(),
        branch: None,
        status: Status::Skipped(why.into()),
    }
}

mod kinks;
use kinks::GroupValues;
pub use kinks::{Kink, KINK_MARGIN};
