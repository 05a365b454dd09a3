//! furrow's keypoint net against PyTorch, number for number: the reference file in
//! data-fixtures/ was written by shared/anchors/pytorch/oracle.py (width 4, 64x64, k 2, 2 steps).

use furrow::verify::{Reference, Status};

const REF: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/data-fixtures/oracle_w4_64x64_k2_s2.safetensors"
);

fn check<T: furrow::Float>() {
    let r = Reference::read(REF).unwrap();
    let groups = r.check::<T>().unwrap();
    let mut bad = Vec::new();
    for g in &groups {
        println!(
            "{:<16} {} rel {:.3e} abs {:.3e} ({:?})",
            g.group, g.dtype, g.max_rel, g.max_abs, g.status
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
}

#[test]
fn matches_pytorch_in_f64() {
    check::<f64>();
}

#[test]
fn matches_pytorch_in_f32() {
    check::<f32>();
}
