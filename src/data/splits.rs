//! Training splits: the paper's seven named splits and user-defined ones from a text file.
//!
//! A split selects *training* days per season. The real dataset's day names are not public, so
//! the built-in splits are defined by rules over the training days of each season that work on
//! any dataset with enough days (the synthetic one included):
//!
//! | split | early | late | very late |
//! |---|---|---|---|
//! | All-Season | all | all | all |
//! | All-Season-Subset | largest 1 | largest 1 | largest 1 |
//! | Early | all | - | - |
//! | Early-Subset1 | largest 1 | - | - |
//! | Early-Subset2 | smallest 6 | - | - |
//! | Late | - | all | - |
//! | Late-Subset | - | smallest 6 | - |
//!
//! "largest n" / "smallest n" take the n training days with the most / fewest images (ties by
//! name: first names for largest, last names for smallest, so the two stay apart where all days
//! have the same size, as on the synthetic dataset), which reproduces the image counts of the paper's table in spirit (its Early-Subset1 day
//! has 1636 of the early 6089 images; its 6-day subsets have ~250 images a day). Validation and
//! test days are never in a split: they are chosen by season (see [`SplitDef::val_days`]).
//!
//! A split file holds sections like
//! ```text
//! # comment
//! [My-Split]
//! early = largest 3      # all | none | largest N | smallest N | first N (by name)
//! late = all
//! very late = none
//! days = 2021-07-01, 2021-07-09   # extra days by name
//! ```

use super::error::DataError;
use super::index::{DatasetIndex, Role, Season};
use std::path::Path;

/// How a split picks the training days of one season.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Pick {
    /// No days.
    None,
    /// Every training day of the season (at least one must exist).
    All,
    /// The n days with the most images (ties broken by name).
    Largest(usize),
    /// The n days with the fewest images (ties broken by name, last first, so that on days of
    /// equal size the smallest-n and largest-n selections overlap as little as possible).
    Smallest(usize),
    /// The first n days by name.
    First(usize),
}

/// A named selection of training days.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitDef {
    /// The split's name.
    pub name: String,
    /// Picks for early, late and very late, in [`Season::ALL`] order.
    pub picks: [Pick; 3],
    /// Extra days by name (any season).
    pub days: Vec<String>,
}

/// The names of the paper's seven splits, in the paper's order.
pub const BUILTIN_NAMES: [&str; 7] = [
    "All-Season",
    "All-Season-Subset",
    "Early",
    "Early-Subset1",
    "Early-Subset2",
    "Late",
    "Late-Subset",
];

/// The paper's seven splits.
pub fn builtin_splits() -> Vec<SplitDef> {
    use Pick::*;
    let mk = |name: &str, e: Pick, l: Pick, v: Pick| SplitDef {
        name: name.into(),
        picks: [e, l, v],
        days: Vec::new(),
    };
    vec![
        mk("All-Season", All, All, All),
        mk("All-Season-Subset", Largest(1), Largest(1), Largest(1)),
        mk("Early", All, None, None),
        mk("Early-Subset1", Largest(1), None, None),
        mk("Early-Subset2", Smallest(6), None, None),
        mk("Late", None, All, None),
        mk("Late-Subset", None, Smallest(6), None),
    ]
}

/// A built-in split by name (case-insensitive).
pub fn builtin(name: &str) -> Option<SplitDef> {
    builtin_splits()
        .into_iter()
        .find(|s| s.name.eq_ignore_ascii_case(name))
}

impl SplitDef {
    /// The training days of this split on a dataset (sorted day indices), or an error saying
    /// which season lacks days.
    pub fn resolve(&self, index: &DatasetIndex) -> Result<Vec<usize>, DataError> {
        let mut out = Vec::new();
        for (season, pick) in Season::ALL.iter().zip(&self.picks) {
            let mut days = index.days_of(*season, Role::Train);
            let have = days.len();
            let need = match pick {
                Pick::None => continue,
                Pick::All => 1,
                Pick::Largest(n) | Pick::Smallest(n) | Pick::First(n) => *n,
            };
            if have < need {
                return Err(DataError::Split {
                    split: self.name.clone(),
                    msg: format!(
                        "needs {} {} training day(s), the dataset has {}",
                        need, season, have
                    ),
                });
            }
            let name = |i: usize| index.days[i].name.as_str();
            let count = |i: usize| index.days[i].images.len();
            match pick {
                Pick::None | Pick::All => {}
                Pick::Largest(n) => {
                    days.sort_by(|&a, &b| count(b).cmp(&count(a)).then(name(a).cmp(name(b))));
                    days.truncate(*n);
                }
                Pick::Smallest(n) => {
                    days.sort_by(|&a, &b| count(a).cmp(&count(b)).then(name(b).cmp(name(a))));
                    days.truncate(*n);
                }
                Pick::First(n) => {
                    days.sort_by(|&a, &b| name(a).cmp(name(b)));
                    days.truncate(*n);
                }
            }
            out.extend(days);
        }
        for d in &self.days {
            match index.day_by_name(d) {
                Some(i) => out.push(i),
                None => {
                    return Err(DataError::Split {
                        split: self.name.clone(),
                        msg: format!("day `{}` is not in the dataset", d),
                    })
                }
            }
        }
        out.sort_unstable();
        out.dedup();
        Ok(out)
    }

