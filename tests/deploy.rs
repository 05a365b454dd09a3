//! furrow::deploy on a fixture checkpoint (the smoke preset's MAML++, trained in the test):
//! adaptation lowers the loss on its images, predictions fall inside the image, the steering
//! geometry against hand-worked numbers and the synthetic renderer's cameras, and every bad
//! input is a clear error.

mod deploy_common;

use deploy_common::*;
use furrow::data::keypoints::{Keypoints, Point};
use furrow::deploy::{labels, overlay, steering, Camera, ErrorKind, Label, LabelledImage, Model};
use furrow::train::config::Method;
use furrow::train::RunState;
use image::RgbImage;
use std::path::Path;

fn model() -> Model {
    Model::load(&maml_checkpoint()).unwrap()
}

fn early_labels(name: &str) -> Vec<LabelledImage> {
    labels::read_dir(&labels_dir(&day_rows("early-test-00"), &scratch(name))).unwrap()
}

#[test]
fn the_recipe_comes_from_the_checkpoint() {
    let m = model();
    let r = m.recipe();
    assert_eq!(r.method, Method::MamlPlusPlus);
    assert_eq!((r.k, r.steps, r.input_size, r.width), (2, 2, (64, 64), 4));
    assert_eq!(r.adaptation, furrow::train::adapt::Adaptation::Learned);
    assert!(!m.is_adapted());
    assert!(r.to_string().contains("k = 2 images in 2 steps"), "{r}");
}

#[test]
fn adaptation_steps_whatever_the_callers_grad_mode() {
    // Grad mode is per thread, and a rayon worker inside one caller's no-grad section can take
    // another caller's adaptation (concurrent tests did): it must still take its steps.
    let mut m = model();
    let set = early_labels("adapt-no-grad");
    let r = rayon::scope(|_| furrow::no_grad(|| m.adapt(&set))).unwrap();
    let mut fresh = model();
    let want = fresh.adapt(&set).unwrap();
    assert!(r.loss_after < r.loss_start, "{r:?}");
    assert_eq!(r.loss_after, want.loss_after);
}

#[test]
fn adaptation_lowers_the_loss_on_the_adaptation_images() {
    let mut m = model();
    let set = early_labels("adapt");
    assert_eq!(set.len(), 3);
    let base = m.predict_batch(&set.iter().map(|l| l.image.clone()).collect::<Vec<_>>());
    let base = base.unwrap();
    let r = m.adapt(&set).unwrap();
    eprintln!("{r:?}");
    assert_eq!((r.images, r.steps), (3, 2));
    // The smoke recipe normalises by the images' own statistics at test time (test_bn =
    // batch): the steps start from the base weights with those statistics, not from the
    // base model's running ones that `loss_before` is measured with.
    assert_eq!(m.recipe().test_bn, furrow::train::config::TestBn::Batch);
    assert_ne!(r.loss_start, r.loss_before);
    assert!(
        r.loss_after < r.loss_start,
        "loss {} (base) / {} (its batch statistics) -> {}",
        r.loss_before,
        r.loss_start,
        r.loss_after
    );
    // 3 images where the recipe's k is 2: all used, said so; 320x224 images resized to 64x64.
    assert!(
        r.warnings.iter().any(|w| w.contains("all are used")),
        "{:?}",
        r.warnings
    );
    assert!(
        r.warnings.iter().any(|w| w.contains("resized")),
        "{:?}",
        r.warnings
    );
    assert!(m.is_adapted());
    // The adapted model's own score on the images agrees with the report.
    let s = m.score(&set).unwrap();
    assert!(
        (s.loss - r.loss_after).abs() < 1e-4 * r.loss_after.max(1.0),
        "{s:?} {r:?}"
    );
    let after = m
        .predict_batch(&set.iter().map(|l| l.image.clone()).collect::<Vec<_>>())
        .unwrap();
    assert!(after.iter().all(|p| p.adapted) && base.iter().all(|p| !p.adapted));
    // Reset goes back to the base model's predictions.
    m.reset();
    let again = m.predict(&set[0].image).unwrap();
    assert_eq!(again.keypoints(), base[0].keypoints());
}

