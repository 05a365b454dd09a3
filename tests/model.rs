//! The keypoint net: shapes, parameter names, whole-net gradient check, loss and metric,
//! checkpoints and every kind of bad weights file.

use furrow::check::{gradcheck, CheckOptions};
use furrow::io::{
    load_checkpoint, load_torchvision_encoder, save_checkpoint, RawData, RawTensor, TensorFile,
};
use furrow::model::{keypoint_l1, kl_div_batchmean, BnMode, KeypointNet};
use furrow::{no_grad, Tensor};
use std::collections::BTreeMap;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("furrow-model-tests-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

#[test]
fn output_is_three_maps_at_quarter_resolution() {
    let net = KeypointNet::new(4);
    let (p, mut bn) = net.init::<f32>(0);
    let x = Tensor::<f32>::randn(&[2, 3, 64, 96], 0.0, 1.0, 1);
    let y = net.forward(&p, &x, BnMode::Train(Some(&mut bn))).unwrap();
    assert_eq!(y.shape(), &[2, 3, 16, 24]);
    assert_eq!(bn.get("layer1.0.bn1").unwrap().num_batches_tracked, 1);
    let e = net
        .forward(&p, &Tensor::zeros(&[1, 3, 60, 96]), BnMode::Eval(&bn))
        .unwrap_err()
        .to_string();
    assert!(e.contains("multiples of 32") && e.contains("60x96"), "{e}");
    assert!(net
        .forward(&p, &Tensor::zeros(&[1, 1, 64, 64]), BnMode::Eval(&bn))
        .is_err());
}

#[test]
fn full_width_has_resnet18_encoder_names_and_sizes() {
    let net = KeypointNet::default();
    let specs = net.param_specs();
    let enc: usize = specs
        .iter()
        .filter(|s| furrow::io::weights::is_encoder_name(&s.name))
        .map(|s| s.shape.iter().product::<usize>())
        .sum();
    // torchvision resnet18 has 11,689,512 parameters, 513,000 of them in fc.
    assert_eq!(enc, 11_689_512 - 513_000);
    for n in [
        "conv1.weight",
        "layer1.0.conv1.weight",
        "layer2.0.downsample.0.weight",
        "layer4.1.bn2.bias",
        "up1.conv.0.weight",
        "up1.conv.4.weight",
        "up3.conv.3.weight",
        "head.weight",
        "head.bias",
    ] {
        assert!(specs.iter().any(|s| s.name == n), "{n} missing");
    }
    assert!(!specs
        .iter()
        .any(|s| s.name == "layer1.0.downsample.0.weight"));
    let up1 = specs
        .iter()
        .find(|s| s.name == "up1.conv.0.weight")
        .unwrap();
    assert_eq!(up1.shape, vec![256, 768, 3, 3]);
    assert_eq!(net.bn_layers().len(), 26);
}

#[test]
fn initialisation_is_seeded_and_pytorch_like() {
    let net = KeypointNet::new(8);
    let (a, _) = net.init::<f32>(3);
    let (b, _) = net.init::<f32>(3);
    let (c, _) = net.init::<f32>(4);
    assert_eq!(
        a.get("layer2.0.conv1.weight").unwrap().to_vec(),
        b.get("layer2.0.conv1.weight").unwrap().to_vec()
    );
    assert_ne!(
        a.get("layer2.0.conv1.weight").unwrap().to_vec(),
        c.get("layer2.0.conv1.weight").unwrap().to_vec()
    );
    // kaiming_uniform(a=sqrt 5): |w| <= 1/sqrt(fan_in); BN weight 1, bias 0.
    let w = a.get("layer2.0.conv1.weight").unwrap().to_vec();
    let bound = 1.0 / ((8 * 9) as f32).sqrt();
    assert!(w.iter().all(|v| v.abs() <= bound) && w.iter().any(|v| v.abs() > 0.9 * bound));
    assert!(a
        .get("bn1.weight")
        .unwrap()
        .to_vec()
        .iter()
        .all(|&v| v == 1.0));
    assert!(a
        .get("up2.conv.4.bias")
        .unwrap()
        .to_vec()
        .iter()
        .all(|&v| v == 0.0));
}

#[test]
fn whole_net_loss_passes_gradcheck_in_f64() {
    let net = KeypointNet::new(2);
    let (p, _) = net.init::<f64>(5);
    // BN affine parameters away from their trivial init, so their gradients are exercised.
    let x0 = Tensor::<f64>::randn(&[2, 3, 32, 32], 0.0, 1.0, 6);
    let target = Tensor::<f64>::rand_uniform(&[2, 3, 8, 8], 0.0, 1.0, 7)
        .reshape(&[2, 3, 64])
        .unwrap()
        .softmax(-1)
        .unwrap()
        .reshape(&[2, 3, 8, 8])
        .unwrap();
    let checked = [
        "head.weight",
        "head.bias",
        "bn1.weight",
        "layer3.1.bn2.bias",
        "up1.conv.1.weight",
        "layer4.0.downsample.0.weight",
    ];
    let mut inputs: Vec<Tensor<f64>> = checked
        .iter()
        .map(|n| p.get(n).unwrap().detach().requires_grad_())
        .collect();
    // The input enters through a 4x4 patch, so the check stays small.
    inputs.push(Tensor::<f64>::randn(&[2, 3, 4, 4], 0.0, 1.0, 8).requires_grad_());
    let f = |t: &[Tensor<f64>]| {
        let mut q = p.detached();
        for (n, v) in checked.iter().zip(t) {
            q.insert(*n, v.clone());
        }
        let patch = t[checked.len()].pad_axis(2, 10, 32)?.pad_axis(3, 20, 32)?;
        let x = x0.add(&patch)?;
        kl_div_batchmean(&net.forward(&q, &x, BnMode::Train(None))?, &target)
    };
    gradcheck(f, &inputs, &CheckOptions::default()).unwrap();
}

#[test]
fn kl_loss_and_l1_metric() {
    let t = Tensor::<f64>::rand_uniform(&[2, 3, 4, 5], 0.0, 1.0, 1)
        .reshape(&[2, 3, 20])
        .unwrap()
        .softmax(-1)
        .unwrap()
        .reshape(&[2, 3, 4, 5])
        .unwrap();
    // KL(t || softmax(log t)) = 0, and > 0 for other logits.
    assert!(
        kl_div_batchmean(&t.log().unwrap(), &t)
            .unwrap()
            .item()
            .unwrap()
            .abs()
            < 1e-12
    );
    assert!(
        kl_div_batchmean(&Tensor::zeros(&[2, 3, 4, 5]), &t)
            .unwrap()
            .item()
            .unwrap()
            > 0.0
    );
    assert!(kl_div_batchmean(&Tensor::<f64>::zeros(&[2, 3, 4, 4]), &t).is_err());
    // One image, keypoints at (row, col): predicted (0,0), (1,2), (3,4); targets (0,1), (1,2), (0,0).
    let mut p = vec![0.0; 3 * 20];
    let mut q = vec![0.0; 3 * 20];
    for (k, (pr, qr)) in [((0, 0), (0, 1)), ((1, 2), (1, 2)), ((3, 4), (0, 0))]
        .iter()
        .enumerate()
    {
        p[k * 20 + pr.0 * 5 + pr.1] = 1.0;
        q[k * 20 + qr.0 * 5 + qr.1] = 1.0;
    }
    let (p, q) = (
        Tensor::<f64>::from_vec(p, &[1, 3, 4, 5]).unwrap(),
        Tensor::<f64>::from_vec(q, &[1, 3, 4, 5]).unwrap(),
    );
    assert_eq!(keypoint_l1(&p, &q).unwrap(), 1.0 + 0.0 + 7.0);
}

#[test]
fn checkpoint_round_trip_f32_and_f64() {
    fn round<T: furrow::Float>(name: &str) {
        let net = KeypointNet::new(4);
        let (p, mut bn) = net.init::<T>(9);
        no_grad(|| {
            net.forward(
                &p,
                &Tensor::randn(&[2, 3, 32, 32], 0.0, 1.0, 1),
                BnMode::Train(Some(&mut bn)),
            )
            .unwrap()
        });
        let mut extra = BTreeMap::new();
        extra.insert(
            "learner.lslr.head.weight".to_string(),
            Tensor::<T>::full(&[3], T::from_f64(0.4)),
        );
        let meta: BTreeMap<String, String> = [("episode".to_string(), "17".to_string())].into();
        let path = tmp(name);
        save_checkpoint(&path, &net, &p, &bn, &extra, &meta).unwrap();
        let c = load_checkpoint::<T>(&path, &net, false).unwrap();
        for (k, v) in &p.tensors {
            assert_eq!(c.params.get(k).unwrap().to_vec(), v.to_vec(), "{k}");
        }
        assert_eq!(c.bn, bn);
        assert_eq!(
            c.extra["learner.lslr.head.weight"].to_vec(),
            extra["learner.lslr.head.weight"].to_vec()
        );
        assert_eq!(c.metadata["episode"], "17");
        assert_eq!(c.metadata["width"], "4");
        // A different width is refused with the tensor named.
        let e = load_checkpoint::<T>(&path, &KeypointNet::new(8), false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("conv1.weight") && e.contains("shape"), "{e}");
    }
    round::<f32>("ck32.safetensors");
    round::<f64>("ck64.safetensors");
}

/// A valid width-4 checkpoint's tensors, to break in different ways.
fn good_file(tag: &str) -> TensorFile {
    let net = KeypointNet::new(4);
    let (p, bn) = net.init::<f32>(1);
    // One file per test: tests run in parallel.
    let path = tmp(&format!("good-{tag}.safetensors"));
    save_checkpoint(&path, &net, &p, &bn, &BTreeMap::new(), &BTreeMap::new()).unwrap();
    TensorFile::read(&path).unwrap()
}

fn load_err(f: &TensorFile, name: &str) -> String {
    let path = tmp(name);
    f.write(&path).unwrap();
    let e = load_checkpoint::<f32>(&path, &KeypointNet::new(4), false)
        .unwrap_err()
        .to_string();
    assert!(e.contains(name), "error should name the file: {e}");
    e
}

#[test]
fn bad_weights_missing_tensor() {
    let mut f = good_file("g1");
    f.tensors.remove("layer2.0.bn1.bias");
    let e = load_err(&f, "missing.safetensors");
    assert!(
        e.contains("layer2.0.bn1.bias") && e.contains("missing"),
        "{e}"
    );
}

#[test]
fn bad_weights_wrong_shape() {
    let mut f = good_file("g2");
    f.tensors.insert(
        "head.weight".into(),
        RawTensor {
            shape: vec![3, 4],
            data: RawData::F32(vec![0.0; 12]),
        },
    );
    let e = load_err(&f, "shape.safetensors");
    assert!(
        e.contains("head.weight") && e.contains("[3, 4]") && e.contains("[3, 4, 1, 1]"),
        "{e}"
    );
}

#[test]
fn bad_weights_wrong_dtype() {
    let mut f = good_file("g3");
    f.tensors.insert(
        "head.bias".into(),
        RawTensor {
            shape: vec![3],
            data: RawData::F64(vec![0.0; 3]),
        },
    );
    let e = load_err(&f, "dtype.safetensors");
    assert!(
        e.contains("head.bias") && e.contains("F64") && e.contains("f32"),
        "{e}"
    );
    let mut f = good_file("g4");
    f.tensors.insert(
        "bn1.num_batches_tracked".into(),
        RawTensor {
            shape: vec![1],
            data: RawData::F32(vec![0.0]),
        },
    );
    let e = load_err(&f, "nbt.safetensors");
    assert!(e.contains("bn1.num_batches_tracked"), "{e}");
}

#[test]
fn bad_weights_unexpected_tensor() {
    let mut f = good_file("g5");
    f.tensors.insert(
        "layer9.0.conv1.weight".into(),
        RawTensor {
            shape: vec![1],
            data: RawData::F32(vec![0.0]),
        },
    );
    let e = load_err(&f, "unexpected.safetensors");
    assert!(
        e.contains("unexpected") && e.contains("layer9.0.conv1.weight"),
        "{e}"
    );
}

#[test]
fn bad_weights_corrupt_truncated_or_absent_file() {
    let good = tmp("good2.safetensors");
    let net = KeypointNet::new(4);
    let (p, bn) = net.init::<f32>(1);
    save_checkpoint(&good, &net, &p, &bn, &BTreeMap::new(), &BTreeMap::new()).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let trunc = tmp("truncated.safetensors");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_checkpoint::<f32>(&trunc, &net, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("truncated.safetensors") && e.contains("safetensors"),
        "{e}"
    );
    let junk = tmp("junk.safetensors");
    std::fs::write(&junk, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}").unwrap();
    assert!(load_checkpoint::<f32>(&junk, &net, false)
        .unwrap_err()
        .to_string()
        .contains("junk.safetensors"));
    let e = load_checkpoint::<f32>(tmp("absent.safetensors"), &net, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.safetensors"), "{e}");
}

#[test]
fn checkpoints_are_written_atomically() {
    // The temporary file is renamed over the target: no partial file is ever at the path, and
    // no temporary is left behind.
    let path = tmp("atomic.safetensors");
    let net = KeypointNet::new(4);
    let (p, bn) = net.init::<f32>(1);
    for _ in 0..3 {
        save_checkpoint(&path, &net, &p, &bn, &BTreeMap::new(), &BTreeMap::new()).unwrap();
    }
    // Only this file's temporaries: tests running beside this one save checkpoints into the
    // same directory, and theirs may be in flight.
    let dir = path.parent().unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(".atomic.safetensors.tmp-")
        })
        .collect();
    assert!(leftovers.is_empty());
    assert!(load_checkpoint::<f32>(&path, &net, false).is_ok());
}

