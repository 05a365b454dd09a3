//! Pictures for long work: training curves and the Table-2 style results bars (plotters).
//!
//! plotters draws the lines, bars, grid and tick marks into an RGB buffer; the text is set
//! here with ab_glyph on top of the finished buffer, because plotters 0.3.7's ab_glyph text
//! drops each glyph's side bearing and rounds the pen to whole pixels ("validati on", a
//! raised decimal point). The same embedded font is registered with plotters, which still
//! lays out the (empty) tick labels of its meshes.
use std::error::Error;
use std::ops::Range;
use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{point, Font, FontRef, PxScale, ScaleFont};
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::register_font;
use plotters::style::text_anchor::{HPos, VPos};

/// One row of a run's metrics for the curves plot.
pub struct CurvePoint {
    /// Episode (MAML-family) or epoch (non-MAML) counter, x axis.
    pub episode: f64,
    /// Training loss at that point (meta-loss or mini-batch loss).
    pub train_loss: f64,
    /// Validation metric (keypoint L1, heatmap pixels) where a validation ran.
    pub val_metric: Option<f64>,
}

/// DejaVu Sans (assets/DejaVuSans-LICENSE.txt), so text renders without system fonts.
static DEJAVU_SANS: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

const CURVES_SIZE: (u32, u32) = (1000, 500);
const RESULTS_SIZE: (u32, u32) = (900, 500);

const TITLE_SIZE: f32 = 22.0;
const CAPTION_SIZE: f32 = 17.0;
const DESC_SIZE: f32 = 15.0;
const TICK_SIZE: f32 = 13.0;
const LEGEND_SIZE: f32 = 14.0;

const INK: RGBColor = RGBColor(25, 25, 25);
const GREY: RGBColor = RGBColor(110, 110, 110);
const TRAIN_COLOR: RGBColor = RGBColor(31, 119, 180);
const VAL_COLOR: RGBColor = RGBColor(214, 39, 40);
/// matplotlib's tab10, one colour per results row (cycled).
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type DrawResult = Result<(), Box<dyn Error>>;

/// The embedded font, parsed and registered with plotters once per process.
fn font() -> Result<&'static FontRef<'static>, String> {
    static FONT: OnceLock<Result<FontRef<'static>, String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let bad = || "the embedded DejaVu Sans font did not load".to_string();
        register_font("sans-serif", FontStyle::Normal, DEJAVU_SANS).map_err(|_| bad())?;
        FontRef::try_from_slice(DEJAVU_SANS).map_err(|_| bad())
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// Draws into an RGB buffer with `draw`, sets the text it asked for, then writes `path` as a PNG.
fn render(
    path: &Path,
    (w, h): (u32, u32),
    draw: impl FnOnce(&Area, &mut Ink) -> DrawResult,
) -> Result<(), String> {
    let mut ink = Ink {
        font: font()?,
        labels: Vec::new(),
    };
    let mut buf = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| e.into())
            .and_then(|()| draw(&root, &mut ink))
            .and_then(|()| root.present().map_err(|e| e.into()))
            .map_err(|e| format!("drawing {}: {e}", path.display()))?;
    }
    ink.paint(&mut buf, (w, h));
    // Encoded in memory and renamed into place, so a reader (or a kill) never sees half a
    // picture; the PNG carries furrow's marker chunk, so `--force` knows furrow wrote it.
    let img = image::RgbImage::from_raw(w, h, buf)
        .ok_or_else(|| format!("drawing {}: buffer size", path.display()))?;
    furrow::io::output::png_bytes(&img)
        .and_then(|bytes| furrow::io::output::write_atomic(path, &bytes))
        .map_err(|e| format!("writing {}: {e}", path.display()))
}

