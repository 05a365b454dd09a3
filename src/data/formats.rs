//! Readers for the two reference formats ("v2" and "bag") and the writer of furrow's own format.
//!
//! **v2** (spec section 3): `dataset_info.csv` with `collection_name, growth_stage, split`;
//! `train/v2_annotations_train.csv` and `val/v2_annotations_val.csv` with one row per
//! `image_name` and columns `X_VAN_Cords, Y_VAN_Cords, X_line_Left, Y_line_Left, X_line_Right,
//! Y_line_Right` (the bottom-intercept columns `Xlbottom_intercept, Ylbottom_intercept,
//! Xrbottom_intercept, Yrbottom_intercept` are used where the line columns are absent only with
//! `ReadOptions::bottom_intercepts`; otherwise that is a missing column); images in
//! `<split>/<collection>/`. An image is found through a `collection_name` column if there is
//! one, else an `image_name` of the form `<collection>/<file>`, else by looking for the file in
//! every collection folder of that split.
//!
//! **furrow** = v2 plus: `split` may also be `test` (annotations in `test/v2_annotations_test.csv`),
//! optional `image_width, image_height` columns in `dataset_info.csv` (source size used when image
//! headers are not read), and a `collection_name` column in the annotation files.
//!
//! **bag**: `<day>/<cam>/labels.csv` (cameras `left_cam`, `right_cam`, or any folder) with columns
//! `image_name, vp, ll, lr`, each point a string `"(x, y)"`; images next to `labels.csv` (or in an
//! `images/` folder there). Seasons and roles come from a `dataset_info.csv` at the root, as in v2,
//! whose `collection_name` is the day folder's name.

use super::csv::{parse_point, quote, Record, Table};
use super::error::DataError;
use super::index::{DatasetIndex, Day, Format, ImageCheck, ImageRecord, ReadOptions, Role, Season};
use super::keypoints::{far_outside, Point, RawLabel};
use rayon::prelude::*;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Name of the manifest file in both formats.
pub const MANIFEST: &str = "dataset_info.csv";

/// The annotation file of a role in the v2 format, relative to the root.
pub fn v2_annotation_path(role: Role) -> PathBuf {
    PathBuf::from(role.as_str()).join(format!("v2_annotations_{}.csv", role.as_str()))
}

/// Detects the format of a dataset directory.
pub fn detect(root: &Path) -> Result<Format, DataError> {
    use std::io::{Error, ErrorKind};
    // Each case its own message: missing, unreadable, a file, a folder without a dataset.
    let io = |kind: ErrorKind, msg: &str| DataError::Io {
        path: root.to_path_buf(),
        source: Error::new(kind, msg.to_string()),
    };
    match std::fs::metadata(root) {
        Err(e) if e.kind() == ErrorKind::NotFound => {
            return Err(io(ErrorKind::NotFound, "the dataset folder does not exist"))
        }
        Err(e) if e.kind() == ErrorKind::PermissionDenied => {
            return Err(io(
                ErrorKind::PermissionDenied,
                "permission denied (cannot read the dataset folder)",
            ))
        }
        Err(e) => return Err(DataError::io(root, e)),
        Ok(m) if !m.is_dir() => {
            return Err(io(
                ErrorKind::NotADirectory,
                "not a directory (a dataset is a folder)",
            ))
        }
        Ok(_) => {}
    }
    if let Err(e) = std::fs::read_dir(root) {
        return Err(match e.kind() {
            ErrorKind::PermissionDenied => io(
                ErrorKind::PermissionDenied,
                "permission denied (cannot list the dataset folder)",
            ),
            _ => DataError::io(root, e),
        });
    }
    if Role::ALL
        .iter()
        .any(|&r| root.join(v2_annotation_path(r)).is_file())
    {
        return Ok(Format::V2);
    }
    if let Ok(rd) = std::fs::read_dir(root) {
        for day in rd.flatten() {
            if let Ok(cams) = std::fs::read_dir(day.path()) {
                if cams
                    .flatten()
                    .any(|c| c.path().join("labels.csv").is_file())
                {
                    return Ok(Format::Bag);
                }
            }
        }
    }
    Err(DataError::UnknownFormat {
        path: root.to_path_buf(),
    })
}

