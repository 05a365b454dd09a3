//! Issue 32 through the command line: no command replaces what furrow did not make (and
//! `--force` replaces only what it did, never a FIFO or a symlink), every numeric flag is
//! range-checked with a message naming it, a request too large for the machine is refused with
//! the figure, and the filesystem messages say which case it is. Each case asserts the exit
//! status, the message and that nothing existing was changed.

use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::SystemTime;

fn furrow_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_furrow"));
    c.args(args).env("RAYON_NUM_THREADS", "2");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run furrow")
}

fn furrow(args: &[&str]) -> Output {
    furrow_env(args, &[])
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-bad-input-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data-fixtures/data/synth-tiny")
}

/// The exit status is `code` and stderr holds every one of `want`; no panic. Returns stderr.
fn fails_with(o: &Output, code: i32, want: &[&str]) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(code), "stderr: {err}");
    for w in want {
        assert!(err.contains(w), "`{w}` not in: {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
    err
}

fn ok(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    String::from_utf8_lossy(&o.stdout).into_owned() + &err
}

/// Every entry under `dir` with its type, size, mode, modification time and bytes (files).
type Snapshot = BTreeMap<PathBuf, (String, u32, Option<SystemTime>, Vec<u8>)>;

fn snapshot(dir: &Path) -> Snapshot {
    let mut m = BTreeMap::new();
    fn walk(root: &Path, d: &Path, m: &mut Snapshot) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            let md = std::fs::symlink_metadata(&p).unwrap();
            let ft = md.file_type();
            let bytes = if ft.is_file() {
                std::fs::read(&p).unwrap()
            } else {
                vec![]
            };
            let kind = format!("{ft:?}");
            m.insert(
                p.strip_prefix(root).unwrap().to_path_buf(),
                (kind, md.permissions().mode(), md.modified().ok(), bytes),
            );
            if ft.is_dir() {
                walk(root, &p, m);
            }
        }
    }
    walk(dir, dir, &mut m);
    m
}

fn jpgs(dir: &Path) -> usize {
    snapshot(dir)
        .keys()
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .count()
}

fn synth_args<'a>(out: &'a str, per_day: &'a str) -> Vec<&'a str> {
    vec![
        "synth",
        "--tiny",
        "--size",
        "64x48",
        "--images-per-day",
        per_day,
        "--out",
        out,
    ]
}

// ---- item 2: nothing replaced that furrow did not make ----

#[test]
fn synth_refuses_a_folder_furrow_did_not_write_with_or_without_force() {
    let d = scratch("synth-foreign");
    std::fs::write(d.join("dataset_info.csv"), "my own manifest\n").unwrap();
    std::fs::write(d.join("notes.txt"), "keep me").unwrap();
    let before = snapshot(&d);
    let e = fails_with(
        &furrow(&synth_args(s(&d), "2")),
        1,
        &["--out", "not empty", "furrow did not write it"],
    );
    assert!(e.contains(".furrow-dataset"), "{e}");
    let mut a = synth_args(s(&d), "2");
    a.push("--force");
    fails_with(
        &furrow(&a),
        1,
        &[
            "--force replaces only a folder furrow wrote",
            "nothing was changed",
        ],
    );
    assert_eq!(before, snapshot(&d));
}

#[test]
fn synth_over_its_own_dataset_needs_force_then_leaves_no_orphans() {
    let d = scratch("synth-own");
    let out = d.join("ds");
    ok(&furrow(&synth_args(s(&out), "3")));
    assert_eq!(jpgs(&out), 33);
    // A user's file beside furrow's.
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let before = snapshot(&out);
    fails_with(
        &furrow(&synth_args(s(&out), "2")),
        1,
        &["holds an earlier dataset", "--force"],
    );
    assert_eq!(before, snapshot(&out), "a refused synth changed the folder");
    let mut a = synth_args(s(&out), "2");
    a.push("--force");
    let text = ok(&furrow(&a));
    assert!(
        text.contains("notes.txt"),
        "the kept file is reported: {text}"
    );
    // The smaller set replaced the larger one whole: no old image is left behind.
    assert_eq!(jpgs(&out), 22);
    assert_eq!(std::fs::read(out.join("notes.txt")).unwrap(), b"mine");
    let idx = furrow::data::DatasetIndex::open(&out, &Default::default()).unwrap();
    assert_eq!(idx.num_images(), 22);
}