#[test]
fn predictions_fall_inside_the_image_at_any_size() {
    let m = model();
    let rows = day_rows("late-test-00");
    let img = furrow::deploy::read_image(&rows[0].image).unwrap();
    let sizes = [(320, 224), (64, 64), (100, 70), (1280, 720), (33, 257)];
    for (w, h) in sizes {
        let im = image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle);
        let p = m.predict(&im).unwrap();
        assert_eq!(p.image_size, (w, h));
        assert_eq!(p.resized, (w, h) != (64, 64), "{w}x{h}");
        for k in [p.vp, p.ll, p.lr] {
            assert!(
                k.x >= 0.0 && k.x <= (w - 1) as f32 && k.y >= 0.0 && k.y <= (h - 1) as f32,
                "{w}x{h}: {k:?}"
            );
            assert!((0.0..=1.0).contains(&k.confidence), "{k:?}");
            assert!(k.mass > 0.0 && k.mass <= 1.0 + 1e-6, "{k:?}");
        }
        assert!(p.steering.heading_rad.is_finite() && p.steering.pitch_rad.is_finite());
    }
    // A batch predicts what single calls predict.
    let imgs: Vec<RgbImage> = rows
        .iter()
        .map(|r| furrow::deploy::read_image(&r.image).unwrap())
        .collect();
    let batch = m.predict_batch(&imgs).unwrap();
    for (img, b) in imgs.iter().zip(&batch) {
        let one = m.predict(img).unwrap();
        for (a, b) in [(one.vp, b.vp), (one.ll, b.ll), (one.lr, b.lr)] {
            assert_eq!(a.cell, b.cell);
            assert!((a.confidence - b.confidence).abs() < 1e-3);
        }
    }
    // Keypoints are 4 * cell in model pixels, scaled to the image's.
    let p = &batch[0];
    assert_eq!(p.vp.x, p.vp.cell.1 as f32 * 4.0 * 320.0 / 64.0);
    assert_eq!(p.vp.y, p.vp.cell.0 as f32 * 4.0 * 224.0 / 64.0);
}

#[test]
fn heading_and_offset_match_a_hand_worked_example() {
    // 320x224 image, hfov 90 degrees: f = 160 px; principal point (160, 112).
    let cam = Camera {
        hfov: 90f32.to_radians(),
        principal: Some((160.0, 112.0)),
        row_spacing_m: Some(0.76),
    };
    let kp = |vp: (f32, f32), ll: (f32, f32), lr: (f32, f32)| Keypoints {
        vp: Point::new(vp.0, vp.1),
        ll: Point::new(ll.0, ll.1),
        lr: Point::new(lr.0, lr.1),
    };
    // VP at the principal point: no pitch, no heading error. The track is the vertical line
    // x = 160; on the bottom row the rows are at 60 and 300: (160 - 60) / 240 - 0.5 = -1/12.
    let s = steering(
        &kp((160.0, 112.0), (60.0, 223.0), (300.0, 223.0)),
        (320, 224),
        &cam,
    );
    assert!(
        s.heading_rad.abs() < 1e-6 && s.pitch_rad.abs() < 1e-6,
        "{s:?}"
    );
    let o = s.offset.unwrap();
    assert!((o - (-1.0 / 12.0)).abs() < 1e-6, "{o}");
    assert!((s.offset_m.unwrap() - (-0.76 / 12.0)).abs() < 1e-6);
    // VP (240, 32): tan(pitch) = (112 - 32) / 160 = 0.5, pitch = 0.463648 rad; cos = 2/sqrt(5);
    // tan(heading) = (160 - 240) cos(pitch) / 160 = -0.447214, heading = -0.420534 rad (the
    // robot points left of the rows). Slopes dx/dy from VP: LL (0, 132): -240/100 = -2.4;
    // LR (290, 132): 50/100 = 0.5; the track: (160 - 240) sin cos / f = -80 * 0.4 / 160 = -0.2.
    // Offset = (-0.2 + 2.4) / (0.5 + 2.4) - 0.5 = 0.258621 (right of the middle).
    let s = steering(
        &kp((240.0, 32.0), (0.0, 132.0), (290.0, 132.0)),
        (320, 224),
        &cam,
    );
    assert!((s.pitch_rad - 0.463_648).abs() < 1e-5, "{s:?}");
    assert!((s.heading_rad - (-0.420_534)).abs() < 1e-5, "{s:?}");
    assert!((s.offset.unwrap() - 0.258_621).abs() < 1e-5, "{s:?}");
    assert!((s.offset_m.unwrap() - 0.258_621 * 0.76).abs() < 1e-5);
    // Any point of a row line gives the same answer (LL on the bottom edge instead).
    let s2 = steering(
        &kp((240.0, 32.0), (240.0 - 2.4 * 191.0, 223.0), (290.0, 132.0)),
        (320, 224),
        &cam,
    );
    assert!((s2.offset.unwrap() - s.offset.unwrap()).abs() < 1e-5);
    // Coinciding row lines: no offset.
    let s = steering(
        &kp((160.0, 50.0), (100.0, 223.0), (100.0, 223.0)),
        (320, 224),
        &cam,
    );
    assert_eq!(s.offset, None);
    assert_eq!(s.offset_m, None);
}

