//! Training and evaluation on the tiny synthetic fixture: each MAML++ switch does what it
//! should, checkpoints round-trip, the NaN guard, and the evaluation protocol's draws,
//! weighting and seeds.

use furrow::learn::cosine_lr;
use furrow::train::adapt::{adapt, batch_tensors, Adaptation, Measured};
use furrow::train::config::{Method, Preset, TrainConfig};
use furrow::train::data::{load, Need, RunData};
use furrow::train::eval::{evaluate, EvalOptions};
use furrow::train::run::{msl_at, train, MetricsRow, Observer, Quiet, RunFiles};
use furrow::train::RunState;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data-fixtures/data/synth-tiny")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn smoke(method: Method) -> TrainConfig {
    let mut c = TrainConfig::preset(Preset::Smoke, method);
    c.split = "Early".into();
    c
}

fn data(c: &TrainConfig, need: Need) -> RunData {
    load(&fixture(), c, need, &|_, _| {}).unwrap()
}

/// Collects the metrics rows.
#[derive(Default)]
struct Rows(Vec<MetricsRow>);

impl Observer for Rows {
    fn progress(&mut self, _: f64, _: usize, _: f64, _: Option<f64>) {}
    fn row(&mut self, r: &MetricsRow) {
        self.0.push(r.clone());
    }
    fn note(&mut self, _: &str) {}
}

fn run(c: &TrainConfig, name: &str) -> (RunState, Vec<MetricsRow>, PathBuf) {
    let d = data(c, Need::Train);
    let mut st = RunState::new(c).unwrap();
    let dir = tmp(name);
    let mut rows = Rows::default();
    train(&mut st, &d, &RunFiles { dir: dir.clone() }, &mut rows).unwrap();
    (st, rows.0, dir)
}

#[test]
fn msl_weights_by_episode_and_off() {
    let mut c = smoke(Method::MamlPlusPlus);
    c.episodes = 100;
    c.steps = 3;
    let st = RunState::new(&c).unwrap();
    let w0 = msl_at(&st, 0);
    assert!(w0.iter().all(|w| (w - 1.0 / 3.0).abs() < 1e-12), "{w0:?}");
    let w50 = msl_at(&st, 50);
    assert!(w50[0] < w0[0] && w50[2] > w0[2], "{w50:?}");
    assert_eq!(
        msl_at(&st, 99),
        vec![0.0, 0.0, 1.0],
        "after 0.99 of the episodes"
    );
    c.msl = false;
    let st = RunState::new(&c).unwrap();
    assert_eq!(msl_at(&st, 0), vec![0.0, 0.0, 1.0]);
}

#[test]
fn da_order_ca_lr_lslr_and_bnrs_follow_the_recipe() {
    let mut c = smoke(Method::MamlPlusPlus);
    c.episodes = 4;
    c.first_order_fraction = 0.5;
    c.val_every = 2;
    let st0 = RunState::new(&c).unwrap();
    let (st, rows, dir) = run(&c, "switches");
    // DA: first order for the first half, second order after.
    let orders: Vec<u8> = rows.iter().map(|r| r.order).collect();
    assert_eq!(orders, vec![1, 1, 2, 2]);
    // CA: the outer rate follows the cosine schedule by episode.
    for (e, r) in rows.iter().enumerate() {
        let want = cosine_lr(c.beta, c.beta_min, e, c.episodes);
        assert!(
            (r.outer_lr - want).abs() < 1e-15,
            "episode {e}: {}",
            r.outer_lr
        );
    }
    assert!(rows[3].outer_lr < rows[0].outer_lr);
    // Validation where asked, and the metrics file has a row per episode.
    assert!(rows[1].val_loss.is_some() && rows[0].val_loss.is_none());
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 4);
    // LSLR: the rates moved, and are saved and read back exactly.
    let moved = st
        .lrs
        .iter()
        .any(|(n, t)| t.to_vec() != st0.lrs[n].to_vec());
    assert!(moved, "no learned rate moved");
    let back = RunState::load(&dir.join("last.safetensors")).unwrap();
    for (n, t) in &st.lrs {
        assert_eq!(t.to_vec(), back.lrs[n].to_vec(), "{n}");
    }
    assert_eq!(back.done, 4);
    assert_eq!(back.config, c);
    // BNRS: one set of statistics per step, each moved by its own step's support passes.
    assert_eq!(st.step_bn.len(), c.steps);
    let layer = "layer1.0.bn1";
    let m0 = &st.step_bn[0].layers[layer].mean;
    let m1 = &st.step_bn[1].layers[layer].mean;
    assert!(m0 != &st0.step_bn[0].layers[layer].mean && m0 != m1);
    for (a, b) in st.step_bn.iter().zip(&back.step_bn) {
        assert_eq!(a.layers[layer].var, b.layers[layer].var);
    }
    // ... and used at test time (test_bn = running): other per-step statistics, another
    // adapted model.
    let mut st = st;
    st.config.test_bn = furrow::train::config::TestBn::Running;
    let d = data(&c, Need::Test);
    let refs = d.index.refs_of(&d.test_days[..1]);
    let (x, t) = batch_tensors(&d.cache, &refs[..2], c.sigma).unwrap();
    let a = adapt(&st, Adaptation::Learned, &x, &t).unwrap();
    let mut other = st.clone();
    for v in other.step_bn[0]
        .layers
        .get_mut(layer)
        .unwrap()
        .var
        .iter_mut()
    {
        *v *= 4.0;
    }
    let b = adapt(&other, Adaptation::Learned, &x, &t).unwrap();
    let w = "head.weight";
    assert_ne!(
        a.params.get(w).unwrap().to_vec(),
        b.params.get(w).unwrap().to_vec()
    );
}

