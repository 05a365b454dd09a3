//! Errors of the data layer: every variant names the file and, where there is one, the line.

use std::fmt;
use std::path::{Path, PathBuf};

/// An error (or, where the reader was asked to skip bad rows, a warning) found while reading data.
#[derive(Debug)]
pub enum DataError {
    /// A file could not be read or written.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A CSV or text file is malformed at a line (unterminated quote, wrong field count...).
    Syntax {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A required column is absent from the header or from a row.
    MissingColumn {
        /// The file.
        path: PathBuf,
        /// 1-based line number (1 = the header).
        line: usize,
        /// The column's name.
        column: String,
    },
    /// A field that should be a number (or a "(x, y)" point) is not.
    BadNumber {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The column's name.
        column: String,
        /// The offending text.
        value: String,
    },
    /// A field has a value outside its vocabulary (season, split...).
    BadValue {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The column's name.
        column: String,
        /// The offending text.
        value: String,
        /// What was expected.
        expected: String,
    },
    /// A keypoint lies far outside its image.
    KeypointOutOfRange {
        /// The annotation file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Which keypoint (vp, ll, lr).
        keypoint: String,
        /// Its coordinates in source pixels.
        x: f32,
        /// Its coordinates in source pixels.
        y: f32,
        /// The image's size in source pixels.
        size: (u32, u32),
    },
    /// An annotated image file does not exist.
    MissingImage {
        /// The annotation file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The image file that is missing.
        image: PathBuf,
    },
    /// An image file exists but cannot be decoded.
    CorruptImage {
        /// The image file.
        image: PathBuf,
        /// The annotation file and line that name it, if known.
        origin: Option<(PathBuf, usize)>,
        /// The decoder's message.
        msg: String,
    },
    /// The same image is annotated twice in one day.
    DuplicateImage {
        /// The annotation file.
        path: PathBuf,
        /// 1-based line number of the repeat.
        line: usize,
        /// Line of the first occurrence.
        first_line: usize,
        /// The image's name.
        name: String,
    },
    /// A day has no usable images.
    EmptyDay {
        /// The manifest (or directory) that declares the day.
        path: PathBuf,
        /// Manifest line, if any.
        line: Option<usize>,
        /// The day's name.
        day: String,
    },
    /// Annotations refer to a day the manifest does not declare, or the manifest is missing.
    Manifest {
        /// The file.
        path: PathBuf,
        /// 1-based line number, if any.
        line: Option<usize>,
        /// What is wrong.
        msg: String,
    },
    /// The directory is not a dataset in any supported format.
    UnknownFormat {
        /// The directory.
        path: PathBuf,
    },
    /// A split cannot be resolved on this dataset, or a split file is malformed.
    Split {
        /// The split's name.
        split: String,
        /// What is wrong.
        msg: String,
    },
    /// A sampler cannot be built (too few images in a day, no days...).
    Sampler {
        /// What is wrong.
        msg: String,
    },
    /// An on-disk tensor cache is stale or malformed.
    Cache {
        /// The cache file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
}

impl DataError {
    /// Wraps an I/O error with the file it concerns.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// The file this error concerns (the annotation file for row errors).
    pub fn path(&self) -> Option<&Path> {
        use DataError::*;
        match self {
            Io { path, .. }
            | Syntax { path, .. }
            | MissingColumn { path, .. }
            | BadNumber { path, .. }
            | BadValue { path, .. }
            | KeypointOutOfRange { path, .. }
            | MissingImage { path, .. }
            | DuplicateImage { path, .. }
            | EmptyDay { path, .. }
            | Manifest { path, .. }
            | UnknownFormat { path }
            | Cache { path, .. } => Some(path),
            CorruptImage { image, .. } => Some(image),
            Split { .. } | Sampler { .. } => None,
        }
    }

    /// The 1-based line this error concerns, if any.
    pub fn line(&self) -> Option<usize> {
        use DataError::*;
        match self {
            Syntax { line, .. }
            | MissingColumn { line, .. }
            | BadNumber { line, .. }
            | BadValue { line, .. }
            | KeypointOutOfRange { line, .. }
            | MissingImage { line, .. }
            | DuplicateImage { line, .. } => Some(*line),
            EmptyDay { line, .. } | Manifest { line, .. } => *line,
            CorruptImage { origin, .. } => origin.as_ref().map(|o| o.1),
            _ => None,
        }
    }

    /// A short machine-readable name of the kind of problem.
    pub fn kind(&self) -> &'static str {
        use DataError::*;
        match self {
            Io { .. } => "io",
            Syntax { .. } => "syntax",
            MissingColumn { .. } => "missing-column",
            BadNumber { .. } => "bad-number",
            BadValue { .. } => "bad-value",
            KeypointOutOfRange { .. } => "keypoint-out-of-range",
            MissingImage { .. } => "missing-image",
            CorruptImage { .. } => "corrupt-image",
            DuplicateImage { .. } => "duplicate-image",
            EmptyDay { .. } => "empty-day",
            Manifest { .. } => "manifest",
            UnknownFormat { .. } => "unknown-format",
            Split { .. } => "split",
            Sampler { .. } => "sampler",
            Cache { .. } => "cache",
        }
    }
}

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use DataError::*;
        match self {
            Io { path, source } => write!(f, "{}: {}", path.display(), source),
            Syntax { path, line, msg } => write!(f, "{}:{}: {}", path.display(), line, msg),
            MissingColumn { path, line, column } => {
                write!(f, "{}:{}: missing column `{}`", path.display(), line, column)
            }
            BadNumber {
                path,
                line,
                column,
                value,
            } => write!(
                f,
                "{}:{}: column `{}`: `{}` is not a number",
                path.display(),
                line,
                column,
                value
            ),
            BadValue {
                path,
                line,
                column,
                value,
                expected,
            } => write!(
                f,
                "{}:{}: column `{}`: `{}` is not one of {}",
                path.display(),
                line,
                column,
                value,
                expected
            ),
            KeypointOutOfRange {
                path,
                line,
                keypoint,
                x,
                y,
                size,
            } => write!(
                f,
                "{}:{}: keypoint {} = ({}, {}) is far outside the {}x{} image",
                path.display(),
                line,
                keypoint,
                x,
                y,
                size.0,
                size.1
            ),
            MissingImage { path, line, image } => write!(
                f,
                "{}:{}: image {} does not exist",
                path.display(),
                line,
                image.display()
            ),
            CorruptImage { image, origin, msg } => {
                write!(f, "{}: cannot decode image: {}", image.display(), msg)?;
                if let Some((p, l)) = origin {
                    write!(f, " (annotated at {}:{})", p.display(), l)?;
                }
                Ok(())
            }
            DuplicateImage {
                path,
                line,
                first_line,
                name,
            } => write!(
                f,
                "{}:{}: image `{}` is annotated again (first at line {})",
                path.display(),
                line,
                name,
                first_line
            ),
            EmptyDay { path, line, day } => match line {
                Some(l) => write!(f, "{}:{}: day `{}` has no usable images", path.display(), l, day),
                None => write!(f, "{}: day `{}` has no usable images", path.display(), day),
            },
            Manifest { path, line, msg } => match line {
                Some(l) => write!(f, "{}:{}: {}", path.display(), l, msg),
                None => write!(f, "{}: {}", path.display(), msg),
            },
            UnknownFormat { path } => write!(
                f,
                "{}: not a dataset: expected dataset_info.csv with train/v2_annotations_train.csv (v2 / furrow format) or <day>/<cam>/labels.csv (bag format)",
                path.display()
            ),
            Split { split, msg } => write!(f, "split `{}`: {}", split, msg),
            Sampler { msg } => write!(f, "sampler: {}", msg),
            Cache { path, msg } => write!(f, "{}: tensor cache: {}", path.display(), msg),
        }
    }
}

impl std::error::Error for DataError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            DataError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