#[test]
fn steering_recovers_the_synthetic_cameras_pose() {
    // The renderer's camera (no roll): the labels it makes give back its yaw and lateral
    // position, whatever its height and pitch.
    use furrow::data::synth::{labels as synth_labels, Camera as SynthCamera};
    let size = (320, 224);
    let spacing = 0.76;
    for (lat, yaw, pitch, h, hfov) in [
        (0.0f32, 0.0f32, 0.1f32, 0.5f32, 1.45f32),
        (0.1, 0.15, 0.12, 0.4, 1.5),
        (-0.12, -0.2, 0.05, 0.6, 1.4),
        (0.05, -0.08, 0.2, 0.45, 1.55),
    ] {
        let cam = SynthCamera::new(lat, h, yaw, pitch, 0.0, hfov, size);
        let (raw, _) = synth_labels(&cam, spacing);
        let kp = raw.to_keypoints(size, size);
        let c = Camera {
            hfov,
            principal: None,
            row_spacing_m: Some(spacing),
        };
        let s = steering(&kp, size, &c);
        assert!((s.heading_rad - yaw).abs() < 2e-3, "yaw {yaw}: {s:?}");
        assert!((s.pitch_rad - pitch).abs() < 2e-3, "pitch {pitch}: {s:?}");
        let o = s.offset.unwrap();
        assert!((o - lat / spacing).abs() < 2e-3, "lateral {lat}: {o}");
        assert!((s.offset_m.unwrap() - lat).abs() < 2e-3);
    }
}

#[test]
fn labels_refer_to_the_size_they_were_clicked_on() {
    // A label made on a 1280x720 frame, used with a 320x224 copy of it.
    let l = Label::new(
        Point::new(640.0, 180.0),
        Point::new(200.0, 719.0),
        Point::new(1100.0, 719.0),
        (1280, 720),
    )
    .unwrap();
    let kp = l.keypoints((320, 224));
    assert_eq!(kp.vp, Point::new(160.0, 56.0));
    // (200, 719) scales to (50, 223.7); the line from VP through it meets y = 223 at x = 50.45.
    assert!(
        (kp.ll.y - 223.0).abs() < 1e-4 && (kp.ll.x - 50.45).abs() < 0.01,
        "{kp:?}"
    );
    // The table reader keeps the size columns, and uses the image's own size without them.
    let d = scratch("label-size");
    std::fs::write(
        d.join("labels.csv"),
        "image_name,vp,ll,lr\na.png,\"(16, 8)\",\"(4, 31)\",\"(28, 31)\"\n",
    )
    .unwrap();
    RgbImage::new(32, 32).save(d.join("a.png")).unwrap();
    let set = labels::read_dir(&d).unwrap();
    assert_eq!(set[0].label.size, (32, 32));
    // write_table round-trips.
    labels::write_table(&d.join("labels.csv"), &[("a.png".into(), l)]).unwrap();
    let rows = labels::read_table(&d.join("labels.csv")).unwrap();
    assert_eq!(rows[0].size, Some((1280, 720)));
    assert_eq!(rows[0].points, [l.vp, l.ll, l.lr]);
}

#[test]
fn overlays_draw_both_triangles_at_the_images_size() {
    let m = model();
    let rows = day_rows("early-test-00");
    let img = furrow::deploy::read_image(&rows[0].image).unwrap();
    let p = m.predict(&img).unwrap();
    let label = Label::new(
        Point::new(rows[0].vp.0, rows[0].vp.1),
        Point::new(rows[0].ll.0, rows[0].ll.1),
        Point::new(rows[0].lr.0, rows[0].lr.1),
        (320, 224),
    )
    .unwrap();
    let out = overlay::draw(&img, &p.keypoints(), Some(&label.keypoints((320, 224))));
    assert_eq!(out.dimensions(), img.dimensions());
    let count = |c: image::Rgb<u8>| out.pixels().filter(|&&q| q == c).count();
    assert!(
        count(overlay::PREDICTED) > 200,
        "{}",
        count(overlay::PREDICTED)
    );
    assert!(
        count(overlay::LABELLED) > 100,
        "{}",
        count(overlay::LABELLED)
    );
    // A far-away VP is clipped, not walked pixel by pixel.
    let far = Keypoints {
        vp: Point::new(1e9, -1e9),
        ..p.keypoints()
    };
    let _ = overlay::draw(&img, &far, None);
}

