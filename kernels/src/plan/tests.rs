//! The planner's tests: every candidate against an f64 direct sum within an f32 rounding
//! bound, on seeded random geometries and on the keypoint net's; measuring, the plan file,
//! and the built-in rule's determinism.

use super::*;
use crate::simd::testing;

/// Unit roundoff of f32 (2^-24).
const U: f64 = 5.960_464_477_539_063e-8;

/// A direct sum's error bound factor: an element of `k` products with `S = sum |a b|` may be
/// off by `DIRECT_C sqrt(k) u S` (blocked or pairwise sums grow as sqrt(k) in practice; the
/// worst case is `k u S`).
const DIRECT_C: f64 = 4.0;

/// Winograd's factor instead of [`DIRECT_C`], with `S` the largest of the element's plane
/// ([`plane_max`]): its transforms add and subtract up to four terms of each input and
/// output tile (docs/kernels.md has the measured ratios).
const WINOGRAD_C: f64 = 32.0;

fn square(
    n: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    s: usize,
) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: k,
        kw: k,
        stride: s,
        pad: k / 2,
    }
}

/// The keypoint net's convolutions at `n x 3 x h x w`, base width `c` (the same list as
/// `furrow bench kernels`).
fn net(n: usize, h: usize, w: usize, c: usize) -> Vec<Conv2dGeom> {
    let mut v = vec![
        square(n, 3, h, w, c, 7, 2),
        square(n, c, h / 4, w / 4, c, 3, 1),
    ];
    for (cin, cout, d) in [(c, 2 * c, 4), (2 * c, 4 * c, 8), (4 * c, 8 * c, 16)] {
        let (hi, wi) = (h / d, w / d);
        v.push(square(n, cin, hi, wi, cout, 3, 2));
        v.push(square(n, cout, hi / 2, wi / 2, cout, 3, 1));
        v.push(square(n, cin, hi, wi, cout, 1, 2));
    }
    for (cup, d, cskip, cout) in [
        (8 * c, 32, 4 * c, 4 * c),
        (4 * c, 16, 2 * c, 2 * c),
        (2 * c, 8, c, c),
    ] {
        let (hi, wi) = (2 * (h / d), 2 * (w / d));
        v.push(square(n, cup + cskip, hi, wi, cout, 3, 1));
        v.push(square(n, cout, hi, wi, cout, 3, 1));
    }
    v.push(Conv2dGeom {
        pad: 0,
        ..square(n, c, h / 4, w / 4, 3, 1, 1)
    });
    v
}

/// Seeded random geometries: kernels 1-7, strides 1-3, paddings up to the kernel's half,
/// channels and sizes small enough for the f64 reference.
fn random_geometries(count: usize, seed: u64) -> Vec<Conv2dGeom> {
    let mut s = seed;
    let mut next = |m: usize| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 33) as usize) % m
    };
    let mut v = Vec::new();
    while v.len() < count {
        let k = [1, 3, 3, 3, 5, 7][next(6)];
        let g = Conv2dGeom {
            n: 1 + next(3),
            c_in: 1 + next(40),
            h: 1 + next(30),
            w: 1 + next(40),
            c_out: 1 + next(40),
            kh: k,
            kw: k,
            stride: 1 + next(3),
            pad: next(k / 2 + 1),
        };
        if has_work(&g) {
            v.push(g);
        }
    }
    v
}

/// f32 values in [-1, 1) and their exact f64 copies.
fn data(len: usize, seed: u64) -> (Vec<f32>, Vec<f64>) {
    let mut v = vec![0.0f32; len];
    fill(&mut v, seed);
    let w = v.iter().map(|&a| a as f64).collect();
    (v, w)
}

/// The f64 direct sums of all three directions and each element's `sum |a b|`:
/// `(y, |y|, gx, |gx|, gw, |gw|)`.
type Reference = [Vec<f64>; 6];

fn reference(g: &Conv2dGeom, x: &[f64], w: &[f64], gy: &[f64]) -> Reference {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut r: Reference = [
        vec![0.0; g.y_len()],
        vec![0.0; g.y_len()],
        vec![0.0; g.x_len()],
        vec![0.0; g.x_len()],
        vec![0.0; g.w_len()],
        vec![0.0; g.w_len()],
    ];
    for b in 0..g.n {
        for o in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let yi = ((b * g.c_out + o) * oh + oy) * ow + ox;
                    let d = gy[yi];
                    for c in 0..g.c_in {
                        for ki in 0..g.kh {
                            let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                            if iy < 0 || iy >= g.h as isize {
                                continue;
                            }
                            for kj in 0..g.kw {
                                let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                                if ix < 0 || ix >= g.w as isize {
                                    continue;
                                }
                                let xi = ((b * g.c_in + c) * g.h + iy as usize) * g.w + ix as usize;
                                let wi = ((o * g.c_in + c) * g.kh + ki) * g.kw + kj;
                                let (xv, wv) = (x[xi], w[wi]);
                                r[0][yi] += xv * wv;
                                r[1][yi] += (xv * wv).abs();
                                r[2][xi] += d * wv;
                                r[3][xi] += (d * wv).abs();
                                r[4][wi] += d * xv;
                                r[5][wi] += (d * xv).abs();
                            }
                        }
                    }
                }
            }
        }
    }
    r
}

