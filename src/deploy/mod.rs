//! Deployment: load a trained checkpoint, adapt it to a new field from a few labelled images
//! with the checkpoint's own inner-loop recipe, predict the keypoints (VP, LL, LR) of new
//! images in their own pixels with a confidence each, and steer from them.
//!
//! ```no_run
//! use furrow::deploy::{labels, Model};
//! let mut model = Model::load("runs/quick/maml++/best.safetensors".as_ref())?;
//! let report = model.adapt(&labels::read_dir("field-7/labels".as_ref())?)?;
//! eprintln!("loss on the 5 images {:.3} -> {:.3}", report.loss_before, report.loss_after);
//! let p = model.predict_file("field-7/frame-0042.jpg".as_ref())?;
//! println!("heading {:.1} deg, offset {:?}", p.steering.heading_rad.to_degrees(), p.steering.offset);
//! # Ok::<(), furrow::deploy::DeployError>(())
//! ```
//!
//! - [`Model::load`] reads a run checkpoint written by `furrow train` (base weights, batch-norm
//!   statistics, learned rates, per-step statistics and the recipe); Adam's moments are
//!   dropped.
//! - [`Model::adapt`] runs the recipe's test-time procedure on the labelled images: the MAML
//!   family's inner loop (its `steps` steps with the learned per-step rates; batch norm as the
//!   recipe's `test_bn` says), or for non-MAML checkpoints plain SGD at the recipe's first
//!   fine-tuning rate for `steps` steps. It always starts from the base weights.
//! - [`Model::predict`] / [`Model::predict_batch`]: each image is resized (area filter) to the
//!   model's input; the keypoint of each channel is the centre of its most probable heatmap
//!   cell (`4 * cell`, the inverse of the training targets' `keypoint / 4`), scaled back to the
//!   image's own pixels. Confidence: see [`KeypointPrediction::confidence`].
//! - [`geometry::steering`]: heading error and lateral offset, with the camera assumptions.
//!
//! Bad input is an error, never a panic: a missing or corrupt checkpoint, a plain weights file
//! without the recipe, an unreadable or empty image, a label with missing or out-of-range
//! points, no labelled image. Fewer labelled images than the recipe's `k` are allowed down to
//! one, with a warning in the [`AdaptReport`]; more are all used. A non-finite loss or weight
//! during adaptation refuses the adapted model: the model goes back to its base weights and
//! the error says so. Images of a size other than the model's input are resized, and the
//! prediction says so (`resized`).

pub mod bench;
pub mod geometry;
pub mod labels;
pub mod overlay;

pub use geometry::{steering, Camera, Steering};
pub use image::RgbImage;
pub use labels::{Label, LabelledImage};

use crate::data::heatmap::{heatmap_into, targets_into_sigma, STRIDE};
use crate::data::image_io::{decode, normalize_into, resize_area};
use crate::data::keypoints::{Keypoints, Point};
use crate::data::HeatmapKind;
use crate::model::{keypoint_l1_per_image, kl_div_batchmean, BnMode};
use crate::tensor::Tensor;
use crate::train::adapt::{adapt, recalibrate, Adaptation, AdaptedModel};
use crate::train::config::{Method, TestBn};
use crate::train::RunState;
use ndarray::{Array2, Array4, Axis};
use std::fmt;
use std::path::{Path, PathBuf};

/// What kind of problem a [`DeployError`] is (the C ABI's error codes follow it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    /// A bad argument (an empty image list, a zero thread count, a bad camera).
    Invalid,
    /// A file is missing or cannot be read or written.
    Io,
    /// The checkpoint file is corrupt, truncated or does not fit the network.
    Corrupt,
    /// The file holds weights but not the deploy recipe (not a `furrow train` checkpoint).
    NoRecipe,
    /// An image cannot be decoded or is empty.
    Image,
    /// A labels file or label with missing, malformed or out-of-range points.
    Labels,
    /// A non-finite loss, weight or prediction; an adapted model is refused.
    Numeric,
}

/// A deployment error: its kind and a message that names the file, line or value at fault.
#[derive(Clone, Debug, PartialEq)]
pub struct DeployError {
    /// The kind.
    pub kind: ErrorKind,
    /// What went wrong.
    pub message: String,
}

impl DeployError {
    /// An error of `kind`.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        DeployError {
            kind,
            message: message.into(),
        }
    }
}