/// Draws `curves.png`: training loss (left panel, log y if it spans > 10x) and validation metric (right panel, markers+line) against episode.
pub fn draw_curves(
    path: &Path,
    title: &str,
    x_label: &str,
    points: &[CurvePoint],
) -> Result<(), String> {
    let mut train: Vec<(f64, f64)> = points
        .iter()
        .filter(|p| p.episode.is_finite() && p.train_loss.is_finite())
        .map(|p| (p.episode, p.train_loss))
        .collect();
    let mut val: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|p| match p.val_metric {
            Some(v) if v.is_finite() && p.episode.is_finite() => Some((p.episode, v)),
            _ => None,
        })
        .collect();
    train.sort_by(|a, b| a.0.total_cmp(&b.0));
    val.sort_by(|a, b| a.0.total_cmp(&b.0));
    let x_range = padded_range(train.iter().chain(&val).map(|p| p.0), 0.02);

    render(path, CURVES_SIZE, |root, ink| {
        let (w, _) = root.dim_in_pixel();
        let title = ink.fit(title, TITLE_SIZE, w as f32 - 20.0);
        ink.put(
            &title,
            (w as i32 / 2, 8),
            TITLE_SIZE,
            INK,
            (HPos::Center, VPos::Top),
        );
        let (_, body) = root.split_vertically(40);
        let (left, right) = body.split_horizontally(w / 2);

        let mut loss = Panel {
            caption: "training loss",
            x_label,
            y_label: "loss",
            x_range: x_range.clone(),
            lines: Vec::new(),
            empty_note: "no training points",
        };
        if train.len() > 200 {
            let window = (train.len() / 40) | 1;
            loss.lines.push(Line {
                points: moving_average(&train, window),
                style: TRAIN_COLOR.stroke_width(2),
                marker: None,
                label: Some(format!("moving average of {window}")),
            });
            loss.lines.insert(
                0,
                Line {
                    points: train.clone(),
                    style: TRAIN_COLOR.mix(0.3).stroke_width(1),
                    marker: None,
                    label: Some("train loss".to_string()),
                },
            );
        } else if !train.is_empty() {
            loss.lines.push(Line {
                points: train.clone(),
                style: TRAIN_COLOR.stroke_width(2),
                marker: (train.len() <= 60).then_some((3, false)),
                label: None,
            });
        }
        let (lo, hi) = min_max(train.iter().map(|p| p.1)).unwrap_or((0.0, 1.0));
        if lo > 0.0 && hi / lo > 10.0 {
            loss.y_label = "loss (log scale)";
            // Pad by 4% of the span in log space (computed there: hi / lo may overflow).
            let pad = 10f64.powf(0.04 * (hi.log10() - lo.log10()));
            let (lo, hi) = ((lo / pad).max(f64::MIN_POSITIVE), (hi * pad).min(f64::MAX));
            let (major, minor) = log_ticks(lo, hi);
            let labels: Vec<String> = major.iter().map(|&v| fmt_log_tick(v)).collect();
            let y = Axis::<LogCoord<f64>>::new((lo..hi).log_scale(), &major, &minor);
            loss.draw(root, &left, ink, y, &major, &labels)?;
        } else {
            let y = padded_range(train.iter().map(|p| p.1), 0.05);
            let (major, labels) = linear_ticks(&y, 8);
            let y = Axis::<RangedCoordf64>::new(y, &major, &[]);
            loss.draw(root, &left, ink, y, &major, &labels)?;
        }

        let mut metric = Panel {
            caption: "validation: keypoint L1",
            x_label,
            y_label: "L1 error (heatmap px)",
            x_range,
            lines: Vec::new(),
            empty_note: "no validation yet",
        };
        if let Some(&best) = val.iter().min_by(|a, b| a.1.total_cmp(&b.1)) {
            let r = if val.len() <= 100 { 4 } else { 2 };
            metric.lines.push(Line {
                points: val.clone(),
                style: VAL_COLOR.stroke_width(2),
                marker: Some((r, false)),
                label: Some("validation".to_string()),
            });
            metric.lines.push(Line {
                points: vec![best],
                style: INK.stroke_width(2),
                marker: Some((8, true)),
                label: Some(format!("best {} at {}", fmt_sig(best.1), fmt_count(best.0))),
            });
        }
        let y = padded_range(val.iter().map(|p| p.1), 0.08);
        let (major, labels) = linear_ticks(&y, 8);
        let y = Axis::<RangedCoordf64>::new(y, &major, &[]);
        metric.draw(root, &right, ink, y, &major, &labels)?;
        Ok(())
    })
}

