//! ReLU kinks: where float32 lands on the other side of zero.
//!
//! A ReLU whose float64 pre-activation is closer to zero than float32's forward error is a coin
//! toss in float32: whichever side an engine's rounding lands on, its gradient through that
//! unit is exact for the side it took, and differs from the float64 truth by the whole gradient
//! there (one unit of `up2.conv.4` on issue 29's first configuration moves every gradient
//! upstream of it by 3-10 %). PyTorch's float32 draws its own tosses (on `w12_64x64_k4_s2_seed21`
//! its ANIL meta-gradient is 4.7e-2 off for this reason, furrow's 8e-6), so its error is no bar
//! for a group whose float32 value depends on one. For such groups furrow's float32 is also
//! measured against the float64 truth on float32's branches: the same computation in f64 with
//! each of those ReLUs' masks set to float32's decision, a replica of the net's forward pass and
//! of the oracle's inner loop whose ReLUs can be recorded or replaced by constant masks.

use super::{max_abs_diff, max_abs_finite, Reference, BN_EPS};
use crate::autograd::{grad, GradOptions};
use crate::error::{Error, Result};
use crate::model::{kl_div_batchmean, ParamMap};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use std::collections::BTreeMap;

/// A float64 pre-activation this close to zero, relative to the largest at its ReLU, is within
/// float32's reach (furrow's and PyTorch's forward errors are 1e-6 to 3e-6 of the scale).
pub const KINK_MARGIN: f64 = 1e-5;

/// One ReLU that float32 puts on the other side of zero than float64.
#[derive(Clone, Debug, PartialEq)]
pub struct Kink {
    /// The forward pass (`grad: support pass`, `meta_grad2: query pass after step 1`, ...).
    pub pass: String,
    /// The ReLU (`up2.conv.4`, `layer3.1` for a block's output ReLU, ...).
    pub relu: String,
    /// Flat index of the unit in the activation.
    pub unit: usize,
    /// The pre-activation in float64 and in furrow's float32.
    pub f64_value: f64,
    /// See `f64_value`.
    pub f32_value: f64,
}

/// ReLUs of a replica pass: record every pre-activation, or apply given masks.
enum Relus<'a> {
    Record(Vec<Vec<Vec<f64>>>),
    Force(&'a [Vec<Vec<bool>>]),
}

/// The replica's state: the mode, the pass and ReLU under way, their names.
struct Branches<'a> {
    mode: Relus<'a>,
    pass: usize,
    site: usize,
    names: Vec<(String, Vec<String>)>,
}

impl Branches<'_> {
    fn begin(&mut self, pass: String) {
        if let Relus::Record(p) = &mut self.mode {
            p.push(Vec::new());
        }
        self.names.push((pass, Vec::new()));
        self.pass = self.names.len() - 1;
        self.site = 0;
    }

    fn relu<T: Float>(&mut self, name: &str, z: &Tensor<T>) -> Result<Tensor<T>> {
        let (pass, site) = (self.pass, self.site);
        self.site += 1;
        self.names[pass].1.push(name.to_string());
        match &mut self.mode {
            Relus::Record(p) => {
                p[pass].push(z.data().iter().map(|v| v.to_f64()).collect());
                z.relu()
            }
            Relus::Force(m) => {
                let mask = m
                    .get(pass)
                    .and_then(|p| p.get(site))
                    .filter(|m| m.len() == z.numel())
                    .ok_or_else(|| Error::Invalid(format!("no ReLU mask for {name}")))?;
                let mask = Tensor::from_vec(
                    mask.iter()
                        .map(|&b| if b { T::ONE } else { T::ZERO })
                        .collect(),
                    z.shape(),
                )?;
                z.mul(&mask)
            }
        }
    }
}

/// Gradient groups of the replica, by group and parameter name, as f64 values.
pub(super) type GroupValues = BTreeMap<String, BTreeMap<String, Vec<f64>>>;