impl fmt::Display for DeployError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for DeployError {}

impl From<crate::Error> for DeployError {
    fn from(e: crate::Error) -> Self {
        let kind = match &e {
            crate::Error::Io { .. } => ErrorKind::Io,
            crate::Error::Format { .. } => ErrorKind::Corrupt,
            crate::Error::Numeric(_) => ErrorKind::Numeric,
            _ => ErrorKind::Invalid,
        };
        DeployError::new(kind, e.to_string())
    }
}

/// Result with a [`DeployError`].
pub type Result<T> = std::result::Result<T, DeployError>;

/// The recipe a checkpoint carries for deployment.
#[derive(Clone, Debug, PartialEq)]
pub struct Recipe {
    /// The learner that trained it.
    pub method: Method,
    /// Adaptation images the recipe was trained for (k).
    pub k: usize,
    /// Inner (adaptation) steps N.
    pub steps: usize,
    /// Model input (W, H).
    pub input_size: (u32, u32),
    /// Encoder base width.
    pub width: usize,
    /// Target sigma (heatmap pixels).
    pub sigma: f64,
    /// How the adaptation runs.
    pub adaptation: Adaptation,
    /// Batch-norm statistics at test time (MAML family).
    pub test_bn: TestBn,
    /// Training units done (episodes, or epochs for non-MAML).
    pub trained: usize,
}

impl fmt::Display for Recipe {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let how = match self.adaptation {
            Adaptation::Learned => format!("learned rates, test_bn {}", self.test_bn.as_str()),
            Adaptation::Sgd { lr, .. } => format!("SGD at lr {lr}"),
            Adaptation::None => "none".into(),
        };
        write!(
            f,
            "{} ({} units trained), input {}x{} (WxH), width {}, adapts on k = {} images in {} steps ({how})",
            self.method.label(),
            self.trained,
            self.input_size.0,
            self.input_size.1,
            self.width,
            self.k,
            self.steps
        )
    }
}

/// One predicted keypoint in the input image's pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeypointPrediction {
    /// Column, in the input image's pixels.
    pub x: f32,
    /// Row, in the input image's pixels.
    pub y: f32,
    /// How peaked the predicted heatmap is around the keypoint, in [0, 1]: the softmax mass
    /// `m` within `sigma` heatmap cells of the chosen cell, placed between what a flat
    /// (uniform) heatmap has there, `m_flat` (confidence 0), and what the training target
    /// centred on the keypoint has there, `m_target` (confidence 1):
    /// `clamp((m - m_flat) / (m_target - m_flat), 0, 1)`. A second peak elsewhere or a
    /// smeared map lowers it.
    pub confidence: f32,
    /// The raw mass `m` above.
    pub mass: f32,
    /// The chosen heatmap cell (row, column) on the model's output grid.
    pub cell: (usize, usize),
}

impl KeypointPrediction {
    /// The keypoint as a point.
    pub fn point(&self) -> Point {
        Point::new(self.x, self.y)
    }
}

/// The prediction for one image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prediction {
    /// Vanishing point.
    pub vp: KeypointPrediction,
    /// Left row line's intersect with the image border.
    pub ll: KeypointPrediction,
    /// Right row line's intersect with the image border.
    pub lr: KeypointPrediction,
    /// The input image's size (W, H), the pixels the keypoints are in.
    pub image_size: (u32, u32),
    /// The image was resized from `image_size` to the model's input (any size but the input's).
    pub resized: bool,
    /// Whether an adapted model made it (else the base model).
    pub adapted: bool,
    /// Heading error and lateral offset from the keypoints (the model's camera).
    pub steering: Steering,
}

impl Prediction {
    /// The three keypoints as points.
    pub fn keypoints(&self) -> Keypoints {
        Keypoints {
            vp: self.vp.point(),
            ll: self.ll.point(),
            lr: self.lr.point(),
        }
    }
}