/// Terms per output element of direction `dir` (an upper bound).
fn terms(g: &Conv2dGeom, dir: ConvDirection) -> usize {
    match dir {
        ConvDirection::Forward => g.k_len(),
        ConvDirection::BackwardInput => g.c_out * g.kh * g.kw,
        ConvDirection::BackwardWeight => g.n * g.out_h() * g.out_w(),
    }
}

/// Elements per plane of direction `dir`'s output: an output or input map, or one kernel.
fn plane(g: &Conv2dGeom, dir: ConvDirection) -> usize {
    match dir {
        ConvDirection::Forward => g.out_h() * g.out_w(),
        ConvDirection::BackwardInput => g.h * g.w,
        ConvDirection::BackwardWeight => g.kh * g.kw,
    }
}

/// Each element's `sum |a b|` replaced by the largest of its plane's: Winograd's transforms
/// mix the elements of a tile (and a kernel's nine taps), so its error scales with their
/// magnitudes, not with one element's.
fn plane_max(abs: &[f64], plane: usize) -> Vec<f64> {
    abs.chunks(plane.max(1))
        .flat_map(|p| {
            let m = p.iter().copied().fold(0.0, f64::max);
            std::iter::repeat_n(m, p.len())
        })
        .collect()
}

const DIRS: [ConvDirection; 3] = [
    ConvDirection::Forward,
    ConvDirection::BackwardInput,
    ConvDirection::BackwardWeight,
];

/// Runs every candidate of every direction of `geoms` at this run's levels against the f64
/// reference; returns the largest `err / (sqrt(k) u S)` seen per algorithm.
fn check_candidates(geoms: &[Conv2dGeom], seed: u64) -> HashMap<Algo, f64> {
    let mut worst: HashMap<Algo, f64> = HashMap::new();
    for (i, g) in geoms.iter().enumerate() {
        let s = seed + 10 * i as u64;
        let ((x32, x), (w32, w), (gy32, gy)) = (
            data(g.x_len(), s),
            data(g.w_len(), s + 1),
            data(g.y_len(), s + 2),
        );
        let r = reference(g, &x, &w, &gy);
        for (d, dir) in DIRS.into_iter().enumerate() {
            let (want, abs) = (&r[2 * d], &r[2 * d + 1]);
            let k = terms(g, dir) as f64;
            let rule = builtin::<f32>(g, dir);
            let cands = candidates(g, dir);
            assert!(
                cands.contains(&rule),
                "{g:?} {dir:?}: rule {rule} not in {cands:?}"
            );
            for algo in cands {
                let mut out = vec![f32::NAN; want.len()];
                run_f32(algo, g, dir, (&x32, &w32, &gy32), &mut out);
                let (c, abs) = if algo.is_winograd() {
                    (WINOGRAD_C, plane_max(abs, plane(g, dir)))
                } else {
                    (DIRECT_C, abs.clone())
                };
                let mut ratio = 0.0f64;
                for (j, ((&got, &want), &s)) in out.iter().zip(want).zip(&abs).enumerate() {
                    let err = (got as f64 - want).abs();
                    let scale = k.sqrt() * U * s;
                    // Exact zeros (no terms) must come out as zeros; tiny sums get one ulp
                    // of slack.
                    let bound = c * scale + f32::MIN_POSITIVE as f64;
                    assert!(
                        err <= bound,
                        "{g:?} {dir:?} {algo} [{j}]: {got} vs {want} (err {err:.3e}, bound \
                         {bound:.3e})"
                    );
                    if scale > 0.0 {
                        ratio = ratio.max(err / scale);
                    }
                }
                let e = worst.entry(algo).or_insert(0.0);
                *e = e.max(ratio);
            }
        }
    }
    worst
}

fn report(what: &str, worst: &HashMap<Algo, f64>) {
    use std::io::Write;
    let mut v: Vec<_> = worst.iter().collect();
    v.sort_by_key(|(a, _)| a.name());
    let list: Vec<String> = v.iter().map(|(a, r)| format!("{a} {r:.2}")).collect();
    let line = format!(
        "ROUNDING ({what}, {}): max err / (sqrt(k) u sum|ab|): {}\n",
        crate::simd::Level::best(),
        list.join(", ")
    );
    let _ = std::io::stderr().lock().write_all(line.as_bytes());
}