impl Reference {
    /// The keypoint net's forward pass (train-mode batch norm) with its ReLUs in `br`'s hands;
    /// the same ops as [`crate::model::KeypointNet::forward`] with the batch norm and its ReLU unfused.
    fn replica_forward<T: Float>(
        &self,
        p: &ParamMap<T>,
        x: &Tensor<T>,
        br: &mut Branches<'_>,
    ) -> Result<Tensor<T>> {
        let w = |n: &str| p.get(&format!("{n}.weight"));
        let bn = |x: &Tensor<T>, n: &str| -> Result<Tensor<T>> {
            Ok(
                x.batch_norm_train(w(n)?, p.get(&format!("{n}.bias"))?, BN_EPS)?
                    .0,
            )
        };
        let conv = |x: &Tensor<T>, n: &str, s: usize, pad: usize| x.conv2d(w(n)?, None, s, pad);
        let mut h = br.relu("bn1", &bn(&conv(x, "conv1", 2, 3)?, "bn1")?)?;
        h = h.max_pool2d(3, 2, 1)?;
        let c = self.net.width;
        let mut skips = Vec::new();
        for (li, (cin, cout, stride)) in [
            (c, c, 1),
            (c, 2 * c, 2),
            (2 * c, 4 * c, 2),
            (4 * c, 8 * c, 2),
        ]
        .into_iter()
        .enumerate()
        {
            for blk in 0..2 {
                let b = format!("layer{}.{blk}", li + 1);
                let (s, down) = if blk == 0 {
                    (stride, stride != 1 || cin != cout)
                } else {
                    (1, false)
                };
                let y = bn(&conv(&h, &format!("{b}.conv1"), s, 1)?, &format!("{b}.bn1"))?;
                let y = br.relu(&format!("{b}.bn1"), &y)?;
                let y = bn(&conv(&y, &format!("{b}.conv2"), 1, 1)?, &format!("{b}.bn2"))?;
                let id = if down {
                    bn(
                        &conv(&h, &format!("{b}.downsample.0"), s, 0)?,
                        &format!("{b}.downsample.1"),
                    )?
                } else {
                    h.clone()
                };
                h = br.relu(&b, &y.add(&id)?)?;
            }
            skips.push(h.clone());
        }
        let mut d = skips.pop().expect("four stages");
        for up in ["up1", "up2", "up3"] {
            let skip = skips.pop().expect("a skip per Up block");
            let (uh, uw) = (d.shape()[2], d.shape()[3]);
            let u = d.upsample_bilinear2d(2 * uh, 2 * uw, true)?;
            let cat = Tensor::concat(&[skip, u], 1)?;
            let y = bn(
                &conv(&cat, &format!("{up}.conv.0"), 1, 1)?,
                &format!("{up}.conv.1"),
            )?;
            let y = br.relu(&format!("{up}.conv.1"), &y)?;
            let y = bn(
                &conv(&y, &format!("{up}.conv.3"), 1, 1)?,
                &format!("{up}.conv.4"),
            )?;
            d = br.relu(&format!("{up}.conv.4"), &y)?;
        }
        d.conv2d(w("head")?, Some(p.get("head.bias")?), 1, 0)
    }

