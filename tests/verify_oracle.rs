//! furrow's keypoint net against PyTorch, number for number: the reference file in
//! data-fixtures/ was written by shared/anchors/pytorch/oracle.py (width 4, 64x64, k 2, 2 steps),
//! with PyTorch's own float32 results (`torch32.*`) beside the float64 truth. The other tests
//! here alter a copy of it: NaN references, an f32 tensor, a wrong shape, no `torch32.*`.

use furrow::io::{RawData, TensorFile};
use furrow::verify::{GroupReport, Reference, Status, F32_REL_TOL, F32_TORCH_FACTOR};
use std::path::PathBuf;

const REF: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/data-fixtures/oracle_w4_64x64_k2_s2.safetensors"
);

fn check<T: furrow::Float>() -> Vec<GroupReport> {
    let r = Reference::read(REF).unwrap();
    let groups = r.check::<T>().unwrap();
    let mut bad = Vec::new();
    for g in &groups {
        println!(
            "{:<16} {} rel {:.3e} abs {:.3e} PyTorch f32 {:?} limit {:.1e} ({:?})",
            g.group,
            g.dtype,
            g.max_rel,
            g.max_abs,
            g.torch32.as_ref().map(|t| t.max_rel),
            g.limit,
            g.status
        );
        if g.status != Status::Pass {
            bad.push(format!(
                "{} ({:?}, rel {:.3e}, worst {})",
                g.group, g.status, g.max_rel, g.worst
            ));
        }
    }
    assert!(groups.len() >= 13, "{} groups", groups.len());
    assert!(bad.is_empty(), "groups outside tolerance: {bad:?}");
    groups
}

#[test]
fn matches_pytorch_in_f64() {
    for g in check::<f64>() {
        assert!(
            g.torch32.is_none(),
            "{}: PyTorch's f32 is no bar for f64",
            g.group
        );
    }
}

#[test]
fn matches_pytorch_in_f32_within_its_own_float32_error() {
    let r = Reference::read(REF).unwrap();
    assert!(r.has_torch32(), "the fixture holds torch32.*");
    assert!(r.warnings().unwrap().is_empty());
    for g in check::<f32>() {
        let t = g.torch32.as_ref().expect("torch32.* for every f32 group");
        assert!(t.max_rel.is_finite() && t.max_rel > 0.0, "{}", g.group);
        assert_eq!(g.limit, F32_REL_TOL.max(F32_TORCH_FACTOR * t.max_rel));
        // On this well-posed configuration furrow's float32 is no worse than PyTorch's
        // float32 (up to 1.5x on a group, from rounding noise).
        assert!(
            g.max_rel <= (1.5 * t.max_rel).max(1e-6),
            "{}: furrow {:.3e} against PyTorch's {:.3e}",
            g.group,
            g.max_rel,
            t.max_rel
        );
    }
}

/// A copy of the fixture, changed by `edit`, in the temporary folder.
fn altered(tag: &str, edit: impl FnOnce(&mut TensorFile)) -> PathBuf {
    let mut f = TensorFile::read(REF).unwrap();
    edit(&mut f);
    let path = std::env::temp_dir().join(format!(
        "furrow-verify-{tag}-{}.safetensors",
        std::process::id()
    ));
    f.write(&path).unwrap();
    path
}

fn values<'a>(f: &'a mut TensorFile, name: &str) -> &'a mut Vec<f64> {
    match &mut f.tensors.get_mut(name).unwrap().data {
        RawData::F64(v) => v,
        other => panic!("{name}: {other:?}"),
    }
}

#[test]
fn nan_references_fail_every_group_naming_the_tensor() {
    let path = altered("nan", |f| {
        for (name, t) in f.tensors.iter_mut() {
            if name.starts_with("expect.") {
                if let RawData::F64(v) = &mut t.data {
                    v.iter_mut().for_each(|x| *x = f64::NAN);
                }
            }
        }
    });
    let groups = Reference::read(&path).unwrap().check::<f64>().unwrap();
    std::fs::remove_file(&path).ok();
    for g in &groups {
        assert_eq!(g.status, Status::Fail, "{} passed on NaN", g.group);
        assert!(
            g.nonfinite.iter().all(|n| n.ends_with("(reference)")) && !g.nonfinite.is_empty(),
            "{}: {:?}",
            g.group,
            g.nonfinite
        );
    }
    let logits = groups.iter().find(|g| g.group == "logits").unwrap();
    assert_eq!(
        logits.nonfinite,
        vec!["expect.logits (reference)".to_string()]
    );
}