/// Every candidate of 40 seeded random geometries (kernels 1-7, strides 1-3) agrees with
/// the f64 direct sum within `4 sqrt(k) u sum|ab|` (Winograd: 32), at this run's levels
/// (`.ci/run` runs the tests at each level the CPU has; the candidates follow the level).
#[test]
fn every_candidate_matches_the_direct_sum_on_random_geometries() {
    let worst = check_candidates(&random_geometries(40, 7), 100);
    report("random geometries", &worst);
    assert!(worst.contains_key(&Algo::Im2colGemm));
}

/// The same on the keypoint net's convolutions at 64x80 (batch 2, width 32) and, with
/// more tiles for the Winograd splits, at 128x160 (batch 1, width 16), and one 32x40 layer
/// with enough tiles for F(4x4).
#[test]
fn every_candidate_matches_the_direct_sum_on_the_nets_layers() {
    let mut geoms = net(2, 64, 80, 32);
    geoms.extend(net(1, 128, 160, 16));
    // Enough 4x4 tiles for F(4x4) (80 per image, 64 per thread; the net's layers above have
    // <= 80 in all).
    let n = 2 * rayon::current_num_threads().max(1);
    geoms.push(square(n, 16, 32, 40, 16, 3, 1));
    let worst = check_candidates(&geoms, 300);
    report("the net's layers", &worst);
    #[cfg(target_arch = "x86_64")]
    if testing::part_runs_at(Level::Avx2Fma, "the Winograd candidates") {
        for algo in [
            Algo::WinogradTiles,
            Algo::WinogradFused,
            Algo::WinogradF4Tiles,
            Algo::WinogradF4TilesKernel,
        ] {
            let algo = algo(Level::Avx2Fma);
            assert!(worst.contains_key(&algo), "{algo} not checked: {worst:?}");
        }
    }
}

/// Measuring picks a candidate, the fastest of those timed, and times every candidate.
#[test]
fn measuring_picks_the_fastest_valid_candidate() {
    for g in [
        square(2, 32, 16, 20, 32, 3, 1),
        square(1, 16, 12, 15, 24, 3, 2),
    ] {
        for dir in DIRS {
            let t = measure(&g, dir);
            let cands = candidates(&g, dir);
            assert!(cands.contains(&t.choice), "{g:?} {dir:?}: {:?}", t.choice);
            if cands.len() == 1 {
                // Nothing to choose (the scalar level): the rule, untimed.
                assert!(t.timings.is_empty() && t.source == Source::Builtin);
                continue;
            }
            assert_eq!(t.timings.len(), cands.len(), "{g:?} {dir:?}");
            let best = t
                .timings
                .iter()
                .map(|x| x.best_s)
                .fold(f64::INFINITY, f64::min);
            let chosen = t.timings.iter().find(|x| x.algo == t.choice).unwrap();
            assert_eq!(chosen.best_s, best);
            // The choice was timed after its warm-up, in at most TIMED_CALLS rounds.
            assert!((1..=3).contains(&chosen.runs), "{chosen:?}");
            assert!(t.timings.iter().all(|x| x.runs <= 3));
            assert!(t
                .timings
                .iter()
                .all(|x| x.best_s > 0.0 && x.best_s.is_finite()));
            assert_eq!(t.source, Source::Measured);
        }
    }
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("furrow-plan-test-{}-{name}", std::process::id()))
}

/// A plan file round-trips: rendered, written atomically, read back equal.
#[test]
fn the_plan_file_round_trips() {
    let mut f = PlanFile::default();
    let g = square(5, 64, 56, 80, 64, 3, 1);
    f.entries.insert(
        (g, ConvDirection::Forward),
        Algo::WinogradTiles(Level::Avx2Fma),
    );
    f.entries.insert(
        (g, ConvDirection::BackwardWeight),
        Algo::ShiftedRows(Level::Avx2Fma),
    );
    f.entries.insert(
        (square(1, 3, 9, 9, 4, 7, 2), ConvDirection::BackwardInput),
        Algo::Col2im,
    );
    let path = tmp("roundtrip").join("plan.txt");
    f.write_atomic(&path).unwrap();
    assert_eq!(PlanFile::read_or_warn(&path), Some(f.clone()));
    assert_eq!(PlanFile::parse(&f.render(), &path), Ok(f));
    // No temporary left beside it.
    let left: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().collect();
    assert_eq!(left.len(), 1);
    let _ = std::fs::remove_dir_all(path.parent().unwrap());
}