/// Reads a dataset in whichever format it is in.
pub fn read_dataset(root: &Path, opts: &ReadOptions) -> Result<DatasetIndex, DataError> {
    match detect(root)? {
        Format::V2 => read_v2(root, opts),
        Format::Bag => read_bag(root, opts),
    }
}

/// One day declared in the manifest.
#[derive(Debug, Clone)]
struct ManifestDay {
    name: String,
    season: Season,
    role: Role,
    size: Option<(u32, u32)>,
    line: usize,
}

/// Collects skipped problems, or turns the first one into an error.
struct Sink<'a> {
    skip: bool,
    problems: &'a mut Vec<DataError>,
}

impl Sink<'_> {
    fn report(&mut self, e: DataError) -> Result<(), DataError> {
        if self.skip {
            self.problems.push(e);
            Ok(())
        } else {
            Err(e)
        }
    }
}

fn read_manifest(path: &Path, sink: &mut Sink) -> Result<Vec<ManifestDay>, DataError> {
    if !path.is_file() {
        return Err(DataError::Manifest {
            path: path.to_path_buf(),
            line: None,
            msg: "missing manifest: write a dataset_info.csv with columns collection_name, growth_stage (early|late|very late), split (train|val|test)".into(),
        });
    }
    let t = Table::read(path)?;
    let c_name = t.require("collection_name")?;
    let c_stage = t.require("growth_stage")?;
    let c_split = t.require("split")?;
    let c_w = t.col("image_width");
    let c_h = t.col("image_height");
    let mut days: Vec<ManifestDay> = Vec::new();
    for rec in &t.rows {
        match manifest_row(&t, rec, c_name, c_stage, c_split, c_w, c_h) {
            Ok(d) => {
                if let Some(prev) = days.iter().find(|p| p.name == d.name) {
                    sink.report(DataError::Manifest {
                        path: path.to_path_buf(),
                        line: Some(rec.line),
                        msg: format!(
                            "collection `{}` is declared again (first at line {})",
                            d.name, prev.line
                        ),
                    })?;
                } else {
                    days.push(d);
                }
            }
            Err(e) => sink.report(e)?,
        }
    }
    Ok(days)
}

fn manifest_row(
    t: &Table,
    rec: &Record,
    c_name: usize,
    c_stage: usize,
    c_split: usize,
    c_w: Option<usize>,
    c_h: Option<usize>,
) -> Result<ManifestDay, DataError> {
    t.check_width(rec)?;
    let name = t.field(rec, c_name)?.to_string();
    if name.is_empty() {
        return Err(DataError::BadValue {
            path: t.path.clone(),
            line: rec.line,
            column: "collection_name".into(),
            value: name,
            expected: "a non-empty name".into(),
        });
    }
    let stage = t.field(rec, c_stage)?;
    let season = Season::parse(stage).ok_or_else(|| DataError::BadValue {
        path: t.path.clone(),
        line: rec.line,
        column: "growth_stage".into(),
        value: stage.into(),
        expected: "early, late, very late".into(),
    })?;
    let split = t.field(rec, c_split)?;
    let role = Role::parse(split).ok_or_else(|| DataError::BadValue {
        path: t.path.clone(),
        line: rec.line,
        column: "split".into(),
        value: split.into(),
        expected: "train, val, test".into(),
    })?;
    let size = match (c_w, c_h) {
        (Some(w), Some(h)) => {
            let (w, h) = (t.number(rec, w)?, t.number(rec, h)?);
            if w < 1.0 || h < 1.0 {
                return Err(DataError::BadValue {
                    path: t.path.clone(),
                    line: rec.line,
                    column: "image_width".into(),
                    value: format!("{w}x{h}"),
                    expected: "a positive size".into(),
                });
            }
            Some((w as u32, h as u32))
        }
        _ => None,
    };
    Ok(ManifestDay {
        name,
        season,
        role,
        size,
        line: rec.line,
    })
}

/// A parsed annotation row waiting for its image check.
struct Pending {
    day: usize,
    name: String,
    path: PathBuf,
    raw: RawLabel,
    file: PathBuf,
    line: usize,
}

