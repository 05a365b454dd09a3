//! The CropFollow++ keypoint U-Net: a ResNet-18 encoder and three bilinear `Up` blocks.
//!
//! The forward is functional: it takes the parameters as a [`ParamMap`] keyed by the
//! torchvision names, so a learner can run it on fast weights. Layer by layer, as the PyTorch
//! module of `REFERENCE.md` section 1:
//!
//! ```text
//! conv1 7x7/2 -> bn1 -> relu -> maxpool 3x3/2      (x1, 1/4 resolution)
//! layer1 (x2) -> layer2 (x3) -> layer3 (x4) -> layer4 (x5), BasicBlocks
//! up1(x5, skip x4) -> up2(., x3) -> up3(., x2) -> head 1x1 -> 3 maps at 1/4 resolution
//! ```

use super::params::{BnMode, BnState, ParamMap, RunningStats};
use crate::error::{Error, Result};
use crate::tensor::Tensor;
use furrow_kernels::Float;
use rand::{Rng, SeedableRng};

/// Batch-norm epsilon (PyTorch's default).
pub const BN_EPS: f64 = 1e-5;
/// Batch-norm running-statistics momentum (PyTorch's default).
pub const BN_MOMENTUM: f64 = 0.1;
/// Output channels: vanishing point, left intersect, right intersect.
pub const KEYPOINTS: usize = 3;

/// What a parameter is, which decides its PyTorch default initialisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// A convolution weight: kaiming_uniform(a = sqrt 5), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    ConvWeight,
    /// A convolution bias: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    ConvBias,
    /// A batch-norm scale: ones.
    BnWeight,
    /// A batch-norm shift: zeros.
    BnBias,
}

/// Name, shape and kind of one parameter.
#[derive(Clone, Debug)]
pub struct ParamSpec {
    /// torchvision name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Kind (for initialisation).
    pub kind: ParamKind,
    /// Fan-in of the layer it belongs to.
    pub fan_in: usize,
}

/// The keypoint network's configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeypointNet {
    /// Encoder base width: 64 is the paper's (torchvision's ResNet-18); smaller for tests.
    pub width: usize,
}

impl Default for KeypointNet {
    fn default() -> Self {
        KeypointNet { width: 64 }
    }
}

/// The widest encoder base width furrow builds (8x the paper's 64).
pub const MAX_WIDTH: usize = 512;

impl KeypointNet {
    /// A network of the given base width, for widths known to be in `1..=MAX_WIDTH`; a width
    /// from user input goes through [`KeypointNet::try_new`].
    pub fn new(width: usize) -> Self {
        KeypointNet { width }
    }

    /// A network of base width `width`, or an error naming the range `1..=MAX_WIDTH`.
    pub fn try_new(width: usize) -> Result<Self> {
        let net = KeypointNet { width };
        net.check_width()?;
        Ok(net)
    }

    /// An error unless the width is in `1..=MAX_WIDTH`.
    pub fn check_width(&self) -> Result<()> {
        if !(1..=MAX_WIDTH).contains(&self.width) {
            return Err(Error::Invalid(format!(
                "keypoint net width {}: must be 1 to {MAX_WIDTH} (64 is the paper's)",
                self.width
            )));
        }
        Ok(())
    }

    /// The number of parameters (checks the width first).
    pub fn num_params(&self) -> Result<usize> {
        self.check_width()?;
        Ok(self
            .param_specs()
            .iter()
            .map(|s| s.shape.iter().product::<usize>())
            .sum())
    }

    /// A lower bound on the bytes of activations one forward pass of `batch` images of
    /// `h x w` holds at once with elements of `elem` bytes: the input and the stem's
    /// convolution and batch-norm outputs (half resolution); with `graph` (training), about
    /// four such feature maps per image are kept for the backward pass.
    pub fn activation_bytes(
        &self,
        batch: usize,
        h: usize,
        w: usize,
        elem: usize,
        graph: bool,
    ) -> u128 {
        use crate::limits::product;
        let px = product(&[batch as u128, h as u128, w as u128]);
        let input = product(&[px, 3]);
        let stem = product(&[px, self.width as u128]) / 2;
        let maps = if graph { stem.saturating_mul(4) } else { stem };
        input.saturating_add(maps).saturating_mul(elem as u128)
    }