/// A malformed plan file is an error naming the file and line (what the warning prints),
/// and loading it leaves no plans and does not panic; a file for another CPU key too.
#[test]
fn a_corrupt_plan_file_is_ignored_with_a_warning() {
    let path = tmp("corrupt.txt");
    let key = format!("# key: {}\n", file::plan_key());
    for (text, says) in [
        (format!("{key}fwd 1 2 3\n"), ":2: expected"),
        (
            format!("{key}sideways 1 2 3 4 5 3 3 1 1 im2col_gemm\n"),
            ":2: direction",
        ),
        (
            format!("{key}fwd 1 2 3 4 5 3 3 x 1 im2col_gemm\n"),
            ":2: \"x\" is not a size",
        ),
        (
            format!("{key}\nfwd 1 2 3 4 5 3 3 1 1 fastest\n"),
            ":3: unknown algorithm",
        ),
        (
            "# key: other-cpu avx2 64\nfwd 1 2 3 4 5 3 3 1 1 im2col_gemm\n".into(),
            ":1: plans for",
        ),
        (
            "fwd 1 2 3 4 5 3 3 1 1 im2col_gemm\n".into(),
            "no `# key:` line",
        ),
        ("\u{0}\u{1}garbage".into(), ":1: expected"),
    ] {
        std::fs::write(&path, &text).unwrap();
        let e = PlanFile::parse(&text, &path).unwrap_err();
        assert!(
            e.contains(&path.display().to_string()) && e.contains(says),
            "{e}"
        );
        assert_eq!(PlanFile::read_or_warn(&path), None);
        let mut s = State {
            plans: HashMap::new(),
            file: Some(path.clone()),
            loaded: false,
        };
        s.load();
        assert!(s.plans.is_empty());
    }
    // Not valid UTF-8: an I/O error, ignored too.
    std::fs::write(&path, [0xff, 0xfe, 0x00]).unwrap();
    assert_eq!(PlanFile::read_or_warn(&path), None);
    let _ = std::fs::remove_file(&path);
}

/// Plans read from a file are kept only where they are candidates here (a plan for a level
/// this run lacks falls back to measuring).
#[test]
fn file_plans_must_be_candidates() {
    let path = tmp("filtered.txt");
    let g = square(1, 16, 8, 10, 16, 3, 1);
    let mut f = PlanFile::default();
    f.entries
        .insert((g, ConvDirection::Forward), Algo::Im2colGemm);
    // Never a forward candidate.
    f.entries
        .insert((g, ConvDirection::BackwardInput), Algo::FewOutputs);
    f.write_atomic(&path).unwrap();
    let mut s = State {
        plans: HashMap::new(),
        file: Some(path.clone()),
        loaded: false,
    };
    s.load();
    assert_eq!(
        s.plans.get(&(g, ConvDirection::Forward)),
        Some(&Plan {
            algo: Algo::Im2colGemm,
            source: Source::File
        })
    );
    assert!(!s.plans.contains_key(&(g, ConvDirection::BackwardInput)));
    let _ = std::fs::remove_file(&path);
}

/// `FURROW_TUNE` parses; under the built-in rule (the unit tests' default) the plan is a
/// pure function of the geometry and two calls compute the same bits.
#[test]
fn the_builtin_rule_is_deterministic() {
    assert_eq!(parse_tune(None), Ok(None));
    assert_eq!(parse_tune(Some("0")), Ok(Some(Mode::Builtin)));
    assert_eq!(parse_tune(Some(" 1 ")), Ok(Some(Mode::Measure)));
    assert!(parse_tune(Some("fast"))
        .unwrap_err()
        .contains("FURROW_TUNE=fast"));
    if std::env::var_os("FURROW_TUNE").is_none() {
        assert_eq!(mode(), Mode::Builtin);
    }
    for g in net(1, 64, 80, 16) {
        for dir in DIRS {
            assert_eq!(builtin::<f32>(&g, dir), builtin::<f32>(&g, dir));
            if mode() == Mode::Builtin {
                assert_eq!(choose::<f32>(&g, dir), builtin::<f32>(&g, dir));
                assert_eq!(plan_of(&g, dir).map(|p| p.source), Some(Source::Builtin));
            }
        }
        let ((x, _), (w, _)) = (data(g.x_len(), 1), data(g.w_len(), 2));
        let (mut a, mut b) = (vec![0.0f32; g.y_len()], vec![1.0f32; g.y_len()]);
        crate::conv::conv2d_forward(&x, &w, None, &g, &mut a);
        crate::conv::conv2d_forward(&x, &w, None, &g, &mut b);
        assert!(
            a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()),
            "{g:?}"
        );
    }
    // f64 always takes the rule.
    let g = square(1, 16, 8, 10, 16, 3, 1);
    assert_eq!(choose::<f64>(&g, ConvDirection::Forward), Algo::Im2colGemm);
}

/// Every algorithm's name parses back to it, and names are unique.
#[test]
fn algorithm_names_round_trip() {
    for a in Algo::ALL {
        assert_eq!(Algo::from_name(a.name()), Some(a));
    }
    let mut names: Vec<_> = Algo::ALL.iter().map(|a| a.name()).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), Algo::ALL.len());
}