/// What [`Model::adapt`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct AdaptReport {
    /// Images adapted on.
    pub images: usize,
    /// Steps run.
    pub steps: usize,
    /// Mean KL loss on the adaptation images with the base model (its prediction mode).
    pub loss_before: f64,
    /// The same with the adapted model.
    pub loss_after: f64,
    /// The loss of the base weights under the adaptation's batch-norm rule, before its first
    /// step: with a recipe that normalises by the images' own statistics (`test_bn = batch`)
    /// that is the base weights with those statistics, else `loss_before`. `loss_after` below
    /// it is what the steps did; the rest of the change from `loss_before` is the statistics'.
    pub loss_start: f64,
    /// Mean keypoint metric (L1 of the argmax cells summed over VP, LL, LR, heatmap pixels) on
    /// the adaptation images with the base model.
    pub metric_before: f64,
    /// The same with the adapted model.
    pub metric_after: f64,
    /// The metric at the start of the steps (see `loss_start`).
    pub metric_start: f64,
    /// Seconds the adaptation took (not counting the two measurements).
    pub seconds: f64,
    /// Warnings (fewer images than the recipe's k, images resized).
    pub warnings: Vec<String>,
}

/// Loss and metric of a model on labelled images.
#[derive(Clone, Debug, PartialEq)]
pub struct Score {
    /// Mean KL loss per image.
    pub loss: f64,
    /// Mean keypoint metric per image (heatmap pixels).
    pub metric: f64,
    /// The metric of each image.
    pub per_image: Vec<f64>,
}

/// Images per forward pass in predictions and measurements.
const CHUNK: usize = 8;

/// A deployable model: the checkpoint's base model, the current adaptation (if any), the
/// camera for steering and an optional thread pool.
pub struct Model {
    state: RunState,
    base: AdaptedModel,
    adapted: Option<AdaptedModel>,
    camera: Camera,
    pool: Option<rayon::ThreadPool>,
    path: PathBuf,
}

impl fmt::Debug for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Model")
            .field("path", &self.path)
            .field("recipe", &self.recipe())
            .field("adapted", &self.adapted.is_some())
            .field("camera", &self.camera)
            .finish()
    }
}

/// Decodes an image file (JPEG or PNG) to 8-bit RGB; an unreadable, undecodable or empty image
/// is an error naming the file.
pub fn read_image(path: &Path) -> Result<RgbImage> {
    let img = decode(path).map_err(|e| {
        let kind = match e {
            crate::data::DataError::Io { ref source, .. }
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                ErrorKind::Io
            }
            _ => ErrorKind::Image,
        };
        DeployError::new(kind, format!("cannot read image: {e}"))
    })?;
    if img.width() == 0 || img.height() == 0 {
        return Err(DeployError::new(
            ErrorKind::Image,
            format!("{}: the image is empty", path.display()),
        ));
    }
    Ok(img)
}

impl Model {
    /// Loads a run checkpoint (`best.safetensors` or `last.safetensors` of `furrow train`).
    pub fn load(path: &Path) -> Result<Model> {
        if !path.is_file() {
            return Err(DeployError::new(
                ErrorKind::Io,
                format!("{}: no such checkpoint file", path.display()),
            ));
        }
        let state = RunState::load(path).map_err(|e| {
            let msg = e.to_string();
            let no_recipe = msg.contains("not a furrow training checkpoint")
                || msg.contains("`config.method` is missing");
            if no_recipe {
                DeployError::new(
                    ErrorKind::NoRecipe,
                    format!(
                        "{}: no deploy recipe: this is a plain weights file, not a checkpoint \
                         of `furrow train` (which carries the recipe, the learned rates and the \
                         per-step statistics that adaptation needs)",
                        path.display()
                    ),
                )
            } else {
                let mut d = DeployError::from(e);
                if d.kind == ErrorKind::Corrupt || d.kind == ErrorKind::Invalid {
                    d.kind = ErrorKind::Corrupt;
                    d.message = format!("corrupt or incompatible checkpoint: {msg}");
                }
                d
            }
        })?;
        let mut m = Model::from_state(state)?;
        m.path = path.to_path_buf();
        Ok(m)
    }

    /// A model from a run state in memory (Adam's moments are dropped).
    pub fn from_state(mut state: RunState) -> Result<Model> {
        // An unknown FURROW_ISA would make the first kernel call panic: say so now.
        furrow_kernels::check_isa_env().map_err(|m| DeployError::new(ErrorKind::Invalid, m))?;
        state.check_finite().map_err(|e| {
            DeployError::new(ErrorKind::Corrupt, format!("the checkpoint's weights: {e}"))
        })?;
        let how = adaptation_of(&state)?;
        if how == Adaptation::Learned && state.lrs.is_empty() {
            return Err(DeployError::new(
                ErrorKind::NoRecipe,
                "no deploy recipe: a meta-learning checkpoint without inner learning rates",
            ));
        }
        state.adam = crate::optim::Adam::new(state.adam.lr);
        let base = AdaptedModel {
            params: state.params.detached(),
            bn: state.bn.clone(),
        };
        Ok(Model {
            state,
            base,
            adapted: None,
            camera: Camera::default(),
            pool: None,
            path: PathBuf::new(),
        })
    }

