//! A run's data: the dataset read at the recipe's input size, the split's training days, its
//! season's validation days, and the images decoded ahead of time into memory.

use super::config::TrainConfig;
use crate::data::{builtin, DatasetIndex, ImageCache, ReadOptions, Role, Season, SplitDef};
use crate::error::{Error, Result};
use std::path::Path;

/// The days and decoded images a run or an evaluation needs.
pub struct RunData {
    /// The dataset.
    pub index: DatasetIndex,
    /// The images of every day in `train_days`, `val_days` and `test_days`, decoded and resized.
    pub cache: ImageCache,
    /// The split's training days.
    pub train_days: Vec<usize>,
    /// Validation days of the split's own seasons.
    pub val_days: Vec<usize>,
    /// Test days of every season.
    pub test_days: Vec<usize>,
}

/// Which days to decode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Need {
    /// Training and validation days.
    Train,
    /// Test days.
    Test,
}

/// Reads the index of `dir` at the recipe's input size, failing on any problem (with the
/// `furrow inspect` report's wording).
pub fn open_index(dir: &Path, config: &TrainConfig) -> Result<DatasetIndex> {
    let opts = ReadOptions {
        input_size: (config.input_w as u32, config.input_h as u32),
        skip_bad_rows: config.skip_bad_rows,
        bottom_intercepts: config.bottom_intercepts,
        ..ReadOptions::default()
    };
    let index = DatasetIndex::open(dir, &opts).map_err(|e| {
        Error::Invalid(format!(
            "the dataset in {} has a problem (run `furrow inspect {}` for the full report; \
             --skip-bad-rows skips bad rows and images): {e}",
            dir.display(),
            dir.display()
        ))
    })?;
    if !index.problems.is_empty() {
        // Skipped with --skip-bad-rows: say how many and where, never silently.
        eprintln!(
            "warning: {} bad row(s) or image(s) skipped in {} (--skip-bad-rows):",
            index.problems.len(),
            dir.display()
        );
        for p in &index.problems {
            eprintln!("  skipped [{}] {p}", p.kind());
        }
    }
    Ok(index)
}

/// Resolves the recipe's split (built-in, or from its split file).
pub fn split_def(config: &TrainConfig) -> Result<SplitDef> {
    if !config.split_file.is_empty() {
        let defs = crate::data::splits::read_split_file(Path::new(&config.split_file))
            .map_err(|e| Error::Invalid(e.to_string()))?;
        return defs
            .into_iter()
            .find(|s| s.name.eq_ignore_ascii_case(&config.split))
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "split `{}` is not in {}",
                    config.split, config.split_file
                ))
            });
    }
    builtin(&config.split).ok_or_else(|| {
        Error::Invalid(format!(
            "unknown split `{}`: expected one of {} (or --split-file FILE)",
            config.split,
            crate::data::splits::BUILTIN_NAMES.join(", ")
        ))
    })
}

/// Reads the dataset and decodes the days a run (`Need::Train`) or an evaluation needs, with
/// the checks that each day has images enough for k.
pub fn load(
    dir: &Path,
    config: &TrainConfig,
    need: Need,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<RunData> {
    let index = open_index(dir, config)?;
    let split = split_def(config)?;
    let train_days = split
        .resolve(&index)
        .map_err(|e| Error::Invalid(e.to_string()))?;
    let val_days = split.val_days(&index);
    let test_days: Vec<usize> = Season::ALL
        .iter()
        .flat_map(|s| index.days_of(*s, Role::Test))
        .collect();
    let k = config.k;
    let check = |days: &[usize], min: usize, what: &str| -> Result<()> {
        for &d in days {
            let day = &index.days[d];
            if day.images.len() < min {
                return Err(Error::Invalid(format!(
                    "{what} day `{}` has {} images; k = {k} needs at least {min}",
                    day.name,
                    day.images.len()
                )));
            }
        }
        Ok(())
    };
    let days = match need {
        Need::Train => {
            if val_days.is_empty() {
                return Err(Error::Invalid(format!(
                    "split `{}` has no validation days: the dataset in {} has no `val` day of \
                     the split's seasons ({}), and checkpoints are chosen in-domain only",
                    split.name,
                    dir.display(),
                    split
                        .seasons()
                        .iter()
                        .map(|s| s.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
            if config.method.is_meta() {
                check(&train_days, k, "training")?;
            }
            check(&val_days, k + 1, "validation")?;
            [train_days.clone(), val_days.clone()].concat()
        }
        Need::Test => {
            if test_days.is_empty() {
                return Err(Error::Invalid(format!(
                    "the dataset in {} has no test days",
                    dir.display()
                )));
            }
            check(&test_days, k + 1, "test")?;
            test_days.clone()
        }
    };
    let refs = index.refs_of(&days);
    let total = refs.len();
    // The decoded images are held in memory (8-bit RGB at the input size).
    crate::limits::check_memory(
        &format!(
            "decoding {total} images at {}x{} for {}",
            config.input_h,
            config.input_w,
            dir.display()
        ),
        crate::limits::product(&[
            total as u128,
            config.input_h as u128,
            config.input_w as u128,
            3,
        ]),
    )?;
    let (cache, _) = ImageCache::build_with_progress(&index, &refs, &|n| progress(n, total))
        .map_err(|e| Error::Invalid(e.to_string()))?;
    Ok(RunData {
        index,
        cache,
        train_days,
        val_days,
        test_days,
    })
}