/// A linear or log axis with its tick marks (and grid lines) where this module wants them.
struct Axis<R> {
    inner: R,
    major: Vec<f64>,
    minor: Vec<f64>,
}

impl<R: Ranged<ValueType = f64>> Axis<R> {
    fn new(inner: impl Into<R>, major: &[f64], minor: &[f64]) -> Self {
        Axis {
            inner: inner.into(),
            major: major.to_vec(),
            minor: minor.to_vec(),
        }
    }
}

impl<R: Ranged<ValueType = f64>> Ranged for Axis<R> {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.minor.clone()
        } else {
            self.major.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.inner.range()
    }
}

/// One series of a curves panel.
struct Line {
    points: Vec<(f64, f64)>,
    style: ShapeStyle,
    /// A circle of this radius at every point, hollow if the flag is set.
    marker: Option<(u32, bool)>,
    label: Option<String>,
}

/// One of the two panels of the curves plot.
struct Panel<'a> {
    caption: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    x_range: Range<f64>,
    lines: Vec<Line>,
    empty_note: &'a str,
}

impl Panel<'_> {
    /// Draws the panel on `area` (part of `root`) with the y axis `y` (linear or log), whose
    /// ticks at `major` read `labels`.
    fn draw<R: Ranged<ValueType = f64>>(
        &self,
        root: &Area,
        area: &Area,
        ink: &mut Ink,
        y: Axis<R>,
        major: &[f64],
        labels: &[String],
    ) -> DrawResult {
        let (area_w, _) = area.dim_in_pixel();
        let (x_major, x_labels) = linear_ticks(&self.x_range, (area_w as usize / 70).max(2));
        let tick_w = labels
            .iter()
            .map(|l| ink.width(l, TICK_SIZE))
            .fold(0.0, f32::max);
        let y_area = tick_w.ceil() as u32 + 40;
        let y_range = y.range();
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .margin_top(30)
            .x_label_area_size(46)
            .y_label_area_size(y_area)
            .build_cartesian_2d(
                Axis::<RangedCoordf64>::new(self.x_range.clone(), &x_major, &[]),
                y,
            )?;
        chart
            .configure_mesh()
            .x_label_formatter(&|_| String::new())
            .y_label_formatter(&|_| String::new())
            .light_line_style(BLACK.mix(0.05))
            .bold_line_style(BLACK.mix(0.12))
            .axis_style(BLACK.mix(0.8))
            .draw()?;
        let (px, py) = chart.plotting_area().get_pixel_range();
        let mid_x = (px.start + px.end) / 2;
        let mid_y = (py.start + py.end) / 2;

        ink.put(
            self.caption,
            (mid_x, py.start - 8),
            CAPTION_SIZE,
            INK,
            (HPos::Center, VPos::Bottom),
        );
        for (x, label) in x_major.iter().zip(&x_labels) {
            let (bx, _) = chart.backend_coord(&(*x, y_range.start));
            ink.put(
                label,
                (bx, py.end + 7),
                TICK_SIZE,
                INK,
                (HPos::Center, VPos::Top),
            );
        }
        for (v, label) in major.iter().zip(labels) {
            let (_, by) = chart.backend_coord(&(self.x_range.start, *v));
            ink.put(
                label,
                (px.start - 7, by),
                TICK_SIZE,
                INK,
                (HPos::Right, VPos::Center),
            );
        }
        let x_label = ink.fit(self.x_label, DESC_SIZE, (px.end - px.start) as f32);
        ink.put(
            &x_label,
            (mid_x, py.end + 26),
            DESC_SIZE,
            INK,
            (HPos::Center, VPos::Top),
        );
        let desc_x = px.start - 7 - tick_w.ceil() as i32 - 14;
        let y_label = ink.fit(self.y_label, DESC_SIZE, (py.end - py.start) as f32);
        ink.put_upright(
            &y_label,
            (desc_x, mid_y),
            DESC_SIZE,
            INK,
            (HPos::Center, VPos::Center),
        );

        for line in &self.lines {
            let dot = match line.marker {
                Some((_, true)) => line.style,
                _ => line.style.filled(),
            };
            chart.draw_series(LineSeries::new(line.points.iter().copied(), line.style))?;
            if let Some((r, _)) = line.marker {
                chart.draw_series(line.points.iter().map(|&p| Circle::new(p, r, dot)))?;
            }
        }

        // The legend, in the top right corner.
        let entries: Vec<&Line> = self.lines.iter().filter(|l| l.label.is_some()).collect();
        if !entries.is_empty() {
            let text_w = entries
                .iter()
                .map(|l| ink.width(l.label.as_deref().unwrap_or(""), LEGEND_SIZE))
                .fold(0.0, f32::max);
            let (line_h, box_w) = (22, text_w.ceil() as i32 + 50);
            let (x1, y0) = (px.end - 10, py.start + 10);
            let (x0, y1) = (x1 - box_w, y0 + 8 + line_h * entries.len() as i32);
            root.draw(&Rectangle::new(
                [(x0, y0), (x1, y1)],
                WHITE.mix(0.9).filled(),
            ))?;
            root.draw(&Rectangle::new([(x0, y0), (x1, y1)], BLACK.mix(0.25)))?;
            for (i, line) in entries.iter().enumerate() {
                let cy = y0 + 4 + line_h * i as i32 + line_h / 2;
                if line.points.len() > 1 {
                    root.draw(&PathElement::new(
                        vec![(x0 + 8, cy), (x0 + 34, cy)],
                        line.style,
                    ))?;
                }
                if let Some((r, hollow)) = line.marker {
                    let style = if hollow {
                        line.style
                    } else {
                        line.style.filled()
                    };
                    root.draw(&Circle::new((x0 + 21, cy), r.min(5), style))?;
                }
                let label = line.label.as_deref().unwrap_or("");
                ink.put(
                    label,
                    (x0 + 42, cy),
                    LEGEND_SIZE,
                    INK,
                    (HPos::Left, VPos::Center),
                );
            }
        }
        if self.lines.is_empty() {
            ink.put(
                self.empty_note,
                (mid_x, mid_y),
                16.0,
                GREY,
                (HPos::Center, VPos::Center),
            );
        }
        Ok(())
    }
}

