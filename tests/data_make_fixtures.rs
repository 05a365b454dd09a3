//! Regenerates the fixture images under `data-fixtures/data/` (run with `--ignored`); the
//! CSVs there are written by hand. The images are small gradients, distinct per file.

use image::{Rgb, RgbImage};
use std::path::Path;

fn write(path: &str, w: u32, h: u32, seed: u32) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data-fixtures/data")
        .join(path);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    let img = RgbImage::from_fn(w, h, |x, y| {
        Rgb([
            ((x * 255 / w + seed * 37) % 256) as u8,
            ((y * 255 / h + seed * 11) % 256) as u8,
            ((seed * 53) % 256) as u8,
        ])
    });
    img.save(&p).unwrap();
}

#[test]
#[ignore = "writes the committed fixture images"]
fn make_fixture_images() {
    let small = [
        "v2/train/e1/e1_000.jpg",
        "v2/train/e1/e1_001.jpg",
        "v2/train/e1/e1_002.jpg",
        "v2/train/e2/e2_000.jpg",
        "v2/train/e2/e2_001.jpg",
        "v2/train/l1/l1_000.jpg",
        "v2/train/l1/l1_001.jpg",
        "v2/train/l1/l1_002.jpg",
        "v2/train/l1/l1_003.jpg",
        "v2/val/ev/ev_000.jpg",
        "v2/val/ev/ev_001.jpg",
        "bag/dayA/left_cam/a_l0.jpg",
        "bag/dayA/left_cam/a_l1.jpg",
        "bag/dayA/right_cam/a_r0.jpg",
        "bag/dayA/right_cam/a_r1.jpg",
        "bag/dayB/left_cam/b_l0.jpg",
        "bag/dayB/left_cam/b_l1.jpg",
        "bag/dayB/left_cam/b_l2.jpg",
    ];
    for (i, p) in small.iter().enumerate() {
        write(p, 160, 90, i as u32);
    }
    write("v2/train/v1/v1_000.jpg", 320, 224, 40);
    write("v2/train/v1/v1_001.png", 320, 224, 41);
    write("bag/dayC/right_cam/c_r0.jpg", 320, 224, 42);
}
