//! `furrow train` and `furrow eval` under `mpirun -n 2` (loopback, the `mpi` feature): the
//! weights equal one process's within float32 summation-order rounding (MAML++ second order,
//! non-MAML), eval.json equals one process's, and a rank that hangs or dies stops the job with
//! a message, after which the run resumes from its last checkpoint (with another rank count).
//!
//! Every process runs with one rayon thread, so the only difference between the runs is where
//! the sums over tasks (or batch shares) happen.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-mpi-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn fixture() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data-fixtures/data/synth-tiny")
        .display()
        .to_string()
}

fn env(c: &mut Command) -> &mut Command {
    c.env("RAYON_NUM_THREADS", "1")
        .env("FURROW_PLAIN_PROGRESS", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env_remove("FURROW_MPI_FAULT")
}

/// furrow alone.
fn one(args: &[&str]) -> Output {
    env(&mut Command::new(env!("CARGO_BIN_EXE_furrow")))
        .args(args)
        .output()
        .expect("run furrow")
}

/// furrow on `n` ranks of mpirun (Open MPI's needs --oversubscribe on a 2-core machine).
fn ranks(n: usize, args: &[&str], fault: Option<&str>) -> Output {
    let version = Command::new("mpirun").arg("--version").output();
    let version = version.expect("mpirun not found: install an MPI (docs/distributed.md)");
    let mut c = Command::new("mpirun");
    if String::from_utf8_lossy(&version.stdout).contains("Open MPI") {
        c.arg("--oversubscribe");
    }
    c.args(["-n", &n.to_string(), env!("CARGO_BIN_EXE_furrow")])
        .args(args);
    env(&mut c);
    if let Some(f) = fault {
        c.env("FURROW_MPI_FAULT", f);
    }
    c.output().expect("run mpirun")
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    String::from_utf8_lossy(&o.stdout).into_owned() + &err
}

/// The f32 tensors of a checkpoint, by name.
fn tensors(p: &Path) -> Vec<(String, Vec<f32>)> {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut v: Vec<(String, Vec<f32>)> = st
        .tensors()
        .into_iter()
        .filter(|(_, t)| t.dtype() == safetensors::Dtype::F32)
        .map(|(n, t)| {
            let f = t
                .data()
                .chunks(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (n, f)
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The largest |a - b| over the tensors whose name passes `select`, with its tensor's name;
/// the two files must hold the same tensors.
fn max_diff(a: &Path, b: &Path, select: impl Fn(&str) -> bool) -> (f32, String) {
    let (ta, tb) = (tensors(a), tensors(b));
    let names = |t: &[(String, Vec<f32>)]| t.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(
        names(&ta),
        names(&tb),
        "{} and {}",
        a.display(),
        b.display()
    );
    let mut worst = (0.0f32, String::new());
    for ((n, x), (_, y)) in ta.iter().zip(&tb) {
        if !select(n) {
            continue;
        }
        assert_eq!(x.len(), y.len(), "{n}");
        for (p, q) in x.iter().zip(y) {
            assert!(p.is_finite() && q.is_finite(), "{n}: {p} {q}");
            if (p - q).abs() > worst.0 {
                worst = ((p - q).abs(), n.clone());
            }
        }
    }
    worst
}

/// The training-loss column of metrics.csv.
fn losses(dir: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().parse().unwrap())
        .collect()
}

fn maml_args<'a>(out: &'a str, data: &'a str, episodes: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--method",
        "maml++",
        "--preset",
        "smoke",
        "--split",
        "early",
        "--data",
        data,
        "--out",
        out,
        "--episodes",
        episodes,
        "--val-every",
        "2",
        // Four tasks: each rank sums two, so the order of the float32 sums differs.
        "--meta-batch",
        "4",
        // Second order in every episode.
        "--first-order-fraction",
        "0",
    ]
}

/// After one Adam step: the step is lr g / (|g| + eps) per weight, so a weight moves by the
/// same amount whatever float32 rounding does to its gradient, except where the gradient is
/// itself within rounding of zero; the bound is 1% of the rate (1e-3). Measured: 2.9e-6.
const WEIGHT_TOL: f32 = 1e-5;
/// Adam's moments are the gradient (0.1 g) and its square: the meta-gradient summed in
/// another order, relative to each tensor's largest value (float32's epsilon is 1.2e-7, four
/// tasks' terms that partly cancel). Measured: 6.9e-7.
const MOMENT_TOL: f32 = 1e-5;

/// The largest |a - b| of each tensor over the tensor's largest |a|, worst first.
fn max_rel_diff(a: &Path, b: &Path, select: impl Fn(&str) -> bool) -> (f32, String) {
    let (ta, tb) = (tensors(a), tensors(b));
    let mut worst = (0.0f32, String::new());
    for ((n, x), (m, y)) in ta.iter().zip(&tb) {
        assert_eq!(n, m);
        if !select(n) {
            continue;
        }
        let scale = x.iter().fold(0.0f32, |s, v| s.max(v.abs())).max(1e-30);
        let d = x
            .iter()
            .zip(y)
            .fold(0.0f32, |s, (p, q)| s.max((p - q).abs()));
        if d / scale > worst.0 {
            worst = (d / scale, n.clone());
        }
    }
    worst
}

#[test]
fn maml_plus_plus_on_two_ranks_gives_the_weights_of_one_process() {
    let data = fixture();
    let (a, b) = (tmp("maml-one"), tmp("maml-two"));
    let (sa, sb) = (a.display().to_string(), b.display().to_string());
    ok(&one(&maml_args(&sa, &data, "1")));
    let log = ok(&ranks(2, &maml_args(&sb, &data, "1"), None));
    assert!(
        log.contains("2 MPI ranks: task i of each meta-batch of 4 on rank i mod 2"),
        "{log}"
    );
    let (la, lb) = (a.join("last.safetensors"), b.join("last.safetensors"));
    let (w, name) = max_diff(&la, &lb, |n| !n.starts_with("learner.adam"));
    eprintln!("MAML++, one episode: weights, BN and BNRS statistics, learned rates: max |one process - two ranks| = {w:e} ({name})");
    assert!(w <= WEIGHT_TOL, "max difference {w} in {name}");
    let (m, name) = max_rel_diff(&la, &lb, |n| n.starts_with("learner.adam"));
    eprintln!("MAML++, one episode: Adam moments (the meta-gradient): max relative difference {m:e} ({name})");
    assert!(m <= MOMENT_TOL, "relative difference {m} in {name}");
    assert!(max_diff(&la, &lb, |n| n.starts_with("learner.lslr.")).0 <= WEIGHT_TOL);
    for (x, y) in losses(&a).iter().zip(losses(&b)) {
        assert!((x - y).abs() <= 1e-6 * x.abs(), "loss {x} against {y}");
    }
    // Rank 0 alone wrote the run folder: the same files as one process.
    for f in [
        "config.txt",
        "metrics.csv",
        "best.safetensors",
        "curves.png",
    ] {
        assert!(b.join(f).is_file(), "{f} missing");
    }
    assert_eq!(
        std::fs::read_to_string(a.join("config.txt")).unwrap(),
        std::fs::read_to_string(b.join("config.txt")).unwrap()
    );

    // eval under mpirun: the days and seeds split over the ranks, the same eval.json.
    let d = data.as_str();
    let ea = ["eval", &sa, "--data", d, "--seeds", "2", "--out"];
    let (oa, ob) = (tmp("eval-one"), tmp("eval-two"));
    ok(&one(&[&ea[..], &[oa.to_str().unwrap()]].concat()));
    ok(&ranks(
        2,
        &[&ea[..], &[ob.to_str().unwrap()]].concat(),
        None,
    ));
    let rows = |p: &Path| -> serde_json::Value {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p.join("eval.json")).unwrap()).unwrap();
        v["rows"].clone()
    };
    let (ra, rb) = (rows(&oa), rows(&ob));
    assert!(!ra.as_array().unwrap().is_empty());
    // Each item is computed as one process computes it and gathered exactly: equal values.
    assert_eq!(ra, rb);

    // Over more episodes this second-order recipe amplifies any float32 difference, the thread
    // count of one process included: reported, for docs/distributed.md.
    let (c, t2, r2) = (tmp("maml-one-4"), tmp("maml-threads-4"), tmp("maml-two-4"));
    ok(&one(&maml_args(c.to_str().unwrap(), &data, "4")));
    ok(&env(&mut Command::new(env!("CARGO_BIN_EXE_furrow")))
        .env("RAYON_NUM_THREADS", "2")
        .args(maml_args(t2.to_str().unwrap(), &data, "4"))
        .output()
        .unwrap());
    ok(&ranks(
        2,
        &maml_args(r2.to_str().unwrap(), &data, "4"),
        None,
    ));
    let last = |d: &Path| d.join("last.safetensors");
    let weights = |n: &str| !n.starts_with("learner.") && !n.contains("running_");
    eprintln!(
        "MAML++, four episodes: max weight difference, one process at 1 against 2 threads {:e}, \
         against 2 ranks {:e}",
        max_diff(&last(&c), &last(&t2), weights).0,
        max_diff(&last(&c), &last(&r2), weights).0
    );
}