#[test]
fn switches_off_keep_rates_fixed_and_constant_lr() {
    let mut c = smoke(Method::MamlPlusPlus);
    c.episodes = 2;
    c.lslr = false;
    c.ca = false;
    c.bnrs = false;
    c.val_every = 2;
    let (st, rows, _) = run(&c, "off");
    assert!(st
        .lrs
        .values()
        .all(|t| t.to_vec().iter().all(|&v| v == c.alpha as f32)));
    assert!(rows.iter().all(|r| r.outer_lr == c.beta));
    assert!(st.step_bn.is_empty());
    // Without BNRS the model's own statistics are what the passes update.
    let fresh = RunState::new(&c).unwrap();
    assert_ne!(
        st.bn.layers["bn1"].mean, fresh.bn.layers["bn1"].mean,
        "the model's statistics did not move"
    );
}

#[test]
fn anil_adapts_only_the_head() {
    let mut c = smoke(Method::AnilPlusPlus);
    c.episodes = 2;
    c.val_every = 2;
    let (st, _, _) = run(&c, "anil");
    assert!(st.lrs.keys().all(|n| n.starts_with("head.")));
    assert_eq!(st.lrs.len(), 2);
    let d = data(&c, Need::Test);
    let refs = d.index.refs_of(&d.test_days[..1]);
    let (x, t) = batch_tensors(&d.cache, &refs[..2], c.sigma).unwrap();
    let a = adapt(&st, Adaptation::Learned, &x, &t).unwrap();
    // head.bias's gradient is zero up to rounding (a per-channel shift does not change a
    // softmax), so whether it moves by a rounding error is not asserted.
    for (n, p) in &st.params.tensors {
        if n == "head.bias" {
            continue;
        }
        let same = a.params.get(n).unwrap().to_vec() == p.to_vec();
        assert_eq!(same, n != "head.weight", "{n}");
    }
}

#[test]
fn non_maml_trains_by_epochs_and_fine_tunes_with_sgd() {
    let c = smoke(Method::NonMaml);
    let (st, rows, dir) = run(&c, "nonmaml");
    assert_eq!(rows.len(), c.epochs);
    assert!(rows.iter().all(|r| r.val_metric.is_some() && r.order == 0));
    assert!(st.lrs.is_empty() && st.step_bn.is_empty());
    assert!(dir.join("best.safetensors").is_file());
    let d = data(&c, Need::Test);
    let refs = d.index.refs_of(&d.test_days[..1]);
    let (x, t) = batch_tensors(&d.cache, &refs[..2], c.sigma).unwrap();
    let none = adapt(&st, Adaptation::None, &x, &t).unwrap();
    let sgd = adapt(&st, Adaptation::Sgd { lr: 0.1, steps: 2 }, &x, &t).unwrap();
    let w = "layer1.0.conv1.weight";
    assert_eq!(
        none.params.get(w).unwrap().to_vec(),
        st.params.get(w).unwrap().to_vec()
    );
    assert_ne!(
        sgd.params.get(w).unwrap().to_vec(),
        st.params.get(w).unwrap().to_vec()
    );
    // A meta-learner's inner loop needs rates a non-MAML checkpoint does not have.
    assert!(adapt(&st, Adaptation::Learned, &x, &t).is_err());
}