#[test]
fn init_refuses_an_existing_file_and_force_replaces_only_a_writable_furrow_checkpoint() {
    let d = scratch("init");
    let user = d.join("user.safetensors");
    std::fs::write(&user, b"someone else's file").unwrap();
    let before = snapshot(&d);
    let u = s(&user);
    fails_with(
        &furrow(&["init", "--width", "2", "--out", u]),
        1,
        &["--out", "user.safetensors", "furrow did not write it"],
    );
    fails_with(
        &furrow(&["init", "--width", "2", "--out", u, "--force"]),
        1,
        &["replaces only files furrow wrote"],
    );
    assert_eq!(before, snapshot(&d));

    // furrow's own checkpoint: refused without --force, replaced with it, mode kept.
    let own = d.join("own.safetensors");
    ok(&furrow(&[
        "init",
        "--width",
        "2",
        "--seed",
        "1",
        "--out",
        s(&own),
    ]));
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o640)).unwrap();
    let first = std::fs::read(&own).unwrap();
    fails_with(
        &furrow(&["init", "--width", "2", "--seed", "2", "--out", s(&own)]),
        1,
        &["exists (furrow wrote it); --force replaces it"],
    );
    assert_eq!(first, std::fs::read(&own).unwrap());
    ok(&furrow(&[
        "init",
        "--width",
        "2",
        "--seed",
        "2",
        "--out",
        s(&own),
        "--force",
    ]));
    assert_ne!(first, std::fs::read(&own).unwrap());
    let mode = std::fs::metadata(&own).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o640, "the replaced file's mode changed");

    // A read-only furrow checkpoint is not replaced, even with --force.
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o444)).unwrap();
    let snap = snapshot(&d);
    fails_with(
        &furrow(&["init", "--width", "2", "--out", s(&own), "--force"]),
        1,
        &["read-only"],
    );
    assert_eq!(snap, snapshot(&d));
    // A missing folder is named.
    fails_with(
        &furrow(&[
            "init",
            "--width",
            "2",
            "--out",
            s(&d.join("no/such/x.safetensors")),
        ]),
        1,
        &["does not exist"],
    );
}

/// Root may write anywhere, so instead of a real device (issue 32 replaced `/dev/full`) this
/// uses a FIFO and a symlink in a temporary folder: `--force` follows neither.
#[test]
fn force_never_writes_into_a_fifo_or_through_a_symlink() {
    let d = scratch("fifo");
    let fifo = d.join("pipe.safetensors");
    let st = Command::new("mkfifo").arg(&fifo).status().expect("mkfifo");
    assert!(st.success());
    let target = d.join("target.safetensors");
    ok(&furrow(&["init", "--width", "2", "--out", s(&target)]));
    let link = d.join("link.safetensors");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let before = snapshot(&d);
    // (A FIFO opened for writing would block: the refusal must come without opening it.)
    fails_with(
        &furrow(&["init", "--width", "2", "--out", s(&fifo), "--force"]),
        1,
        &["pipe.safetensors", "a FIFO"],
    );
    fails_with(
        &furrow(&["init", "--width", "2", "--out", s(&link), "--force"]),
        1,
        &["link.safetensors", "a symbolic link"],
    );
    fails_with(
        &furrow(&[
            "inspect",
            s(&fixture()),
            "--load",
            "--cache",
            s(&fifo),
            "--force",
        ]),
        1,
        &["--cache", "a FIFO"],
    );
    assert_eq!(before, snapshot(&d));
    // A run folder given as a symlink is not followed by --force either.
    let run = d.join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join(".furrow-dataset"), "furrow dataset\nx.jpg\n").unwrap();
    std::fs::write(run.join("x.jpg"), "x").unwrap();
    let rlink = d.join("run-link");
    std::os::unix::fs::symlink(&run, &rlink).unwrap();
    let before = snapshot(&d);
    fails_with(
        &furrow(&[&synth_args(s(&rlink), "1")[..], &["--force"]].concat()),
        1,
        &["symbolic link"],
    );
    assert_eq!(before, snapshot(&d));
}