#[test]
fn torchvision_resnet18_state_dict_fills_the_encoder() {
    // A state_dict laid out as torchvision's resnet18 exports it (encoder + fc), in f32.
    let net = KeypointNet::default();
    let (src, src_bn) = net.init::<f32>(11);
    let mut f = TensorFile::default();
    for (k, v) in &src.tensors {
        if furrow::io::weights::is_encoder_name(k) {
            f.tensors.insert(k.clone(), RawTensor::from_tensor(v));
        }
    }
    for (layer, s) in &src_bn.layers {
        if furrow::io::weights::is_encoder_name(layer) {
            f.tensors.insert(
                format!("{layer}.running_mean"),
                RawTensor::from_slice(&s.mean, &[s.mean.len()]),
            );
            f.tensors.insert(
                format!("{layer}.running_var"),
                RawTensor::from_slice(&s.var, &[s.var.len()]),
            );
            f.tensors.insert(
                format!("{layer}.num_batches_tracked"),
                RawTensor {
                    shape: vec![],
                    data: RawData::I64(vec![5]),
                },
            );
        }
    }
    f.tensors.insert(
        "fc.weight".into(),
        RawTensor {
            shape: vec![1000, 512],
            data: RawData::F32(vec![0.0; 512_000]),
        },
    );
    f.tensors.insert(
        "fc.bias".into(),
        RawTensor {
            shape: vec![1000],
            data: RawData::F32(vec![0.0; 1000]),
        },
    );
    let path = tmp("resnet18.safetensors");
    f.write(&path).unwrap();
    let (mut p, mut bn) = net.init::<f32>(12);
    let head_before = p.get("head.weight").unwrap().to_vec();
    let n = load_torchvision_encoder(&path, &net, &mut p, &mut bn).unwrap();
    // 20 conv weights + 20 BN layers x (weight, bias, running_mean, running_var, num_batches_tracked):
    // torchvision's 122 state_dict entries less fc.weight and fc.bias.
    assert_eq!(n, 20 + 20 * 5);
    assert_eq!(
        p.get("layer3.1.conv2.weight").unwrap().to_vec(),
        src.get("layer3.1.conv2.weight").unwrap().to_vec()
    );
    assert_eq!(p.get("head.weight").unwrap().to_vec(), head_before);
    assert_eq!(bn.get("layer1.0.bn1").unwrap().num_batches_tracked, 5);
    // The same file does not fit a narrower net, and says which tensor.
    let narrow = KeypointNet::new(32);
    let (mut p2, mut bn2) = narrow.init::<f32>(1);
    let e = load_torchvision_encoder(&path, &narrow, &mut p2, &mut bn2)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("conv1.weight") && e.contains("[64, 3, 7, 7]"),
        "{e}"
    );
}

