//! `furrow synth --out DIR`: render a synthetic under-canopy dataset.

use furrow::data::synth::{generate_with, SynthConfig};
use furrow::data::{DatasetIndex, ReadOptions};
use std::path::PathBuf;

/// Arguments of `furrow synth`.
#[derive(clap::Args, Debug)]
pub struct SynthArgs {
    /// Output directory (furrow format: dataset_info.csv + <role>/v2_annotations_<role>.csv).
    #[arg(long)]
    pub out: PathBuf,
    /// Master seed: same seed, same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Images per day, 1 to 100000 (default 20; 3 with --tiny).
    #[arg(long, value_parser = super::checks::int_in(1usize, furrow::data::synth::MAX_IMAGES_PER_DAY))]
    pub images_per_day: Option<usize>,
    /// A tiny dataset for tests: 2/2/1 train days, 1 val and 1 test day per season, 3 images a day.
    #[arg(long)]
    pub tiny: bool,
    /// Output image size WxH (at least 320x224 recommended; the model input is 320x224).
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(u32, u32)>,
    /// Supersampling factor, 1 to 4 (default 2; 1 with --tiny).
    #[arg(long, value_parser = super::checks::int_in(1u32, furrow::data::synth::MAX_SUPERSAMPLE))]
    pub supersample: Option<u32>,
    /// After generating, write a contact sheet of samples per season to this PNG (.png).
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Images per season in the preview, 1 to 64.
    #[arg(long, default_value_t = 4, value_parser = super::checks::int_in(1usize, furrow::data::preview::MAX_PER_SEASON))]
    pub preview_per_season: usize,
    /// Replace a dataset (and a preview) furrow wrote earlier at --out: the files its
    /// .furrow-dataset marker lists are removed first; a folder furrow did not write is
    /// refused either way.
    #[arg(long)]
    pub force: bool,
}

/// Runs `furrow synth`.
pub fn run(args: &SynthArgs) -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg = if args.tiny {
        SynthConfig::tiny()
    } else {
        SynthConfig::default()
    };
    cfg.seed = args.seed;
    if let Some(n) = args.images_per_day {
        cfg.images_per_day = n;
    }
    if let Some(sz) = args.size {
        cfg.size = sz;
    }
    if let Some(s) = args.supersample {
        cfg.supersample = s;
    }
    cfg.validate()?;
    // Everything that could refuse is checked before the first image is rendered.
    if let Some(p) = &args.preview {
        super::checks::check_preview(p, args.force)?;
    }
    furrow::io::output::OutDir::check(&args.out, "dataset", args.force)
        .map_err(|e| super::checks::at("--out", &args.out, e))?;
    let days = furrow::data::synth::plan_days(&cfg);
    let total = days.len() * cfg.images_per_day;
    let pb = indicatif::ProgressBar::new(total as u64);
    pb.set_style(indicatif::ProgressStyle::with_template(
        "rendering {bar:40} {pos}/{len} images {per_sec} eta {eta}",
    )?);
    let t = std::time::Instant::now();
    let s = generate_with(&cfg, &args.out, args.force, &|_| pb.inc(1))
        .map_err(|e| format!("--out {e}"))?;
    pb.finish_and_clear();
    if !s.kept.is_empty() {
        eprintln!(
            "note: {} keeps {} entries furrow did not write: {}",
            args.out.display(),
            s.kept.len(),
            s.kept.join(", ")
        );
    }
    println!(
        "wrote {} days, {} images ({}x{}) to {} in {:.1}s",
        s.days,
        s.images,
        cfg.size.0,
        cfg.size.1,
        args.out.display(),
        t.elapsed().as_secs_f64()
    );
    if let Some(p) = &args.preview {
        let index = DatasetIndex::open(&args.out, &ReadOptions::default())?;
        let img = furrow::data::preview::contact_sheet(&index, args.preview_per_season, 0)?;
        super::checks::check_preview(p, args.force)?;
        super::checks::write_preview(p, &img)?;
        println!("preview: wrote {}", p.display());
    }
    Ok(())
}

/// Parses `WxH`.
fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}`: expected WxH, e.g. 320x224"))?;
    let w: u32 = w.trim().parse().map_err(|_| format!("`{s}`: bad width"))?;
    let h: u32 = h.trim().parse().map_err(|_| format!("`{s}`: bad height"))?;
    if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
        return Err(format!("`{s}`: sides must be in 16..=8192"));
    }
    Ok((w, h))
}