#[test]
fn one_infinite_value_fails_its_group_only() {
    let path = altered("inf", |f| {
        values(f, "expect.grad.layer2.0.conv1.weight")[5] = f64::INFINITY;
    });
    let groups = Reference::read(&path).unwrap().check::<f32>().unwrap();
    std::fs::remove_file(&path).ok();
    for g in &groups {
        if g.group == "grad" {
            assert_eq!(g.status, Status::Fail);
            assert_eq!(
                g.nonfinite,
                vec!["expect.grad.layer2.0.conv1.weight (reference)".to_string()]
            );
            // The other tensors are still measured.
            assert!(g.max_rel.is_finite() && g.max_rel < 1e-3, "{}", g.max_rel);
        } else {
            assert_eq!(g.status, Status::Pass, "{}", g.group);
        }
    }
}

#[test]
fn an_f32_tensor_in_the_reference_is_an_error_about_the_file() {
    let path = altered("dtype", |f| {
        let v = values(f, "expect.grad.conv1.weight").clone();
        f.tensors.get_mut("expect.grad.conv1.weight").unwrap().data =
            RawData::F32(v.iter().map(|&x| x as f32).collect());
    });
    let err = Reference::read(&path)
        .err()
        .expect("an f32 tensor is refused");
    std::fs::remove_file(&path).ok();
    let msg = err.to_string();
    assert!(
        msg.contains(&*path.to_string_lossy())
            && msg.contains("`expect.grad.conv1.weight` (F32)")
            && msg.contains("float64"),
        "{msg}"
    );
}

#[test]
fn shapes_must_match_exactly() {
    // Same element count, another shape: an error naming the tensor and both shapes.
    let path = altered("shape", |f| {
        let t = f.tensors.get_mut("expect.logits").unwrap();
        let s = t.shape.clone();
        t.shape = vec![s[0], s[1], s[3], s[2] / 2, 2];
    });
    let err = Reference::read(&path)
        .unwrap()
        .check::<f64>()
        .expect_err("a shape mismatch is an error");
    std::fs::remove_file(&path).ok();
    let msg = err.to_string();
    assert!(
        msg.contains("`expect.logits`") && msg.contains("[2, 3, 16, 8, 2]"),
        "{msg}"
    );
}

#[test]
fn without_torch32_the_fixed_f32_tolerance_applies() {
    let path = altered("no-torch32", |f| {
        f.tensors.retain(|n, _| !n.starts_with("torch32."));
    });
    let r = Reference::read(&path).unwrap();
    assert!(!r.has_torch32());
    let groups = r.check::<f32>().unwrap();
    std::fs::remove_file(&path).ok();
    for g in &groups {
        assert!(g.torch32.is_none());
        assert_eq!(g.limit, F32_REL_TOL);
        assert_eq!(g.status, Status::Pass, "{}", g.group);
    }
}

#[test]
fn pytorch_float32_error_sets_the_bar() {
    // Move the float64 truth of `grad` by 1 %: furrow's f32 is then ~1e-2 off, over the fixed
    // 2e-3, and PyTorch's float32 (unchanged) is as far off, so the bar becomes 2x that.
    let shift = |f: &mut TensorFile| {
        let names: Vec<String> = f
            .tensors
            .keys()
            .filter(|n| n.starts_with("expect.grad."))
            .cloned()
            .collect();
        for n in names {
            values(f, &n).iter_mut().for_each(|x| *x *= 1.01);
        }
    };
    let with = altered("bar", shift);
    let without = altered("bar-no-torch32", |f| {
        shift(f);
        f.tensors.retain(|n, _| !n.starts_with("torch32."));
    });
    let grad = |p: &PathBuf| {
        let g = Reference::read(p).unwrap().check::<f32>().unwrap();
        g.into_iter().find(|g| g.group == "grad").unwrap()
    };
    let (a, b) = (grad(&with), grad(&without));
    std::fs::remove_file(&with).ok();
    std::fs::remove_file(&without).ok();
    let t = a.torch32.as_ref().unwrap();
    assert!((t.max_rel - 0.0099).abs() < 5e-4, "{}", t.max_rel);
    assert!((a.max_rel - 0.0099).abs() < 5e-4, "{}", a.max_rel);
    assert_eq!(a.limit, 2.0 * t.max_rel);
    assert_eq!(a.status, Status::Pass);
    assert_eq!(b.limit, F32_REL_TOL);
    assert_eq!(b.status, Status::Fail);
}