/// Draws `results.png`: grouped bars, one group per season (`seasons`, e.g. early/late/very late), one bar per row (`rows`, e.g. "Non-MAML w/o finetune", "MAML++"), height = mean, error bar = std; `values[row][season] = Some((mean, std))` or None for a missing cell. y label: `y_label`. A legend naming the rows. Value labels above bars are a plus.
pub fn draw_results(
    path: &Path,
    title: &str,
    y_label: &str,
    rows: &[String],
    seasons: &[String],
    values: &[Vec<Option<(f64, f64)>>],
) -> Result<(), String> {
    // cells[row][season]: a finite mean and a finite, non-negative std (0 when not finite).
    let cells: Vec<Vec<Option<(f64, f64)>>> = (0..rows.len())
        .map(|r| {
            (0..seasons.len())
                .map(
                    |s| match values.get(r).and_then(|row| row.get(s)).copied().flatten() {
                        Some((m, sd)) if m.is_finite() => {
                            Some((m, if sd.is_finite() { sd.abs() } else { 0.0 }))
                        }
                        _ => None,
                    },
                )
                .collect()
        })
        .collect();
    let filled: Vec<(f64, f64)> = cells.iter().flatten().flatten().copied().collect();

    render(path, RESULTS_SIZE, |root, ink| {
        let (w, _) = root.dim_in_pixel();
        let title = ink.fit(title, TITLE_SIZE, w as f32 - 20.0);
        ink.put(
            &title,
            (w as i32 / 2, 8),
            TITLE_SIZE,
            INK,
            (HPos::Center, VPos::Top),
        );
        let (_, body) = root.split_vertically(40);

        // The legend takes a column on the right, as wide as the longest row name needs (names
        // wider than a third of the picture are cut short).
        let swatch = 14;
        let max_text = w as f32 / 3.0 - 40.0;
        let names: Vec<String> = rows
            .iter()
            .map(|r| ink.fit(r, LEGEND_SIZE, max_text))
            .collect();
        let text_w = names
            .iter()
            .map(|n| ink.width(n, LEGEND_SIZE))
            .fold(0.0, f32::max);
        let legend_w = if rows.is_empty() {
            0
        } else {
            text_w.ceil() as u32 + swatch + 34
        };
        let (plot, _) = body.split_horizontally(w - legend_w);

        // The y axis: from 0 (or below, for negative bars) to the tallest error bar, plus
        // headroom for the value labels (more when they have to stand on end).
        let n_seasons = seasons.len().max(1);
        let n_rows = rows.len().max(1);
        let group = 0.8;
        let slot = group / n_rows as f64;
        let slot_px =
            f64::from(plot.dim_in_pixel().0.saturating_sub(110)) * slot / n_seasons as f64;
        let value_w = filled
            .iter()
            .map(|c| ink.width(&fmt_sig(c.0), 12.0))
            .fold(0.0, f32::max);
        let upright = f64::from(value_w) + 2.0 > slot_px;
        let top = filled.iter().map(|c| c.0 + c.1).fold(0.0, f64::max);
        let bottom = filled.iter().map(|c| c.0 - c.1).fold(0.0, f64::min);
        let (mut y_lo, mut y_hi) = (bottom, top);
        let span = y_hi - y_lo;
        if span > 0.0 && span.is_finite() {
            let head = span * if upright { 0.2 } else { 0.1 };
            if y_hi > 0.0 {
                y_hi += head;
            }
            if y_lo < 0.0 {
                y_lo -= head;
            }
        } else {
            (y_lo, y_hi) = (0.0, 1.0);
        }
        let (major, labels) = linear_ticks(&(y_lo..y_hi), 8);
        let tick_w = labels
            .iter()
            .map(|l| ink.width(l, TICK_SIZE))
            .fold(0.0, f32::max);

        let mut chart = ChartBuilder::on(&plot)
            .margin(12)
            .x_label_area_size(34)
            .y_label_area_size(tick_w.ceil() as u32 + 40)
            .build_cartesian_2d(
                Axis::<RangedCoordf64>::new(-0.5..n_seasons as f64 - 0.5, &[], &[]),
                Axis::<RangedCoordf64>::new(y_lo..y_hi, &major, &[]),
            )?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_label_formatter(&|_| String::new())
            .bold_line_style(BLACK.mix(0.12))
            .axis_style(BLACK.mix(0.8))
            .draw()?;
        let (px, py) = chart.plotting_area().get_pixel_range();
        let px_per_unit = f64::from(px.end - px.start) / n_seasons as f64;
        for (v, label) in major.iter().zip(&labels) {
            let (_, by) = chart.backend_coord(&(-0.5, *v));
            ink.put(
                label,
                (px.start - 7, by),
                TICK_SIZE,
                INK,
                (HPos::Right, VPos::Center),
            );
        }
        let desc_x = px.start - 7 - tick_w.ceil() as i32 - 14;
        let mid_y = (py.start + py.end) / 2;
        let y_label = ink.fit(y_label, DESC_SIZE, (py.end - py.start) as f32);
        ink.put_upright(
            &y_label,
            (desc_x, mid_y),
            DESC_SIZE,
            INK,
            (HPos::Center, VPos::Center),
        );
        if y_lo < 0.0 {
            let zero = chart.backend_coord(&(0.0, 0.0)).1;
            root.draw(&PathElement::new(
                vec![(px.start, zero), (px.end, zero)],
                BLACK.mix(0.6),
            ))?;
        }
        for (s, season) in seasons.iter().enumerate() {
            let (bx, _) = chart.backend_coord(&(s as f64, y_lo));
            ink.put(
                season,
                (bx, py.end + 8),
                DESC_SIZE,
                INK,
                (HPos::Center, VPos::Top),
            );
        }

        let value_size = if upright { 11.0 } else { 12.0 };
        for (r, row_cells) in cells.iter().enumerate() {
            let color = PALETTE[r % PALETTE.len()];
            for (s, cell) in row_cells.iter().enumerate() {
                let x0 = s as f64 - group / 2.0 + r as f64 * slot;
                let mid = x0 + slot / 2.0;
                let Some((mean, sd)) = *cell else {
                    let (bx, by) = chart.backend_coord(&(mid, 0.0));
                    ink.value_label("n/a", (bx, by - 3), 11.0, GREY, upright, true);
                    continue;
                };
                let bar = [(x0 + slot * 0.08, 0.0), (x0 + slot * 0.92, mean)];
                chart.draw_series(std::iter::once(Rectangle::new(bar, color.filled())))?;
                if sd > 0.0 {
                    let cap = (slot * 0.18).min(6.0 / px_per_unit);
                    let err = BLACK.mix(0.75).stroke_width(1);
                    let (lo, hi) = (mean - sd, mean + sd);
                    chart.draw_series([
                        PathElement::new(vec![(mid, lo), (mid, hi)], err),
                        PathElement::new(vec![(mid - cap, hi), (mid + cap, hi)], err),
                        PathElement::new(vec![(mid - cap, lo), (mid + cap, lo)], err),
                    ])?;
                }
                let up = mean >= 0.0;
                let (bx, by) = chart.backend_coord(&(mid, if up { mean + sd } else { mean - sd }));
                let at = if up { (bx, by - 3) } else { (bx, by + 3) };
                ink.value_label(&fmt_sig(mean), at, value_size, INK, upright, up);
            }
        }
        if filled.is_empty() {
            let at = ((px.start + px.end) / 2, mid_y);
            ink.put("no results", at, 16.0, GREY, (HPos::Center, VPos::Center));
        }

        // The legend: a swatch and the row's name a line, in a box level with the plot's top
        // (lines closer together and smaller when there are many rows).
        if !rows.is_empty() {
            let line_h = ((py.end - py.start - 10) / rows.len() as i32).clamp(10, 24);
            let size = (line_h as f32 - 4.0).min(LEGEND_SIZE);
            let swatch = swatch.min(line_h as u32 - 4);
            let (x0, y0) = (px.end + 18, py.start);
            let (x1, y1) = (w as i32 - 8, y0 + 10 + line_h * rows.len() as i32);
            root.draw(&Rectangle::new([(x0, y0), (x1, y1)], BLACK.mix(0.25)))?;
            let half = swatch as i32 / 2;
            for (r, name) in names.iter().enumerate() {
                let cy = y0 + 5 + line_h * r as i32 + line_h / 2;
                let color = PALETTE[r % PALETTE.len()];
                let square = [(x0 + 9, cy - half), (x0 + 9 + 2 * half, cy + half)];
                root.draw(&Rectangle::new(square, color.filled()))?;
                let at = (x0 + 17 + 2 * half, cy);
                ink.put(name, at, size, INK, (HPos::Left, VPos::Center));
            }
        }
        Ok(())
    })
}

