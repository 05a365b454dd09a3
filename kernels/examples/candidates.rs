//! Every plan candidate of one convolution, timed in several rounds (the planner's own
//! measurement, repeated): `cargo run --release -p furrow-kernels --example candidates --
//! fwd|bwd_input|bwd_weight NxCxHxW->CO K S P [rounds]`, e.g. `bwd_weight 5x3x128x160->64 7 2 3`.
//! Prints each candidate's median over the rounds of its fastest call, in ms.

use furrow_kernels::conv::{Conv2dGeom, ConvDirection};
use furrow_kernels::plan::measure;

fn parse_shape(s: &str) -> Option<[usize; 5]> {
    let (a, co) = s.split_once("->")?;
    let v: Vec<usize> = a.split('x').filter_map(|p| p.parse().ok()).collect();
    let co = co.parse().ok()?;
    (v.len() == 4).then(|| [v[0], v[1], v[2], v[3], co])
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: candidates fwd|bwd_input|bwd_weight NxCxHxW->CO K S P [rounds]";
    if args.len() < 5 {
        eprintln!("{usage}");
        std::process::exit(2);
    }
    let dir = match args[0].as_str() {
        "fwd" => ConvDirection::Forward,
        "bwd_input" => ConvDirection::BackwardInput,
        "bwd_weight" => ConvDirection::BackwardWeight,
        d => {
            eprintln!("unknown direction {d}; {usage}");
            std::process::exit(2);
        }
    };
    let Some([n, c_in, h, w, c_out]) = parse_shape(&args[1]) else {
        eprintln!("bad shape {}; {usage}", args[1]);
        std::process::exit(2);
    };
    let num = |i: usize| -> usize {
        args[i].parse().unwrap_or_else(|_| {
            eprintln!("bad number {}; {usage}", args[i]);
            std::process::exit(2)
        })
    };
    let (k, stride, pad) = (num(2), num(3), num(4));
    let rounds = args.get(5).map_or(5, |_| num(5));
    let g = Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: k,
        kw: k,
        stride,
        pad,
    };
    let mut per: Vec<(String, Vec<f64>)> = Vec::new();
    for _ in 0..rounds {
        for t in measure(&g, dir).timings {
            let name = t.algo.name().to_string();
            match per.iter_mut().find(|(n, _)| *n == name) {
                Some((_, v)) => v.push(t.best_s),
                None => per.push((name, vec![t.best_s])),
            }
        }
    }
    for (name, mut v) in per {
        v.sort_by(f64::total_cmp);
        let ms: Vec<String> = v.iter().map(|s| format!("{:.3}", s * 1e3)).collect();
        println!(
            "{name:36} median {:8.3} ms   [{}]",
            v[v.len() / 2] * 1e3,
            ms.join(" ")
        );
    }
}
