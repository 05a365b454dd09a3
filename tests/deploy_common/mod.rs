//! Shared by tests/deploy.rs, tests/cli_predict.rs and capi/tests: a fixture checkpoint (the
//! smoke preset's MAML++ trained on the tiny synthetic dataset, once per test process) and
//! labels folders made from the fixture's v2 annotations.
#![allow(dead_code)]

use furrow::train::config::{Method, Preset, TrainConfig};
use furrow::train::data::{load, Need};
use furrow::train::run::{train, Quiet, RunFiles};
use furrow::train::RunState;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The tiny synthetic dataset (320x224 images, 3 per test day).
pub fn synth_tiny() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data-fixtures/data/synth-tiny")
        .canonicalize()
        .or_else(|_| {
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../data-fixtures/data/synth-tiny")
                .canonicalize()
        })
        .expect("data-fixtures/data/synth-tiny")
}

/// A fresh scratch directory.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-deploy-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The smoke preset's recipe for `method` (64x64 input, width 4, k 2, N 2).
pub fn smoke(method: Method) -> TrainConfig {
    let mut c = TrainConfig::preset(Preset::Smoke, method);
    c.split = "Early".into();
    c
}

/// Trains `c` on the tiny dataset into `dir`; returns `dir/last.safetensors`.
pub fn train_fixture(c: &TrainConfig, dir: &Path) -> PathBuf {
    let d = load(&synth_tiny(), c, Need::Train, &|_, _| {}).unwrap();
    let mut st = RunState::new(c).unwrap();
    train(
        &mut st,
        &d,
        &RunFiles {
            dir: dir.to_path_buf(),
        },
        &mut Quiet,
    )
    .unwrap();
    dir.join("last.safetensors")
}

/// A plain weights file (what `furrow init` writes: weights, no recipe) in `dir`.
pub fn weights_file(dir: &Path) -> PathBuf {
    let net = furrow::model::KeypointNet::new(4);
    let (params, bn) = net.init::<f32>(0);
    let w = dir.join("weights.safetensors");
    let (extra, meta) = (Default::default(), Default::default());
    furrow::io::weights::save_checkpoint(&w, &net, &params, &bn, &extra, &meta).unwrap();
    w
}

/// The MAML++ fixture checkpoint, trained once per test process.
pub fn maml_checkpoint() -> PathBuf {
    static CK: OnceLock<PathBuf> = OnceLock::new();
    CK.get_or_init(|| train_fixture(&smoke(Method::MamlPlusPlus), &scratch("fixture-mamlpp")))
        .clone()
}

/// One row of the fixture's test annotations: image file, VP, left and right bottom intercepts
/// (in 320x224 pixels).
pub struct Row {
    pub image: PathBuf,
    pub name: String,
    pub vp: (f32, f32),
    pub ll: (f32, f32),
    pub lr: (f32, f32),
}

/// The annotated test images of `day` (e.g. `verylate-test-00`).
pub fn day_rows(day: &str) -> Vec<Row> {
    let root = synth_tiny();
    let text = std::fs::read_to_string(root.join("test/v2_annotations_test.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (ci, cc) = (col("image_name"), col("collection_name"));
    let num = |f: &[&str], n: &str| f[col(n)].parse::<f32>().unwrap();
    lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[cc] == day)
        .map(|f| Row {
            image: root.join("test").join(day).join(f[ci]),
            name: f[ci].to_string(),
            vp: (num(&f, "X_VAN_Cords"), num(&f, "Y_VAN_Cords")),
            ll: (num(&f, "Xlbottom_intercept"), num(&f, "Ylbottom_intercept")),
            lr: (num(&f, "Xrbottom_intercept"), num(&f, "Yrbottom_intercept")),
        })
        .collect()
}

/// A labels folder: the images of `rows` copied in, and a labels.csv in the documented format
/// (with the 320x224 size the points refer to).
pub fn labels_dir(rows: &[Row], dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let mut s = String::from("image_name,vp,ll,lr,image_width,image_height\n");
    for r in rows {
        std::fs::copy(&r.image, dir.join(&r.name)).unwrap();
        s.push_str(&format!(
            "{},\"({}, {})\",\"({}, {})\",\"({}, {})\",320,224\n",
            r.name, r.vp.0, r.vp.1, r.ll.0, r.ll.1, r.lr.0, r.lr.1
        ));
    }
    std::fs::write(dir.join("labels.csv"), s).unwrap();
    dir.to_path_buf()
}