    /// The checkpoint's recipe.
    pub fn recipe(&self) -> Recipe {
        let c = &self.state.config;
        Recipe {
            method: c.method,
            k: c.k,
            steps: c.steps,
            input_size: self.input_size(),
            width: c.width,
            sigma: c.sigma,
            adaptation: adaptation_of(&self.state).unwrap_or(Adaptation::None),
            test_bn: c.test_bn,
            trained: self.state.done,
        }
    }

    /// The model's input size (W, H).
    pub fn input_size(&self) -> (u32, u32) {
        (
            self.state.config.input_w as u32,
            self.state.config.input_h as u32,
        )
    }

    /// The run state the model was loaded from (weights, rates, recipe).
    pub fn state(&self) -> &RunState {
        &self.state
    }

    /// Whether predictions come from an adapted model.
    pub fn is_adapted(&self) -> bool {
        self.adapted.is_some()
    }

    /// Forgets the adaptation: predictions come from the base model again.
    pub fn reset(&mut self) {
        self.adapted = None;
    }

    /// The camera used for steering.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Sets the camera used for steering (checked).
    pub fn set_camera(&mut self, camera: Camera) -> Result<()> {
        camera
            .validate()
            .map_err(|m| DeployError::new(ErrorKind::Invalid, m))?;
        self.camera = camera;
        Ok(())
    }

    /// Runs this model's work on a private pool of `threads` threads (default: rayon's global
    /// pool, all cores unless `RAYON_NUM_THREADS` says otherwise).
    pub fn set_threads(&mut self, threads: usize) -> Result<()> {
        if threads == 0 || threads > 1024 {
            return Err(DeployError::new(
                ErrorKind::Invalid,
                format!("threads = {threads}: must be 1 to 1024"),
            ));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("furrow-{i}"))
            .build()
            .map_err(|e| DeployError::new(ErrorKind::Invalid, format!("thread pool: {e}")))?;
        self.pool = Some(pool);
        Ok(())
    }

