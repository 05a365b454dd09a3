//! `furrow inspect DIR`: the index of a dataset, its splits, and every problem found.

use furrow::data::splits::{builtin_splits, read_split_file, SplitDef};
use furrow::data::{DatasetIndex, ImageCache, ImageCheck, ReadOptions, Season};
use std::path::PathBuf;

/// Arguments of `furrow inspect`.
#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// Dataset directory (v2/furrow or bag format, detected).
    pub dir: PathBuf,
    /// Extra split definitions (a split file, see docs/data.md).
    #[arg(long)]
    pub splits: Option<PathBuf>,
    /// Fully decode every image (catches truncated files; slower than the default header check).
    #[arg(long)]
    pub decode: bool,
    /// Read v2 annotation files without X_line_*/Y_line_* columns from their bottom-intercept
    /// columns (without it, that is a missing-column error).
    #[arg(long)]
    pub bottom_intercepts: bool,
    /// Only check that image files exist (fastest).
    #[arg(long, conflicts_with = "decode")]
    pub quick: bool,
    /// Measure loading throughput: decode + resize every image in parallel into memory.
    #[arg(long)]
    pub load: bool,
    /// With --load: also write (or reuse, if fresh) this on-disk tensor cache and time reading
    /// it back.
    #[arg(long, requires = "load")]
    pub cache: Option<PathBuf>,
    /// Write a contact sheet of samples per season with the labelled triangle to this PNG (.png).
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Images per season in the preview, 1 to 64.
    #[arg(long, default_value_t = 4, value_parser = super::checks::int_in(1usize, furrow::data::preview::MAX_PER_SEASON))]
    pub preview_per_season: usize,
    /// Replace a stale --cache or an existing --preview, if furrow wrote them.
    #[arg(long)]
    pub force: bool,
}

/// Runs `furrow inspect`; an error (non-zero exit) where the dataset cannot be used as it is.
pub fn run(args: &InspectArgs) -> Result<(), Box<dyn std::error::Error>> {
    let opts = ReadOptions {
        skip_bad_rows: true,
        bottom_intercepts: args.bottom_intercepts,
        check: if args.decode {
            ImageCheck::Decode
        } else if args.quick {
            ImageCheck::Exists
        } else {
            ImageCheck::Header
        },
        ..ReadOptions::default()
    };
    // Output files are checked before the (possibly long) read.
    if let Some(p) = &args.preview {
        super::checks::check_preview(p, args.force)?;
    }
    if let Some(p) = &args.cache {
        // A fresh furrow cache is reused, a stale one needs --force; anything else is refused.
        furrow::io::output::check_replace(p, true, furrow::io::output::is_furrow_cache)
            .map_err(|e| super::checks::at("--cache", p, e))?;
    }
    let index = DatasetIndex::open(&args.dir, &opts)?;
    let mut splits = builtin_splits();
    if let Some(f) = &args.splits {
        splits.extend(read_split_file(f)?);
    }
    print_index(&index, &splits);

    if args.load && index.problems.is_empty() {
        measure_load(&index, args.cache.as_deref(), args.force)?;
    }
    if let Some(p) = &args.preview {
        let img = furrow::data::preview::contact_sheet(&index, args.preview_per_season, 0)?;
        super::checks::write_preview(p, &img)?;
        println!("preview: wrote {}", p.display());
    }

    if index.problems.is_empty() {
        println!("\nproblems: none");
        Ok(())
    } else {
        println!("\nproblems ({}):", index.problems.len());
        for p in &index.problems {
            println!("  [{}] {}", p.kind(), p);
        }
        Err(format!(
            "{}: {} problem(s): the dataset cannot be used as it is (train, eval and experiment refuse it unless --skip-bad-rows)",
            args.dir.display(),
            index.problems.len()
        )
        .into())
    }
}