/// A piece of text to set on the finished picture.
struct Label {
    text: String,
    at: (i32, i32),
    size: f32,
    color: RGBColor,
    anchor: (HPos, VPos),
    /// Reads bottom to top (rotated a quarter turn anticlockwise) instead of left to right.
    upright: bool,
}

/// The font and the text collected while plotters draws, set once it is done.
struct Ink {
    font: &'static FontRef<'static>,
    labels: Vec<Label>,
}

impl Ink {
    /// The advance width of `text` at pixel size `size`.
    fn width(&self, text: &str, size: f32) -> f32 {
        let font = self.font.as_scaled(PxScale::from(size));
        let mut prev = None;
        let mut w = 0.0;
        for c in text.chars() {
            let id = font.glyph_id(c);
            if let Some(p) = prev {
                w += font.kern(p, id);
            }
            w += font.h_advance(id);
            prev = Some(id);
        }
        w
    }

    /// `text`, cut short with an ellipsis if it is wider than `max_w` pixels.
    fn fit(&self, text: &str, size: f32, max_w: f32) -> String {
        if self.width(text, size) <= max_w {
            return text.to_string();
        }
        let mut chars: Vec<char> = text.chars().collect();
        while chars.pop().is_some() {
            let cut: String = chars.iter().chain(['…'].iter()).collect();
            if self.width(&cut, size) <= max_w {
                return cut;
            }
        }
        String::new()
    }