// ---- bad input ----

#[test]
fn a_missing_corrupt_or_recipe_less_checkpoint_is_a_clear_error() {
    let d = scratch("bad-checkpoints");
    let e = Model::load(&d.join("nope.safetensors")).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Io);
    assert!(
        e.message.contains("nope.safetensors") && e.message.contains("no such"),
        "{e}"
    );
    // Garbage and a truncated checkpoint.
    std::fs::write(
        d.join("garbage.safetensors"),
        b"this is not a checkpoint at all",
    )
    .unwrap();
    let e = Model::load(&d.join("garbage.safetensors")).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Corrupt, "{e}");
    assert!(e.message.contains("garbage.safetensors"), "{e}");
    let bytes = std::fs::read(maml_checkpoint()).unwrap();
    std::fs::write(d.join("cut.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    let e = Model::load(&d.join("cut.safetensors")).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Corrupt, "{e}");
    // A plain weights file (what `furrow init` writes): weights but no recipe.
    let e = Model::load(&weights_file(&d)).unwrap_err();
    assert_eq!(e.kind, ErrorKind::NoRecipe, "{e}");
    assert!(e.message.contains("no deploy recipe"), "{e}");
}

#[test]
fn unreadable_and_empty_images_are_errors_naming_them() {
    let d = scratch("bad-images");
    std::fs::write(d.join("broken.png"), b"\x89PNG\r\n\x1a\nnot really").unwrap();
    let m = model();
    let e = m.predict_file(&d.join("broken.png")).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Image, "{e}");
    assert!(e.message.contains("broken.png"), "{e}");
    let e = m.predict_file(&d.join("missing.jpg")).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Io, "{e}");
    let e = m.predict(&RgbImage::new(0, 0)).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Image, "{e}");
    // A labels folder naming a broken image.
    std::fs::write(
        d.join("labels.csv"),
        "image_name,vp,ll,lr\nbroken.png,\"(16, 8)\",\"(4, 31)\",\"(28, 31)\"\n",
    )
    .unwrap();
    let e = labels::read_dir(&d).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Image, "{e}");
}

/// Writes `labels.csv` with one row (after the header) into a folder holding a 32x32 `a.png`.
fn bad_labels(name: &str, header: &str, row: &str) -> furrow::deploy::DeployError {
    let d = scratch(name);
    RgbImage::new(32, 32).save(d.join("a.png")).unwrap();
    std::fs::write(d.join("labels.csv"), format!("{header}\n{row}\n")).unwrap();
    labels::read_dir(&d).unwrap_err()
}

#[test]
fn labels_with_missing_or_out_of_range_points_are_refused_with_file_and_line() {
    let h = "image_name,vp,ll,lr";
    let e = bad_labels("lab-missing", h, "a.png,,\"(4, 31)\",\"(28, 31)\"");
    assert_eq!(e.kind, ErrorKind::Labels);
    assert!(
        e.message.contains("labels.csv:2") && e.message.contains("`vp` is missing"),
        "{e}"
    );
    // A short row: which field is missing cannot be told, so the row is refused whole (issue 32).
    let e = bad_labels("lab-short", h, "a.png,\"(16, 8)\",\"(4, 31)\"");
    assert!(
        e.message
            .contains("labels.csv:2: 3 fields but the header has 4"),
        "{e}"
    );
    let e = bad_labels("lab-nan", h, "a.png,\"(16, x)\",\"(4, 31)\",\"(28, 31)\"");
    assert!(e.message.contains("not a point"), "{e}");
    let e = bad_labels("lab-unquoted", h, "a.png,(16, 8),(4, 31),(28, 31)");
    assert!(e.message.contains("unquoted"), "{e}");
    let e = bad_labels(
        "lab-range",
        h,
        "a.png,\"(16, 8)\",\"(400, 31)\",\"(28, 31)\"",
    );
    assert_eq!(e.kind, ErrorKind::Labels);
    assert!(
        e.message.contains("out of range") && e.message.contains("labels.csv:2"),
        "{e}"
    );
    let e = bad_labels("lab-vp", h, "a.png,\"(16, 800)\",\"(4, 31)\",\"(28, 31)\"");
    assert!(
        e.message.contains("vp") && e.message.contains("out of range"),
        "{e}"
    );
    let e = bad_labels("lab-swap", h, "a.png,\"(16, 8)\",\"(28, 31)\",\"(4, 31)\"");
    assert!(e.message.contains("swapped"), "{e}");
    let e = bad_labels(
        "lab-col",
        "image_name,vp,ll",
        "a.png,\"(16, 8)\",\"(4, 31)\"",
    );
    assert!(e.message.contains("lr"), "{e}");
    let e = bad_labels("lab-img", h, "b.png,\"(16, 8)\",\"(4, 31)\",\"(28, 31)\"");
    assert_eq!(e.kind, ErrorKind::Io);
    assert!(e.message.contains("`b.png` not found"), "{e}");
    let e = bad_labels(
        "lab-size",
        "image_name,vp,ll,lr,image_width",
        "a.png,\"(16, 8)\",\"(4, 31)\",\"(28, 31)\",32",
    );
    assert!(e.message.contains("go together"), "{e}");
    // No labels at all.
    let d = scratch("lab-none");
    let e = labels::read_dir(&d).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Io);
    std::fs::write(d.join("labels.csv"), "image_name,vp,ll,lr\n").unwrap();
    assert!(labels::read_dir(&d)
        .unwrap_err()
        .message
        .contains("no labelled images"));
    // A label built in code is checked too.
    let bad = Label {
        vp: Point::new(f32::NAN, 1.0),
        ll: Point::new(0.0, 31.0),
        lr: Point::new(31.0, 31.0),
        size: (32, 32),
    };
    let mut m = model();
    let e = m
        .adapt(&[LabelledImage {
            name: "x".into(),
            image: RgbImage::new(32, 32),
            label: bad,
        }])
        .unwrap_err();
    assert_eq!(e.kind, ErrorKind::Labels);
    assert!(!m.is_adapted());
}