#[test]
fn non_maml_on_two_ranks_gives_the_weights_of_one_process_with_two_batch_shares() {
    let data = fixture();
    let args = |out: &str| -> Vec<String> {
        [
            "train", "--method", "non-maml", "--preset", "smoke", "--split", "early", "--data",
            &data, "--epochs", "3", "--out", out,
        ]
        .map(String::from)
        .to_vec()
    };
    let s = |v: &[String]| {
        v.iter()
            .map(String::as_str)
            .collect::<Vec<_>>()
            .join("\u{1}")
    };
    let run_one = |out: &Path, extra: &[&str]| {
        let mut a = args(out.to_str().unwrap());
        a.extend(extra.iter().map(|x| x.to_string()));
        ok(&one(&s(&a).split('\u{1}').collect::<Vec<_>>()));
    };
    let (whole, shares, two) = (tmp("nm-whole"), tmp("nm-shares"), tmp("nm-two"));
    run_one(&whole, &[]);
    run_one(&shares, &["--batch-shares", "2"]);
    let a = args(two.to_str().unwrap());
    ok(&ranks(2, &s(&a).split('\u{1}').collect::<Vec<_>>(), None));
    let last = |d: &Path| d.join("last.safetensors");
    // With two shares of each batch (batch norm over each share, as each rank normalises its
    // own), one process and two ranks differ by the order of one float32 sum of two terms
    // (exact) and the per-share BN running statistics (folded in the same order): equal to
    // rounding.
    let (w, name) = max_diff(&last(&shares), &last(&two), |_| true);
    eprintln!("non-MAML, 2 shares in one process against 2 ranks: max difference {w:e} ({name})");
    assert!(w <= 1e-6, "max difference {w} in {name}");
    // Against whole batches the shares' batch statistics differ: a real difference, reported.
    let (w, name) = max_diff(&last(&whole), &last(&two), |n| !n.starts_with("learner."));
    eprintln!("non-MAML, whole batches against 2 ranks: max difference {w:e} ({name})");
    assert!(
        w > 1e-6,
        "batch norm over shares should differ from whole batches"
    );
}