/// The spec's source size for a season when the image header is not read.
fn default_size(season: Season) -> (u32, u32) {
    match season {
        Season::VeryLate => (320, 224),
        _ => (1280, 720),
    }
}

/// Checks images in parallel, then builds the index in row order.
fn finish(
    root: &Path,
    format: Format,
    manifest_path: &Path,
    manifest: Vec<ManifestDay>,
    pending: Vec<Pending>,
    opts: &ReadOptions,
    sink: &mut Sink,
) -> Result<DatasetIndex, DataError> {
    // Duplicates within a day.
    let mut seen: HashMap<(usize, &str), usize> = HashMap::new();
    let mut dup = vec![false; pending.len()];
    let mut dup_errs = Vec::new();
    for (i, p) in pending.iter().enumerate() {
        if let Some(&first) = seen.get(&(p.day, p.name.as_str())) {
            dup[i] = true;
            dup_errs.push((
                i,
                DataError::DuplicateImage {
                    path: p.file.clone(),
                    line: p.line,
                    first_line: first,
                    name: p.name.clone(),
                },
            ));
        } else {
            seen.insert((p.day, p.name.as_str()), p.line);
        }
    }
    let checks: Vec<Result<Option<(u32, u32)>, DataError>> = pending
        .par_iter()
        .map(|p| check_image(p, opts.check))
        .collect();
    let mut dup_errs: HashMap<usize, DataError> = dup_errs.into_iter().collect();
    let mut days: Vec<Day> = manifest
        .iter()
        .map(|m| Day {
            name: m.name.clone(),
            season: m.season,
            role: m.role,
            images: Vec::new(),
        })
        .collect();
    for (i, (p, chk)) in pending.into_iter().zip(checks).enumerate() {
        if dup[i] {
            if let Some(e) = dup_errs.remove(&i) {
                sink.report(e)?;
            }
            continue;
        }
        let size = match chk {
            Ok(s) => s,
            Err(e) => {
                sink.report(e)?;
                continue;
            }
        };
        let m = &manifest[p.day];
        let size = size.or(m.size).unwrap_or_else(|| default_size(m.season));
        let mut bad = None;
        for (kp, pt) in [("vp", p.raw.vp), ("ll", p.raw.left), ("lr", p.raw.right)] {
            if far_outside(pt, size) {
                bad = Some(DataError::KeypointOutOfRange {
                    path: p.file.clone(),
                    line: p.line,
                    keypoint: kp.into(),
                    x: pt.x,
                    y: pt.y,
                    size,
                });
                break;
            }
        }
        if let Some(e) = bad {
            sink.report(e)?;
            continue;
        }
        let keypoints = p.raw.to_keypoints(size, opts.input_size);
        days[p.day].images.push(ImageRecord {
            name: p.name,
            path: p.path,
            raw: p.raw,
            source_size: size,
            keypoints,
            origin: (p.file, p.line),
        });
    }
    let mut kept = Vec::new();
    for (d, m) in days.into_iter().zip(&manifest) {
        if d.images.is_empty() {
            sink.report(DataError::EmptyDay {
                path: manifest_path.to_path_buf(),
                line: Some(m.line),
                day: d.name.clone(),
            })?;
        } else {
            kept.push(d);
        }
    }
    Ok(DatasetIndex {
        root: root.to_path_buf(),
        format,
        input_size: opts.input_size,
        days: kept,
        problems: Vec::new(),
    })
}

fn check_image(p: &Pending, check: ImageCheck) -> Result<Option<(u32, u32)>, DataError> {
    if !p.path.is_file() {
        return Err(DataError::MissingImage {
            path: p.file.clone(),
            line: p.line,
            image: p.path.clone(),
        });
    }
    let corrupt = |msg: String| DataError::CorruptImage {
        image: p.path.clone(),
        origin: Some((p.file.clone(), p.line)),
        msg,
    };
    match check {
        ImageCheck::Exists => Ok(None),
        ImageCheck::Header => {
            // The file's two ends: a truncated JPEG or PNG lacks its end marker.
            super::image_io::check_file_ends(&p.path).map_err(|e| match e {
                DataError::CorruptImage { msg, .. } => corrupt(msg),
                e => e,
            })?;
            let r = image::ImageReader::open(&p.path)
                .map_err(|e| DataError::io(&p.path, e))?
                .with_guessed_format()
                .map_err(|e| DataError::io(&p.path, e))?;
            if r.format().is_none() {
                return Err(corrupt("unknown image format".into()));
            }
            r.into_dimensions()
                .map(Some)
                .map_err(|e| corrupt(e.to_string()))
        }
        ImageCheck::Decode => {
            let img = super::image_io::decode(&p.path).map_err(|e| match e {
                DataError::CorruptImage { image, msg, .. } => DataError::CorruptImage {
                    image,
                    origin: Some((p.file.clone(), p.line)),
                    msg,
                },
                e => e,
            })?;
            Ok(Some((img.width(), img.height())))
        }
    }
}

