//! A training run's recipe: the method, the model, the data and every hyperparameter, with the
//! presets (`smoke`, `quick`, `paper`) and a plain `key = value` text form that is written into
//! the run folder and read back by `--config` and `--resume`.

use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::fmt;

/// The learners of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Adam over mini-batches of every training image; few-shot SGD fine-tuning at test time.
    NonMaml,
    /// MAML (Finn 2017): one fixed inner rate, last-step loss only, second order.
    Maml,
    /// MAML++: MSL, DA, BNRS, LSLR and CA.
    MamlPlusPlus,
    /// ANIL++: MAML++ in which only the head adapts.
    AnilPlusPlus,
}

impl Method {
    /// Every method, in the order of the paper's table.
    pub const ALL: [Method; 4] = [
        Method::NonMaml,
        Method::Maml,
        Method::MamlPlusPlus,
        Method::AnilPlusPlus,
    ];

    /// Parses `non-maml`, `maml`, `maml++`, `anil++` (also `mamlpp`, `anilpp`, any case).
    pub fn parse(s: &str) -> Result<Method> {
        match s.trim().to_ascii_lowercase().as_str() {
            "non-maml" | "nonmaml" | "non_maml" => Ok(Method::NonMaml),
            "maml" => Ok(Method::Maml),
            "maml++" | "mamlpp" => Ok(Method::MamlPlusPlus),
            "anil++" | "anilpp" | "anil" => Ok(Method::AnilPlusPlus),
            other => Err(Error::Invalid(format!(
                "unknown method `{other}`: expected non-maml, maml, maml++ or anil++"
            ))),
        }
    }

    /// The name as the command line spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::NonMaml => "non-maml",
            Method::Maml => "maml",
            Method::MamlPlusPlus => "maml++",
            Method::AnilPlusPlus => "anil++",
        }
    }

    /// The name as the paper's table spells it.
    pub fn label(self) -> &'static str {
        match self {
            Method::NonMaml => "Non-MAML",
            Method::Maml => "MAML",
            Method::MamlPlusPlus => "MAML++",
            Method::AnilPlusPlus => "ANIL++",
        }
    }

    /// Whether the method meta-learns (episodes of tasks) rather than training on batches.
    pub fn is_meta(self) -> bool {
        self != Method::NonMaml
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How the meta-batch's task losses combine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskReduction {
    /// Summed over tasks (the MetaCropFollow authors' code).
    Sum,
    /// Averaged over tasks (MAML++'s code).
    Mean,
}

impl TaskReduction {
    /// Parses `sum` or `mean`.
    pub fn parse(s: &str) -> Result<TaskReduction> {
        match s.trim() {
            "sum" => Ok(TaskReduction::Sum),
            "mean" => Ok(TaskReduction::Mean),
            o => Err(Error::Invalid(format!(
                "unknown task reduction `{o}`: expected sum or mean"
            ))),
        }
    }

    /// `sum` or `mean`.
    pub fn as_str(self) -> &'static str {
        match self {
            TaskReduction::Sum => "sum",
            TaskReduction::Mean => "mean",
        }
    }
}

/// Which batch-norm statistics the MAML family uses at test time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TestBn {
    /// The spec's: each adaptation step's support pass normalises with that step's BNRS
    /// running statistics (the model's own without BNRS), predictions with the model's own.
    Running,
    /// As during training: the adaptation passes normalise with the support batch's
    /// statistics, and predictions with statistics re-estimated on the support images by the
    /// adapted weights.
    Batch,
}

impl TestBn {
    /// Parses `running` or `batch`.
    pub fn parse(s: &str) -> Result<TestBn> {
        match s.trim() {
            "running" => Ok(TestBn::Running),
            "batch" => Ok(TestBn::Batch),
            o => Err(Error::Invalid(format!(
                "unknown test_bn `{o}`: expected running or batch"
            ))),
        }
    }

    /// `running` or `batch`.
    pub fn as_str(self) -> &'static str {
        match self {
            TestBn::Running => "running",
            TestBn::Batch => "batch",
        }
    }
}