#[test]
fn a_hung_or_dead_rank_stops_the_job_and_the_run_resumes_from_its_last_checkpoint() {
    let data = fixture();
    let (straight, hung, dead) = (tmp("straight"), tmp("hung"), tmp("dead"));
    let s = |p: &Path| p.display().to_string();
    ok(&ranks(2, &maml_args(&s(&straight), &data, "4"), None));
    // Collectives per episode: the gradient sum, the loss sum, the BN statistics; a validation
    // adds one. Episodes 1-2 and the validation after 2 are collectives 1-7 (the checkpoint of
    // episode 2 is written), so collective 9 is inside episode 3.
    let hung_s = s(&hung);
    let mut args = maml_args(&hung_s, &data, "4");
    args.extend(["--mpi-timeout", "3"]);
    let t = Instant::now();
    let o = ranks(2, &args, Some("1:9:hang"));
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{err}");
    assert!(t.elapsed() < Duration::from_secs(60), "{:?}", t.elapsed());
    assert!(
        err.contains("rank 0 of 2: error: the meta-gradient sum of episode 3 waited"),
        "{err}"
    );
    assert!(
        err.contains("(--mpi-timeout 3): a rank died or hangs"),
        "{err}"
    );
    assert!(err.contains("--resume RUN"), "{err}");
    // The run folder holds the checkpoint of episode 2 and its two rows.
    let done = |d: &Path| {
        let ck = std::fs::read(d.join("last.safetensors")).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&ck).unwrap();
        meta.metadata().as_ref().unwrap()["done"].clone()
    };
    assert_eq!(done(&hung), "2");
    assert_eq!(losses(&hung), losses(&straight)[..2]);
    // It resumes on one process, to the end.
    ok(&one(&["train", "--resume", &s(&hung), "--data", &data]));
    assert_eq!(done(&hung), "4");
    assert_eq!(losses(&hung).len(), 4);
    assert_eq!(losses(&hung)[..2], losses(&straight)[..2]);

    // A rank that exits: the job stops at once (no timeout); it resumes on two ranks, where
    // it computes what the uninterrupted run computed, bit for bit.
    let t = Instant::now();
    let o = ranks(2, &maml_args(&s(&dead), &data, "4"), Some("1:9:exit"));
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{err}");
    assert!(t.elapsed() < Duration::from_secs(30), "{:?}", t.elapsed());
    assert!(err.contains("FURROW_MPI_FAULT: exiting"), "{err}");
    assert_eq!(done(&dead), "2");
    ok(&ranks(
        2,
        &["train", "--resume", &s(&dead), "--data", &data],
        None,
    ));
    assert_eq!(
        tensors(&dead.join("last.safetensors")),
        tensors(&straight.join("last.safetensors"))
    );
}