fn print_index(index: &DatasetIndex, splits: &[SplitDef]) {
    println!(
        "dataset {} (format {}): {} days, {} images, keypoints at {}x{}",
        index.root.display(),
        index.format,
        index.days.len(),
        index.num_images(),
        index.input_size.0,
        index.input_size.1
    );
    let resolved: Vec<(String, Result<Vec<usize>, String>)> = splits
        .iter()
        .map(|s| (s.name.clone(), s.resolve(index).map_err(|e| e.to_string())))
        .collect();
    let wname = index
        .days
        .iter()
        .map(|d| d.name.len())
        .max()
        .unwrap_or(3)
        .max(3);
    println!(
        "\n{:wname$}  {:9}  {:5}  {:>6}  {:>9}  splits",
        "day", "season", "role", "images", "source"
    );
    for (i, d) in index.days.iter().enumerate() {
        let mut sizes: Vec<(u32, u32)> = d.images.iter().map(|r| r.source_size).collect();
        sizes.sort_unstable();
        sizes.dedup();
        let size = match sizes.as_slice() {
            [s] => format!("{}x{}", s.0, s.1),
            _ => "mixed".into(),
        };
        let member: Vec<&str> = resolved
            .iter()
            .filter(|(_, r)| r.as_ref().is_ok_and(|v| v.contains(&i)))
            .map(|(n, _)| n.as_str())
            .collect();
        println!(
            "{:wname$}  {:9}  {:5}  {:>6}  {:>9}  {}",
            d.name,
            d.season.as_str(),
            d.role.as_str(),
            d.images.len(),
            size,
            if member.is_empty() {
                "-".to_string()
            } else {
                member.join(", ")
            }
        );
    }
    println!("\nseason totals (train / val / test days, images):");
    for s in Season::ALL {
        let mut parts = Vec::new();
        for r in furrow::data::Role::ALL {
            let days = index.days_of(s, r);
            let n: usize = days.iter().map(|&d| index.days[d].images.len()).sum();
            parts.push(format!("{} {}d/{}img", r, days.len(), n));
        }
        println!("  {:9}  {}", s.as_str(), parts.join(", "));
    }
    println!("\nsplits:");
    for (name, r) in &resolved {
        match r {
            Ok(days) => {
                let n: usize = days.iter().map(|&d| index.days[d].images.len()).sum();
                println!("  {:18} {} days, {} images", name, days.len(), n);
            }
            Err(e) => println!("  {:18} unavailable: {}", name, e),
        }
    }
}

fn measure_load(
    index: &DatasetIndex,
    cache: Option<&std::path::Path>,
    force: bool,
) -> Result<(), Box<dyn std::error::Error>> {
    let refs = index.all_refs();
    let threads = rayon::current_num_threads();
    let pb = indicatif::ProgressBar::new(refs.len() as u64);
    pb.set_style(indicatif::ProgressStyle::with_template(
        "decoding {bar:40} {pos}/{len} {per_sec} eta {eta}",
    )?);
    let (c, s) = ImageCache::build_with_progress(index, &refs, &|_| pb.inc(1))?;
    pb.finish_and_clear();
    println!(
        "\nload: decode+resize {} images in {:.2}s on {} threads: {:.0} images/s ({:.1} MB in memory)",
        s.images,
        s.seconds,
        threads,
        s.images_per_sec(),
        c.bytes() as f64 / 1e6
    );
    let t = std::time::Instant::now();
    let bs = 32.min(refs.len());
    let mut n = 0;
    for chunk in refs.chunks(bs) {
        let b = c.batch(chunk, Default::default())?;
        n += b.images.dim().0;
    }
    let dt = t.elapsed().as_secs_f64();
    println!(
        "load: batch assembly from memory (normalise + targets, batch {}): {:.0} images/s",
        bs,
        n as f64 / dt.max(1e-9)
    );
    if let Some(p) = cache {
        if p.exists() {
            match ImageCache::load(p, index, &refs) {
                Ok(_) => println!(
                    "load: {} is a fresh cache of these images: reused",
                    p.display()
                ),
                Err(e) if force => {
                    println!("load: replacing {} ({e})", p.display());
                    c.save(p, index)?;
                }
                Err(e) => {
                    return Err(format!(
                        "--cache {e}; it is not replaced without --force (nothing was changed)"
                    )
                    .into())
                }
            }
        } else {
            c.save(p, index)?;
        }
        let (_, s2) = ImageCache::load(p, index, &refs)?;
        println!(
            "load: on-disk tensor cache {} read back: {:.0} images/s",
            p.display(),
            s2.images_per_sec()
        );
    }
    Ok(())
}