#[test]
fn nan_guard_names_the_episode_and_inner_step_and_keeps_the_last_good_checkpoint() {
    let mut c = smoke(Method::MamlPlusPlus);
    c.episodes = 4;
    c.val_every = 4;
    c.ca = false;
    c.msl = false;
    let d = data(&c, Need::Train);
    let mut st = RunState::new(&c).unwrap();
    // Finite weights whose logits overflow f32: the first support loss is not finite.
    let w = st.params.get("head.weight").unwrap();
    let huge = furrow::Tensor::from_vec(vec![3e38f32; w.numel()], w.shape()).unwrap();
    st.params.insert("head.weight", huge);
    let dir = tmp("nan");
    let e = train(&mut st, &d, &RunFiles { dir: dir.clone() }, &mut Quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("episode 0") && e.contains("inner step 0"), "{e}");
    assert!(e.contains("last good checkpoint"), "{e}");
    let back = RunState::load(&dir.join("last.safetensors")).unwrap();
    assert_eq!(back.done, 0);
    back.check_finite().unwrap();
}

#[test]
fn protocol_draws_are_seeded_days_weighted_and_seeds_counted() {
    let mut c = smoke(Method::MamlPlusPlus);
    c.episodes = 1;
    c.val_every = 1;
    let (st, _, _) = run(&c, "protocol");
    let d = data(&c, Need::Test);
    let opts = EvalOptions {
        seeds: 3,
        k: 2,
        seed: 0,
    };
    let rows = evaluate(&st, &d, &opts, &mut |_, _| {}).unwrap();
    assert_eq!(rows.len(), 1);
    let r = &rows[0];
    assert_eq!(r.label, "MAML++");
    assert_eq!(r.days.len(), 3 * d.test_days.len());
    assert_eq!(r.per_seed.len(), 3, "early, late, very late");
    assert!(r.per_seed.iter().all(|(_, v)| v.len() == 3));
    // Each day measures its images less the k support ones.
    assert!(r.days.iter().all(|x| x.measured.images == 3 - 2));
    // A season's per-seed value is its days' metric sums over their image counts.
    for (season, v) in &r.per_seed {
        for (s, val) in v.iter().enumerate() {
            let mut m = Measured::default();
            for x in r.days.iter().filter(|x| x.season == *season && x.seed == s) {
                m.add(&x.measured);
            }
            assert_eq!(m.metric(), *val);
        }
    }
    // Same options, same numbers; the draws depend on the seed.
    let again = evaluate(&st, &d, &opts, &mut |_, _| {}).unwrap();
    assert_eq!(
        format!("{:?}", again[0].per_seed),
        format!("{:?}", r.per_seed)
    );
    // Non-MAML: without fine-tuning and at each rate.
    let n = smoke(Method::NonMaml);
    let (sn, _, _) = run(&n, "protocol-nonmaml");
    let rows = evaluate(&sn, &d, &opts, &mut |_, _| {}).unwrap();
    let labels: Vec<&str> = rows.iter().map(|r| r.label.as_str()).collect();
    assert_eq!(
        labels,
        [
            "Non-MAML w/o finetune",
            "Non-MAML @ lr=0.1",
            "Non-MAML @ lr=0.4"
        ]
    );
}

#[test]
fn bad_recipes_and_data_are_clear_errors() {
    let mut c = smoke(Method::MamlPlusPlus);
    c.k = 5;
    let e = load(&fixture(), &c, Need::Train, &|_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("has 3 images") && e.contains("k = 5"), "{e}");
    let mut c = smoke(Method::MamlPlusPlus);
    c.split = "Winter".into();
    let e = load(&fixture(), &c, Need::Train, &|_, _| {})
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("unknown split `Winter`"), "{e}");
    assert!(Method::parse("reptile").is_err());
    assert!(Preset::parse("huge").is_err());
    let e = load(
        Path::new("/nonexistent/furrow"),
        &smoke(Method::Maml),
        Need::Train,
        &|_, _| {},
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("/nonexistent/furrow") && e.contains("furrow inspect"),
        "{e}"
    );
}

#[test]
fn a_split_without_validation_days_is_refused() {
    // The bag fixture has early, late and very-late training or test days, no validation day.
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("data-fixtures/data/bag");
    let e = match load(&bag, &smoke(Method::MamlPlusPlus), Need::Train, &|_, _| {}) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted a split without validation days"),
    };
    assert!(e.contains("no validation days"), "{e}");
}
