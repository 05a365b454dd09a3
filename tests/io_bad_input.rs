//! Bad weights and safetensors files (issue 32): a tensor whose data runs past the end of the
//! file is named; a NaN or infinite weight is refused by checkpoint and encoder loading,
//! naming the tensor, through the library and through `furrow init --encoder`.

use furrow::io::{load_checkpoint, load_torchvision_encoder, RawData, RawTensor, TensorFile};
use furrow::model::KeypointNet;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("furrow-io-bad-{}-{name}", std::process::id()))
}

/// A width-4 net's checkpoint as a `TensorFile` (written by `furrow init`'s library path).
fn checkpoint(name: &str) -> (KeypointNet, TensorFile, PathBuf) {
    let net = KeypointNet::new(4);
    let (params, bn) = net.init::<f32>(1);
    let p = tmp(name);
    furrow::io::save_checkpoint(
        &p,
        &net,
        &params,
        &bn,
        &Default::default(),
        &Default::default(),
    )
    .unwrap();
    let f = TensorFile::read(&p).unwrap();
    (net, f, p)
}

fn set_f32(f: &mut TensorFile, name: &str, i: usize, v: f32) {
    match &mut f.tensors.get_mut(name).unwrap().data {
        RawData::F32(d) => d[i] = v,
        other => panic!("{name}: {other:?}"),
    }
}

#[test]
fn tensor_data_past_the_end_of_the_file_names_the_tensor() {
    let mut f = TensorFile::default();
    f.tensors
        .insert("a".into(), RawTensor::from_slice(&[1.0f32; 4], &[4]));
    f.tensors.insert(
        "z.last".into(),
        RawTensor::from_slice(&[2.0f32; 8], &[2, 4]),
    );
    let p = tmp("past_end.safetensors");
    f.write(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
    let e = TensorFile::read(&p).unwrap_err().to_string();
    std::fs::remove_file(&p).ok();
    assert!(
        e.contains(&*p.to_string_lossy())
            && e.contains("tensor `z.last` has data offsets [16, 48)")
            && e.contains("only 43 bytes"),
        "{e}"
    );
}

#[test]
fn nan_or_infinite_weight_is_refused_naming_the_tensor() {
    let (net, mut f, p) = checkpoint("nan.safetensors");
    set_f32(&mut f, "layer1.0.conv1.weight", 3, f32::NAN);
    f.write(&p).unwrap();
    let e = load_checkpoint::<f32>(&p, &net, false)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("tensor `layer1.0.conv1.weight` has 1 non-finite value(s)")
            && e.contains("flat index 3"),
        "{e}"
    );
    // A batch-norm statistic too.
    let (_, mut f, p2) = checkpoint("inf.safetensors");
    set_f32(&mut f, "bn1.running_var", 0, f32::INFINITY);
    f.write(&p2).unwrap();
    let e = load_checkpoint::<f32>(&p2, &net, false)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("tensor `bn1.running_var`"), "{e}");
    std::fs::remove_file(&p).ok();
    std::fs::remove_file(&p2).ok();
}

/// An encoder file (torchvision names only) from a checkpoint, one weight set to NaN.
fn nan_encoder(name: &str) -> (KeypointNet, PathBuf) {
    let (net, mut f, p) = checkpoint(name);
    f.tensors
        .retain(|k, _| furrow::io::weights::is_encoder_name(k));
    set_f32(&mut f, "conv1.weight", 0, f32::NAN);
    f.write(&p).unwrap();
    (net, p)
}

#[test]
fn encoder_with_a_nan_weight_is_refused() {
    let (net, p) = nan_encoder("enc_nan.safetensors");
    let (mut params, mut bn) = net.init::<f32>(0);
    let e = load_torchvision_encoder(&p, &net, &mut params, &mut bn)
        .err()
        .unwrap()
        .to_string();
    std::fs::remove_file(&p).ok();
    assert!(e.contains("tensor `conv1.weight` has 1 non-finite"), "{e}");
}

#[cfg(feature = "cli")]
#[test]
fn init_encoder_with_a_nan_weight_exits_non_zero_naming_the_tensor() {
    let (_, enc) = nan_encoder("cli_enc_nan.safetensors");
    let out = tmp("cli_init_out.safetensors");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_furrow"))
        .args(["init", "--width", "4", "--encoder"])
        .arg(&enc)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    std::fs::remove_file(&enc).ok();
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&*enc.to_string_lossy()) && err.contains("`conv1.weight`"),
        "{err}"
    );
    assert!(!out.exists(), "no checkpoint is written");
}