#[test]
fn kernel_bench_cases_name_their_ops_before_building() {
    // The cheap names used to filter must be exactly the names the built runs carry.
    for case in furrow::bench::kernel_cases(&[(64, 64)], 1, 4) {
        let runs = case.build();
        let built: Vec<String> = runs.iter().map(|r| r.op.clone()).collect();
        assert_eq!(case.op_names(), built);
        // And the cheap shape (the --shape filter) is the shape of every run.
        assert!(
            runs.iter().all(|r| r.shape == case.shape()),
            "{}",
            case.shape()
        );
    }
}

#[test]
fn kernel_bench_keeps_only_the_named_shape_and_ops() {
    let opts = furrow::bench::KernelBenchOpts {
        min_time: 0.0,
        retries: 0,
        budget_s: 0.0,
    };
    let shape = "1x4x16x16->4";
    let rows = furrow::bench::kernel_bench(
        &[(64, 64)],
        1,
        4,
        opts,
        Some("conv3x3_s1"),
        Some(shape),
        |_| {},
    );
    let ops: Vec<&str> = rows.iter().map(|(r, _)| r.op.as_str()).collect();
    assert_eq!(
        ops,
        [
            "conv3x3_s1_fwd",
            "conv3x3_s1_bwd_input",
            "conv3x3_s1_bwd_weight"
        ]
    );
    assert!(rows
        .iter()
        .all(|(r, _)| r.shape == shape && r.median_s > 0.0));
    let none =
        furrow::bench::kernel_bench(&[(64, 64)], 1, 4, opts, None, Some("1x2x3x4->5"), |_| {});
    assert!(none.is_empty());
}