/// The named presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preset {
    /// At most 2 minutes: what the end-to-end test runs.
    Smoke,
    /// The whole Early-split experiment on a 2-core machine in at most 30 minutes.
    Quick,
    /// The paper's hyperparameters exactly (224x320, width 64, 20,000 episodes, ...).
    Paper,
}

impl Preset {
    /// Parses `smoke`, `quick` or `paper`.
    pub fn parse(s: &str) -> Result<Preset> {
        match s.trim().to_ascii_lowercase().as_str() {
            "smoke" => Ok(Preset::Smoke),
            "quick" => Ok(Preset::Quick),
            "paper" => Ok(Preset::Paper),
            o => Err(Error::Invalid(format!(
                "unknown preset `{o}`: expected smoke, quick or paper"
            ))),
        }
    }

    /// The preset's name.
    pub fn as_str(self) -> &'static str {
        match self {
            Preset::Smoke => "smoke",
            Preset::Quick => "quick",
            Preset::Paper => "paper",
        }
    }
}

/// Everything that defines a training run (and the test-time procedure of its model).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainConfig {
    /// The learner.
    pub method: Method,
    /// Training split (a built-in name such as `Early`, or one from `split_file`).
    pub split: String,
    /// A split file with user-defined splits (empty: none).
    pub split_file: String,
    /// Master seed: every random choice of the run flows from it.
    pub seed: u64,
    /// Model input height (a multiple of 32).
    pub input_h: usize,
    /// Model input width (a multiple of 32).
    pub input_w: usize,
    /// Encoder base width (64 is ResNet-18).
    pub width: usize,
    /// Target heatmap Gaussian sigma, heatmap pixels.
    pub sigma: f64,
    /// Support (and query) images per task, and adaptation images at test time.
    pub k: usize,
    /// Inner steps N (also the fine-tuning steps of non-MAML at test time).
    pub steps: usize,
    /// Initial (MAML: fixed) inner learning rate alpha.
    pub alpha: f64,
    /// Tasks per meta-batch.
    pub meta_batch: usize,
    /// Episodes (meta-iterations).
    pub episodes: usize,
    /// Outer learning rate beta (Adam).
    pub beta: f64,
    /// Final outer learning rate of cosine annealing.
    pub beta_min: f64,
    /// MSL: multi-step loss on.
    pub msl: bool,
    /// MSL: fraction of the episodes that use it.
    pub msl_fraction: f64,
    /// DA: fraction of the episodes run first order (0: always second order, 1: first-order MAML).
    pub first_order_fraction: f64,
    /// BNRS: per-step batch-norm running statistics.
    pub bnrs: bool,
    /// LSLR: learned per-layer per-step inner learning rates.
    pub lslr: bool,
    /// CA: cosine annealing of the outer learning rate.
    pub ca: bool,
    /// How the meta-batch's task losses combine.
    pub task_reduction: TaskReduction,
    /// Batch-norm statistics of the MAML family at test time.
    pub test_bn: TestBn,
    /// Non-MAML: epochs.
    pub epochs: usize,
    /// Non-MAML: mini-batch size.
    pub batch_size: usize,
    /// Non-MAML: Adam learning rate.
    pub lr: f64,
    /// Non-MAML: the fine-tuning learning rates evaluated at test time.
    pub finetune_lrs: Vec<f64>,
    /// Validate (and checkpoint) every this many episodes (epochs for non-MAML).
    pub val_every: usize,
    /// Every this many episodes, compare second- and first-order meta-gradients (0: never).
    pub probe_order_every: usize,
    /// A torchvision ResNet-18 encoder to start from (empty: random init).
    pub encoder: String,
    /// How the dataset is read, not part of the recipe (never written to config.txt):
    /// skip bad rows and images, reporting each (`--skip-bad-rows`).
    pub skip_bad_rows: bool,
    /// Read v2 files without line columns from their bottom intercepts (`--bottom-intercepts`);
    /// also not part of the recipe.
    pub bottom_intercepts: bool,
}