    /// Runs `f` on one of the pool's workers (each parallel op then starts on a thread that
    /// works on it, rather than waking the pool from outside).
    fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(p) => p.install(f),
            None => rayon::scope(|_| f()),
        }
    }

    fn current(&self) -> &AdaptedModel {
        self.adapted.as_ref().unwrap_or(&self.base)
    }

    /// Adapts the base model on labelled images with the checkpoint's recipe, replacing any
    /// earlier adaptation. Bad input (no image, a bad label) leaves the model as it was; a
    /// non-finite result is refused and the model goes back to its base weights.
    pub fn adapt(&mut self, images: &[LabelledImage]) -> Result<AdaptReport> {
        let k = self.state.config.k;
        if images.is_empty() {
            return Err(DeployError::new(
                ErrorKind::Invalid,
                format!("no labelled images to adapt on (the recipe adapts on k = {k})"),
            ));
        }
        let mut warnings = Vec::new();
        for li in images {
            li.label.validate().map_err(|e| {
                DeployError::new(ErrorKind::Labels, format!("`{}`: {}", li.name, e.message))
            })?;
            check_image(&li.image, &li.name)?;
        }
        if images.len() < k {
            warnings.push(format!(
                "{} labelled image{} where the recipe adapts on k = {k}: adapting anyway, \
                 expect a weaker adaptation",
                images.len(),
                if images.len() == 1 { "" } else { "s" }
            ));
        } else if images.len() > k {
            warnings.push(format!(
                "{} labelled images where the recipe adapts on k = {k}: all are used in one batch",
                images.len()
            ));
        }
        let size = self.input_size();
        let resized = images
            .iter()
            .filter(|li| li.image.dimensions() != size)
            .count();
        if resized > 0 {
            warnings.push(format!(
                "{resized} of {} adaptation images resized to the model's input {}x{}",
                images.len(),
                size.0,
                size.1
            ));
        }
        let imgs: Vec<&RgbImage> = images.iter().map(|li| &li.image).collect();
        let x = self.input_tensor(&imgs);
        let t = self.target_tensor(images.iter().map(|li| &li.label))?;
        let how = adaptation_of(&self.state)?;
        let before = self.run(|| score_tensors(&self.state, &self.base, &x, &t))?;
        let start =
            if matches!(how, Adaptation::Learned) && self.state.config.test_bn == TestBn::Batch {
                self.run(|| {
                    let bn = recalibrate(&self.state, &self.base.params, &x)?;
                    let m = AdaptedModel {
                        params: self.base.params.clone(),
                        bn,
                    };
                    score_tensors(&self.state, &m, &x, &t)
                })?
            } else {
                before.clone()
            };
        let t0 = std::time::Instant::now();
        let result = self.run(|| adapt(&self.state, how, &x, &t));
        let seconds = t0.elapsed().as_secs_f64();
        let refuse = |m: &mut Model, why: String| {
            m.adapted = None;
            DeployError::new(
                ErrorKind::Numeric,
                format!("adaptation refused, the base model is kept: {why}"),
            )
        };
        let model = match result {
            Ok(m) => m,
            Err(e) => return Err(refuse(self, e.to_string())),
        };
        let model = AdaptedModel {
            params: model.params.detached(),
            bn: model.bn,
        };
        if let Some(n) = non_finite(&model) {
            return Err(refuse(
                self,
                format!("`{n}` is not finite after adaptation"),
            ));
        }
        let after = match self.run(|| score_tensors(&self.state, &model, &x, &t)) {
            Ok(s) => s,
            Err(e) => return Err(refuse(self, e.message)),
        };
        self.adapted = Some(model);
        Ok(AdaptReport {
            images: images.len(),
            steps: match how {
                Adaptation::Sgd { steps, .. } => steps,
                Adaptation::Learned => self.state.config.steps,
                Adaptation::None => 0,
            },
            loss_before: before.loss,
            loss_after: after.loss,
            loss_start: start.loss,
            metric_before: before.metric,
            metric_after: after.metric,
            metric_start: start.metric,
            seconds,
            warnings,
        })
    }

    /// Loss and metric of the current model on labelled images.
    pub fn score(&self, images: &[LabelledImage]) -> Result<Score> {
        let mut per_image = Vec::with_capacity(images.len());
        let mut loss = 0.0;
        for chunk in images.chunks(CHUNK) {
            for li in chunk {
                li.label.validate().map_err(|e| {
                    DeployError::new(ErrorKind::Labels, format!("`{}`: {}", li.name, e.message))
                })?;
                check_image(&li.image, &li.name)?;
            }
            let imgs: Vec<&RgbImage> = chunk.iter().map(|li| &li.image).collect();
            let x = self.input_tensor(&imgs);
            let t = self.target_tensor(chunk.iter().map(|li| &li.label))?;
            let s = self.run(|| score_tensors(&self.state, self.current(), &x, &t))?;
            loss += s.loss * chunk.len() as f64;
            per_image.extend(s.per_image);
        }
        let n = per_image.len().max(1) as f64;
        Ok(Score {
            loss: loss / n,
            metric: per_image.iter().sum::<f64>() / n,
            per_image,
        })
    }

    /// Predicts one image (any size; resized to the model's input).
    pub fn predict(&self, image: &RgbImage) -> Result<Prediction> {
        Ok(self.predict_batch(std::slice::from_ref(image))?.remove(0))
    }

    /// Reads and predicts one image file.
    pub fn predict_file(&self, path: &Path) -> Result<Prediction> {
        self.predict(&read_image(path)?)
    }

    /// Predicts a batch of images (forward passes of up to 8 images).
    pub fn predict_batch(&self, images: &[RgbImage]) -> Result<Vec<Prediction>> {
        let labels = vec![None; images.len()];
        Ok(self
            .predict_scored(images, &labels)?
            .into_iter()
            .map(|(p, _)| p)
            .collect())
    }

    /// Predicts a batch of images and, for those with a label, the paper's metric (heatmap
    /// pixels) from the same forward pass.
    pub fn predict_scored(
        &self,
        images: &[RgbImage],
        labels: &[Option<Label>],
    ) -> Result<Vec<(Prediction, Option<f64>)>> {
        if labels.len() != images.len() {
            return Err(DeployError::new(
                ErrorKind::Invalid,
                format!("{} labels for {} images", labels.len(), images.len()),
            ));
        }
        for (i, (img, l)) in images.iter().zip(labels).enumerate() {
            check_image(img, &format!("image {i}"))?;
            if let Some(l) = l {
                l.validate()?;
            }
        }
        let mut out = Vec::with_capacity(images.len());
        for (chunk, lchunk) in images.chunks(CHUNK).zip(labels.chunks(CHUNK)) {
            let refs: Vec<&RgbImage> = chunk.iter().collect();
            let x = self.input_tensor(&refs);
            let logits = self.run(|| {
                crate::no_grad(|| {
                    let m = self.current();
                    self.state.net.forward(&m.params, &x, BnMode::Eval(&m.bn))
                })
            })?;
            if !logits.all_finite() {
                return Err(DeployError::new(
                    ErrorKind::Numeric,
                    "the model's output is not finite",
                ));
            }
            let [_, c, gh, gw] = logits.shape()[..] else {
                unreachable!("the net's output is [b, 3, h, w]")
            };
            let data = logits.data();
            for (i, img) in chunk.iter().enumerate() {
                let lanes = &data[i * c * gh * gw..(i + 1) * c * gh * gw];
                let kps: Vec<KeypointPrediction> = lanes
                    .chunks(gh * gw)
                    .map(|lane| self.decode_lane(lane, (gw, gh), img.dimensions()))
                    .collect();
                let (vp, ll, lr) = (kps[0], kps[1], kps[2]);
                let kp = Keypoints {
                    vp: vp.point(),
                    ll: ll.point(),
                    lr: lr.point(),
                };
                let metric = lchunk[i].as_ref().map(|l| {
                    let want = self.target_cells(l);
                    kps.iter()
                        .zip(want)
                        .map(|(p, (r, cc))| {
                            (p.cell.0 as f64 - r as f64).abs() + (p.cell.1 as f64 - cc as f64).abs()
                        })
                        .sum::<f64>()
                });
                out.push((
                    Prediction {
                        vp,
                        ll,
                        lr,
                        image_size: img.dimensions(),
                        resized: img.dimensions() != self.input_size(),
                        adapted: self.adapted.is_some(),
                        steering: steering(&kp, img.dimensions(), &self.camera),
                    },
                    metric,
                ));
            }
        }
        Ok(out)
    }

    /// The argmax cells (row, column) of a label's training targets, VP, LL, LR.
    pub fn target_cells(&self, label: &Label) -> [(usize, usize); 3] {
        let size = self.input_size();
        let (gw, gh) = ((size.0 / STRIDE) as usize, (size.1 / STRIDE) as usize);
        let kp = label.keypoints(size);
        let mut t = Array2::<f32>::zeros((gh, gw));
        kp.as_array().map(|p| {
            heatmap_into(
                p.x,
                p.y,
                self.state.config.sigma as f32,
                HeatmapKind::Softmax,
                t.view_mut(),
            );
            let i = argmax(t.as_slice().expect("contiguous"));
            (i / gw, i % gw)
        })
    }

    /// One channel's logits `[gh * gw]` to a keypoint in the pixels of an image of `size`.
    fn decode_lane(
        &self,
        lane: &[f32],
        grid: (usize, usize),
        size: (u32, u32),
    ) -> KeypointPrediction {
        let (gw, gh) = grid;
        let i = argmax(lane);
        let (r, c) = (i / gw, i % gw);
        let mx = lane[i] as f64;
        let z: f64 = lane.iter().map(|&v| (v as f64 - mx).exp()).sum();
        let sigma = self.state.config.sigma;
        let in_disc = |rr: usize, cc: usize| {
            let (dr, dc) = (rr as f64 - r as f64, cc as f64 - c as f64);
            dr * dr + dc * dc <= sigma * sigma
        };
        let mut mass = 0.0;
        let mut cells = 0usize;
        for rr in 0..gh {
            for cc in 0..gw {
                if in_disc(rr, cc) {
                    mass += (lane[rr * gw + cc] as f64 - mx).exp() / z;
                    cells += 1;
                }
            }
        }
        let flat = cells as f64 / (gw * gh) as f64;
        let stride = STRIDE as f32;
        let mut t = Array2::<f32>::zeros((gh, gw));
        heatmap_into(
            c as f32 * stride,
            r as f32 * stride,
            sigma as f32,
            HeatmapKind::Softmax,
            t.view_mut(),
        );
        let target: f64 = t
            .indexed_iter()
            .filter(|((rr, cc), _)| in_disc(*rr, *cc))
            .map(|(_, &v)| v as f64)
            .sum();
        let confidence = if target > flat {
            ((mass - flat) / (target - flat)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let input = self.input_size();
        let p = Point::new(c as f32 * stride, r as f32 * stride).scale(input, size);
        KeypointPrediction {
            x: p.x,
            y: p.y,
            confidence: confidence as f32,
            mass: mass as f32,
            cell: (r, c),
        }
    }

    /// Images resized to the model's input, normalised, as `[b, 3, h, w]`.
    fn input_tensor(&self, images: &[&RgbImage]) -> Tensor<f32> {
        let (w, h) = self.input_size();
        let mut a = Array4::<f32>::zeros((images.len(), 3, h as usize, w as usize));
        for (img, mut out) in images.iter().zip(a.axis_iter_mut(Axis(0))) {
            if img.dimensions() == (w, h) {
                normalize_into(img.as_raw(), out.view_mut());
            } else {
                normalize_into(resize_area(img, (w, h)).as_raw(), out.view_mut());
            }
        }
        Tensor::from_ndarray(&a)
    }

    /// Training targets of labels, `[b, 3, h/4, w/4]`.
    fn target_tensor<'a>(&self, labels: impl Iterator<Item = &'a Label>) -> Result<Tensor<f32>> {
        let size = self.input_size();
        let labels: Vec<&Label> = labels.collect();
        let (gw, gh) = ((size.0 / STRIDE) as usize, (size.1 / STRIDE) as usize);
        let mut t = Array4::<f32>::zeros((labels.len(), 3, gh, gw));
        for (l, out) in labels.iter().zip(t.axis_iter_mut(Axis(0))) {
            targets_into_sigma(
                &l.keypoints(size),
                HeatmapKind::Softmax,
                self.state.config.sigma as f32,
                out,
            );
        }
        Ok(Tensor::from_ndarray(&t))
    }
}

