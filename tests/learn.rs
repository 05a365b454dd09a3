//! The learner building blocks: Adam, SGD, MAML++'s meta-gradient over a meta-batch with
//! per-step BN statistics (BNRS), first against second order.

use furrow::learn::{meta_gradient, msl_weights, Episode, InnerLoop};
use furrow::model::{BnState, KeypointNet, ParamMap};
use furrow::optim::{sgd_step, Adam};
use furrow::Tensor;
use std::collections::BTreeMap;

#[test]
fn adam_first_step_moves_each_weight_by_lr_against_the_gradient_sign() {
    let mut p: BTreeMap<String, Tensor<f64>> = [(
        "w".to_string(),
        Tensor::from_vec(vec![1.0, -2.0, 3.0], &[3]).unwrap(),
    )]
    .into();
    let g: BTreeMap<String, Tensor<f64>> = [(
        "w".to_string(),
        Tensor::from_vec(vec![0.5, -4.0, 1e-3], &[3]).unwrap(),
    )]
    .into();
    let mut opt = Adam::new(0.1);
    opt.step(&mut p, &g).unwrap();
    let w = p["w"].to_vec();
    // After bias correction m/sqrt(v) = g/|g|, so the first step is lr * sign(g) (up to eps).
    for (got, want) in w.iter().zip([0.9, -1.9, 2.9]) {
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
    assert!(p["w"].requires_grad());
    // A second, equal gradient gives the same step again.
    opt.step(&mut p, &g).unwrap();
    assert!((p["w"].to_vec()[0] - 0.8).abs() < 1e-6);
    // Errors: unknown name, wrong shape, NaN gradient.
    let bad: BTreeMap<String, Tensor<f64>> = [("v".to_string(), Tensor::zeros(&[3]))].into();
    assert!(opt.step(&mut p, &bad).is_err());
    let bad: BTreeMap<String, Tensor<f64>> = [("w".to_string(), Tensor::zeros(&[2]))].into();
    assert!(opt
        .step(&mut p, &bad)
        .unwrap_err()
        .to_string()
        .contains("[2]"));
    let bad: BTreeMap<String, Tensor<f64>> =
        [("w".to_string(), Tensor::full(&[3], f64::NAN))].into();
    assert!(opt
        .step(&mut p, &bad)
        .unwrap_err()
        .to_string()
        .contains("not finite"));
    // A parameter that changed size since the last step: its moments no longer fit.
    let mut p2: BTreeMap<String, Tensor<f64>> = [("w".to_string(), Tensor::zeros(&[4]))].into();
    let g2: BTreeMap<String, Tensor<f64>> = [("w".to_string(), Tensor::ones(&[4]))].into();
    assert!(opt
        .step(&mut p2, &g2)
        .unwrap_err()
        .to_string()
        .contains("moments"));
    sgd_step(&mut p, &g, 1.0).unwrap();
    assert!((p["w"].to_vec()[0] - 0.3).abs() < 1e-6);
}

#[test]
fn adam_on_a_large_tensor_matches_the_textbook_update() {
    // 50_000 elements: several parallel chunks, the last one partial.
    let n = 50_000;
    let p0: Vec<f64> = (0..n).map(|i| (i % 97) as f64 * 0.01 - 0.5).collect();
    let g0: Vec<f64> = (0..n)
        .map(|i| ((i * 31) % 89) as f64 * 0.02 - 0.9)
        .collect();
    let mut p: BTreeMap<String, Tensor<f64>> =
        [("w".to_string(), Tensor::from_vec(p0.clone(), &[n]).unwrap())].into();
    let g: BTreeMap<String, Tensor<f64>> =
        [("w".to_string(), Tensor::from_vec(g0.clone(), &[n]).unwrap())].into();
    let mut opt = Adam::new(0.01);
    opt.step(&mut p, &g).unwrap();
    opt.step(&mut p, &g).unwrap();
    let (b1, b2, eps, lr) = (0.9f64, 0.999f64, 1e-8, 0.01);
    let got = p["w"].to_vec();
    for i in 0..n {
        let (mut w, mut m, mut v) = (p0[i], 0.0, 0.0);
        for t in 1..=2 {
            m = b1 * m + (1.0 - b1) * g0[i];
            v = b2 * v + (1.0 - b2) * g0[i] * g0[i];
            let (mh, vh) = (m / (1.0 - b1.powi(t)), v / (1.0 - b2.powi(t)));
            w -= lr * mh / (vh.sqrt() + eps);
        }
        assert!((got[i] - w).abs() < 1e-12, "element {i}: {} vs {w}", got[i]);
    }
}

/// A width-2 net, its weights, rates 0.1 for 2 steps, and two tasks' data.
type Tiny = (
    KeypointNet,
    ParamMap<f64>,
    BTreeMap<String, Tensor<f64>>,
    Vec<[Tensor<f64>; 4]>,
);

fn tiny() -> Tiny {
    let net = KeypointNet::new(2);
    let (p, _) = net.init::<f64>(1);
    let lrs = p
        .names()
        .into_iter()
        .map(|n| (n, Tensor::full(&[2], 0.1).requires_grad_()))
        .collect();
    let t = |seed| {
        Tensor::<f64>::rand_uniform(&[2, 3, 64], 0.0, 1.0, seed)
            .softmax(-1)
            .unwrap()
            .reshape(&[2, 3, 8, 8])
            .unwrap()
    };
    let tasks = (0..2)
        .map(|i| {
            [
                Tensor::randn(&[2, 3, 32, 32], 0.0, 1.0, 10 + i),
                t(20 + i),
                Tensor::randn(&[2, 3, 32, 32], 0.0, 1.0, 30 + i),
                t(40 + i),
            ]
        })
        .collect();
    (net, p, lrs, tasks)
}

#[test]
fn meta_gradient_sums_tasks_and_updates_per_step_statistics() {
    let (net, p, lrs, data) = tiny();
    let eps: Vec<Episode<f64>> = data
        .iter()
        .map(|d| Episode {
            support_x: &d[0],
            support_t: &d[1],
            query_x: &d[2],
            query_t: &d[3],
        })
        .collect();
    let all = |_: &str| true;
    let inner = InnerLoop {
        steps: 2,
        second_order: true,
        adapt: &all,
    };
    let msl = msl_weights(2, 0, 10);
    let mut bnrs: Vec<BnState<f64>> = (0..2).map(|_| net.fresh_bn_state()).collect();
    let both = meta_gradient(&net, &p, &lrs, &eps, &inner, &msl, Some(&mut bnrs)).unwrap();
    // BNRS: each step's statistics saw one support pass per task.
    assert_eq!(bnrs[0].get("layer1.0.bn1").unwrap().num_batches_tracked, 2);
    assert_eq!(bnrs[1].get("up3.conv.4").unwrap().num_batches_tracked, 2);
    assert_ne!(
        bnrs[0].get("bn1").unwrap().mean,
        bnrs[1].get("bn1").unwrap().mean
    );
    // The meta-batch's gradient is the sum of the tasks' gradients.
    let one = meta_gradient(&net, &p, &lrs, &eps[..1], &inner, &msl, None).unwrap();
    let two = meta_gradient(&net, &p, &lrs, &eps[1..], &inner, &msl, None).unwrap();
    assert!((both.loss - one.loss - two.loss).abs() < 1e-12);
    for n in ["conv1.weight", "layer3.1.bn2.bias", "head.weight"] {
        let s: Vec<f64> = one.params[n]
            .to_vec()
            .iter()
            .zip(two.params[n].to_vec())
            .map(|(a, b)| a + b)
            .collect();
        for (a, b) in both.params[n].to_vec().iter().zip(&s) {
            assert!((a - b).abs() < 1e-12 * (1.0 + b.abs()), "{n}");
        }
    }
    assert_eq!(both.lrs.len(), p.tensors.len());
    // First order differs from second order (the inner gradients' derivative is missing).
    let fo = InnerLoop {
        steps: 2,
        second_order: false,
        adapt: &all,
    };
    let first = meta_gradient(&net, &p, &lrs, &eps, &fo, &msl, None).unwrap();
    assert!((first.loss - both.loss).abs() < 1e-12, "same forward");
    let d: f64 = first.params["layer2.0.conv1.weight"]
        .to_vec()
        .iter()
        .zip(both.params["layer2.0.conv1.weight"].to_vec())
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(
        d > 1e-9,
        "first and second order meta-gradients should differ"
    );
    // Wrong number of MSL weights is refused.
    assert!(meta_gradient(&net, &p, &lrs, &eps, &inner, &[1.0], None).is_err());
}

#[test]
fn anil_adapts_only_the_head() {
    let (net, p, lrs, data) = tiny();
    let ep = Episode {
        support_x: &data[0][0],
        support_t: &data[0][1],
        query_x: &data[0][2],
        query_t: &data[0][3],
    };
    let head = |n: &str| n.starts_with("head");
    let inner = InnerLoop {
        steps: 2,
        second_order: true,
        adapt: &head,
    };
    let out = inner.run(&net, &p, &lrs, &ep, None, true).unwrap();
    assert_eq!(out.query_losses.len(), 2);
    assert_eq!(
        out.fast.get("conv1.weight").unwrap().id(),
        p.get("conv1.weight").unwrap().id()
    );
    assert_ne!(
        out.fast.get("head.weight").unwrap().to_vec(),
        p.get("head.weight").unwrap().to_vec()
    );
    let g = meta_gradient(&net, &p, &lrs, &[ep], &inner, &[0.0, 1.0], None).unwrap();
    assert_eq!(
        g.lrs.keys().collect::<Vec<_>>(),
        vec!["head.bias", "head.weight"]
    );
    assert!(
        g.params.contains_key("layer1.0.conv1.weight"),
        "the shared encoder still gets a meta-gradient"
    );
}