impl TrainConfig {
    /// The paper's values (Appendix B) for a method.
    pub fn paper(method: Method) -> TrainConfig {
        let mut c = TrainConfig {
            method,
            split: "Early".into(),
            split_file: String::new(),
            seed: 0,
            input_h: 224,
            input_w: 320,
            width: 64,
            sigma: 10.0,
            k: 5,
            steps: 3,
            alpha: 0.4,
            meta_batch: 4,
            episodes: 20_000,
            beta: 1e-3,
            beta_min: 1e-5,
            msl: true,
            msl_fraction: 0.99,
            first_order_fraction: 0.3,
            bnrs: true,
            lslr: true,
            ca: true,
            task_reduction: TaskReduction::Sum,
            test_bn: TestBn::Batch,
            epochs: 50,
            batch_size: 16,
            lr: 1e-4,
            finetune_lrs: vec![0.1, 0.4],
            val_every: 500,
            probe_order_every: 0,
            encoder: String::new(),
            skip_bad_rows: false,
            bottom_intercepts: false,
        };
        if method == Method::Maml {
            // Finn 2017: one fixed rate, last-step loss, always second order, constant beta.
            c.msl = false;
            c.first_order_fraction = 0.0;
            c.bnrs = false;
            c.lslr = false;
            c.ca = false;
        }
        if method == Method::NonMaml {
            c.val_every = 1;
        }
        c
    }

    /// A preset for a method.
    pub fn preset(preset: Preset, method: Method) -> TrainConfig {
        let mut c = TrainConfig::paper(method);
        match preset {
            Preset::Paper => {}
            Preset::Quick => {
                // 96x128 input, width 16: a second-order task costs ~0.6 s on 2 cores, so the three
                // methods train in about 15 minutes.
                c.input_h = 96;
                c.input_w = 128;
                c.width = 16;
                c.sigma = 10.0 * 128.0 / 320.0;
                c.meta_batch = 2;
                c.episodes = 500;
                c.val_every = 50;
                c.epochs = 30;
                c.batch_size = 8;
                c.lr = 1e-3;
                if method == Method::NonMaml {
                    c.val_every = 1;
                }
            }
            Preset::Smoke => {
                c.input_h = 64;
                c.input_w = 64;
                c.width = 4;
                c.sigma = 10.0 * 64.0 / 320.0;
                c.k = 2;
                c.steps = 2;
                c.meta_batch = 2;
                c.episodes = 6;
                c.val_every = 3;
                c.epochs = 2;
                c.batch_size = 4;
                c.lr = 1e-3;
                if method == Method::NonMaml {
                    c.val_every = 1;
                }
            }
        }
        c
    }

    /// The total number of training units: episodes, or epochs for non-MAML.
    pub fn units(&self) -> usize {
        if self.method.is_meta() {
            self.episodes
        } else {
            self.epochs
        }
    }