    /// The gradient groups (`grad` and the meta-gradients) through the replica, in `T`: the
    /// oracle's inner loop (LSLR steps, MSL-weighted query losses, batch statistics).
    fn replica_groups<T: Float>(&self, br: &mut Branches<'_>) -> Result<GroupValues> {
        let params = self.params::<T>()?;
        let names = params.names();
        let v = |t: &Tensor<T>| t.data().iter().map(|x| x.to_f64()).collect::<Vec<f64>>();
        let (xs, ts) = (
            self.t::<T>("input.support_x")?,
            self.t::<T>("input.support_t")?,
        );
        let (xq, tq) = (self.t::<T>("input.query_x")?, self.t::<T>("input.query_t")?);
        let mut out = GroupValues::new();
        br.begin("grad: support pass".into());
        let loss = kl_div_batchmean(&self.replica_forward(&params, &xs, br)?, &ts)?;
        let leaves: Vec<Tensor<T>> = names
            .iter()
            .map(|n| params.get(n).cloned())
            .collect::<Result<_>>()?;
        let g = grad(&[loss], &leaves, GradOptions::default())?;
        out.insert(
            "grad".into(),
            names
                .iter()
                .zip(&g)
                .map(|(n, g)| (n.clone(), g.as_ref().map(v).unwrap_or_default()))
                .collect(),
        );
        let msl: Vec<f64> = self.t::<f64>("msl_weights")?.to_vec();
        let lrs: BTreeMap<String, Tensor<T>> = names
            .iter()
            .map(|n| {
                Ok((
                    n.clone(),
                    self.t::<T>(&format!("lslr.{n}"))?.requires_grad_(),
                ))
            })
            .collect::<Result<_>>()?;
        for (group, lgroup, second, anil) in [
            ("meta_grad2", "meta_grad2_lslr", true, false),
            ("meta_grad1", "meta_grad1_lslr", false, false),
            ("anil_meta_grad2", "", true, true),
        ] {
            let adapt: Vec<String> = names
                .iter()
                .filter(|n| !anil || n.starts_with("head"))
                .cloned()
                .collect();
            let mut fast = params.clone();
            let mut total: Option<Tensor<T>> = None;
            if msl.len() != self.steps {
                return Err(Error::Invalid(format!(
                    "{} MSL weights for {} inner steps",
                    msl.len(),
                    self.steps
                )));
            }
            for (s, &weight) in msl.iter().enumerate() {
                br.begin(format!("{group}: support pass of step {}", s + 1));
                let ls = kl_div_batchmean(&self.replica_forward(&fast, &xs, br)?, &ts)?;
                let xsv: Vec<Tensor<T>> = adapt
                    .iter()
                    .map(|n| fast.get(n).cloned())
                    .collect::<Result<_>>()?;
                let gs = grad(
                    &[ls],
                    &xsv,
                    GradOptions {
                        create_graph: second,
                        allow_unused: true,
                        grad_outputs: None,
                        release_graph: false,
                    },
                )?;
                for ((n, x), g) in adapt.iter().zip(&xsv).zip(gs) {
                    if let Some(g) = g {
                        fast.insert(n.clone(), x.sub(&g.mul(&lrs[n].narrow(0, s, 1)?)?)?);
                    }
                }
                br.begin(format!("{group}: query pass after step {}", s + 1));
                let lq = kl_div_batchmean(&self.replica_forward(&fast, &xq, br)?, &tq)?;
                let term = lq.mul_scalar(T::from_f64(weight))?;
                total = Some(match total {
                    Some(t) => t.add(&term)?,
                    None => term,
                });
            }
            let mut wrt = leaves.clone();
            wrt.extend(adapt.iter().map(|n| lrs[n].clone()));
            let total = total.ok_or_else(|| Error::Invalid("no inner steps".into()))?;
            let gs = grad(
                &[total],
                &wrt,
                GradOptions {
                    allow_unused: true,
                    ..Default::default()
                },
            )?;
            let (pg, lg) = gs.split_at(names.len());
            let zeros = |n: &String| -> Result<Vec<f64>> { Ok(vec![0.0; params.get(n)?.numel()]) };
            let pm = names
                .iter()
                .zip(pg)
                .map(|(n, g)| Ok((n.clone(), g.as_ref().map(v).map_or_else(|| zeros(n), Ok)?)))
                .collect::<Result<_>>()?;
            out.insert(group.into(), pm);
            if !anil {
                let lm = adapt
                    .iter()
                    .zip(lg)
                    .map(|(n, g)| {
                        (
                            n.clone(),
                            g.as_ref().map(v).unwrap_or_else(|| vec![0.0; self.steps]),
                        )
                    })
                    .collect();
                out.insert(lgroup.into(), lm);
            }
        }
        Ok(out)
    }