#[test]
fn inspect_cache_never_replaces_a_foreign_file_and_writes_no_600_file() {
    let d = scratch("cache");
    let user = d.join("user.bin");
    std::fs::write(&user, b"precious").unwrap();
    std::fs::set_permissions(&user, std::fs::Permissions::from_mode(0o644)).unwrap();
    let before = snapshot(&d);
    let fx = fixture();
    for force in [false, true] {
        let mut a = vec!["inspect", s(&fx), "--load", "--cache", s(&user)];
        if force {
            a.push("--force");
        }
        fails_with(
            &furrow(&a),
            1,
            &["--cache", "user.bin", "furrow did not write it"],
        );
    }
    assert_eq!(before, snapshot(&d));
    // A new cache file gets the default mode (not 0600), and a second run reuses it.
    let c = d.join("cache.safetensors");
    ok(&furrow(&["inspect", s(&fx), "--load", "--cache", s(&c)]));
    let mode = std::fs::metadata(&c).unwrap().permissions().mode() & 0o777;
    assert_ne!(mode, 0o600, "the cache was written with mode 600");
    let snap = snapshot(&d);
    let text = ok(&furrow(&["inspect", s(&fx), "--load", "--cache", s(&c)]));
    assert!(text.contains("reused"), "{text}");
    assert_eq!(snap, snapshot(&d));
}

#[test]
fn preview_files_are_checked_before_any_work_and_not_replaced() {
    let d = scratch("preview");
    let out = d.join("ds");
    let user = d.join("sheet.png");
    std::fs::write(&user, b"not furrow's").unwrap();
    let before = snapshot(&d);
    for (p, want) in [
        (d.join("sheet"), "no file extension"),
        (d.join("sheet.bmp"), "unknown image extension `.bmp`"),
        (user.clone(), "furrow did not write it"),
    ] {
        let mut a = synth_args(s(&out), "1");
        a.extend(["--preview", s(&p)]);
        let e = fails_with(&furrow(&a), 1, &["--preview", want]);
        assert!(e.contains(p.file_name().unwrap().to_str().unwrap()), "{e}");
        if want.contains("extension") {
            assert!(e.contains(".png"), "the allowed extensions are named: {e}");
        }
        let e2 = fails_with(
            &furrow(&["inspect", s(&fixture()), "--preview", s(&p)]),
            1,
            &["--preview", want],
        );
        assert!(e2.contains("sheet"), "{e2}");
    }
    assert!(
        !out.exists(),
        "synth rendered before refusing its --preview"
    );
    assert_eq!(before, snapshot(&d));
    // furrow's own preview is replaced with --force only.
    let own = d.join("own.png");
    ok(&furrow(&["inspect", s(&fixture()), "--preview", s(&own)]));
    fails_with(
        &furrow(&["inspect", s(&fixture()), "--preview", s(&own)]),
        1,
        &["--force replaces it"],
    );
    ok(&furrow(&[
        "inspect",
        s(&fixture()),
        "--preview",
        s(&own),
        "--force",
    ]));
    assert!(image::open(&own).is_ok());
}

#[test]
fn train_force_refuses_a_folder_that_holds_no_furrow_run() {
    let d = scratch("train");
    let out = d.join("run");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("metrics.csv"), "my metrics").unwrap();
    std::fs::write(out.join("thesis.tex"), "mine").unwrap();
    let before = snapshot(&d);
    let fx = fixture();
    let base = [
        "train",
        "--method",
        "maml++",
        "--preset",
        "smoke",
        "--split",
        "early",
        "--data",
        s(&fx),
        "--out",
        s(&out),
        "--episodes",
        "1",
    ];
    fails_with(&furrow(&base), 1, &["--out", "not empty"]);
    fails_with(
        &furrow(&[&base[..], &["--force"]].concat()),
        1,
        &["furrow did not write it", "nothing was changed"],
    );
    assert_eq!(before, snapshot(&d));
}

