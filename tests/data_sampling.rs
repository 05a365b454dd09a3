//! Samplers (proportions, independence, determinism), batches, cache, and synth determinism.

mod common;
use common::*;
use furrow::data::keypoints::{Keypoints, Point, RawLabel};
use furrow::data::sampler::{BatchSampler, TaskSampler};
use furrow::data::{
    DatasetIndex, Day, Format, HeatmapKind, ImageCache, ImageRecord, ReadOptions, Role, Season,
};
use std::collections::HashSet;

/// An in-memory index with days of the given image counts (no files).
fn fake_index(counts: &[usize]) -> DatasetIndex {
    let kp = Keypoints {
        vp: Point::new(160.0, 60.0),
        ll: Point::new(10.0, 223.0),
        lr: Point::new(300.0, 223.0),
    };
    let days = counts
        .iter()
        .enumerate()
        .map(|(d, &n)| Day {
            name: format!("d{d}"),
            season: Season::Early,
            role: Role::Train,
            images: (0..n)
                .map(|i| ImageRecord {
                    name: format!("{i}.jpg"),
                    path: format!("/nonexistent/{d}/{i}.jpg").into(),
                    raw: RawLabel {
                        vp: kp.vp,
                        left: kp.ll,
                        right: kp.lr,
                    },
                    source_size: (320, 224),
                    keypoints: kp,
                    origin: ("x.csv".into(), i + 2),
                })
                .collect(),
        })
        .collect();
    DatasetIndex {
        root: "/nonexistent".into(),
        format: Format::V2,
        input_size: (320, 224),
        days,
        problems: Vec::new(),
    }
}

#[test]
fn task_days_proportional_to_image_count() {
    let counts = [10, 30, 60, 100];
    let idx = fake_index(&counts);
    let mut s = TaskSampler::new(&idx, &[0, 1, 2, 3], 5, 42).unwrap();
    let n = 20_000;
    let mut hits = [0usize; 4];
    for _ in 0..n {
        hits[s.sample().day] += 1;
    }
    // Chi-square with 3 degrees of freedom: 16.27 is the 0.999 quantile.
    let total: usize = counts.iter().sum();
    let chi2: f64 = counts
        .iter()
        .zip(hits)
        .map(|(&c, h)| {
            let e = n as f64 * c as f64 / total as f64;
            (h as f64 - e).powi(2) / e
        })
        .sum();
    assert!(chi2 < 16.27, "chi2 {chi2}, hits {hits:?}");
    // A uniform-over-days sampler would fail badly.
    assert!(hits[3] > 8 * hits[0], "{hits:?}");
}

#[test]
fn support_and_query_are_distinct_sets_from_the_day_drawn_independently() {
    let idx = fake_index(&[8, 12]);
    let mut s = TaskSampler::new(&idx, &[0, 1], 5, 7).unwrap();
    let mut overlaps = 0;
    let mut identical = 0;
    for _ in 0..2000 {
        let t = s.sample();
        assert_eq!(t.support.len(), 5);
        assert_eq!(t.query.len(), 5);
        for set in [&t.support, &t.query] {
            let u: HashSet<_> = set.iter().collect();
            assert_eq!(u.len(), 5, "images within a set are distinct");
            assert!(set.iter().all(|r| r.day == t.day));
        }
        let su: HashSet<_> = t.support.iter().collect();
        let common = t.query.iter().filter(|r| su.contains(r)).count();
        if common > 0 {
            overlaps += 1;
        }
        if common == 5 {
            identical += 1;
        }
    }
    // Independent draws of 5 from 8 or 12 overlap nearly always, but rarely coincide.
    assert!(overlaps > 1500, "{overlaps}");
    assert!(identical < 100, "{identical}");
}

#[test]
fn task_sampler_is_reproducible_and_seed_dependent() {
    let idx = fake_index(&[10, 20, 30]);
    let run = |seed| {
        TaskSampler::new(&idx, &[0, 1, 2], 3, seed)
            .unwrap()
            .sample_batch(50)
    };
    assert_eq!(run(1), run(1));
    assert_ne!(run(1), run(2));
    let e = TaskSampler::new(&idx, &[0], 11, 0).unwrap_err();
    assert!(e.to_string().contains("fewer than k = 11"), "{e}");
}

#[test]
fn batch_sampler_covers_every_image_once_per_epoch() {
    let idx = fake_index(&[5, 7, 9]);
    let b = BatchSampler::new(&idx, &[0, 2], 4, false, 3).unwrap();
    assert_eq!(b.len(), 14);
    assert_eq!(b.batches_per_epoch(), 4);
    let e0 = b.epoch(0);
    let all: Vec<_> = e0.iter().flatten().copied().collect();
    assert_eq!(all.len(), 14);
    let u: HashSet<_> = all.iter().collect();
    assert_eq!(u.len(), 14);
    assert!(all.iter().all(|r| r.day != 1));
    assert_eq!(b.epoch(0), e0);
    assert_ne!(b.epoch(1), e0);
    let d = BatchSampler::new(&idx, &[0, 2], 4, true, 3).unwrap();
    assert!(d.epoch(5).iter().all(|x| x.len() == 4));
    assert_eq!(d.epoch(5).len(), 3);
}