    /// The ReLUs where furrow's float32 lands on the other side of zero than float64, within
    /// [`KINK_MARGIN`], over every forward pass of the gradient groups, and the float64 truth
    /// of those groups on float32's branches (`None` when there is no such ReLU).
    pub fn kinks(&self) -> Result<(Vec<Kink>, Option<GroupValues>)> {
        type Recorded = (Vec<Vec<Vec<f64>>>, Vec<(String, Vec<String>)>, GroupValues);
        let record = |f32: bool| -> Result<Recorded> {
            let mut br = Branches {
                mode: Relus::Record(Vec::new()),
                pass: 0,
                site: 0,
                names: Vec::new(),
            };
            let groups = if f32 {
                self.replica_groups::<f32>(&mut br)?
            } else {
                self.replica_groups::<f64>(&mut br)?
            };
            match br.mode {
                Relus::Record(p) => Ok((p, br.names, groups)),
                Relus::Force(_) => unreachable!("recording"),
            }
        };
        let (z32, names, _) = record(true)?;
        let (z64, _, g64) = record(false)?;
        // The replica must reproduce the reference's float64 groups, or its truth on float32's
        // branches means nothing.
        for (group, values) in &g64 {
            let mut scale = 0.0f64;
            let mut err = 0.0f64;
            for (n, v) in values {
                let want = self.expected(&format!("expect.{group}.{n}"))?.to_vec();
                scale = scale.max(max_abs_finite(&want));
                err = err.max(max_abs_diff(v, &want));
            }
            if err.is_nan() || err > 1e-9 * scale {
                return Ok((Vec::new(), None));
            }
        }
        let mut kinks = Vec::new();
        let mut masks: Vec<Vec<Vec<bool>>> = Vec::with_capacity(z64.len());
        for (pass, (p32, p64)) in z32.iter().zip(&z64).enumerate() {
            let mut pm = Vec::with_capacity(p64.len());
            for (site, (a, b)) in p32.iter().zip(p64).enumerate() {
                let scale = max_abs_finite(b);
                let mut m: Vec<bool> = b.iter().map(|&v| v > 0.0).collect();
                for (unit, (&x32, &x64)) in a.iter().zip(b).enumerate() {
                    if (x32 > 0.0) != (x64 > 0.0) && x64.abs() <= KINK_MARGIN * scale {
                        m[unit] = x32 > 0.0;
                        kinks.push(Kink {
                            pass: names[pass].0.clone(),
                            relu: names[pass].1[site].clone(),
                            unit,
                            f64_value: x64,
                            f32_value: x32,
                        });
                    }
                }
                pm.push(m);
            }
            masks.push(pm);
        }
        if kinks.is_empty() {
            return Ok((kinks, None));
        }
        let mut br = Branches {
            mode: Relus::Force(&masks),
            pass: 0,
            site: 0,
            names: Vec::new(),
        };
        let truth = self.replica_groups::<f64>(&mut br)?;
        Ok((kinks, Some(truth)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FIXTURE: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data-fixtures/oracle_w4_64x64_k2_s2.safetensors"
    );

    fn branches(mode: Relus<'_>) -> Branches<'_> {
        Branches {
            mode,
            pass: 0,
            site: 0,
            names: Vec::new(),
        }
    }

    #[test]
    fn the_replica_reproduces_the_reference_and_its_masks_steer_the_gradient() {
        let r = Reference::read(FIXTURE).unwrap();
        // No ReLU of the fixture is within float32's reach of zero.
        let (kinks, truth) = r.kinks().unwrap();
        assert!(kinks.is_empty() && truth.is_none(), "{kinks:?}");
        let mut rec = branches(Relus::Record(Vec::new()));
        let plain = r.replica_groups::<f64>(&mut rec).unwrap();
        let Relus::Record(z) = rec.mode else {
            unreachable!()
        };
        // 1 + 2 x 3 x steps passes, 23 ReLUs each.
        assert_eq!(z.len(), 1 + 6 * r.steps);
        assert!(z.iter().all(|p| p.len() == 23));
        for (n, v) in &plain["grad"] {
            let want = r.expected(&format!("expect.grad.{n}")).unwrap().to_vec();
            let scale = max_abs_finite(&want).max(1e-300);
            assert!(max_abs_diff(v, &want) <= 1e-12 * scale.max(1.0), "{n}");
        }
        // Its own decisions as masks: the same gradients.
        let mut masks: Vec<Vec<Vec<bool>>> = z
            .iter()
            .map(|p| {
                p.iter()
                    .map(|s| s.iter().map(|&v| v > 0.0).collect())
                    .collect()
            })
            .collect();
        let same = r
            .replica_groups::<f64>(&mut branches(Relus::Force(&masks)))
            .unwrap();
        for (g, values) in &plain {
            for (n, v) in values {
                assert!(
                    max_abs_diff(v, &same[g][n]) <= 1e-12 * max_abs_finite(v),
                    "{g} {n}"
                );
            }
        }
        // One unit switched on in the first pass's `up3.conv.4` ReLU: the support-loss gradient
        // (pass 0) moves, the meta-gradients' passes are untouched.
        let site = rec.names[0]
            .1
            .iter()
            .position(|s| s == "up3.conv.4")
            .unwrap();
        let unit = masks[0][site].iter().position(|&b| !b).unwrap();
        masks[0][site][unit] = true;
        let moved = r
            .replica_groups::<f64>(&mut branches(Relus::Force(&masks)))
            .unwrap();
        let diff = |g: &str| {
            plain[g]
                .iter()
                .map(|(n, v)| max_abs_diff(v, &moved[g][n]))
                .fold(0.0, f64::max)
        };
        assert!(diff("grad") > 0.0);
        assert_eq!(diff("meta_grad2"), 0.0);
    }
}