// ---- item 5: numeric flags have ranges, and no request allocates without bound ----

/// A clap usage error (exit 2) naming the flag and the range.
fn bad_flag(args: &[&str], flag: &str, range: &str) {
    fails_with(&furrow(args), 2, &[flag, range]);
}

#[test]
fn widths_counts_and_factors_out_of_range_name_the_flag_and_the_range() {
    let d = scratch("flags");
    let out = d.join("x");
    let o = s(&out);
    for w in ["0", "513", "1000000000000"] {
        bad_flag(
            &["init", "--width", w, "--out", o],
            "--width",
            "must be 1 to 512",
        );
        bad_flag(
            &["bench", "forward", "--width", w],
            "--width",
            "must be 1 to 512",
        );
    }
    for n in ["0", "1000000000000"] {
        bad_flag(
            &["synth", "--images-per-day", n, "--out", o],
            "--images-per-day",
            "must be 1 to 100000",
        );
        bad_flag(
            &["synth", "--preview-per-season", n, "--out", o],
            "--preview-per-season",
            "must be 1 to 64",
        );
        bad_flag(
            &["inspect", o, "--preview-per-season", n],
            "--preview-per-season",
            "must be 1 to 64",
        );
    }
    for n in ["0", "5", "4294967295"] {
        bad_flag(
            &["synth", "--supersample", n, "--out", o],
            "--supersample",
            "must be 1 to 4",
        );
    }
    bad_flag(
        &["eval", o, "--data", o, "--seeds", "0"],
        "--seeds",
        "must be 1 to 1000",
    );
    bad_flag(
        &["eval", o, "--data", o, "--k", "0"],
        "--k",
        "must be 1 to 1000",
    );
    bad_flag(
        &["experiment", "--out", o, "--seeds", "0"],
        "--seeds",
        "must be 1 to 1000",
    );
    bad_flag(
        &["demo", "--iterations", "0"],
        "--iterations",
        "must be 1 to 10000000",
    );
    bad_flag(
        &["bench", "maml", "--iters", "0"],
        "--iters",
        "must be 1 to 1000",
    );
    bad_flag(
        &["bench", "maml", "--order", "3"],
        "--order",
        "must be 1 to 2",
    );
    bad_flag(
        &["bench", "maml", "--h", "100"],
        "--h",
        "not a multiple of 32",
    );
    bad_flag(
        &["bench", "kernels", "--min-time", "NaN"],
        "--min-time",
        "must be 0 to 3600",
    );
    bad_flag(
        &["bench", "kernels", "--batch", "0"],
        "--batch",
        "must be 1 to 10000",
    );
    bad_flag(
        &["predict", "--checkpoint", o, o, "--out", o, "--hfov", "180"],
        "--hfov",
        "at most 179.9",
    );
    bad_flag(
        &[
            "predict",
            "--checkpoint",
            o,
            o,
            "--out",
            o,
            "--threads",
            "0",
        ],
        "--threads",
        "must be 1 to 1024",
    );
    fails_with(
        &furrow(&["bench", "forward", "--sizes", "32000x32000"]),
        1,
        &["--sizes", "up to 4096"],
    );
    fails_with(
        &furrow(&["bench", "predict", "--threads", "0,1"]),
        1,
        &["--threads", "must be 1 to 1024"],
    );
    assert!(!out.exists());
}