fn point_cols(t: &Table, x: &str, y: &str) -> Option<(usize, usize)> {
    Some((t.col(x)?, t.col(y)?))
}

fn read_point(t: &Table, rec: &Record, c: (usize, usize)) -> Result<Point, DataError> {
    Ok(Point::new(t.number(rec, c.0)?, t.number(rec, c.1)?))
}

/// Reads a dataset in the v2 format (or furrow's superset of it).
pub fn read_v2(root: &Path, opts: &ReadOptions) -> Result<DatasetIndex, DataError> {
    let mut problems = Vec::new();
    let mut sink = Sink {
        skip: opts.skip_bad_rows,
        problems: &mut problems,
    };
    let manifest_path = root.join(MANIFEST);
    let manifest = read_manifest(&manifest_path, &mut sink)?;
    let by_name: HashMap<&str, usize> = manifest
        .iter()
        .enumerate()
        .map(|(i, m)| (m.name.as_str(), i))
        .collect();
    let mut pending = Vec::new();
    for role in Role::ALL {
        let file = root.join(v2_annotation_path(role));
        let declared = manifest.iter().any(|m| m.role == role);
        if !file.is_file() {
            if declared {
                sink.report(DataError::Manifest {
                    path: file.clone(),
                    line: None,
                    msg: format!(
                        "annotation file missing, but {} declares {} days",
                        MANIFEST, role
                    ),
                })?;
            }
            continue;
        }
        let t = Table::read(&file)?;
        let base = root.join(role.as_str());
        let c_img = t.require("image_name")?;
        let c_coll = t.col("collection_name");
        let need = |x: &str, y: &str| {
            point_cols(&t, x, y).ok_or_else(|| DataError::MissingColumn {
                path: file.clone(),
                line: 1,
                column: if t.col(x).is_none() { x } else { y }.to_string(),
            })
        };
        let c_vp = need("X_VAN_Cords", "Y_VAN_Cords")?;
        // The line columns, or (only when asked for) the bottom intercepts in their place.
        let line_or_bottom = |x: &str, y: &str, bx: &str, by: &str| {
            if let Some(c) = point_cols(&t, x, y) {
                return Ok(c);
            }
            match point_cols(&t, bx, by) {
                Some(c) if opts.bottom_intercepts => Ok(c),
                Some(_) => Err(DataError::Syntax {
                    path: file.clone(),
                    line: 1,
                    msg: format!(
                        "missing column `{}`; the file has the bottom-intercept columns {bx}, {by}: \
                         to read the point from them, pass --bottom-intercepts \
                         (ReadOptions::bottom_intercepts)",
                        if t.col(x).is_none() { x } else { y }
                    ),
                }),
                None => need(x, y),
            }
        };
        let c_left = line_or_bottom(
            "X_line_Left",
            "Y_line_Left",
            "Xlbottom_intercept",
            "Ylbottom_intercept",
        )?;
        let c_right = line_or_bottom(
            "X_line_Right",
            "Y_line_Right",
            "Xrbottom_intercept",
            "Yrbottom_intercept",
        )?;
        // Collections to search when a row names only a file.
        let mut search: Vec<usize> = (0..manifest.len())
            .filter(|&i| manifest[i].role == role)
            .collect();
        search.extend((0..manifest.len()).filter(|&i| manifest[i].role != role));
        for rec in &t.rows {
            let row = (|| -> Result<Pending, DataError> {
                t.check_width(rec)?;
                let img = t.field(rec, c_img)?.to_string();
                if img.is_empty() {
                    return Err(DataError::BadValue {
                        path: file.clone(),
                        line: rec.line,
                        column: "image_name".into(),
                        value: img,
                        expected: "a file name".into(),
                    });
                }
                let (coll, fname) = if let Some(c) = c_coll {
                    (Some(t.field(rec, c)?.to_string()), img.clone())
                } else if let Some((c, f)) = img.split_once('/') {
                    (Some(c.to_string()), f.to_string())
                } else {
                    (None, img.clone())
                };
                let day = match &coll {
                    Some(c) => *by_name.get(c.as_str()).ok_or_else(|| DataError::Manifest {
                        path: file.clone(),
                        line: Some(rec.line),
                        msg: format!("collection `{}` is not declared in {}", c, MANIFEST),
                    })?,
                    None => *search
                        .iter()
                        .find(|&&i| base.join(&manifest[i].name).join(&fname).is_file())
                        .ok_or_else(|| DataError::MissingImage {
                            path: file.clone(),
                            line: rec.line,
                            image: base.join("<collection>").join(&fname),
                        })?,
                };
                let raw = RawLabel {
                    vp: read_point(&t, rec, c_vp)?,
                    left: read_point(&t, rec, c_left)?,
                    right: read_point(&t, rec, c_right)?,
                };
                Ok(Pending {
                    day,
                    path: base.join(&manifest[day].name).join(&fname),
                    name: fname,
                    raw,
                    file: file.clone(),
                    line: rec.line,
                })
            })();
            match row {
                Ok(p) => pending.push(p),
                Err(e) => sink.report(e)?,
            }
        }
    }
    let mut idx = finish(
        root,
        Format::V2,
        &manifest_path,
        manifest,
        pending,
        opts,
        &mut sink,
    )?;
    idx.problems = problems;
    Ok(idx)
}