    /// Seasons this split trains on.
    pub fn seasons(&self) -> Vec<Season> {
        Season::ALL
            .iter()
            .zip(&self.picks)
            .filter(|(_, p)| **p != Pick::None)
            .map(|(s, _)| *s)
            .collect()
    }

    /// Validation days of the split's training domain: the val days of its seasons (of the
    /// seasons of its named days too).
    pub fn val_days(&self, index: &DatasetIndex) -> Vec<usize> {
        let mut seasons = self.seasons();
        for d in &self.days {
            if let Some(i) = index.day_by_name(d) {
                seasons.push(index.days[i].season);
            }
        }
        (0..index.days.len())
            .filter(|&i| index.days[i].role == Role::Val && seasons.contains(&index.days[i].season))
            .collect()
    }
}

fn parse_pick(v: &str) -> Option<Pick> {
    let mut it = v.split_whitespace();
    let word = it.next()?.to_ascii_lowercase();
    let n = it.next().map(|n| n.parse::<usize>());
    if it.next().is_some() {
        return None;
    }
    match (word.as_str(), n) {
        ("all", None) => Some(Pick::All),
        ("none", None) => Some(Pick::None),
        ("largest", Some(Ok(n))) => Some(Pick::Largest(n)),
        ("smallest", Some(Ok(n))) => Some(Pick::Smallest(n)),
        ("first", Some(Ok(n))) => Some(Pick::First(n)),
        _ => None,
    }
}

/// Parses a split file (format in the module docs); `path` is used in error messages.
pub fn parse_split_file(text: &str, path: &Path) -> Result<Vec<SplitDef>, DataError> {
    let err = |line: usize, msg: String| DataError::Syntax {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut out: Vec<SplitDef> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let l = raw.split('#').next().unwrap_or("").trim();
        if l.is_empty() {
            continue;
        }
        if let Some(name) = l.strip_prefix('[') {
            let name = name
                .strip_suffix(']')
                .ok_or_else(|| err(line, "expected `[split name]`".into()))?
                .trim();
            if name.is_empty() {
                return Err(err(line, "empty split name".into()));
            }
            if out.iter().any(|s| s.name == name) {
                return Err(err(line, format!("split `{}` is defined twice", name)));
            }
            out.push(SplitDef {
                name: name.into(),
                picks: [Pick::None, Pick::None, Pick::None],
                days: Vec::new(),
            });
            continue;
        }
        let cur = out
            .last_mut()
            .ok_or_else(|| err(line, "a `[split name]` line must come first".into()))?;
        let (k, v) = l
            .split_once('=')
            .ok_or_else(|| err(line, "expected `key = value`".into()))?;
        let (k, v) = (k.trim(), v.trim());
        if k.eq_ignore_ascii_case("days") {
            cur.days.extend(
                v.split(',')
                    .map(|s| s.trim().to_string())
                    .filter(|s| !s.is_empty()),
            );
        } else if let Some(season) = Season::parse(k) {
            let pick = parse_pick(v).ok_or_else(|| {
                err(
                    line,
                    format!(
                        "bad selection `{}`: expected all, none, largest N, smallest N or first N",
                        v
                    ),
                )
            })?;
            cur.picks[season as usize] = pick;
        } else {
            return Err(err(
                line,
                format!(
                    "unknown key `{}`: expected early, late, very late or days",
                    k
                ),
            ));
        }
    }
    Ok(out)
}

/// Reads a split file.
pub fn read_split_file(path: &Path) -> Result<Vec<SplitDef>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_split_file(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_file_parses_and_reports_lines() {
        let t = "# mine\n[A]\nearly = largest 2\nvery late = all\ndays = x, y\n[B]\nlate=first 1\n";
        let s = parse_split_file(t, Path::new("s.txt")).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].picks, [Pick::Largest(2), Pick::None, Pick::All]);
        assert_eq!(s[0].days, vec!["x", "y"]);
        assert_eq!(s[1].picks[1], Pick::First(1));
        let e = parse_split_file("[A]\nearly = most 2\n", Path::new("s.txt")).unwrap_err();
        assert_eq!(e.line(), Some(2));
        assert!(e.to_string().starts_with("s.txt:2:"));
    }
}