/// The adaptation a checkpoint's recipe calls for.
fn adaptation_of(state: &RunState) -> Result<Adaptation> {
    let c = &state.config;
    if c.method.is_meta() {
        return Ok(Adaptation::Learned);
    }
    match c.finetune_lrs.first() {
        Some(&lr) => Ok(Adaptation::Sgd { lr, steps: c.steps }),
        None => Err(DeployError::new(
            ErrorKind::NoRecipe,
            "no deploy recipe: a non-MAML checkpoint without a fine-tuning rate (finetune_lrs)",
        )),
    }
}

/// The first tensor of a model that is not finite.
fn non_finite(m: &AdaptedModel) -> Option<String> {
    for (n, t) in &m.params.tensors {
        if !t.all_finite() {
            return Some(n.clone());
        }
    }
    for (n, r) in &m.bn.layers {
        if r.mean.iter().chain(&r.var).any(|v| !v.is_finite()) {
            return Some(format!("{n} running statistics"));
        }
    }
    None
}

/// An empty image is refused, naming it.
fn check_image(img: &RgbImage, name: &str) -> Result<()> {
    if img.width() == 0 || img.height() == 0 {
        return Err(DeployError::new(
            ErrorKind::Image,
            format!(
                "`{name}`: the image is empty ({}x{})",
                img.width(),
                img.height()
            ),
        ));
    }
    Ok(())
}

/// Loss and metric of `model` on `x` against targets `t` (eval mode, no graph).
fn score_tensors(
    state: &RunState,
    model: &AdaptedModel,
    x: &Tensor<f32>,
    t: &Tensor<f32>,
) -> Result<Score> {
    let logits = crate::no_grad(|| state.net.forward(&model.params, x, BnMode::Eval(&model.bn)))?;
    let loss = kl_div_batchmean(&logits, t)?.item()? as f64;
    if !loss.is_finite() {
        return Err(DeployError::new(
            ErrorKind::Numeric,
            format!("the loss on the adaptation images is {loss}"),
        ));
    }
    let per_image = keypoint_l1_per_image(&logits, t)?;
    let metric = per_image.iter().sum::<f64>() / per_image.len().max(1) as f64;
    Ok(Score {
        loss,
        metric,
        per_image,
    })
}

/// Index of the first largest value (NaN never wins).
fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] || v[best].is_nan() {
            best = i;
        }
    }
    best
}