/// Reads a dataset in the bag format (`<day>/<cam>/labels.csv` plus a manifest).
pub fn read_bag(root: &Path, opts: &ReadOptions) -> Result<DatasetIndex, DataError> {
    let mut problems = Vec::new();
    let mut sink = Sink {
        skip: opts.skip_bad_rows,
        problems: &mut problems,
    };
    let manifest_path = root.join(MANIFEST);
    let manifest = read_manifest(&manifest_path, &mut sink)?;
    // Day folders with labels that the manifest does not declare.
    let mut undeclared = Vec::new();
    if let Ok(rd) = std::fs::read_dir(root) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let has_labels = std::fs::read_dir(e.path())
                .map(|cams| {
                    cams.flatten()
                        .any(|c| c.path().join("labels.csv").is_file())
                })
                .unwrap_or(false);
            if has_labels && !manifest.iter().any(|m| m.name == name) {
                undeclared.push(name);
            }
        }
    }
    undeclared.sort();
    for name in undeclared {
        sink.report(DataError::Manifest {
            path: manifest_path.clone(),
            line: None,
            msg: format!("day folder `{}` has labels but is not declared", name),
        })?;
    }
    let mut pending = Vec::new();
    for (di, m) in manifest.iter().enumerate() {
        let dir = root.join(&m.name);
        let mut cams: Vec<PathBuf> = match std::fs::read_dir(&dir) {
            Ok(rd) => rd
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.join("labels.csv").is_file())
                .collect(),
            Err(_) => Vec::new(),
        };
        cams.sort();
        for cam in cams {
            let file = cam.join("labels.csv");
            let camname = cam
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .to_string();
            let t = match Table::read(&file) {
                Ok(t) => t,
                Err(e) => {
                    sink.report(e)?;
                    continue;
                }
            };
            let cols = (|| {
                Ok::<_, DataError>([
                    t.require("image_name")?,
                    t.require("vp")?,
                    t.require("ll")?,
                    t.require("lr")?,
                ])
            })();
            let [c_img, c_vp, c_ll, c_lr] = match cols {
                Ok(c) => c,
                Err(e) => {
                    sink.report(e)?;
                    continue;
                }
            };
            for rec in &t.rows {
                let row = (|| -> Result<Pending, DataError> {
                    t.check_width(rec)?;
                    let img = t.field(rec, c_img)?.to_string();
                    if img.is_empty() {
                        return Err(DataError::BadValue {
                            path: file.clone(),
                            line: rec.line,
                            column: "image_name".into(),
                            value: img,
                            expected: "a file name".into(),
                        });
                    }
                    let pt = |c: usize| -> Result<Point, DataError> {
                        let s = t.field(rec, c)?;
                        parse_point(s)
                            .map(|(x, y)| Point::new(x, y))
                            .ok_or_else(|| DataError::BadNumber {
                                path: file.clone(),
                                line: rec.line,
                                column: t.header[c].clone(),
                                value: s.to_string(),
                            })
                    };
                    let raw = RawLabel {
                        vp: pt(c_vp)?,
                        left: pt(c_ll)?,
                        right: pt(c_lr)?,
                    };
                    let mut path = cam.join(&img);
                    if !path.is_file() && cam.join("images").join(&img).is_file() {
                        path = cam.join("images").join(&img);
                    }
                    Ok(Pending {
                        day: di,
                        name: format!("{}/{}", camname, img),
                        path,
                        raw,
                        file: file.clone(),
                        line: rec.line,
                    })
                })();
                match row {
                    Ok(p) => pending.push(p),
                    Err(e) => sink.report(e)?,
                }
            }
        }
    }
    let mut idx = finish(
        root,
        Format::Bag,
        &manifest_path,
        manifest,
        pending,
        opts,
        &mut sink,
    )?;
    idx.problems = problems;
    Ok(idx)
}

