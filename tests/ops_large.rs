//! Broadcast, reduction and strided-copy ops on tensors large enough to take their parallel
//! paths, checked element by element against plain loops.

use furrow::Tensor;

/// Deterministic values, distinct enough that a wrong index shows.
fn ramp(n: usize, scale: f64) -> Vec<f64> {
    (0..n)
        .map(|i| ((i * 37 % 101) as f64 - 50.0) * scale)
        .collect()
}

#[test]
fn per_channel_broadcast_matches_loops() {
    let (n, c, h, w) = (3, 16, 24, 40); // 46080 elements: above the parallel threshold
    let x = Tensor::<f64>::from_vec(ramp(n * c * h * w, 0.01), &[n, c, h, w]).unwrap();
    let s = Tensor::<f64>::from_vec(ramp(c, 0.1), &[1, c, 1, 1]).unwrap();
    let (xv, sv) = (x.to_vec(), s.to_vec());
    for (name, got) in [
        ("mul", x.mul(&s).unwrap().to_vec()),
        ("sub_rev", s.sub(&x).unwrap().to_vec()),
    ] {
        for (i, &g) in got.iter().enumerate() {
            let ch = (i / (h * w)) % c;
            let want = if name == "mul" {
                xv[i] * sv[ch]
            } else {
                sv[ch] - xv[i]
            };
            assert_eq!(g, want, "{name} at {i}");
        }
    }
}

#[test]
fn row_and_column_broadcast_match_loops() {
    let (r, k) = (300, 170);
    let a = Tensor::<f64>::from_vec(ramp(r, 0.3), &[r, 1]).unwrap();
    let b = Tensor::<f64>::from_vec(ramp(k, 0.7), &[1, k]).unwrap();
    let got = a.add(&b).unwrap();
    assert_eq!(got.shape(), &[r, k]);
    let (av, bv) = (a.to_vec(), b.to_vec());
    for (i, &g) in got.to_vec().iter().enumerate() {
        assert_eq!(g, av[i / k] + bv[i % k], "at {i}");
    }
}

#[test]
fn sums_over_kept_and_reduced_axes_match_loops() {
    let (n, c, h, w) = (4, 8, 30, 36);
    let xv = ramp(n * c * h * w, 0.01);
    let x = Tensor::<f64>::from_vec(xv.clone(), &[n, c, h, w]).unwrap();
    let at = |a: usize, b: usize, y: usize, z: usize| xv[((a * c + b) * h + y) * w + z];
    // Per channel (the batch-norm reduction): small result, private partial sums.
    let per_c = x.sum(&[0, 2, 3], false).unwrap().to_vec();
    for (ch, &g) in per_c.iter().enumerate() {
        let mut want = 0.0;
        for a in 0..n {
            for y in 0..h {
                for z in 0..w {
                    want += at(a, ch, y, z);
                }
            }
        }
        assert!(
            (g - want).abs() < 1e-9 * want.abs().max(1.0),
            "channel {ch}: {g} vs {want}"
        );
    }
    // Over the batch: a large result, rows added onto rows.
    let over_n = x.sum(&[0], false).unwrap().to_vec();
    for (i, &g) in over_n.iter().enumerate() {
        let want: f64 = (0..n).map(|a| xv[a * c * h * w + i]).sum();
        assert!((g - want).abs() < 1e-12, "at {i}");
    }
    // Over the last axis: contiguous rows.
    let rows = x.sum(&[3], false).unwrap().to_vec();
    for (i, &g) in rows.iter().enumerate() {
        let want: f64 = xv[i * w..(i + 1) * w].iter().sum();
        assert!((g - want).abs() < 1e-12, "row {i}");
    }
}

#[test]
fn permute_and_expand_match_loops() {
    let (a, b, c) = (20, 33, 64);
    let xv = ramp(a * b * c, 1.0);
    let x = Tensor::<f64>::from_vec(xv.clone(), &[a, b, c]).unwrap();
    let p = x.permute(&[2, 0, 1]).unwrap();
    assert_eq!(p.shape(), &[c, a, b]);
    for (i, &g) in p.to_vec().iter().enumerate() {
        let (k, rest) = (i / (a * b), i % (a * b));
        let (ia, ib) = (rest / b, rest % b);
        assert_eq!(g, xv[(ia * b + ib) * c + k], "permute at {i}");
    }
    let row = Tensor::<f64>::from_vec(ramp(c, 1.0), &[1, c]).unwrap();
    let e = row.expand(&[a * b, c]).unwrap().to_vec();
    let rv = row.to_vec();
    for (i, &g) in e.iter().enumerate() {
        assert_eq!(g, rv[i % c], "expand at {i}");
    }
}
