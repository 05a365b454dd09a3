//! Labels of adaptation (and evaluation) images: the spec's `labels.csv` with `"(x, y)"`
//! points, in the pixels of a stated image size.
//!
//! ```text
//! image_name,vp,ll,lr,image_width,image_height
//! 00003.jpg,"(176.5, 82.2)","(73.4, 223.0)","(319.0, 177.9)",320,224
//! ```
//!
//! - `image_name`: the image file, relative to the folder of `labels.csv` (or its `images/`
//!   subfolder).
//! - `vp`: the vanishing point of the rows; it may lie outside the frame, up to one image size
//!   past any edge.
//! - `ll`, `lr`: a point of the left and of the right row line inside the image: where the
//!   line leaves the image (the bottom edge, or the left/right edge), as the spec's labels
//!   are, or any other point of it. The spec's edge rule turns them into the training
//!   keypoints (the line from VP through the point, cut at the bottom edge or the side edge).
//! - `image_width`, `image_height` (optional, both or neither): the size of the image the
//!   points were clicked on; without them, the points are in the image file's own pixels. A
//!   label made on a 1280x720 frame thus works with a 320x224 copy of it.
//!
//! Points are written `"(x, y)"` (quoted, because of the comma) in pixels, x to the right and
//! y down, the centre of the top-left pixel at (0, 0).

use super::{DeployError, ErrorKind, Result};
use crate::data::csv::{parse_point, Table};
use crate::data::keypoints::{far_outside, Keypoints, Point, RawLabel};
use image::RgbImage;
use std::path::{Path, PathBuf};

/// The file name of a labels table.
pub const LABELS_FILE: &str = "labels.csv";

/// One image's label: VP and a point of each row line, in the pixels of an image of `size`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Label {
    /// Vanishing point.
    pub vp: Point,
    /// A point of the left row line.
    pub ll: Point,
    /// A point of the right row line.
    pub lr: Point,
    /// The image size (W, H) the points refer to.
    pub size: (u32, u32),
}

impl Label {
    /// Checks the label (see [`Label::validate`]) and makes it.
    pub fn new(vp: Point, ll: Point, lr: Point, size: (u32, u32)) -> Result<Label> {
        let l = Label { vp, ll, lr, size };
        l.validate()?;
        Ok(l)
    }

    /// A label is refused when a point is not finite, VP is more than one image size past an
    /// edge, LL or LR is outside the image (one pixel of slack), a row point coincides with VP,
    /// or LL ends up right of LR after the edge rule (swapped columns).
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(DeployError::new(ErrorKind::Labels, m));
        let (w, h) = self.size;
        if w == 0 || h == 0 {
            return bad(format!("label image size {w}x{h}: must be positive"));
        }
        for (n, p) in [("vp", self.vp), ("ll", self.ll), ("lr", self.lr)] {
            if !p.is_finite() {
                return bad(format!("{n} ({}, {}) is not finite", p.x, p.y));
            }
        }
        if far_outside(self.vp, self.size) {
            return bad(format!(
                "vp ({}, {}) is out of range: more than one image size outside the {w}x{h} image",
                self.vp.x, self.vp.y
            ));
        }
        let (xmax, ymax) = (w as f32, h as f32);
        for (n, p) in [("ll", self.ll), ("lr", self.lr)] {
            if p.x < -1.0 || p.y < -1.0 || p.x > xmax || p.y > ymax {
                return bad(format!(
                    "{n} ({}, {}) is out of range: outside the {w}x{h} image the points refer to \
                     (were they clicked on an image of another size? say which with \
                     image_width, image_height)",
                    p.x, p.y
                ));
            }
            if (p.x - self.vp.x).hypot(p.y - self.vp.y) < 1.0 {
                return bad(format!(
                    "{n} ({}, {}) is at the vanishing point: it must be another point of the row line",
                    p.x, p.y
                ));
            }
        }
        let kp = self.keypoints(self.size);
        if kp.ll.x > kp.lr.x {
            return bad(format!(
                "the left row line ends right of the right one (ll at x = {:.1}, lr at x = {:.1} \
                 after the edge rule): are ll and lr swapped?",
                kp.ll.x, kp.lr.x
            ));
        }
        Ok(())
    }

    /// The keypoints (VP, LL, LR after the spec's edge rule) in the pixels of an image of
    /// `size`.
    pub fn keypoints(&self, size: (u32, u32)) -> Keypoints {
        RawLabel {
            vp: self.vp,
            left: self.ll,
            right: self.lr,
        }
        .to_keypoints(self.size, size)
    }
}

/// An image with its label.
#[derive(Clone, Debug)]
pub struct LabelledImage {
    /// A name for messages (the file name, for images read from a folder).
    pub name: String,
    /// The image (any size: it is resized to the model's input).
    pub image: RgbImage,
    /// Its label.
    pub label: Label,
}

/// One row of a labels table, before its image is read.
#[derive(Clone, Debug)]
pub struct LabelRow {
    /// `image_name` as written.
    pub image_name: String,
    /// The image file (next to `labels.csv`, or in its `images/` folder).
    pub path: PathBuf,
    /// VP, LL, LR as written.
    pub points: [Point; 3],
    /// `image_width, image_height` if given.
    pub size: Option<(u32, u32)>,
    /// The table's line.
    pub line: usize,
}