#[test]
fn training_rates_and_counts_are_checked_before_anything_is_written() {
    let d = scratch("train-flags");
    let out = d.join("run");
    let fx = fixture();
    for (flag, v, want) in [
        ("--lr", "0", "lr (--lr) = 0: must be > 0 and at most 10"),
        ("--lr", "NaN", "lr (--lr) = NaN"),
        ("--alpha=-1", "", "alpha (--alpha) = -1"),
        ("--k", "0", "k (--k) = 0: must be 1 to 1000"),
        (
            "--episodes",
            "0",
            "episodes (--episodes) = 0: must be 1 to 10000000",
        ),
        ("--width", "0", "width (--width) = 0: must be 1 to 512"),
        ("--sigma", "inf", "sigma (--sigma) = inf"),
    ] {
        let mut a = vec![
            "train",
            "--method",
            "maml++",
            "--preset",
            "smoke",
            "--split",
            "early",
            "--data",
            s(&fx),
            "--out",
            s(&out),
            flag,
        ];
        if !v.is_empty() {
            a.push(v);
        }
        fails_with(&furrow(&a), 1, &[want]);
    }
    assert!(!out.exists(), "a refused recipe created its run folder");
}

#[test]
fn a_request_larger_than_the_memory_is_refused_with_the_figure() {
    let d = scratch("memory");
    let ck = d.join("big.safetensors");
    // 1 MiB "available": the paper's width-64 net alone needs about 45 MB.
    let lim = [("FURROW_MEMORY_LIMIT", "1048576")];
    fails_with(
        &furrow_env(&["init", "--width", "64", "--out", s(&ck)], &lim),
        1,
        &[
            "width-64 keypoint net",
            "needs at least",
            "MiB of memory",
            "1.0 MiB is available (FURROW_MEMORY_LIMIT)",
        ],
    );
    assert!(!ck.exists());
    let ds = d.join("ds");
    fails_with(
        &furrow_env(
            &synth_args(s(&ds), "100000"),
            &[("FURROW_MEMORY_LIMIT", "100000000")],
        ),
        1,
        &[
            "rendering 1100000 images",
            "needs at least",
            "available (FURROW_MEMORY_LIMIT)",
        ],
    );
    assert!(!ds.exists());
    // Without a limit set, an absurd forward is refused against the machine's MemAvailable.
    fails_with(
        &furrow(&[
            "bench",
            "forward",
            "--width",
            "512",
            "--sizes",
            "4096x4096",
            "--batches",
            "10000",
        ]),
        1,
        &["needs at least", "TiB of memory", "/proc/meminfo"],
    );
    fails_with(
        &furrow(&[
            "bench", "maml", "--width", "512", "--h", "4096", "--w", "4096", "--k", "1000",
        ]),
        1,
        &["needs at least", "of memory"],
    );
}

// ---- item 6: filesystem messages name the path and the case ----

#[test]
fn dataset_folder_messages_say_which_case_it_is() {
    let d = scratch("fs");
    let missing = d.join("missing");
    fails_with(
        &furrow(&["inspect", s(&missing)]),
        1,
        &["missing", "does not exist"],
    );
    let file = d.join("a-file");
    std::fs::write(&file, "x").unwrap();
    fails_with(
        &furrow(&["inspect", s(&file)]),
        1,
        &["a-file", "not a directory"],
    );
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    fails_with(
        &furrow(&["inspect", s(&empty)]),
        1,
        &["empty", "not a dataset"],
    );
    // The same through train's --data.
    let run = d.join("run");
    let a = [
        "train",
        "--method",
        "maml++",
        "--preset",
        "smoke",
        "--split",
        "early",
        "--data",
        s(&missing),
        "--out",
        s(&run),
    ];
    fails_with(&furrow(&a), 1, &["missing", "does not exist"]);
    // An unreadable folder; root reads it anyway, so there the case cannot be made.
    let locked = d.join("locked");
    std::fs::create_dir_all(&locked).unwrap();
    std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o000)).unwrap();
    if std::fs::read_dir(&locked).is_err() {
        fails_with(
            &furrow(&["inspect", s(&locked)]),
            1,
            &["locked", "permission denied"],
        );
    } else {
        eprintln!("running with privileges: the permission-denied case is not exercised");
    }
    std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o755)).unwrap();
}