    /// Sets `text` left to right, its `anchor` point at `at`.
    fn put(
        &mut self,
        text: &str,
        at: (i32, i32),
        size: f32,
        color: RGBColor,
        anchor: (HPos, VPos),
    ) {
        self.labels.push(Label {
            text: text.to_string(),
            at,
            size,
            color,
            anchor,
            upright: false,
        });
    }

    /// Sets `text` bottom to top; `anchor` is along (HPos) and across (VPos) the text.
    fn put_upright(
        &mut self,
        text: &str,
        at: (i32, i32),
        size: f32,
        color: RGBColor,
        anchor: (HPos, VPos),
    ) {
        self.put(text, at, size, color, anchor);
        if let Some(label) = self.labels.last_mut() {
            label.upright = true;
        }
    }

    /// A bar's value label at `at`, growing away from the bar (up when `up`), on end if `upright`.
    fn value_label(
        &mut self,
        text: &str,
        at: (i32, i32),
        size: f32,
        color: RGBColor,
        upright: bool,
        up: bool,
    ) {
        match (upright, up) {
            (true, true) => self.put_upright(text, at, size, color, (HPos::Left, VPos::Center)),
            (true, false) => self.put_upright(text, at, size, color, (HPos::Right, VPos::Center)),
            (false, true) => self.put(text, at, size, color, (HPos::Center, VPos::Bottom)),
            (false, false) => self.put(text, at, size, color, (HPos::Center, VPos::Top)),
        }
    }

