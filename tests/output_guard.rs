//! Issue 32 through the library: output folders and files are never replaced unless furrow
//! wrote them (`furrow::io::output`), bad sizes are errors rather than panics or unbounded
//! allocations, and the dataset-folder errors say which case it is.

use furrow::data::synth::{generate, generate_with, Layout, SynthConfig};
use furrow::data::{DatasetIndex, ImageCache, ReadOptions};
use furrow::io::output::{self, OutDir};
use furrow::model::KeypointNet;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-guard-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("data-fixtures/data/synth-tiny")
}

/// Names, kinds and bytes of everything under `dir`.
fn listing(dir: &Path) -> Vec<(PathBuf, String, Vec<u8>)> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let ft = std::fs::symlink_metadata(&p).unwrap().file_type();
            let bytes = if ft.is_file() {
                std::fs::read(&p).unwrap()
            } else {
                vec![]
            };
            if ft.is_dir() {
                stack.push(p.clone());
            }
            v.push((p, format!("{ft:?}"), bytes));
        }
    }
    v.sort();
    v
}

/// A change to a configuration, and what the error must say.
type Case<C> = (fn(&mut C), &'static str);

fn small_synth() -> SynthConfig {
    SynthConfig {
        images_per_day: 1,
        size: (32, 32),
        layout: Layout::TINY,
        supersample: 1,
        ..SynthConfig::default()
    }
}

#[test]
fn keypoint_net_widths_out_of_range_are_errors_not_panics() {
    for w in [0, furrow::model::MAX_WIDTH + 1, 1_000_000_000_000] {
        let e = KeypointNet::try_new(w).unwrap_err().to_string();
        assert!(
            e.contains(&format!("width {w}")) && e.contains("must be 1 to 512"),
            "{e}"
        );
        let net = KeypointNet::new(w);
        assert!(net.try_init::<f32>(0).is_err());
        assert!(net.num_params().is_err());
    }
    // A width-0 net built directly: its forward is an error too (issue 32: a panic).
    let x = furrow::Tensor::<f32>::zeros(&[1, 3, 32, 32]);
    let (p, bn) = KeypointNet::new(1).init::<f32>(0);
    let e = KeypointNet::new(0)
        .forward(&p, &x, furrow::model::BnMode::Eval(&bn))
        .unwrap_err();
    assert!(e.to_string().contains("must be 1 to 512"), "{e}");
    assert!(KeypointNet::try_new(4).unwrap().num_params().unwrap() > 0);
}

#[test]
fn an_allocation_beyond_the_machine_is_refused_with_the_figure() {
    let e = furrow::limits::check_memory("a test request", u128::MAX)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("a test request needs at least") && e.contains("available"),
        "{e}"
    );
    assert!(furrow::limits::check_memory("a byte", 1).is_ok());
    // Rendering 10^5 images per day of a paper-sized layout at 8192x8192, 4x supersampled.
    let cfg = SynthConfig {
        images_per_day: 100_000,
        size: (8192, 8192),
        supersample: 4,
        ..SynthConfig::default()
    };
    let e = cfg.validate().unwrap_err().to_string();
    assert!(e.contains("needs at least"), "{e}");
}

#[test]
fn synth_config_values_out_of_range_are_errors_naming_the_flag() {
    let cases: [Case<SynthConfig>; 6] = [
        (
            |c| c.images_per_day = 0,
            "--images-per-day) = 0: must be 1 to 100000",
        ),
        (
            |c| c.images_per_day = 1_000_000_000_000,
            "must be 1 to 100000",
        ),
        (|c| c.supersample = 0, "--supersample) = 0: must be 1 to 4"),
        (|c| c.supersample = u32::MAX, "--supersample) = 4294967295"),
        (|c| c.size = (8, 8), "--size) 8x8: sides must be 16 to 8192"),
        (
            |c| {
                c.layout = Layout {
                    train: [0; 3],
                    val: [0; 3],
                    test: [0; 3],
                }
            },
            "layout of 0 days: must be 1 to 10000",
        ),
    ];
    for (f, want) in cases {
        let mut c = small_synth();
        f(&mut c);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains(want), "{want}: {e}");
        // generate refuses it before creating anything.
        let d = scratch("synth-range").join("out");
        assert!(generate(&c, &d, &|_| {}).is_err());
        assert!(!d.exists());
    }
}

