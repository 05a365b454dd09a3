//! Benchmarks behind `furrow bench`: every kernel of the keypoint net at its real shapes, and
//! the full forward pass. Each result is one JSON-ready [`BenchRecord`].

use crate::tensor::{Aligned, Tensor};
use furrow_kernels::conv::{
    conv2d_algorithm, conv2d_backward_input, conv2d_backward_weight, conv2d_forward, Conv2dGeom,
    ConvDirection,
};
use furrow_kernels::norm::{batch_norm_apply, batch_norm_backward, batch_norm_stats};
use furrow_kernels::pool::{max_pool2d_forward, max_pool2d_scatter, Pool2dGeom};
use furrow_kernels::resize::{upsample_bilinear2d, upsample_bilinear2d_adjoint};
use std::time::Instant;

/// One measured op.
#[derive(Clone, Debug)]
pub struct BenchRecord {
    /// Kernel, size and direction, e.g. `conv3x3_s1_bwd_input`.
    pub op: String,
    /// Input shape (`5x64x56x80->64` for convs: N x C_in x H x W -> C_out).
    pub shape: String,
    /// Median seconds per call.
    pub median_s: f64,
    /// Fastest call.
    pub min_s: f64,
    /// Calls timed.
    pub reps: usize,
    /// Billions of floating-point operations per second (convs only).
    pub gflops: Option<f64>,
    /// Peak resident memory in MiB where measured.
    pub peak_rss_mib: Option<f64>,
    /// How a conv computes (`direct`, or `winograd_f2x2_3x3` / `winograd_f4x4_3x3`, whose
    /// GFLOP/s are effective: the direct count over the time).
    pub algo: Option<&'static str>,
    /// The conv's plan: the planner's algorithm (`furrow_kernels::plan::Algo::name`).
    pub plan: Option<&'static str>,
}

/// Times `f`: `warm` untimed calls, then at least `min_reps` calls and at least `min_time`
/// seconds, but no more than `max_reps` calls once `min_reps` are done. Returns (median,
/// fastest, calls).
pub fn time_it(
    mut f: impl FnMut(),
    warm: usize,
    min_reps: usize,
    min_time: f64,
    max_reps: usize,
) -> (f64, f64, usize) {
    for _ in 0..warm {
        f();
    }
    let mut t = Vec::new();
    let start = Instant::now();
    while t.len() < min_reps || (start.elapsed().as_secs_f64() < min_time && t.len() < max_reps) {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
    }
    t.sort_by(|a, b| a.total_cmp(b));
    let mid = t.len() / 2;
    let median = if t.len() % 2 == 0 {
        (t[mid - 1] + t[mid]) / 2.0
    } else {
        t[mid]
    };
    (median, t[0], t.len())
}

/// Peak resident set size of this process so far, in MiB (Linux `VmHWM`).
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// A layer of the net as the kernel bench sees it.
#[derive(Clone, Debug, PartialEq)]
enum Case {
    Conv { g: Conv2dGeom, bias: bool },
    MaxPool([usize; 4]),
    BatchNorm([usize; 4]),
    Upsample([usize; 4]),
}