    /// The encoder stages: (name, in channels, out channels, first stride).
    fn stages(&self) -> [(&'static str, usize, usize, usize); 4] {
        let c = self.width;
        [
            ("layer1", c, c, 1),
            ("layer2", c, 2 * c, 2),
            ("layer3", 2 * c, 4 * c, 2),
            ("layer4", 4 * c, 8 * c, 2),
        ]
    }

    /// The decoder blocks: (name, in channels after concat, out channels).
    fn ups(&self) -> [(&'static str, usize, usize); 3] {
        let c = self.width;
        [
            ("up1", 8 * c + 4 * c, 4 * c),
            ("up2", 4 * c + 2 * c, 2 * c),
            ("up3", 2 * c + c, c),
        ]
    }

    /// Every parameter, in torchvision's `named_parameters` order.
    pub fn param_specs(&self) -> Vec<ParamSpec> {
        let mut v = Vec::new();
        let conv = |v: &mut Vec<ParamSpec>, name: String, co: usize, ci: usize, k: usize| {
            v.push(ParamSpec {
                name,
                shape: vec![co, ci, k, k],
                kind: ParamKind::ConvWeight,
                fan_in: ci * k * k,
            });
        };
        let bn = |v: &mut Vec<ParamSpec>, name: &str, c: usize| {
            v.push(ParamSpec {
                name: format!("{name}.weight"),
                shape: vec![c],
                kind: ParamKind::BnWeight,
                fan_in: 0,
            });
            v.push(ParamSpec {
                name: format!("{name}.bias"),
                shape: vec![c],
                kind: ParamKind::BnBias,
                fan_in: 0,
            });
        };
        let c = self.width;
        conv(&mut v, "conv1.weight".into(), c, 3, 7);
        bn(&mut v, "bn1", c);
        for (layer, cin, cout, stride) in self.stages() {
            for b in 0..2 {
                let p = format!("{layer}.{b}");
                let bin = if b == 0 { cin } else { cout };
                conv(&mut v, format!("{p}.conv1.weight"), cout, bin, 3);
                bn(&mut v, &format!("{p}.bn1"), cout);
                conv(&mut v, format!("{p}.conv2.weight"), cout, cout, 3);
                bn(&mut v, &format!("{p}.bn2"), cout);
                if b == 0 && (stride != 1 || cin != cout) {
                    conv(&mut v, format!("{p}.downsample.0.weight"), cout, cin, 1);
                    bn(&mut v, &format!("{p}.downsample.1"), cout);
                }
            }
        }
        for (up, cin, cout) in self.ups() {
            conv(&mut v, format!("{up}.conv.0.weight"), cout, cin, 3);
            bn(&mut v, &format!("{up}.conv.1"), cout);
            conv(&mut v, format!("{up}.conv.3.weight"), cout, cout, 3);
            bn(&mut v, &format!("{up}.conv.4"), cout);
        }
        conv(&mut v, "head.weight".into(), KEYPOINTS, c, 1);
        v.push(ParamSpec {
            name: "head.bias".into(),
            shape: vec![KEYPOINTS],
            kind: ParamKind::ConvBias,
            fan_in: c,
        });
        v
    }

    /// Names and channel counts of every batch-norm layer.
    pub fn bn_layers(&self) -> Vec<(String, usize)> {
        self.param_specs()
            .into_iter()
            .filter(|s| s.kind == ParamKind::BnWeight)
            .map(|s| (s.name.trim_end_matches(".weight").to_string(), s.shape[0]))
            .collect()
    }

    /// Fresh parameters with PyTorch's default initialisation for each layer, and fresh
    /// running statistics (mean 0, variance 1), all from `seed`.
    ///
    /// Panics if the width is outside `1..=MAX_WIDTH`; [`KeypointNet::try_init`] returns an
    /// error instead.
    pub fn init<T: Float>(&self, seed: u64) -> (ParamMap<T>, BnState<T>) {
        self.try_init(seed).unwrap_or_else(|e| panic!("{e}"))
    }

    /// [`KeypointNet::init`], with an error for a width outside `1..=MAX_WIDTH` or parameters
    /// that do not fit in the memory available.
    pub fn try_init<T: Float>(&self, seed: u64) -> Result<(ParamMap<T>, BnState<T>)> {
        let n = self.num_params()?;
        crate::limits::check_memory(
            &format!("a width-{} keypoint net ({n} parameters)", self.width),
            (n as u128) * std::mem::size_of::<T>() as u128,
        )?;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut params = ParamMap::default();
        for s in self.param_specs() {
            let n: usize = s.shape.iter().product();
            let data: Vec<T> = match s.kind {
                ParamKind::ConvWeight | ParamKind::ConvBias => {
                    let b = 1.0 / (s.fan_in as f64).sqrt();
                    (0..n)
                        .map(|_| T::from_f64(rng.random_range(-b..b)))
                        .collect()
                }
                ParamKind::BnWeight => vec![T::ONE; n],
                ParamKind::BnBias => vec![T::ZERO; n],
            };
            params.insert(
                s.name.clone(),
                Tensor::from_vec(data, &s.shape)
                    .expect("spec shape")
                    .requires_grad_(),
            );
        }
        Ok((params, self.fresh_bn_state()))
    }

    /// Running statistics in PyTorch's initial state for every batch-norm layer.
    pub fn fresh_bn_state<T: Float>(&self) -> BnState<T> {
        BnState {
            layers: self
                .bn_layers()
                .into_iter()
                .map(|(n, c)| (n, RunningStats::new(c)))
                .collect(),
        }
    }

    /// Checks an input batch: `[n, 3, h, w]` with sides multiples of 32.
    pub fn check_input<T: Float>(&self, x: &Tensor<T>) -> Result<()> {
        self.check_width()?;
        match *x.shape() {
            [0, ..] => Err(Error::shape(
                "KeypointNet::forward",
                format!("empty batch: input shape {:?}", x.shape()),
            )),
            [_, 3, h, w] if h % 32 == 0 && w % 32 == 0 && h > 0 && w > 0 => Ok(()),
            [_, 3, h, w] => Err(Error::shape(
                "KeypointNet::forward",
                format!(
                    "input sides must be positive multiples of 32, got {h}x{w} (shape {:?})",
                    x.shape()
                ),
            )),
            _ => Err(Error::shape(
                "KeypointNet::forward",
                format!("input must be [n, 3, h, w], got {:?}", x.shape()),
            )),
        }
    }

    /// The forward pass: `x [n, 3, h, w]` to logits `[n, 3, h/4, w/4]`.
    pub fn forward<T: Float>(
        &self,
        params: &ParamMap<T>,
        x: &Tensor<T>,
        bn: BnMode<'_, T>,
    ) -> Result<Tensor<T>> {
        self.check_input(x)?;
        let mut f = Forward { p: params, bn };
        // Stem.
        let x1 = f
            .conv_bn_relu("conv1", "bn1", x, 2, 3)?
            .max_pool2d(3, 2, 1)?;
        // Encoder.
        let mut skips = Vec::with_capacity(4);
        let mut h = x1;
        for (layer, cin, cout, stride) in self.stages() {
            h = f.basic_block(
                &format!("{layer}.0"),
                &h,
                stride,
                stride != 1 || cin != cout,
            )?;
            h = f.basic_block(&format!("{layer}.1"), &h, 1, false)?;
            skips.push(h.clone());
        }
        // Decoder: up1(x5, x4), up2(., x3), up3(., x2).
        let mut d = skips.pop().expect("four stages");
        for (up, _, _) in self.ups() {
            let skip = skips.pop().expect("a skip per Up block");
            d = f.up(up, &d, &skip)?;
        }
        d.conv2d(
            params.get("head.weight")?,
            Some(params.get("head.bias")?),
            1,
            0,
        )
    }
}

/// One forward pass's parameters and batch-norm mode.
struct Forward<'a, 'b, T: Float> {
    p: &'a ParamMap<T>,
    bn: BnMode<'b, T>,
}

impl<T: Float> Forward<'_, '_, T> {
    fn conv(&self, name: &str, x: &Tensor<T>, stride: usize, pad: usize) -> Result<Tensor<T>> {
        x.conv2d(self.p.get(&format!("{name}.weight"))?, None, stride, pad)
    }

    /// Batch norm `name` on `x`, optionally fused with the ReLU that follows it.
    fn bn_maybe_relu(&mut self, name: &str, x: &Tensor<T>, relu: bool) -> Result<Tensor<T>> {
        let gamma = self.p.get(&format!("{name}.weight"))?;
        let beta = self.p.get(&format!("{name}.bias"))?;
        match &mut self.bn {
            BnMode::Train(state) => {
                let (y, stats) = if relu {
                    x.batch_norm_train_relu(gamma, beta, BN_EPS)?
                } else {
                    x.batch_norm_train(gamma, beta, BN_EPS)?
                };
                if let Some(state) = state {
                    let rs = state.layers.get_mut(name).ok_or_else(|| {
                        Error::Invalid(format!(
                            "missing running statistics for batch-norm layer `{name}`"
                        ))
                    })?;
                    rs.update(&stats, BN_MOMENTUM);
                }
                Ok(y)
            }
            BnMode::Eval(state) => {
                let rs = state.get(name)?;
                if relu {
                    x.batch_norm_eval_relu(gamma, beta, &rs.mean, &rs.var, BN_EPS)
                } else {
                    x.batch_norm_eval(gamma, beta, &rs.mean, &rs.var, BN_EPS)
                }
            }
        }
    }

    fn bn(&mut self, name: &str, x: &Tensor<T>) -> Result<Tensor<T>> {
        self.bn_maybe_relu(name, x, false)
    }

    /// conv -> BN -> ReLU (the BN and ReLU fused).
    fn conv_bn_relu(
        &mut self,
        conv: &str,
        bn: &str,
        x: &Tensor<T>,
        stride: usize,
        pad: usize,
    ) -> Result<Tensor<T>> {
        let y = self.conv(conv, x, stride, pad)?;
        self.bn_maybe_relu(bn, &y, true)
    }

    /// torchvision's BasicBlock: conv3x3(stride) -> BN -> relu -> conv3x3 -> BN, + identity or
    /// downsample (1x1 conv, stride, + BN), -> relu.
    fn basic_block(
        &mut self,
        p: &str,
        x: &Tensor<T>,
        stride: usize,
        downsample: bool,
    ) -> Result<Tensor<T>> {
        let y = self.conv_bn_relu(&format!("{p}.conv1"), &format!("{p}.bn1"), x, stride, 1)?;
        let y = self.conv(&format!("{p}.conv2"), &y, 1, 1)?;
        let y = self.bn(&format!("{p}.bn2"), &y)?;
        let identity = if downsample {
            let d = self.conv(&format!("{p}.downsample.0"), x, stride, 0)?;
            self.bn(&format!("{p}.downsample.1"), &d)?
        } else {
            x.clone()
        };
        y.add(&identity)?.relu()
    }

    /// `Up`: bilinear x2 (align_corners), concat [skip, upsampled], then twice conv3x3-BN-ReLU.
    fn up(&mut self, p: &str, x: &Tensor<T>, skip: &Tensor<T>) -> Result<Tensor<T>> {
        let [_, _, h, w] = [x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]];
        let cat = skip.upsample_concat(x, 2 * h, 2 * w, true)?;
        let y = self.conv_bn_relu(&format!("{p}.conv.0"), &format!("{p}.conv.1"), &cat, 1, 1)?;
        self.conv_bn_relu(&format!("{p}.conv.3"), &format!("{p}.conv.4"), &y, 1, 1)
    }
}