#[test]
fn generate_never_replaces_a_folder_it_did_not_write() {
    let d = scratch("gen");
    std::fs::write(d.join("dataset_info.csv"), "mine").unwrap();
    let before = listing(&d);
    for replace in [false, true] {
        let e = generate_with(&small_synth(), &d, replace, &|_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("furrow did not write it"), "{e}");
    }
    assert_eq!(before, listing(&d));
    // Its own dataset: refused by `generate`, replaced by `generate_with(.., true, ..)`.
    let own = d.join("own");
    generate(&small_synth(), &own, &|_| {}).unwrap();
    let first = listing(&own);
    assert!(generate(&small_synth(), &own, &|_| {}).is_err());
    assert_eq!(first, listing(&own));
    let mut two = small_synth();
    two.images_per_day = 2;
    generate_with(&two, &own, true, &|_| {}).unwrap();
    let idx = DatasetIndex::open(&own, &ReadOptions::default()).unwrap();
    assert_eq!(idx.num_images(), 22);
    let mut one = small_synth();
    one.seed = 9;
    generate_with(&one, &own, true, &|_| {}).unwrap();
    let jpgs = listing(&own)
        .iter()
        .filter(|(p, _, _)| p.extension().is_some_and(|e| e == "jpg"))
        .count();
    assert_eq!(jpgs, 11, "images of the replaced dataset were left behind");
}

#[test]
fn out_dir_force_removes_only_what_its_marker_lists() {
    let d = scratch("outdir").join("o");
    let mut o = OutDir::claim(&d, "eval", false).unwrap();
    o.write("a.json", b"1", false).unwrap();
    assert!(d.join(".furrow-eval").is_file());
    std::fs::write(d.join("user.txt"), "mine").unwrap();
    // The user replaced a listed file by a symlink to something precious: not followed.
    let precious = d.parent().unwrap().join("precious");
    std::fs::write(&precious, "precious").unwrap();
    std::fs::remove_file(d.join("a.json")).unwrap();
    std::os::unix::fs::symlink(&precious, d.join("a.json")).unwrap();
    let e = OutDir::claim(&d, "eval", false).unwrap_err();
    assert!(e.to_string().contains("--force replaces it"), "{e}");
    let e = OutDir::claim(&d, "run", true).unwrap_err();
    assert!(e.to_string().contains("no .furrow-run marker"), "{e}");
    let o = OutDir::claim(&d, "eval", true).unwrap();
    assert!(
        o.kept()
            .iter()
            .any(|k| k.contains("a.json (a symbolic link)")),
        "{:?}",
        o.kept()
    );
    assert!(o.kept().iter().any(|k| k == "user.txt"), "{:?}", o.kept());
    assert_eq!(std::fs::read(&precious).unwrap(), b"precious");
    assert_eq!(std::fs::read(d.join("user.txt")).unwrap(), b"mine");
    // A file the marker does not list is not replaced, even with force.
    let mut o = OutDir::open(&d, &["eval"], "eval").unwrap();
    let e = o.prepare("user.txt", true).unwrap_err();
    assert!(e.to_string().contains("not listed in .furrow-eval"), "{e}");
    // A marker entry that leaves the folder is ignored.
    std::fs::write(
        d.join(".furrow-eval"),
        "furrow eval\n../precious\n/etc/passwd\n",
    )
    .unwrap();
    OutDir::claim(&d, "eval", true).unwrap();
    assert_eq!(std::fs::read(&precious).unwrap(), b"precious");
}

