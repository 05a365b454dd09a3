//! A contact sheet of images (the deployment demo's overlays, docs/deploy/): each image
//! area-resized by a scale factor, laid out in rows of `--cols`, 2 pixels apart, written with
//! the PNG encoder's best compression.
//!
//! ```text
//! cargo run --release --example contact_sheet -- --cols 3 --scale 0.75 OUT.png IMG...
//! ```

use furrow::data::image_io::resize_area;
use image::RgbImage;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let (mut cols, mut scale, mut files) = (3usize, 1.0f64, Vec::new());
    while let Some(a) = args.next() {
        match a.as_str() {
            "--cols" => cols = args.next().ok_or("--cols N")?.parse()?,
            "--scale" => scale = args.next().ok_or("--scale F")?.parse()?,
            _ => files.push(a),
        }
    }
    if files.len() < 2 || cols == 0 || !(scale > 0.0 && scale <= 4.0) {
        return Err("usage: contact_sheet [--cols N] [--scale F] OUT.png IMG...".into());
    }
    let out = files.remove(0);
    let imgs: Vec<RgbImage> = files
        .iter()
        .map(|f| {
            let img = image::open(f).map_err(|e| format!("{f}: {e}"))?.to_rgb8();
            let size = (
                ((img.width() as f64 * scale).round() as u32).max(1),
                ((img.height() as f64 * scale).round() as u32).max(1),
            );
            Ok::<_, String>(resize_area(&img, size))
        })
        .collect::<Result<_, _>>()?;
    let (cw, ch) = (
        imgs.iter().map(|i| i.width()).max().unwrap_or(1),
        imgs.iter().map(|i| i.height()).max().unwrap_or(1),
    );
    let rows = imgs.len().div_ceil(cols) as u32;
    let gap = 2;
    let c = cols.min(imgs.len()) as u32;
    let mut sheet = RgbImage::from_pixel(
        c * cw + (c - 1) * gap,
        rows * ch + (rows - 1) * gap,
        image::Rgb([255, 255, 255]),
    );
    for (i, img) in imgs.iter().enumerate() {
        let (x, y) = (
            (i % cols) as u32 * (cw + gap),
            (i / cols) as u32 * (ch + gap),
        );
        image::imageops::replace(&mut sheet, img, x as i64, y as i64);
    }
    // The PNG encoder's best compression (its default is the fastest).
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let file = std::io::BufWriter::new(std::fs::File::create(&out)?);
    PngEncoder::new_with_quality(file, CompressionType::Best, FilterType::Adaptive).write_image(
        sheet.as_raw(),
        sheet.width(),
        sheet.height(),
        image::ExtendedColorType::Rgb8,
    )?;
    println!("{out}: {}x{}", sheet.width(), sheet.height());
    Ok(())
}