#[test]
fn fewer_images_than_k_adapt_with_a_warning_and_none_is_refused() {
    let mut m = model();
    let set = early_labels("few");
    let r = m.adapt(&set[..1]).unwrap();
    assert_eq!(r.images, 1);
    assert!(
        r.warnings
            .iter()
            .any(|w| w.contains("1 labelled image where the recipe adapts on k = 2")),
        "{:?}",
        r.warnings
    );
    assert!(m.is_adapted());
    let e = m.adapt(&[]).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Invalid);
    assert!(e.message.contains("no labelled images"), "{e}");
    assert!(m.is_adapted(), "bad input leaves the model as it was");
}

#[test]
fn a_diverging_adaptation_is_refused_and_the_base_model_kept() {
    // The fixture with inner rates of 1e30: the first step's weights overflow.
    let mut st = RunState::load(&maml_checkpoint()).unwrap();
    for t in st.lrs.values_mut() {
        *t = t.detach().mul_scalar(1e30).unwrap();
    }
    let d = scratch("nan");
    let path = d.join("diverges.safetensors");
    st.save(&path).unwrap();
    let mut m = Model::load(&path).unwrap();
    let set = early_labels("nan-labels");
    let before = m.predict(&set[0].image).unwrap();
    let e = m.adapt(&set).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Numeric, "{e}");
    assert!(
        e.message.contains("base model is kept") && e.message.contains("not finite"),
        "{e}"
    );
    assert!(!m.is_adapted());
    let after = m.predict(&set[0].image).unwrap();
    assert_eq!(before, after);
}

#[test]
fn non_maml_checkpoints_adapt_with_sgd_at_their_fine_tuning_rate() {
    let mut c = smoke(Method::NonMaml);
    c.epochs = 1;
    let ck = train_fixture(&c, &scratch("nonmaml"));
    let mut m = Model::load(&ck).unwrap();
    let r = m.recipe();
    assert_eq!(
        r.adaptation,
        furrow::train::adapt::Adaptation::Sgd { lr: 0.1, steps: 2 }
    );
    let rep = m.adapt(&early_labels("nonmaml-labels")).unwrap();
    assert_eq!(rep.steps, 2);
    assert!(rep.loss_after.is_finite() && m.is_adapted());
}

#[test]
fn a_bad_camera_or_thread_count_is_refused() {
    let mut m = model();
    let e = m
        .set_camera(Camera {
            hfov: 0.0,
            ..Camera::default()
        })
        .unwrap_err();
    assert_eq!(e.kind, ErrorKind::Invalid);
    assert!(m.set_threads(0).is_err());
    m.set_threads(1).unwrap();
    let rows = day_rows("early-test-00");
    let p = m.predict_file(Path::new(&rows[0].image)).unwrap();
    assert!(p.vp.x.is_finite());
}
