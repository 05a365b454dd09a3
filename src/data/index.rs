//! The dataset index: days (each with a season and a role) and their labelled images.

use super::error::DataError;
use super::keypoints::{Keypoints, RawLabel, INPUT_SIZE};
use std::fmt;
use std::path::{Path, PathBuf};

/// Growth stage of a day.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Season {
    /// Early season: small plants, bare soil.
    Early,
    /// Late season: tall dense rows, closed canopy.
    Late,
    /// Very late season: senescent plants.
    VeryLate,
}

impl Season {
    /// All seasons in order.
    pub const ALL: [Season; 3] = [Season::Early, Season::Late, Season::VeryLate];

    /// Parses `early`, `late`, `very late` (also `very-late`, `very_late`, `verylate`), any case.
    pub fn parse(s: &str) -> Option<Season> {
        let t: String = s
            .trim()
            .to_ascii_lowercase()
            .chars()
            .filter(|c| !matches!(c, ' ' | '-' | '_'))
            .collect();
        match t.as_str() {
            "early" => Some(Season::Early),
            "late" => Some(Season::Late),
            "verylate" => Some(Season::VeryLate),
            _ => None,
        }
    }

    /// The name as written in `dataset_info.csv` (`early`, `late`, `very late`).
    pub fn as_str(self) -> &'static str {
        match self {
            Season::Early => "early",
            Season::Late => "late",
            Season::VeryLate => "very late",
        }
    }
}

impl fmt::Display for Season {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a day is used for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// Training day.
    Train,
    /// Validation day (checkpoint selection).
    Val,
    /// Test day (few-shot adaptation and the metric).
    Test,
}

impl Role {
    /// All roles in order.
    pub const ALL: [Role; 3] = [Role::Train, Role::Val, Role::Test];

    /// Parses `train`, `val` (or `validation`), `test`, any case.
    pub fn parse(s: &str) -> Option<Role> {
        match s.trim().to_ascii_lowercase().as_str() {
            "train" => Some(Role::Train),
            "val" | "validation" => Some(Role::Val),
            "test" => Some(Role::Test),
            _ => None,
        }
    }

    /// The name as written in `dataset_info.csv` and used as a folder name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Train => "train",
            Role::Val => "val",
            Role::Test => "test",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One labelled image.
#[derive(Debug, Clone)]
pub struct ImageRecord {
    /// Name, unique within its day (for the bag format it includes the camera folder).
    pub name: String,
    /// Path of the image file.
    pub path: PathBuf,
    /// The label as annotated, in source pixels.
    pub raw: RawLabel,
    /// Size (W, H) of the source image.
    pub source_size: (u32, u32),
    /// Keypoints in model-input pixels (edge rule applied) at the index's `input_size`.
    pub keypoints: Keypoints,
    /// The annotation file and line this image came from.
    pub origin: (PathBuf, usize),
}

/// One collection day: a task for meta-learning.
#[derive(Debug, Clone)]
pub struct Day {
    /// The collection's name.
    pub name: String,
    /// Its growth stage.
    pub season: Season,
    /// What it is used for.
    pub role: Role,
    /// Its images, in annotation order.
    pub images: Vec<ImageRecord>,
}

/// Which on-disk format a dataset is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `dataset_info.csv` + `<role>/v2_annotations_<role>.csv` (furrow's own format is a superset).
    V2,
    /// `<day>/<cam>/labels.csv` with "(x, y)" points, plus a `dataset_info.csv` manifest.
    Bag,
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Format::V2 => "v2",
            Format::Bag => "bag",
        })
    }
}

/// How thoroughly the reader checks image files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageCheck {
    /// Only that the file exists (sizes come from the manifest or the spec's defaults).
    Exists,
    /// Read each image's header (size, format): fast, catches most corrupt files.
    Header,
    /// Fully decode each image (in parallel): slow, catches truncated files.
    Decode,
}

/// Options for reading a dataset.
#[derive(Debug, Clone)]
pub struct ReadOptions {
    /// Warn (into `DatasetIndex::problems`) and skip bad rows, images and empty days instead of
    /// failing on the first one.
    pub skip_bad_rows: bool,
    /// Model input size (W, H) the keypoints are scaled to.
    pub input_size: (u32, u32),
    /// How image files are checked.
    pub check: ImageCheck,
    /// Read a v2 file's left/right points from its bottom-intercept columns where it has no
    /// `X_line_*`/`Y_line_*` columns (the authors' validation files); without it that is a
    /// missing-column error, never a silent switch.
    pub bottom_intercepts: bool,
}

impl Default for ReadOptions {
    fn default() -> Self {
        ReadOptions {
            skip_bad_rows: false,
            input_size: INPUT_SIZE,
            check: ImageCheck::Header,
            bottom_intercepts: false,
        }
    }
}

/// A reference to one image of an index: (day index, image index within the day).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ImageRef {
    /// Index into `DatasetIndex::days`.
    pub day: usize,
    /// Index into that day's `images`.
    pub image: usize,
}

/// A dataset: its days and images, and the problems found while reading it.
#[derive(Debug)]
pub struct DatasetIndex {
    /// The dataset's root directory.
    pub root: PathBuf,
    /// The format it was read from.
    pub format: Format,
    /// Model input size (W, H) of the keypoints.
    pub input_size: (u32, u32),
    /// Days in manifest order.
    pub days: Vec<Day>,
    /// Problems that were skipped (only with `skip_bad_rows`).
    pub problems: Vec<DataError>,
}

impl DatasetIndex {
    /// Opens a dataset, detecting its format.
    pub fn open(root: &Path, opts: &ReadOptions) -> Result<DatasetIndex, DataError> {
        super::formats::read_dataset(root, opts)
    }

    /// Total number of images.
    pub fn num_images(&self) -> usize {
        self.days.iter().map(|d| d.images.len()).sum()
    }

    /// Indices of the days with a season and role, in manifest order.
    pub fn days_of(&self, season: Season, role: Role) -> Vec<usize> {
        (0..self.days.len())
            .filter(|&i| self.days[i].season == season && self.days[i].role == role)
            .collect()
    }

    /// Index of a day by name.
    pub fn day_by_name(&self, name: &str) -> Option<usize> {
        self.days.iter().position(|d| d.name == name)
    }

    /// The image a reference points to.
    pub fn image(&self, r: ImageRef) -> &ImageRecord {
        &self.days[r.day].images[r.image]
    }

    /// All image references of a set of days, day by day.
    pub fn refs_of(&self, days: &[usize]) -> Vec<ImageRef> {
        days.iter()
            .flat_map(|&d| {
                (0..self.days[d].images.len()).map(move |i| ImageRef { day: d, image: i })
            })
            .collect()
    }

    /// All image references of the dataset.
    pub fn all_refs(&self) -> Vec<ImageRef> {
        self.refs_of(&(0..self.days.len()).collect::<Vec<_>>())
    }
}
