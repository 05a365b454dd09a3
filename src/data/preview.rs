//! Contact sheets: sample images per season with the labelled triangle (VP, LL, LR) drawn on.

use super::error::DataError;
use super::image_io::load_resized;
use super::index::{DatasetIndex, ImageRef, Season};
use super::keypoints::Point;
use image::{Rgb, RgbImage};

/// 5x7 glyphs (rows top to bottom, 5 bits each) for `A-Z 0-9 - _ . : /` and space.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1E],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '/' => [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10],
        _ => [0; 7],
    }
}

/// Draws text with the built-in 5x7 font at (x, y), `scale` pixels per font pixel.
pub fn draw_text(img: &mut RgbImage, x: i32, y: i32, text: &str, scale: i32, color: [u8; 3]) {
    for (i, c) in text.chars().enumerate() {
        let g = glyph(c);
        for (r, bits) in g.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            put(
                                img,
                                x + (i as i32 * 6 + col) * scale + dx,
                                y + r as i32 * scale + dy,
                                color,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn put(img: &mut RgbImage, x: i32, y: i32, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

/// Draws a line (clipped to the image), `thick` pixels wide.
pub fn draw_line(img: &mut RgbImage, a: Point, b: Point, thick: i32, c: [u8; 3]) {
    let n = ((b.x - a.x).abs().max((b.y - a.y).abs()).ceil() as i32).clamp(1, 4000);
    for i in 0..=n {
        let t = i as f32 / n as f32;
        let x = (a.x + t * (b.x - a.x)).round() as i32;
        let y = (a.y + t * (b.y - a.y)).round() as i32;
        for dy in -(thick / 2)..=(thick - 1) / 2 {
            for dx in -(thick / 2)..=(thick - 1) / 2 {
                put(img, x + dx, y + dy, c);
            }
        }
    }
}

/// Draws a filled disc with a dark outline.
pub fn draw_dot(img: &mut RgbImage, p: Point, r: i32, c: [u8; 3]) {
    let (cx, cy) = (p.x.round() as i32, p.y.round() as i32);
    for dy in -r - 1..=r + 1 {
        for dx in -r - 1..=r + 1 {
            let d2 = dx * dx + dy * dy;
            if d2 <= r * r {
                put(img, cx + dx, cy + dy, c);
            } else if d2 <= (r + 1) * (r + 1) {
                put(img, cx + dx, cy + dy, [0, 0, 0]);
            }
        }
    }
}

/// Draws the labelled triangle VP-LL-LR (keypoints in this image's pixels).
pub fn draw_triangle(img: &mut RgbImage, kp: &super::keypoints::Keypoints) {
    draw_line(img, kp.vp, kp.ll, 2, [255, 230, 0]);
    draw_line(img, kp.vp, kp.lr, 2, [255, 230, 0]);
    draw_line(img, kp.ll, kp.lr, 2, [0, 220, 255]);
    draw_dot(img, kp.vp, 4, [255, 40, 40]);
    draw_dot(img, kp.ll, 4, [40, 255, 40]);
    draw_dot(img, kp.lr, 4, [60, 120, 255]);
}

/// Picks up to `n` images of a season spread over its days (round robin over days, then
/// evenly within each day), deterministic for a `seed`.
pub fn pick_samples(index: &DatasetIndex, season: Season, n: usize, seed: u64) -> Vec<ImageRef> {
    let days: Vec<usize> = (0..index.days.len())
        .filter(|&d| index.days[d].season == season && !index.days[d].images.is_empty())
        .collect();
    let mut out = Vec::new();
    if days.is_empty() {
        return out;
    }
    let per_day = n.div_ceil(days.len());
    let stride = (days.len() / n.max(1)).max(1);
    let mut round = 0;
    while out.len() < n && round < per_day.max(1) * 4 {
        for (j, &d) in days.iter().enumerate().step_by(stride) {
            if out.len() >= n {
                break;
            }
            let len = index.days[d].images.len();
            let image = (round * len / per_day.max(1) + seed as usize + j) % len;
            let r = ImageRef { day: d, image };
            if !out.contains(&r) {
                out.push(r);
            }
        }
        round += 1;
    }
    out
}

/// Most images per season a contact sheet shows.
pub const MAX_PER_SEASON: usize = 64;

/// A contact sheet: one row per season present, `per_season` thumbnails at the index's input
/// size, each with its triangle and day name drawn on.
pub fn contact_sheet(
    index: &DatasetIndex,
    per_season: usize,
    seed: u64,
) -> Result<RgbImage, DataError> {
    if !(1..=MAX_PER_SEASON).contains(&per_season) {
        return Err(DataError::Sampler {
            msg: format!(
                "preview images per season (--preview-per-season) = {per_season}: must be 1 to \
                 {MAX_PER_SEASON}"
            ),
        });
    }
    let (tw, th) = index.input_size;
    let pad = 6u32;
    let head = 22u32;
    let rows: Vec<(Season, Vec<ImageRef>)> = Season::ALL
        .iter()
        .map(|&s| (s, pick_samples(index, s, per_season, seed)))
        .filter(|(_, v)| !v.is_empty())
        .collect();
    let cols = rows.iter().map(|r| r.1.len()).max().unwrap_or(1) as u32;
    let w = pad + cols * (tw + pad);
    let h = rows.len().max(1) as u32 * (head + th + pad) + pad;
    let mut sheet = RgbImage::from_pixel(w, h, Rgb([24, 24, 24]));
    for (ri, (season, refs)) in rows.iter().enumerate() {
        let y0 = pad + ri as u32 * (head + th + pad);
        let title = format!("{} season", season.as_str());
        draw_text(
            &mut sheet,
            pad as i32,
            y0 as i32 + 3,
            &title,
            2,
            [240, 240, 240],
        );
        for (ci, r) in refs.iter().enumerate() {
            let rec = index.image(*r);
            let mut t = load_resized(&rec.path, index.input_size)?;
            draw_triangle(&mut t, &rec.keypoints);
            let label = format!("{} {}", index.days[r.day].name, index.days[r.day].role);
            for yy in th - 12..th {
                for xx in 0..(label.len() as u32 * 6 + 4).min(tw) {
                    let p = t.get_pixel_mut(xx, yy);
                    p.0 = [p.0[0] / 3, p.0[1] / 3, p.0[2] / 3];
                }
            }
            draw_text(&mut t, 2, th as i32 - 10, &label, 1, [255, 255, 255]);
            let x0 = pad + ci as u32 * (tw + pad);
            image::imageops::replace(&mut sheet, &t, x0 as i64, (y0 + head) as i64);
        }
    }
    Ok(sheet)
}