/// A day entry for furrow's manifest.
#[derive(Debug, Clone)]
pub struct DayInfo {
    /// Collection name (also its folder name under `<role>/`).
    pub name: String,
    /// Growth stage.
    pub season: Season,
    /// Role.
    pub role: Role,
    /// Source image size (W, H).
    pub size: (u32, u32),
}

/// One annotation row of furrow's format.
#[derive(Debug, Clone)]
pub struct V2Row {
    /// Collection (day) name.
    pub collection: String,
    /// Image file name inside `<role>/<collection>/`.
    pub image_name: String,
    /// VP and a point on each row line, in source pixels.
    pub raw: RawLabel,
    /// The exact LL and LR in source pixels (bottom-intercept columns).
    pub bottom: (Point, Point),
}

/// Writes furrow's `dataset_info.csv` (v2 columns plus `image_width, image_height`).
pub fn write_manifest(root: &Path, days: &[DayInfo]) -> Result<(), DataError> {
    let path = root.join(MANIFEST);
    let mut s = String::from("collection_name,growth_stage,split,image_width,image_height\n");
    for d in days {
        s.push_str(&format!(
            "{},{},{},{},{}\n",
            quote(&d.name),
            d.season.as_str(),
            d.role.as_str(),
            d.size.0,
            d.size.1
        ));
    }
    crate::io::output::write_atomic(&path, s.as_bytes()).map_err(|e| DataError::io(&path, e))
}

/// Writes one role's v2 annotation file (with furrow's `collection_name` column).
pub fn write_v2_annotations(root: &Path, role: Role, rows: &[V2Row]) -> Result<(), DataError> {
    let path = root.join(v2_annotation_path(role));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let mut w: Vec<u8> = Vec::new();
    let r = (|| -> std::io::Result<()> {
        writeln!(w, "image_name,collection_name,X_VAN_Cords,Y_VAN_Cords,X_line_Left,Y_line_Left,X_line_Right,Y_line_Right,Xlbottom_intercept,Ylbottom_intercept,Xrbottom_intercept,Yrbottom_intercept")?;
        for r in rows {
            writeln!(
                w,
                "{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
                quote(&r.image_name),
                quote(&r.collection),
                r.raw.vp.x,
                r.raw.vp.y,
                r.raw.left.x,
                r.raw.left.y,
                r.raw.right.x,
                r.raw.right.y,
                r.bottom.0.x,
                r.bottom.0.y,
                r.bottom.1.x,
                r.bottom.1.y
            )?;
        }
        Ok(())
    })();
    r.and_then(|()| crate::io::output::write_atomic(&path, &w))
        .map_err(|e| DataError::io(&path, e))
}