    /// Checks every value, with an error naming the key, its flag and the range.
    pub fn validate(&self) -> Result<()> {
        let bad = |k: &str, v: String, why: &str| {
            let flag = match k {
                "input_h" | "input_w" => "input".to_string(),
                _ => k.replace('_', "-"),
            };
            Err(Error::Invalid(format!("{k} (--{flag}) = {v}: {why}")))
        };
        for (k, v) in [("input_h", self.input_h), ("input_w", self.input_w)] {
            if v == 0 || !v.is_multiple_of(32) || v > 4096 {
                return bad(
                    k,
                    v.to_string(),
                    "must be a positive multiple of 32 up to 4096",
                );
            }
        }
        let max_width = crate::model::MAX_WIDTH;
        let ints = [
            ("width", self.width, 1, max_width),
            ("k", self.k, 1, 1000),
            ("steps", self.steps, 1, 100),
            ("meta_batch", self.meta_batch, 1, 10_000),
            ("batch_size", self.batch_size, 1, 100_000),
            ("val_every", self.val_every, 1, 10_000_000),
            ("probe_order_every", self.probe_order_every, 0, 10_000_000),
        ];
        for (k, v, lo, hi) in ints {
            if !(lo..=hi).contains(&v) {
                return bad(k, v.to_string(), &format!("must be {lo} to {hi}"));
            }
        }
        if self.method.is_meta() && !(1..=10_000_000).contains(&self.episodes) {
            return bad(
                "episodes",
                self.episodes.to_string(),
                "must be 1 to 10000000",
            );
        }
        if !self.method.is_meta() && !(1..=100_000).contains(&self.epochs) {
            return bad("epochs", self.epochs.to_string(), "must be 1 to 100000");
        }
        if !(self.sigma.is_finite() && self.sigma > 0.0 && self.sigma <= 1000.0) {
            return bad(
                "sigma",
                self.sigma.to_string(),
                "must be > 0 and at most 1000",
            );
        }
        // Rates of 0 would train nothing; above 10 every step diverges.
        for (k, v) in [("alpha", self.alpha), ("beta", self.beta), ("lr", self.lr)] {
            if !(v.is_finite() && v > 0.0 && v <= 10.0) {
                return bad(k, v.to_string(), "must be > 0 and at most 10");
            }
        }
        if !(self.beta_min.is_finite() && (0.0..=10.0).contains(&self.beta_min)) {
            return bad("beta_min", self.beta_min.to_string(), "must be 0 to 10");
        }
        for (k, v) in [
            ("msl_fraction", self.msl_fraction),
            ("first_order_fraction", self.first_order_fraction),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(k, v.to_string(), "must be between 0 and 1");
            }
        }
        if let Some(v) = self
            .finetune_lrs
            .iter()
            .find(|v| !(v.is_finite() && (0.0..=10.0).contains(*v)))
        {
            return bad("finetune_lrs", v.to_string(), "each must be 0 to 10");
        }
        Ok(())
    }

    /// Refuses a recipe whose training cannot fit in memory (a lower bound): the parameters
    /// with their gradients, Adam moments, LSLR rates and fast weights, and the activations
    /// one meta-batch (or mini-batch) keeps for its backward pass.
    pub fn check_memory(&self) -> Result<()> {
        let net = crate::model::KeypointNet::try_new(self.width)?;
        if self.method.is_meta() {
            crate::bench::maml_memory_check(
                &net,
                self.k,
                self.meta_batch,
                self.steps,
                self.input_h,
                self.input_w,
            )
        } else {
            let n = net.num_params()? as u128;
            crate::limits::check_memory(
                &format!(
                    "a mini-batch of {} images of {}x{} through a width-{} net",
                    self.batch_size, self.input_h, self.input_w, self.width
                ),
                (n * 16).saturating_add(net.activation_bytes(
                    self.batch_size,
                    self.input_h,
                    self.input_w,
                    4,
                    true,
                )),
            )
        }
    }

    /// The `key = value` lines of this configuration (every key, in a fixed order).
    pub fn to_text(&self) -> String {
        let mut s = String::from("# furrow training configuration (furrow train --config FILE)\n");
        for (k, v) in self.pairs() {
            s.push_str(&format!("{k} = {v}\n"));
        }
        s
    }

    /// Key and value strings (floats in Rust's shortest round-trip form).
    pub fn pairs(&self) -> Vec<(&'static str, String)> {
        let lrs: Vec<String> = self.finetune_lrs.iter().map(|v| format!("{v:?}")).collect();
        vec![
            ("method", self.method.as_str().into()),
            ("split", self.split.clone()),
            ("split_file", self.split_file.clone()),
            ("seed", self.seed.to_string()),
            ("input_h", self.input_h.to_string()),
            ("input_w", self.input_w.to_string()),
            ("width", self.width.to_string()),
            ("sigma", format!("{:?}", self.sigma)),
            ("k", self.k.to_string()),
            ("steps", self.steps.to_string()),
            ("alpha", format!("{:?}", self.alpha)),
            ("meta_batch", self.meta_batch.to_string()),
            ("episodes", self.episodes.to_string()),
            ("beta", format!("{:?}", self.beta)),
            ("beta_min", format!("{:?}", self.beta_min)),
            ("msl", self.msl.to_string()),
            ("msl_fraction", format!("{:?}", self.msl_fraction)),
            (
                "first_order_fraction",
                format!("{:?}", self.first_order_fraction),
            ),
            ("bnrs", self.bnrs.to_string()),
            ("lslr", self.lslr.to_string()),
            ("ca", self.ca.to_string()),
            ("task_reduction", self.task_reduction.as_str().into()),
            ("test_bn", self.test_bn.as_str().into()),
            ("epochs", self.epochs.to_string()),
            ("batch_size", self.batch_size.to_string()),
            ("lr", format!("{:?}", self.lr)),
            ("finetune_lrs", lrs.join(",")),
            ("val_every", self.val_every.to_string()),
            ("probe_order_every", self.probe_order_every.to_string()),
            ("encoder", self.encoder.clone()),
        ]
    }

    /// Sets one key from its text value, with an error naming the key.
    pub fn set(&mut self, key: &str, value: &str) -> Result<()> {
        let v = value.trim();
        let num = |k: &str| -> Result<f64> {
            v.parse::<f64>()
                .map_err(|_| Error::Invalid(format!("{k} = {v:?} is not a number")))
        };
        let int = |k: &str| -> Result<usize> {
            v.parse::<usize>()
                .map_err(|_| Error::Invalid(format!("{k} = {v:?} is not a whole number")))
        };
        let boolean = |k: &str| -> Result<bool> {
            match v {
                "true" => Ok(true),
                "false" => Ok(false),
                _ => Err(Error::Invalid(format!(
                    "{k} = {v:?}: expected true or false"
                ))),
            }
        };
        match key {
            "method" => self.method = Method::parse(v)?,
            "split" => self.split = v.into(),
            "split_file" => self.split_file = v.into(),
            "seed" => {
                self.seed = v
                    .parse()
                    .map_err(|_| Error::Invalid(format!("seed = {v:?} is not a whole number")))?
            }
            "input_h" => self.input_h = int(key)?,
            "input_w" => self.input_w = int(key)?,
            "width" => self.width = int(key)?,
            "sigma" => self.sigma = num(key)?,
            "k" => self.k = int(key)?,
            "steps" => self.steps = int(key)?,
            "alpha" => self.alpha = num(key)?,
            "meta_batch" => self.meta_batch = int(key)?,
            "episodes" => self.episodes = int(key)?,
            "beta" => self.beta = num(key)?,
            "beta_min" => self.beta_min = num(key)?,
            "msl" => self.msl = boolean(key)?,
            "msl_fraction" => self.msl_fraction = num(key)?,
            "first_order_fraction" => self.first_order_fraction = num(key)?,
            "bnrs" => self.bnrs = boolean(key)?,
            "lslr" => self.lslr = boolean(key)?,
            "ca" => self.ca = boolean(key)?,
            "task_reduction" => self.task_reduction = TaskReduction::parse(v)?,
            "test_bn" => self.test_bn = TestBn::parse(v)?,
            "epochs" => self.epochs = int(key)?,
            "batch_size" => self.batch_size = int(key)?,
            "lr" => self.lr = num(key)?,
            "finetune_lrs" => {
                self.finetune_lrs = v
                    .split(',')
                    .filter(|s| !s.trim().is_empty())
                    .map(|s| {
                        s.trim().parse::<f64>().map_err(|_| {
                            Error::Invalid(format!("finetune_lrs: {s:?} is not a number"))
                        })
                    })
                    .collect::<Result<_>>()?
            }
            "val_every" => self.val_every = int(key)?,
            "probe_order_every" => self.probe_order_every = int(key)?,
            "encoder" => self.encoder = v.into(),
            other => {
                return Err(Error::Invalid(format!(
                    "unknown configuration key `{other}`"
                )))
            }
        }
        Ok(())
    }

    /// Parses the text form (every key optional over the method's paper values), with errors
    /// naming the line.
    pub fn from_text(text: &str, origin: &str) -> Result<TrainConfig> {
        let mut kv: BTreeMap<String, (usize, String)> = BTreeMap::new();
        for (i, raw) in text.lines().enumerate() {
            let l = raw.split('#').next().unwrap_or("").trim();
            if l.is_empty() {
                continue;
            }
            let (k, v) = l.split_once('=').ok_or_else(|| {
                Error::Invalid(format!("{origin}:{}: expected `key = value`", i + 1))
            })?;
            if kv
                .insert(k.trim().to_string(), (i + 1, v.trim().to_string()))
                .is_some()
            {
                return Err(Error::Invalid(format!(
                    "{origin}:{}: `{}` is set twice",
                    i + 1,
                    k.trim()
                )));
            }
        }
        let method = match kv.get("method") {
            Some((line, m)) => {
                Method::parse(m).map_err(|e| Error::Invalid(format!("{origin}:{line}: {e}")))?
            }
            None => return Err(Error::Invalid(format!("{origin}: no `method` line"))),
        };
        let mut c = TrainConfig::paper(method);
        for (k, (line, v)) in &kv {
            c.set(k, v)
                .map_err(|e| Error::Invalid(format!("{origin}:{line}: {e}")))?;
        }
        c.validate()
            .map_err(|e| Error::Invalid(format!("{origin}: {e}")))?;
        Ok(c)
    }

    /// The keys whose values differ from `other` (for a recipe check on `--resume`).
    pub fn differences(&self, other: &TrainConfig) -> Vec<String> {
        self.pairs()
            .into_iter()
            .zip(other.pairs())
            .filter(|(a, b)| a.1 != b.1)
            .map(|(a, b)| format!("{} ({} against {})", a.0, a.1, b.1))
            .collect()
    }

    /// The parameters the inner loop adapts (all for MAML and MAML++, the head for ANIL++).
    pub fn adapts(&self, name: &str) -> bool {
        self.method != Method::AnilPlusPlus || name.starts_with("head.")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_round_trips_and_errors_name_the_line() {
        for p in [Preset::Smoke, Preset::Quick, Preset::Paper] {
            for m in Method::ALL {
                let c = TrainConfig::preset(p, m);
                c.validate().unwrap();
                assert_eq!(TrainConfig::from_text(&c.to_text(), "c").unwrap(), c);
            }
        }
        let e = TrainConfig::from_text("method = maml++\nk = five\n", "run/config.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("run/config.txt:2") && e.contains("k"), "{e}");
        let e = TrainConfig::from_text("method = reptile\n", "c").unwrap_err();
        assert!(e.to_string().contains("unknown method"), "{e}");
        assert!(TrainConfig::from_text("method = maml\nwidth = 0\n", "c").is_err());
    }

    #[test]
    fn maml_is_finn_and_maml_plus_plus_has_every_switch_on() {
        let m = TrainConfig::paper(Method::Maml);
        assert!(!m.msl && !m.lslr && !m.bnrs && !m.ca && m.first_order_fraction == 0.0);
        let p = TrainConfig::paper(Method::MamlPlusPlus);
        assert!(p.msl && p.lslr && p.bnrs && p.ca);
        assert_eq!((p.episodes, p.meta_batch, p.k, p.steps), (20_000, 4, 5, 3));
        assert_eq!((p.alpha, p.beta, p.beta_min), (0.4, 1e-3, 1e-5));
        assert_eq!((p.msl_fraction, p.first_order_fraction), (0.99, 0.3));
        let a = TrainConfig::paper(Method::AnilPlusPlus);
        assert!(a.adapts("head.weight") && !a.adapts("layer1.0.conv1.weight"));
        assert!(p.adapts("layer1.0.conv1.weight"));
    }
}