#[test]
fn check_replace_refuses_fifos_symlinks_read_only_and_foreign_files() {
    let d = scratch("replace");
    let fifo = d.join("fifo.png");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let img = image::RgbImage::new(4, 4);
    let own = d.join("own.png");
    std::fs::write(&own, output::png_bytes(&img).unwrap()).unwrap();
    assert!(output::is_furrow_png(&own));
    let link = d.join("link.png");
    std::os::unix::fs::symlink(&own, &link).unwrap();
    let foreign = d.join("foreign.png");
    {
        let mut b = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut b), image::ImageFormat::Png)
            .unwrap();
        std::fs::write(&foreign, b).unwrap();
    }
    assert!(!output::is_furrow_png(&foreign));
    let is = output::is_furrow_png;
    for (p, want) in [
        (&fifo, "a FIFO"),
        (&link, "a symbolic link"),
        (&foreign, "furrow did not write it"),
    ] {
        let e = output::check_replace(p, true, is).unwrap_err().to_string();
        assert!(e.contains(want), "{want}: {e}");
    }
    assert!(output::check_replace(&own, false, is)
        .unwrap_err()
        .to_string()
        .contains("--force"));
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o444)).unwrap();
    assert!(output::check_replace(&own, true, is)
        .unwrap_err()
        .to_string()
        .contains("read-only"));
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o664)).unwrap();
    output::write_file(&own, &output::png_bytes(&img).unwrap(), true, is).unwrap();
    assert_eq!(
        std::fs::metadata(&own).unwrap().permissions().mode() & 0o777,
        0o664
    );
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    let e = output::check_replace(&d.join("nope/x.png"), false, is)
        .unwrap_err()
        .to_string();
    assert!(e.contains("does not exist"), "{e}");
    assert!(output::check_preview_name(Path::new("x"))
        .unwrap_err()
        .contains(".png"));
    assert!(output::check_preview_name(Path::new("x.bmp"))
        .unwrap_err()
        .contains("`.bmp`"));
}

#[test]
fn the_image_cache_replaces_only_a_furrow_cache_and_keeps_its_mode() {
    let d = scratch("cache");
    let idx = DatasetIndex::open(&fixture(), &ReadOptions::default()).unwrap();
    let refs = idx.all_refs();
    let (c, _) = ImageCache::build(&idx, &refs).unwrap();
    let user = d.join("user.bin");
    std::fs::write(&user, b"precious").unwrap();
    let e = c.save(&user, &idx).unwrap_err().to_string();
    assert!(e.contains("furrow did not write it"), "{e}");
    assert_eq!(std::fs::read(&user).unwrap(), b"precious");
    let own = d.join("cache.safetensors");
    c.save(&own, &idx).unwrap();
    assert!(output::is_furrow_cache(&own) && !output::is_furrow_checkpoint(&own));
    std::fs::set_permissions(&own, std::fs::Permissions::from_mode(0o640)).unwrap();
    c.save(&own, &idx).unwrap();
    assert_eq!(
        std::fs::metadata(&own).unwrap().permissions().mode() & 0o777,
        0o640
    );
    ImageCache::load(&own, &idx, &refs).unwrap();
}

#[test]
fn preview_and_training_ranges_are_errors() {
    let idx = DatasetIndex::open(&fixture(), &ReadOptions::default()).unwrap();
    for n in [0, 65, 1_000_000_000_000] {
        let e = furrow::data::preview::contact_sheet(&idx, n, 0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--preview-per-season") && e.contains("must be 1 to 64"),
            "{e}"
        );
    }
    use furrow::train::config::{Method, Preset, TrainConfig};
    let base = TrainConfig::preset(Preset::Smoke, Method::MamlPlusPlus);
    let cases: [Case<TrainConfig>; 5] = [
        (|c| c.lr = 0.0, "lr (--lr) = 0: must be > 0"),
        (|c| c.beta = f64::NAN, "beta (--beta) = NaN"),
        (|c| c.k = 0, "k (--k) = 0: must be 1 to 1000"),
        (|c| c.episodes = 0, "episodes (--episodes) = 0"),
        (|c| c.input_h = 33, "input_h (--input) = 33"),
    ];
    for (f, want) in cases {
        let mut c = base.clone();
        f(&mut c);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains(want), "{want}: {e}");
    }
}

#[test]
fn dataset_folder_errors_say_which_case_it_is() {
    let d = scratch("fs");
    let open = |p: &Path| {
        DatasetIndex::open(p, &ReadOptions::default())
            .unwrap_err()
            .to_string()
    };
    let e = open(&d.join("missing"));
    assert!(e.contains("missing") && e.contains("does not exist"), "{e}");
    std::fs::write(d.join("file"), "x").unwrap();
    let e = open(&d.join("file"));
    assert!(
        e.contains("not a directory") && !e.contains("does not exist"),
        "{e}"
    );
    std::fs::create_dir_all(d.join("empty")).unwrap();
    let e = open(&d.join("empty"));
    assert!(e.contains("not a dataset"), "{e}");
}