#[test]
fn reversed_dimensions_are_an_error_naming_the_tensor() {
    // The same element count with the dimensions reversed used to pass (counts compared only).
    let path = altered("reversed", |f| {
        let t = f.tensors.get_mut("expect.grad.conv1.weight").unwrap();
        t.shape.reverse();
    });
    let err = Reference::read(&path)
        .unwrap()
        .check::<f64>()
        .expect_err("reversed dims are an error");
    std::fs::remove_file(&path).ok();
    let msg = err.to_string();
    assert!(
        msg.contains("`expect.grad.conv1.weight` has shape [7, 7, 3, 4]")
            && msg.contains("[4, 3, 7, 7]"),
        "{msg}"
    );
}

#[test]
fn an_f32_parameter_is_an_error_about_the_file_not_fail_groups() {
    let path = altered("param_f32", |f| {
        let t = f.tensors.get_mut("param.conv1.weight").unwrap();
        let v = match &t.data {
            RawData::F64(v) => v.clone(),
            other => panic!("{other:?}"),
        };
        t.data = RawData::F32(v.iter().map(|&x| x as f32).collect());
    });
    let err = Reference::read(&path).err().expect("refused");
    std::fs::remove_file(&path).ok();
    let msg = err.to_string();
    assert!(
        msg.contains(&*path.to_string_lossy())
            && msg.contains("`param.conv1.weight` (F32)")
            && msg.contains("not float64"),
        "{msg}"
    );
}

#[test]
fn a_nan_parameter_or_input_is_an_error_naming_the_tensor() {
    // NaN inputs would surface as NaN on furrow's side and blame the engine: the file is at fault.
    for name in ["param.layer1.0.conv1.weight", "input.query_x"] {
        let path = altered("nan_input", |f| values(f, name)[2] = f64::NAN);
        let err = Reference::read(&path)
            .unwrap()
            .check::<f64>()
            .expect_err("a NaN input is an error");
        std::fs::remove_file(&path).ok();
        let msg = err.to_string();
        assert!(
            msg.contains(&format!("tensor `{name}` has 1 non-finite value(s)")),
            "{msg}"
        );
    }
}

#[cfg(feature = "cli")]
#[test]
fn cli_verify_fails_on_nan_references_and_on_an_f32_parameter() {
    let run = |p: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_furrow"))
            .arg("verify")
            .arg(p)
            .output()
            .unwrap()
    };
    let nan = altered("cli_nan", |f| {
        values(f, "expect.logits")
            .iter_mut()
            .for_each(|x| *x = f64::NAN)
    });
    let out = run(&nan);
    std::fs::remove_file(&nan).ok();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(
        text.contains("NaN/inf in expect.logits (reference)")
            && !text.contains("all computed groups within"),
        "{text}"
    );
    let f32p = altered("cli_f32", |f| {
        let t = f.tensors.get_mut("param.conv1.weight").unwrap();
        let v = match &t.data {
            RawData::F64(v) => v.clone(),
            other => panic!("{other:?}"),
        };
        t.data = RawData::F32(v.iter().map(|&x| x as f32).collect());
    });
    let out = run(&f32p);
    std::fs::remove_file(&f32p).ok();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&*f32p.to_string_lossy()) && err.contains("`param.conv1.weight` (F32)"),
        "{err}"
    );
    assert!(!String::from_utf8_lossy(&out.stdout).contains("FAIL"));
}