impl LabelRow {
    /// The label for an image of `image_size` (used when the table gives no size), checked.
    pub fn label(&self, image_size: (u32, u32), file: &Path) -> Result<Label> {
        let [vp, ll, lr] = self.points;
        Label::new(vp, ll, lr, self.size.unwrap_or(image_size)).map_err(|e| {
            DeployError::new(
                ErrorKind::Labels,
                format!(
                    "{}:{}: `{}`: {}",
                    file.display(),
                    self.line,
                    self.image_name,
                    e.message
                ),
            )
        })
    }
}

/// Reads a labels table (`labels.csv` format above), every row checked for missing and
/// malformed fields; errors name the file and the line.
pub fn read_table(file: &Path) -> Result<Vec<LabelRow>> {
    let dir = file.parent().unwrap_or(Path::new("."));
    let lab = |m: String| DeployError::new(ErrorKind::Labels, m);
    if !file.is_file() {
        return Err(DeployError::new(
            ErrorKind::Io,
            format!(
                "{}: no such labels file (expected a {LABELS_FILE} with columns image_name, vp, ll, lr)",
                file.display()
            ),
        ));
    }
    let t = Table::read(file).map_err(|e| lab(e.to_string()))?;
    let col = |n: &str| t.require(n).map_err(|e| lab(e.to_string()));
    let (c_img, c_vp, c_ll, c_lr) = (col("image_name")?, col("vp")?, col("ll")?, col("lr")?);
    let (c_w, c_h) = (t.col("image_width"), t.col("image_height"));
    if c_w.is_some() != c_h.is_some() {
        return Err(lab(format!(
            "{}:1: image_width and image_height go together: give both or neither",
            file.display()
        )));
    }
    let mut rows: Vec<LabelRow> = Vec::new();
    for rec in &t.rows {
        let at = |m: String| lab(format!("{}:{}: {m}", file.display(), rec.line));
        t.check_width(rec).map_err(|e| lab(e.to_string()))?;
        let field = |c: usize| -> Result<&str> {
            match rec.fields.get(c).map(|s| s.trim()) {
                Some(s) if !s.is_empty() => Ok(s),
                _ => Err(at(format!("column `{}` is missing", t.header[c]))),
            }
        };
        let name = field(c_img)?.to_string();
        let point = |c: usize| -> Result<Point> {
            let s = field(c)?;
            parse_point(s)
                .map(|(x, y)| Point::new(x, y))
                .ok_or_else(|| {
                    at(format!(
                        "column `{}`: {s:?} is not a point \"(x, y)\" of two finite numbers",
                        t.header[c]
                    ))
                })
        };
        let points = [point(c_vp)?, point(c_ll)?, point(c_lr)?];
        let size = match (c_w, c_h) {
            (Some(cw), Some(ch)) => {
                let dim = |c: usize| -> Result<u32> {
                    let s = field(c)?;
                    match s.parse::<u32>() {
                        Ok(v) if v > 0 => Ok(v),
                        _ => Err(at(format!(
                            "column `{}`: {s:?} is not a positive whole number of pixels",
                            t.header[c]
                        ))),
                    }
                };
                Some((dim(cw)?, dim(ch)?))
            }
            _ => None,
        };
        if let Some(prev) = rows.iter().find(|r| r.image_name == name) {
            return Err(at(format!(
                "`{name}` is labelled again (first at line {})",
                prev.line
            )));
        }
        let mut path = dir.join(&name);
        if !path.is_file() && dir.join("images").join(&name).is_file() {
            path = dir.join("images").join(&name);
        }
        rows.push(LabelRow {
            image_name: name,
            path,
            points,
            size,
            line: rec.line,
        });
    }
    Ok(rows)
}

/// Reads every image of a labels folder (`DIR/labels.csv` and the images it names) with its
/// checked label. An empty table, a missing or unreadable image, or a bad point is an error
/// naming the file (and line).
pub fn read_dir(dir: &Path) -> Result<Vec<LabelledImage>> {
    let file = if dir.is_file() {
        dir.to_path_buf()
    } else {
        dir.join(LABELS_FILE)
    };
    let rows = read_table(&file)?;
    if rows.is_empty() {
        return Err(DeployError::new(
            ErrorKind::Labels,
            format!("{}: no labelled images", file.display()),
        ));
    }
    rows.iter()
        .map(|r| {
            if !r.path.is_file() {
                return Err(DeployError::new(
                    ErrorKind::Io,
                    format!(
                        "{}:{}: image `{}` not found (looked for {})",
                        file.display(),
                        r.line,
                        r.image_name,
                        r.path.display()
                    ),
                ));
            }
            let image = super::read_image(&r.path)?;
            let label = r.label(image.dimensions(), &file)?;
            Ok(LabelledImage {
                name: r.image_name.clone(),
                image,
                label,
            })
        })
        .collect()
}

/// Writes a labels table (with the size columns) for `rows` of (image name, label).
pub fn write_table(file: &Path, rows: &[(String, Label)]) -> Result<()> {
    let mut s = String::from("image_name,vp,ll,lr,image_width,image_height\n");
    let p = |p: Point| format!("\"({}, {})\"", p.x, p.y);
    for (name, l) in rows {
        s.push_str(&format!(
            "{},{},{},{},{},{}\n",
            crate::data::csv::quote(name),
            p(l.vp),
            p(l.ll),
            p(l.lr),
            l.size.0,
            l.size.1
        ));
    }
    std::fs::write(file, s)
        .map_err(|e| DeployError::new(ErrorKind::Io, format!("{}: {e}", file.display())))
}