    /// Sets every label into the `w`x`h` RGB buffer `buf`, blending by glyph coverage.
    fn paint(&self, buf: &mut [u8], (w, h): (u32, u32)) {
        for label in &self.labels {
            let scale = PxScale::from(label.size);
            let font = self.font.as_scaled(scale);
            let width = self.width(&label.text, label.size);
            let mut pen = match label.anchor.0 {
                HPos::Left => 0.0,
                HPos::Center => (-width / 2.0).round(),
                HPos::Right => -width.round(),
            };
            let baseline = match label.anchor.1 {
                VPos::Top => font.ascent(),
                VPos::Center => (font.ascent() + font.descent()) / 2.0,
                VPos::Bottom => font.descent(),
            }
            .round();
            let [r, g, b] = [label.color.0, label.color.1, label.color.2].map(f32::from);
            let mut prev = None;
            for c in label.text.chars() {
                let id = font.glyph_id(c);
                if let Some(p) = prev {
                    pen += font.kern(p, id);
                }
                prev = Some(id);
                let glyph = id.with_scale_and_position(scale, point(pen, baseline));
                pen += font.h_advance(id);
                let Some(outline) = self.font.outline_glyph(glyph) else {
                    continue;
                };
                let min = outline.px_bounds().min;
                outline.draw(|gx, gy, coverage| {
                    // The pixel in the text's own frame (x along it, y down across it).
                    let (fx, fy) = (min.x as i32 + gx as i32, min.y as i32 + gy as i32);
                    let (x, y) = if label.upright {
                        (label.at.0 + fy, label.at.1 - fx - 1)
                    } else {
                        (label.at.0 + fx, label.at.1 + fy)
                    };
                    if x < 0 || y < 0 || x >= w as i32 || y >= h as i32 {
                        return;
                    }
                    let a = coverage.clamp(0.0, 1.0);
                    let i = (y as usize * w as usize + x as usize) * 3;
                    for (k, ink) in [r, g, b].into_iter().enumerate() {
                        let old = f32::from(buf[i + k]);
                        buf[i + k] = (old + (ink - old) * a).round() as u8;
                    }
                });
            }
        }
    }
}

mod scale;
use scale::{
    fmt_count, fmt_log_tick, fmt_sig, linear_ticks, log_ticks, min_max, moving_average,
    padded_range,
};

#[cfg(test)]
mod tests;
