//! Embedding furrow in a Rust program: load a trained checkpoint, adapt it on a folder of
//! labelled images, predict and steer. Builds on the library's core dependencies only:
//!
//! ```text
//! cargo run --release --no-default-features --example embed -- \
//!     runs/quick/maml++/best.safetensors field-7/labels field-7/frame-0042.jpg
//! ```

use furrow::deploy::{labels, Camera, Model};
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [checkpoint, labels_dir, images @ ..] = &args[..] else {
        return Err("usage: embed CHECKPOINT LABELS_DIR [IMAGE...]".into());
    };

    let mut model = Model::load(Path::new(checkpoint))?;
    model.set_camera(Camera::default())?; // 85-degree lens, 0.76 m rows: set yours
    println!("{}", model.recipe());

    let report = model.adapt(&labels::read_dir(Path::new(labels_dir))?)?;
    report
        .warnings
        .iter()
        .for_each(|w| eprintln!("warning: {w}"));
    println!(
        "adapted on {} images: loss {:.4} -> {:.4}",
        report.images, report.loss_before, report.loss_after
    );

    for image in images {
        let p = model.predict_file(Path::new(image))?;
        let s = p.steering;
        println!(
            "{image}: VP ({:.0}, {:.0}) {:.2}, LL ({:.0}, {:.0}) {:.2}, LR ({:.0}, {:.0}) {:.2}; \
             heading {:+.1} deg, offset {}",
            p.vp.x,
            p.vp.y,
            p.vp.confidence,
            p.ll.x,
            p.ll.y,
            p.ll.confidence,
            p.lr.x,
            p.lr.y,
            p.lr.confidence,
            s.heading_rad.to_degrees(),
            s.offset_m
                .map_or("undefined".into(), |m| format!("{m:+.3} m")),
        );
    }
    Ok(())
}