/// Every conv / pool / upsample / BN of the forward at `n x 3 x h x w`, base width `c`, in
/// order, de-duplicated (the same list as `scripts/torch_kernels_bench.py`).
fn net_cases(n: usize, h: usize, w: usize, c: usize) -> Vec<Case> {
    let mut v = Vec::new();
    let conv = |v: &mut Vec<Case>, cin, hh, ww, cout, k: usize, s, bias| {
        v.push(Case::Conv {
            g: Conv2dGeom {
                n,
                c_in: cin,
                h: hh,
                w: ww,
                c_out: cout,
                kh: k,
                kw: k,
                stride: s,
                pad: k / 2,
            },
            bias,
        })
    };
    let (h2, w2, h4, w4, h8, w8) = (h / 2, w / 2, h / 4, w / 4, h / 8, w / 8);
    let (h16, w16, h32, w32) = (h / 16, w / 16, h / 32, w / 32);
    conv(&mut v, 3, h, w, c, 7, 2, false);
    v.push(Case::MaxPool([n, c, h2, w2]));
    conv(&mut v, c, h4, w4, c, 3, 1, false);
    v.push(Case::BatchNorm([n, c, h4, w4]));
    for (cin, cout, hi, wi, ho, wo) in [
        (c, 2 * c, h4, w4, h8, w8),
        (2 * c, 4 * c, h8, w8, h16, w16),
        (4 * c, 8 * c, h16, w16, h32, w32),
    ] {
        conv(&mut v, cin, hi, wi, cout, 3, 2, false);
        conv(&mut v, cout, ho, wo, cout, 3, 1, false);
        conv(&mut v, cin, hi, wi, cout, 1, 2, false);
    }
    for (cup, hi, wi, cskip, cout) in [
        (8 * c, h32, w32, 4 * c, 4 * c),
        (4 * c, h16, w16, 2 * c, 2 * c),
        (2 * c, h8, w8, c, c),
    ] {
        v.push(Case::Upsample([n, cup, hi, wi]));
        conv(&mut v, cup + cskip, 2 * hi, 2 * wi, cout, 3, 1, false);
        conv(&mut v, cout, 2 * hi, 2 * wi, cout, 3, 1, false);
    }
    conv(&mut v, c, h4, w4, 3, 1, 1, true);
    let mut out: Vec<Case> = Vec::new();
    for x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

fn dims(s: &[usize; 4]) -> String {
    format!("{}x{}x{}x{}", s[0], s[1], s[2], s[3])
}

fn randv(n: usize, seed: u64) -> Vec<f32> {
    Tensor::<f32>::randn(&[n], 0.0, 1.0, seed).to_vec()
}

/// One kernel call at one shape, ready to run repeatedly (its buffers allocated).
pub struct KernelRun {
    /// Kernel, size and direction, e.g. `conv3x3_s1_bwd_input`.
    pub op: String,
    /// Input shape, as in [`BenchRecord::shape`].
    pub shape: String,
    /// Floating-point operations per call (convs only: the direct count, whatever the
    /// algorithm).
    pub flops: Option<f64>,
    /// The conv's algorithm ([`BenchRecord::algo`]).
    pub algo: Option<&'static str>,
    /// The conv's plan ([`BenchRecord::plan`]).
    pub plan: Option<&'static str>,
    /// Runs the kernel once.
    pub run: Box<dyn FnMut()>,
}

/// A de-duplicated layer shape of the net; [`KernelCase::build`] allocates its buffers.
pub struct KernelCase(Case);

/// Every distinct kernel shape of the net at `batch x 3 x h x w` for each size, base width `width`.
pub fn kernel_cases(sizes: &[(usize, usize)], batch: usize, width: usize) -> Vec<KernelCase> {
    let mut seen = Vec::new();
    for &(h, w) in sizes {
        for case in net_cases(batch, h, w, width) {
            if !seen.contains(&case) {
                seen.push(case);
            }
        }
    }
    seen.into_iter().map(KernelCase).collect()
}

impl KernelCase {
    /// The case's convolution geometry, if it is a convolution.
    pub fn conv_geom(&self) -> Option<Conv2dGeom> {
        match self.0 {
            Case::Conv { g, .. } => Some(g),
            _ => None,
        }
    }

    /// The op names [`build`](Self::build) would give, without allocating anything.
    pub fn op_names(&self) -> Vec<String> {
        let (base, dirs): (String, &[&str]) = match self.0 {
            Case::Conv { g, .. } => (
                format!("conv{}x{}_s{}", g.kh, g.kw, g.stride),
                &["_fwd", "_bwd_input", "_bwd_weight"],
            ),
            Case::MaxPool(_) => ("maxpool3x3_s2".into(), &["_fwd", "_bwd"]),
            Case::BatchNorm(_) => ("bn_train".into(), &["_fwd", "_bwd"]),
            Case::Upsample(_) => ("upsample2x".into(), &["_fwd", "_bwd"]),
        };
        dirs.iter().map(|d| format!("{base}{d}")).collect()
    }

    /// The `shape` field of the case's rows: `NxCinxHxW->Cout` for convs, `NxCxHxW` of the
    /// input otherwise.
    pub fn shape(&self) -> String {
        match self.0 {
            Case::Conv { g, .. } => format!("{}x{}x{}x{}->{}", g.n, g.c_in, g.h, g.w, g.c_out),
            Case::MaxPool(s) | Case::BatchNorm(s) | Case::Upsample(s) => dims(&s),
        }
    }

    /// The case's calls, one per direction (fwd, bwd_input, bwd_weight / fwd, bwd).
    pub fn build(&self) -> Vec<KernelRun> {
        use std::sync::Arc;
        let k = |op: &str, shape: &str, flops: Option<f64>, run: Box<dyn FnMut()>| KernelRun {
            op: op.into(),
            shape: shape.into(),
            flops,
            algo: None,
            plan: None,
            run,
        };
        match self.0 {
            Case::Conv { g, bias } => {
                let base = format!("conv{}x{}_s{}", g.kh, g.kw, g.stride);
                let shape = self.shape();
                let x = Arc::new(randv(g.x_len(), 1));
                let wt = Arc::new(randv(g.w_len(), 2));
                let gy = Arc::new(randv(g.y_len(), 3));
                let b = bias.then(|| randv(g.c_out, 4));
                let fl = Some(g.flops());
                let (x1, w1, w2, x3, g2, g3) = (x.clone(), wt.clone(), wt, x, gy.clone(), gy);
                // Outputs aligned as the engine's conv ops allocate them (ops::zeros_aligned).
                let mut y = Aligned::filled(g.y_len(), 0.0f32, 1 << 14);
                let mut gx = Aligned::filled(g.x_len(), 0.0f32, 1 << 14);
                let mut gw = Aligned::filled(g.w_len(), 0.0f32, 1 << 14);
                // One direction's call, with the algorithm it runs by.
                let conv = |dir: &str, d: ConvDirection, run: Box<dyn FnMut()>| KernelRun {
                    algo: Some(conv2d_algorithm::<f32>(&g, d).name()),
                    plan: Some(furrow_kernels::plan::choose::<f32>(&g, d).name()),
                    ..k(&format!("{base}{dir}"), &shape, fl, run)
                };
                vec![
                    conv(
                        "_fwd",
                        ConvDirection::Forward,
                        Box::new(move || {
                            conv2d_forward(&x1, &w1, b.as_deref(), &g, y.as_mut_slice())
                        }),
                    ),
                    conv(
                        "_bwd_input",
                        ConvDirection::BackwardInput,
                        Box::new(move || conv2d_backward_input(&g2, &w2, &g, gx.as_mut_slice())),
                    ),
                    conv(
                        "_bwd_weight",
                        ConvDirection::BackwardWeight,
                        Box::new(move || conv2d_backward_weight(&x3, &g3, &g, gw.as_mut_slice())),
                    ),
                ]
            }
            Case::MaxPool(s) => {
                let g = Pool2dGeom {
                    n: s[0],
                    c: s[1],
                    h: s[2],
                    w: s[3],
                    k: 3,
                    stride: 2,
                    pad: 1,
                };
                let x = randv(g.x_len(), 5);
                let (mut y, mut idx) = (vec![0.0; g.y_len()], vec![0u32; g.y_len()]);
                max_pool2d_forward(&x, &g, &mut y, &mut idx);
                let (gy, idx2) = (y.clone(), idx.clone());
                let mut gx = vec![0.0; g.x_len()];
                vec![
                    k(
                        "maxpool3x3_s2_fwd",
                        &dims(&s),
                        None,
                        Box::new(move || max_pool2d_forward(&x, &g, &mut y, &mut idx)),
                    ),
                    k(
                        "maxpool3x3_s2_bwd",
                        &dims(&s),
                        None,
                        Box::new(move || max_pool2d_scatter(&gy, &idx2, &g, &mut gx)),
                    ),
                ]
            }
            Case::BatchNorm(s) => {
                let (n, c, hw) = (s[0], s[1], s[2] * s[3]);
                let x = Arc::new(randv(n * c * hw, 6));
                let gy = randv(n * c * hw, 7);
                let gamma = Arc::new(vec![1.0f32; c]);
                let beta = vec![0.0f32; c];
                let (x1, g1) = (x.clone(), gamma.clone());
                let mut y = vec![0.0; n * c * hw];
                let mut gx = vec![0.0; n * c * hw];
                let (m, v) = batch_norm_stats(&x, n, c, hw);
                let inv: Vec<f32> = v.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
                vec![
                    k(
                        "bn_train_fwd",
                        &dims(&s),
                        None,
                        Box::new(move || {
                            let (m, v) = batch_norm_stats(&x1, n, c, hw);
                            let inv: Vec<f32> = v.iter().map(|v| 1.0 / (v + 1e-5).sqrt()).collect();
                            batch_norm_apply(&x1, n, c, hw, &m, &inv, &g1, &beta, false, &mut y);
                        }),
                    ),
                    k(
                        "bn_train_bwd",
                        &dims(&s),
                        None,
                        // As the engine's no-graph backward: the forward's saved statistics, then
                        // the two per-channel sums and the input gradient in one fused pass.
                        Box::new(move || {
                            batch_norm_backward(&x, &gy, n, c, hw, &m, &inv, &gamma, Some(&mut gx));
                        }),
                    ),
                ]
            }
            Case::Upsample(s) => {
                let (planes, hh, ww) = (s[0] * s[1], s[2], s[3]);
                let x = randv(planes * hh * ww, 8);
                let gy = randv(planes * 4 * hh * ww, 9);
                let (mut y, mut gx) =
                    (vec![0.0; planes * 4 * hh * ww], vec![0.0; planes * hh * ww]);
                vec![
                    k(
                        "upsample2x_fwd",
                        &dims(&s),
                        None,
                        Box::new(move || {
                            upsample_bilinear2d(&x, planes, hh, ww, 2 * hh, 2 * ww, true, &mut y)
                        }),
                    ),
                    k(
                        "upsample2x_bwd",
                        &dims(&s),
                        None,
                        Box::new(move || {
                            upsample_bilinear2d_adjoint(
                                &gy,
                                planes,
                                hh,
                                ww,
                                2 * hh,
                                2 * ww,
                                true,
                                &mut gx,
                            )
                        }),
                    ),
                ]
            }
        }
    }
}

/// How [`kernel_bench`] times each op: the protocol of the PyTorch anchor
/// (`scripts/torch_kernels_bench.py`), so that the two sides are measured alike.
#[derive(Clone, Copy, Debug)]
pub struct KernelBenchOpts {
    /// Keep repeating each op for at least this many seconds.
    pub min_time: f64,
    /// Re-measure noisy rows (median over 1.5x the fastest call) up to this many more times,
    /// keeping the attempt with the lowest median.
    pub retries: usize,
    /// Seconds after which no re-measurement starts.
    pub budget_s: f64,
}

impl Default for KernelBenchOpts {
    fn default() -> Self {
        KernelBenchOpts {
            min_time: 0.4,
            retries: 3,
            budget_s: 150.0,
        }
    }
}

/// A row whose timing a burst of load elsewhere may have decided (the anchor's rule).
pub fn is_noisy(r: &BenchRecord) -> bool {
    r.median_s > 1.5 * r.min_s
}

/// Measures every kernel and direction of the net at `batch x 3 x h x w` for each size.
///
/// `filter` keeps only ops whose name contains it, and `shape` only the cases of that shape
/// ([`KernelCase::shape`]; `scripts/bench_kernels_interleaved.py` measures one shape at a time
/// this way, alternating with PyTorch). Each op is timed (3 warm calls, then at
/// least 7 calls and `min_time` seconds, at most 200 calls); noisy rows ([`is_noisy`]) are
/// measured again, as the PyTorch anchor does. `on_op` hears each op's name before it is
/// timed (for progress). Returns the records in the net's order with the number of attempts
/// each took.
pub fn kernel_bench(
    sizes: &[(usize, usize)],
    batch: usize,
    width: usize,
    opts: KernelBenchOpts,
    filter: Option<&str>,
    shape: Option<&str>,
    mut on_op: impl FnMut(&str),
) -> Vec<(BenchRecord, usize)> {
    let start = Instant::now();
    let cases: Vec<KernelCase> = kernel_cases(sizes, batch, width)
        .into_iter()
        .filter(|c| filter.is_none_or(|p| c.op_names().iter().any(|n| n.contains(p))))
        .filter(|c| shape.is_none_or(|s| c.shape() == s))
        .collect();
    // Per case, its rows (None until measured) and attempts.
    let mut rows: Vec<Vec<Option<(BenchRecord, usize)>>> = vec![Vec::new(); cases.len()];
    for round in 0..=opts.retries {
        for (case, out) in cases.iter().zip(rows.iter_mut()) {
            let retry = round > 0;
            if retry
                && (start.elapsed().as_secs_f64() > opts.budget_s
                    || !out.iter().flatten().any(|(r, _)| is_noisy(r)))
            {
                continue;
            }
            for (i, mut r) in case
                .build()
                .into_iter()
                .filter(|r| filter.is_none_or(|p| r.op.contains(p)))
                .enumerate()
            {
                if out.len() <= i {
                    out.push(None);
                }
                if out[i].as_ref().is_some_and(|(old, _)| !is_noisy(old)) {
                    continue;
                }
                on_op(&format!("{} {}", r.op, r.shape));
                let (median_s, min_s, reps) = time_it(&mut r.run, 3, 7, opts.min_time, 200);
                let new = BenchRecord {
                    op: r.op,
                    shape: r.shape,
                    median_s,
                    min_s,
                    reps,
                    gflops: r.flops.map(|fl| fl / median_s / 1e9),
                    peak_rss_mib: None,
                    algo: r.algo,
                    plan: r.plan,
                };
                out[i] = Some(match out[i].take() {
                    Some((old, n)) if old.median_s <= new.median_s => (old, n + 1),
                    Some((_, n)) => (new, n + 1),
                    None => (new, 1),
                });
            }
        }
    }
    rows.into_iter().flatten().flatten().collect()
}

/// Times the eval-mode forward of a width-`width` net on `batch x 3 x h x w` (no graph kept).
pub fn forward_bench(
    h: usize,
    w: usize,
    batch: usize,
    width: usize,
    min_time: f64,
) -> crate::Result<BenchRecord> {
    use crate::model::{BnMode, KeypointNet};
    let net = KeypointNet::try_new(width)?;
    let n = net.num_params()? as u128;
    crate::limits::check_memory(
        &format!("the forward of {batch}x3x{h}x{w} images through a width-{width} net"),
        (n * 4).saturating_add(net.activation_bytes(batch, h, w, 4, false)),
    )?;
    let (params, bn) = net.try_init::<f32>(0)?;
    let params = params.detached();
    let x = Tensor::<f32>::randn(&[batch, 3, h, w], 0.0, 1.0, 1);
    net.forward(&params, &x, BnMode::Eval(&bn))?;
    let mut err = None;
    let (median_s, min_s, reps) = time_it(
        || {
            if let Err(e) = crate::no_grad(|| net.forward(&params, &x, BnMode::Eval(&bn))) {
                err = Some(e);
            }
        },
        1,
        5,
        min_time,
        1000,
    );
    if let Some(e) = err {
        return Err(e);
    }
    Ok(BenchRecord {
        op: "forward_eval".into(),
        shape: format!("{batch}x3x{h}x{w}"),
        median_s,
        min_s,
        reps,
        gflops: None,
        peak_rss_mib: peak_rss_mib(),
        algo: None,
        plan: None,
    })
}

/// Settings of one MAML++ meta-iteration benchmark (the work of `../shared/anchors/pytorch/maml_step.py`).
#[derive(Clone, Debug)]
pub struct MamlBench {
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Support (and query) images per task.
    pub k: usize,
    /// Inner steps.
    pub steps: usize,
    /// Tasks per meta-batch.
    pub tasks: usize,
    /// Second order (create_graph through the inner steps) or first.
    pub second_order: bool,
    /// Adapt only the head (ANIL).
    pub anil: bool,
    /// Timed iterations (after one untimed).
    pub iters: usize,
    /// Encoder base width.
    pub width: usize,
}

/// Times MAML++ meta-iterations (LSLR inner updates, multi-step query loss, Adam step) of the
/// keypoint net at random init on random data, like the PyTorch anchor.
pub fn maml_bench(c: &MamlBench) -> crate::Result<BenchRecord> {
    use crate::learn::{meta_gradient, Episode, InnerLoop};
    use crate::model::KeypointNet;
    use crate::optim::Adam;
    use std::collections::BTreeMap;
    let net = KeypointNet::try_new(c.width)?;
    maml_memory_check(&net, c.k, c.tasks, c.steps, c.h, c.w)?;
    let (params, _) = net.try_init::<f32>(0)?;
    let mut all: BTreeMap<String, Tensor<f32>> = params.tensors.clone();
    for n in params.names() {
        all.insert(
            format!("lslr.{n}"),
            Tensor::full(&[c.steps], 0.4).requires_grad_(),
        );
    }
    let (oh, ow) = (c.h / 4, c.w / 4);
    let batch = |seed: u64| -> crate::Result<(Tensor<f32>, Tensor<f32>)> {
        let x = Tensor::randn(&[c.k, 3, c.h, c.w], 0.0, 1.0, seed);
        let t = Tensor::randn(&[c.k, 3, oh * ow], 0.0, 1.0, seed + 1)
            .softmax(-1)?
            .reshape(&[c.k, 3, oh, ow])?;
        Ok((x, t))
    };
    let data: Vec<_> = (0..c.tasks)
        .map(|i| Ok((batch(10 * i as u64)?, batch(10 * i as u64 + 5)?)))
        .collect::<crate::Result<_>>()?;
    let msl = vec![1.0 / c.steps as f64; c.steps];
    let mut opt = Adam::<f32>::new(1e-3);
    let anil = c.anil;
    let adapt = move |n: &str| !anil || n.starts_with("head");
    let inner = InnerLoop {
        steps: c.steps,
        second_order: c.second_order,
        adapt: &adapt,
    };
    let mut times = Vec::new();
    let mut profile = Vec::new();
    let mut convs = Vec::new();
    for it in 0..=c.iters {
        let t0 = Instant::now();
        crate::profile::reset();
        let p = crate::model::ParamMap {
            tensors: all
                .iter()
                .filter(|(k, _)| !k.starts_with("lslr."))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        };
        let lrs: BTreeMap<String, Tensor<f32>> = all
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("lslr.").map(|n| (n.to_string(), v.clone())))
            .collect();
        let eps: Vec<Episode<f32>> = data
            .iter()
            .map(|((xs, ts), (xq, tq))| Episode {
                support_x: xs,
                support_t: ts,
                query_x: xq,
                query_t: tq,
            })
            .collect();
        let g = meta_gradient(&net, &p, &lrs, &eps, &inner, &msl, None)?;
        let mut grads = g.params;
        grads.extend(g.lrs.into_iter().map(|(k, v)| (format!("lslr.{k}"), v)));
        opt.step(&mut all, &grads)?;
        crate::profile::lap("adam_step");
        if it > 0 {
            times.push(t0.elapsed().as_secs_f64());
            if it == 1 {
                profile = crate::profile::take();
                convs = crate::profile::take_convs();
            }
        }
    }
    if crate::profile::enabled() {
        eprintln!(
            "FURROW_PROFILE: first timed iteration, by op (main thread wall time)\n{}",
            crate::profile::format_table(&profile)
        );
        eprintln!(
            "FURROW_PROFILE: the same iteration's convolutions, by geometry (kernel calls)\n{}",
            crate::profile::format_conv_table(&convs)
        );
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Ok(BenchRecord {
        op: format!(
            "maml_step_order{}{}",
            if c.second_order { 2 } else { 1 },
            if c.anil { "_anil" } else { "" }
        ),
        shape: format!("{}x3x{}x{}", c.k, c.h, c.w),
        median_s: times[times.len() / 2],
        min_s: times[0],
        reps: times.len(),
        gflops: None,
        peak_rss_mib: peak_rss_mib(),
        algo: None,
        plan: None,
    })
}

/// Refuses a MAML configuration whose graph cannot fit: the parameters with their LSLR
/// rates, Adam moments and one set of fast weights per inner step, and per task the
/// activations of `steps + 1` forward passes of `k` images kept for the meta-gradient (a lower
/// bound).
pub fn maml_memory_check(
    net: &crate::model::KeypointNet,
    k: usize,
    tasks: usize,
    steps: usize,
    h: usize,
    w: usize,
) -> crate::Result<()> {
    use crate::limits::product;
    let n = net.num_params()? as u128;
    let params = product(&[n, 4, 4 + steps as u128]);
    let acts = product(&[
        net.activation_bytes(k, h, w, 4, true),
        steps as u128 + 1,
        tasks as u128,
    ]);
    crate::limits::check_memory(
        &format!(
            "{tasks} task(s) of {k} images of {h}x{w} through {steps} inner step(s) of a \
             width-{} net",
            net.width
        ),
        params.saturating_add(acts),
    )
}