#[test]
fn batches_have_the_right_shapes_and_values() {
    let idx = DatasetIndex::open(&fixture("synth-tiny"), &ReadOptions::default()).unwrap();
    let refs = idx.all_refs();
    let (cache, stats) = ImageCache::build(&idx, &refs).unwrap();
    assert_eq!(stats.images, 33);
    let b = cache.batch(&refs[..4], HeatmapKind::Softmax).unwrap();
    assert_eq!(b.images.dim(), (4, 3, 224, 320));
    assert_eq!(b.targets.dim(), (4, 3, 56, 80));
    for i in 0..4 {
        for c in 0..3 {
            let s: f32 = b.targets.slice(ndarray::s![i, c, .., ..]).sum();
            assert!((s - 1.0).abs() < 1e-3);
        }
    }
    // Normalised values lie within [(0-mean)/std, (1-mean)/std].
    assert!(b.images.iter().all(|&v| (-2.2..=2.7).contains(&v)));
    // Uncached loading gives the same tensors.
    let u = furrow::data::load_batch(&idx, &refs[..4], HeatmapKind::Softmax).unwrap();
    assert_eq!(u.images, b.images);
    assert_eq!(u.targets, b.targets);
    // The on-disk cache round-trips, and goes stale when an image changes.
    let dir = scratch("tensor_cache");
    let p = dir.join("cache.safetensors");
    cache.save(&p, &idx).unwrap();
    let (c2, _) = ImageCache::load(&p, &idx, &refs).unwrap();
    assert_eq!(
        c2.batch(&refs[..4], HeatmapKind::Softmax).unwrap().images,
        b.images
    );
    let (_, _, used) = ImageCache::load_or_build(&p, &idx, &refs).unwrap();
    assert!(used);
    let e = ImageCache::load(&p, &idx, &refs[..3]).unwrap_err();
    assert_eq!(e.kind(), "cache");
}

#[test]
fn synth_same_seed_same_bytes() {
    use furrow::data::synth::{generate, SynthConfig};
    let mut cfg = SynthConfig::tiny();
    cfg.images_per_day = 2;
    cfg.layout.train = [1, 1, 1];
    cfg.layout.val = [0, 0, 0];
    cfg.layout.test = [1, 0, 0];
    let d = scratch("synth_det");
    let a = d.join("a");
    let b = d.join("b");
    let c = d.join("c");
    generate(&cfg, &a, &|_| {}).unwrap();
    // Another thread count must not change the bytes.
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| generate(&cfg, &b, &|_| {}).unwrap());
    cfg.seed = 1;
    generate(&cfg, &c, &|_| {}).unwrap();
    let files = [
        "dataset_info.csv",
        "train/v2_annotations_train.csv",
        "train/early-train-00/00000.jpg",
        "train/verylate-train-00/00001.jpg",
        "test/v2_annotations_test.csv",
    ];
    for f in files {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    assert_ne!(
        std::fs::read(a.join(files[2])).unwrap(),
        std::fs::read(c.join(files[2])).unwrap()
    );
    // And the output reads back with the expected layout.
    let idx = DatasetIndex::open(&a, &ReadOptions::default()).unwrap();
    assert_eq!(idx.days.len(), 4);
    assert_eq!(idx.num_images(), 8);
}

#[test]
fn synth_labels_match_the_camera() {
    use furrow::data::synth::{labels, Camera};
    // Straight ahead, centred, level: VP at the principal point, symmetric row intersects.
    let cam = Camera::new(0.0, 0.3, 0.0, 0.0, 0.0, 1.5, (320, 224));
    let (raw, (ll, lr)) = labels(&cam, 0.76);
    close(raw.vp.x, 159.5);
    close(raw.vp.y, 111.5);
    close(ll.x + lr.x, 319.0);
    assert!(ll.y == 223.0 || ll.x == 0.0);
    // Turning right moves the VP left of centre; a ground point on the row projects on the line.
    let cam = Camera::new(0.1, 0.3, 0.15, 0.1, 0.02, 1.5, (320, 224));
    let (raw, _) = labels(&cam, 0.76);
    assert!(raw.vp.x < 159.5);
    let p = cam.project([-0.38, 0.0, 9.0]).unwrap();
    let cross =
        (raw.left.x - raw.vp.x) * (p.y - raw.vp.y) - (raw.left.y - raw.vp.y) * (p.x - raw.vp.x);
    assert!(
        cross.abs() < 1e-2 * (p.x - raw.vp.x).hypot(p.y - raw.vp.y).max(1.0) * 10.0,
        "{cross}"
    );
}
