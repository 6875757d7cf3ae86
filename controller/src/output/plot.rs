//! Figures from plain data, as SVG or PNG (chosen by the file extension): ADEV curves with their fitted terms
//! and confidence bands, fit residuals per axis (thesis Figures 48–53), the Kalman estimate against the
//! truth, PSDs. The commands map their results onto [`Figure`]s; nothing here knows the analysis types.
//!
//! Text needs a TrueType font, loaded at run time (plotters' ab_glyph backend has no system font lookup):
//! `$RATECTL_FONT`, or the first of [`FONT_PATHS`] that exists.

use anyhow::{anyhow, bail, Context as _, Result};
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::series::DashedLineSeries;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Where a sans-serif TrueType font is looked for when `$RATECTL_FONT` is not set: Debian/Ubuntu
/// (fonts-dejavu-core), Arch, Fedora, Liberation, macOS, Windows.
pub const FONT_PATHS: [&str; 7] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Size of a single-panel figure, pixels (also the SVG's user units).
pub const FIGURE_SIZE: (u32, u32) = (1000, 700);
/// Size of one panel of a grid.
pub const PANEL_SIZE: (u32, u32) = (640, 440);

/// One curve of a figure. Points with a non-finite coordinate, or a non-positive one on a log axis, are
/// left out (the line breaks there).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// A confidence band (lo, hi) at the same x, drawn as a translucent area.
    pub band: Option<(Vec<f64>, Vec<f64>)>,
    pub style: Style,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    Line,
    Dashed,
    Points,
}

/// One panel: axes, labels and curves.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_x: bool,
    pub log_y: bool,
    pub series: Vec<Series>,
}

/// Draws one figure to `path` (`.svg` or `.png`).
pub fn draw(fig: &Figure, path: &Path) -> Result<()> {
    draw_sized(std::slice::from_ref(fig), 1, FIGURE_SIZE, path)
}

/// Draws figures in a grid of `columns` columns, row by row, each panel [`PANEL_SIZE`]; a single figure is
/// drawn as by [`draw`].
pub fn draw_panels(figs: &[Figure], columns: usize, path: &Path) -> Result<()> {
    if let [fig] = figs {
        return draw(fig, path);
    }
    let columns = columns.clamp(1, figs.len().max(1));
    let rows = figs.len().div_ceil(columns);
    let size = (PANEL_SIZE.0 * columns as u32, PANEL_SIZE.1 * rows.max(1) as u32);
    draw_sized(figs, columns, size, path)
}

/// Draws figures in a grid of `columns` columns on a canvas of `size` pixels.
pub fn draw_sized(figs: &[Figure], columns: usize, size: (u32, u32), path: &Path) -> Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if ext != "svg" && ext != "png" {
        bail!("{}: unknown figure format '.{ext}': use .svg or .png", path.display());
    }
    // Checked before the backend is created so that bad data does not leave an empty file behind.
    let panels = figs.iter().map(Panel::new).collect::<Result<Vec<_>>>()?;
    if panels.is_empty() {
        bail!("{}: no figures to draw", path.display());
    }
    ensure_font()?;
    let what = || format!("drawing {}", path.display());
    if ext == "svg" {
        render(SVGBackend::new(path, size).into_drawing_area(), &panels, columns).with_context(what)
    } else {
        render(BitMapBackend::new(path, size).into_drawing_area(), &panels, columns).with_context(what)
    }
}

/// The font search order: `$RATECTL_FONT` if set (then it must exist), else [`FONT_PATHS`].
fn font_candidates() -> Vec<PathBuf> {
    match std::env::var_os("RATECTL_FONT") {
        Some(p) => vec![PathBuf::from(p)],
        None => FONT_PATHS.iter().map(PathBuf::from).collect(),
    }
}

fn find_font(candidates: &[PathBuf]) -> Result<&Path> {
    candidates
        .iter()
        .map(PathBuf::as_path)
        .find(|p| p.is_file())
        .ok_or_else(|| {
            let list: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
            anyhow!(
                "no TrueType font for the figure text: looked for {} (on Debian/Ubuntu: apt install \
             fonts-dejavu-core; or set RATECTL_FONT to a .ttf file)",
                list.join(", ")
            )
        })
}

/// Registers the font once per process as plotters' "sans-serif".
fn ensure_font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates = font_candidates();
        let path = find_font(&candidates).map_err(|e| e.to_string())?;
        let bytes = std::fs::read(path).map_err(|e| format!("reading font {}: {e}", path.display()))?;
        // plotters keeps fonts for the life of the process and wants them 'static; this happens once.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{}: not a usable TrueType font", path.display()))
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// Tableau 10: distinguishable, and readable on white.
const COLOURS: [RGBColor; 10] = [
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

/// A figure checked and reduced to drawable runs of points, with its axis ranges.
struct Panel<'a> {
    fig: &'a Figure,
    /// Per series: contiguous runs of drawable points.
    lines: Vec<Vec<Vec<(f64, f64)>>>,
    /// Per series: contiguous runs of (x, lo, hi).
    bands: Vec<Vec<Vec<(f64, f64, f64)>>>,
    x: Range<f64>,
    y: Range<f64>,
}

impl<'a> Panel<'a> {
    fn new(fig: &'a Figure) -> Result<Self> {
        let name = &fig.title;
        if fig.series.is_empty() {
            bail!("figure '{name}': no series to draw");
        }
        let ok_x = |v: f64| v.is_finite() && (!fig.log_x || v > 0.0);
        let ok_y = |v: f64| v.is_finite() && (!fig.log_y || v > 0.0);
        let mut lines = Vec::new();
        let mut bands = Vec::new();
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for s in &fig.series {
            if s.x.len() != s.y.len() {
                bail!(
                    "figure '{name}', series '{}': {} x values but {} y values",
                    s.label,
                    s.x.len(),
                    s.y.len()
                );
            }
            let points =
                s.x.iter()
                    .zip(&s.y)
                    .map(|(&x, &y)| (ok_x(x) && ok_y(y)).then_some((x, y)));
            let mut line_runs = runs(points);
            if s.style != Style::Points {
                line_runs.iter_mut().for_each(|r| *r = decimate_line(r));
            }
            let band_runs = match &s.band {
                None => Vec::new(),
                Some((lo, hi)) => {
                    if lo.len() != s.x.len() || hi.len() != s.x.len() {
                        bail!(
                            "figure '{name}', series '{}': the band has {} and {} values for {} points",
                            s.label,
                            lo.len(),
                            hi.len(),
                            s.x.len()
                        );
                    }
                    let pts =
                        s.x.iter()
                            .zip(lo.iter().zip(hi))
                            .map(|(&x, (&l, &h))| (ok_x(x) && ok_y(l) && ok_y(h)).then_some((x, l.min(h), l.max(h))));
                    runs(pts).iter().map(|r| decimate_band(r)).collect()
                }
            };
            xs.extend(line_runs.iter().flatten().map(|p| p.0));
            ys.extend(line_runs.iter().flatten().map(|p| p.1));
            xs.extend(band_runs.iter().flatten().map(|p| p.0));
            ys.extend(band_runs.iter().flatten().flat_map(|p| [p.1, p.2]));
            lines.push(line_runs);
            bands.push(band_runs);
        }
        if xs.is_empty() {
            bail!(
                "figure '{name}': no drawable points (all are non-finite{})",
                if fig.log_x || fig.log_y {
                    ", or not positive on a log axis"
                } else {
                    ""
                }
            );
        }
        Ok(Panel {
            fig,
            lines,
            bands,
            x: axis_range(&xs, fig.log_x),
            y: axis_range(&ys, fig.log_y),
        })
    }

    /// Where the legend covers the fewest points: the emptiest corner of the plot.
    fn legend_corner(&self) -> SeriesLabelPosition {
        let unit = |v: f64, r: &Range<f64>, log: bool| {
            if log {
                (v.log10() - r.start.log10()) / (r.end.log10() - r.start.log10())
            } else {
                (v - r.start) / (r.end - r.start)
            }
        };
        let mut counts = [0usize; 4];
        for (x, y) in self.lines.iter().flatten().flatten() {
            let (u, v) = (unit(*x, &self.x, self.fig.log_x), unit(*y, &self.y, self.fig.log_y));
            let corner = match (u < 0.4, u > 0.6, v < 0.4, v > 0.6) {
                (true, _, _, true) => 0,
                (_, true, _, true) => 1,
                (true, _, true, _) => 2,
                (_, true, true, _) => 3,
                _ => continue,
            };
            counts[corner] += 1;
        }
        let order = [
            SeriesLabelPosition::UpperRight,
            SeriesLabelPosition::UpperLeft,
            SeriesLabelPosition::LowerLeft,
            SeriesLabelPosition::LowerRight,
        ];
        let index = [1, 0, 2, 3];
        order
            .into_iter()
            .zip(index)
            .min_by_key(|(_, i)| counts[*i])
            .map(|(p, _)| p)
            .unwrap_or(SeriesLabelPosition::UpperRight)
    }
}

/// Splits a sequence of optional points into the runs between the missing ones.
fn runs<T>(points: impl Iterator<Item = Option<T>>) -> Vec<Vec<T>> {
    let mut out: Vec<Vec<T>> = vec![Vec::new()];
    for p in points {
        match p {
            Some(p) => out.last_mut().map(|r| r.push(p)).unwrap_or(()),
            None if out.last().is_some_and(|r| !r.is_empty()) => out.push(Vec::new()),
            None => {}
        }
    }
    out.retain(|r| !r.is_empty());
    out
}

/// Runs longer than this are reduced to the extremes of [`BUCKETS`] buckets before drawing.
const MAX_RUN: usize = 8000;
const BUCKETS: usize = 2000;

/// A long line (a Kalman series of 10^5–10^6 samples) as the minimum and maximum of each bucket of
/// consecutive points, in their order: the same picture at a panel's resolution, and a small SVG.
fn decimate_line(run: &[(f64, f64)]) -> Vec<(f64, f64)> {
    if run.len() <= MAX_RUN {
        return run.to_vec();
    }
    let mut out = Vec::with_capacity(2 * BUCKETS);
    for chunk in run.chunks(run.len().div_ceil(BUCKETS)) {
        let by_y = |a: &&(f64, f64), b: &&(f64, f64)| a.1.total_cmp(&b.1);
        let lo = chunk
            .iter()
            .enumerate()
            .min_by(|a, b| by_y(&a.1, &b.1))
            .map(|(i, _)| i)
            .unwrap_or(0);
        let hi = chunk
            .iter()
            .enumerate()
            .max_by(|a, b| by_y(&a.1, &b.1))
            .map(|(i, _)| i)
            .unwrap_or(0);
        out.push(chunk[lo.min(hi)]);
        if lo != hi {
            out.push(chunk[lo.max(hi)]);
        }
    }
    out
}

/// A long band as the lowest lo and highest hi of each bucket: it never gets narrower than the data.
fn decimate_band(run: &[(f64, f64, f64)]) -> Vec<(f64, f64, f64)> {
    if run.len() <= MAX_RUN {
        return run.to_vec();
    }
    run.chunks(run.len().div_ceil(BUCKETS))
        .map(|c| {
            let lo = c.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
            let hi = c.iter().map(|p| p.2).fold(f64::NEG_INFINITY, f64::max);
            (c[c.len() / 2].0, lo, hi)
        })
        .collect()
}

/// A linear axis padded by 5 %; a log axis widened to whole decades, so its ticks are the decades.
fn axis_range(v: &[f64], log: bool) -> Range<f64> {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if log {
        let a = lo.log10().floor();
        let b = hi.log10().ceil().max(a + 1.0);
        // A hair wider than the decades: plotters places log ticks from ⌈log10(start)⌉, which rounding can
        // push past the first decade.
        10f64.powf(a) * (1.0 - 1e-9)..10f64.powf(b) * (1.0 + 1e-9)
    } else if hi > lo {
        let pad = 0.05 * (hi - lo);
        lo - pad..hi + pad
    } else {
        let pad = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        lo - pad..hi + pad
    }
}

/// `10⁻³`-style label of a decade, plain otherwise.
fn decade_label(v: f64) -> String {
    let e = v.log10().round();
    if (v / 10f64.powf(e) - 1.0).abs() > 1e-9 {
        return format!("{v:.3e}");
    }
    const SUP: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let digits: String = (e.abs() as u64)
        .to_string()
        .chars()
        .map(|c| SUP[c.to_digit(10).unwrap_or(0) as usize])
        .collect();
    format!("10{}{digits}", if e < 0.0 { "⁻" } else { "" })
}

/// Tick labels of a linear axis over `r`, one format for the whole axis: fixed decimals enough for the tick
/// spacing (plotters picks about ten ticks), or scientific for very small or large numbers.
fn linear_labels(r: &Range<f64>) -> impl Fn(&f64) -> String {
    let step = (r.end - r.start) / 10.0;
    let big = r.start.abs().max(r.end.abs());
    let scientific = step < 1e-4 || big >= 1e5;
    let decimals = (-step.log10()).ceil().max(0.0) as usize;
    move |v: &f64| {
        let v = if v.abs() < step * 1e-6 { 0.0 } else { *v };
        if scientific && v != 0.0 {
            format!("{v:.2e}")
        } else if scientific {
            "0".into()
        } else {
            format!("{v:.decimals$}")
        }
    }
}

fn render<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, panels: &[Panel], columns: usize) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let columns = columns.clamp(1, panels.len());
    let rows = panels.len().div_ceil(columns);
    let areas = root.split_evenly((rows, columns));
    for (panel, area) in panels.iter().zip(&areas) {
        draw_panel(area, panel)?;
    }
    root.present()?;
    Ok(())
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> Result<()>
where
    DB::ErrorType: 'static,
{
    // Text scales with the panel so grids stay readable.
    let h = area.dim_in_pixel().1 as f64;
    let k = (h / 700.0).clamp(0.85, 1.5);
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(&p.fig.title, ("sans-serif", 26.0 * k))
        .margin((14.0 * k) as i32)
        .x_label_area_size((55.0 * k) as i32)
        .y_label_area_size((90.0 * k) as i32);
    // Each of the four axis combinations is its own coordinate type.
    let (x, y) = (p.x.clone(), p.y.clone());
    match (p.fig.log_x, p.fig.log_y) {
        (false, false) => finish(builder.build_cartesian_2d(x, y)?, p, k),
        (true, false) => finish(builder.build_cartesian_2d(x.log_scale(), y)?, p, k),
        (false, true) => finish(builder.build_cartesian_2d(x, y.log_scale())?, p, k),
        (true, true) => finish(builder.build_cartesian_2d(x.log_scale(), y.log_scale())?, p, k),
    }
}

/// Axes, grid, series and legend, with text scaled by `k`.
fn finish<'a, DB, X, Y>(mut chart: ChartContext<'a, DB, Cartesian2d<X, Y>>, p: &Panel, k: f64) -> Result<()>
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let font = |s: f64| ("sans-serif", s * k).into_font();
    let formatter = |r: &Range<f64>, log: bool| -> Box<dyn Fn(&f64) -> String> {
        if log {
            Box::new(|v: &f64| decade_label(*v))
        } else {
            Box::new(linear_labels(r))
        }
    };
    let (fx, fy) = (formatter(&p.x, p.fig.log_x), formatter(&p.y, p.fig.log_y));
    let mut mesh = chart.configure_mesh();
    mesh.x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .x_desc(&p.fig.x_label)
        .y_desc(&p.fig.y_label)
        .label_style(font(17.0))
        .axis_desc_style(font(19.0))
        .light_line_style(RGBColor(235, 235, 235));
    // Asking for as many labels as there are decades gives exactly the decades; the light lines then fall
    // on 2…9 × each decade. Linear axes get four light lines between labels.
    if p.fig.log_x {
        mesh.x_labels(decades(&p.x));
    } else {
        mesh.x_max_light_lines(4);
    }
    if p.fig.log_y {
        mesh.y_labels(decades(&p.y));
    } else {
        mesh.y_max_light_lines(4);
    }
    mesh.draw()?;
    plot_series(&mut chart, p, font(16.0))
}

/// The number of decades a log range spans.
fn decades(r: &Range<f64>) -> usize {
    ((r.end / r.start).log10().round() as usize).max(1)
}

fn plot_series<'a, DB, X, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    p: &Panel,
    legend_font: FontDesc,
) -> Result<()>
where
    DB: DrawingBackend + 'a,
    DB::ErrorType: 'static,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    // Bands first, so every line stays on top of every band.
    for (i, bands) in p.bands.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        for run in bands {
            let outline = run
                .iter()
                .map(|&(x, _, hi)| (x, hi))
                .chain(run.iter().rev().map(|&(x, lo, _)| (x, lo)));
            chart.draw_series(std::iter::once(Polygon::new(
                outline.collect::<Vec<_>>(),
                colour.mix(0.18).filled(),
            )))?;
        }
    }
    for (i, s) in p.fig.series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let line = colour.stroke_width(2);
        // The legend entry comes from an empty series, so it exists even if every point was left out.
        let entry = chart.draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())?;
        entry.label(s.label.clone());
        match s.style {
            Style::Line => {
                entry.legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], line));
            }
            Style::Dashed => {
                entry.legend(move |(x, y)| DashedPathElement::new(vec![(x, y), (x + 24, y)], 6, 4, line));
            }
            Style::Points => {
                entry.legend(move |(x, y)| Circle::new((x + 12, y), 4, colour.filled()));
            }
        }
        for run in &p.lines[i] {
            match s.style {
                Style::Line => {
                    chart.draw_series(LineSeries::new(run.iter().copied(), line))?;
                }
                Style::Dashed => {
                    chart.draw_series(DashedLineSeries::new(run.iter().copied(), 8, 5, line))?;
                }
                Style::Points => {
                    chart.draw_series(run.iter().map(|&pt| Circle::new(pt, 4, colour.filled())))?;
                }
            }
        }
    }
    chart
        .configure_series_labels()
        .position(p.legend_corner())
        .label_font(legend_font)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A white-noise-plus-rate-random-walk ADEV curve, its two terms and a band: what `ratectl allan` draws.
    fn adev_figure() -> Figure {
        let tau: Vec<f64> = (0..20).map(|i| 1e-3 * 2f64.powi(i)).collect();
        let n = 0.0015;
        let k = 1e-4;
        let adev: Vec<f64> = tau.iter().map(|t| (n * n / t + k * k * t / 3.0).sqrt()).collect();
        let rel: Vec<f64> = tau.iter().map(|t| 1.0 / (1000.0 * t / 4.0).sqrt().max(1.0)).collect();
        Figure {
            title: "Allan deviation, gx".into(),
            x_label: "τ (s)".into(),
            y_label: "σ(τ) (deg/s)".into(),
            log_x: true,
            log_y: true,
            series: vec![
                Series {
                    label: "overlapping ADEV".into(),
                    x: tau.clone(),
                    y: adev.clone(),
                    band: Some((
                        adev.iter().zip(&rel).map(|(a, r)| a * (1.0 - 0.6 * r)).collect(),
                        adev.iter().zip(&rel).map(|(a, r)| a * (1.0 + r)).collect(),
                    )),
                    style: Style::Points,
                },
                Series {
                    label: "random walk N/√τ".into(),
                    x: tau.clone(),
                    y: tau.iter().map(|t| n / t.sqrt()).collect(),
                    band: None,
                    style: Style::Dashed,
                },
                Series {
                    label: "rate random walk K√(τ/3)".into(),
                    x: tau.clone(),
                    y: tau.iter().map(|t| k * (t / 3.0).sqrt()).collect(),
                    band: None,
                    style: Style::Line,
                },
            ],
        }
    }

    fn residual_figure(axis: &str) -> Figure {
        let x: Vec<f64> = (0..60).map(|i| -300.0 + 10.0 * i as f64).collect();
        let y: Vec<f64> = x.iter().map(|v| 1e-3 * (v / 50.0).sin() + 2e-4).collect();
        Figure {
            title: format!("{axis} residual"),
            x_label: "reference rate (deg/s)".into(),
            y_label: "residual (deg/s)".into(),
            log_x: false,
            log_y: false,
            series: vec![Series {
                label: format!("{axis} after calibration"),
                x,
                y,
                band: None,
                style: Style::Points,
            }],
        }
    }

    #[test]
    fn svg_has_the_title_axis_labels_and_legend_as_text() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adev.svg");
        draw(&adev_figure(), &path).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..svg.len().min(100)]);
        for text in [
            "Allan deviation, gx",
            "τ (s)",
            "σ(τ) (deg/s)",
            "overlapping ADEV",
            "random walk N/√τ",
            "rate random walk K√(τ/3)",
            "10⁻³",
            "10⁰",
        ] {
            assert!(svg.contains(text), "{text:?} missing");
        }
        // The band is a translucent filled polygon.
        assert!(svg.contains("<polygon") && svg.contains("opacity=\"0.18"), "no band");
    }

    /// Width and height from a PNG's IHDR chunk, after checking the signature.
    fn png_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        (be(&bytes[16..20]), be(&bytes[20..24]))
    }

    #[test]
    fn png_has_the_requested_size_and_is_not_blank() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("adev.png");
        draw(&adev_figure(), &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(png_size(&bytes), FIGURE_SIZE);
        // A blank 1000×700 image compresses to a few hundred bytes; text, curves and a band do not.
        assert!(bytes.len() > 10_000, "{} bytes", bytes.len());

        let figs: Vec<Figure> = ["x", "y", "z"].iter().map(|a| residual_figure(a)).collect();
        let grid = dir.path().join("residuals.PNG");
        draw_panels(&figs, 2, &grid).unwrap();
        let bytes = std::fs::read(&grid).unwrap();
        assert_eq!(png_size(&bytes), (2 * PANEL_SIZE.0, 2 * PANEL_SIZE.1));
    }

    #[test]
    fn rendered_pixels_hold_curves_band_and_text() {
        // The same rendering as the PNG file, into a buffer that can be inspected.
        ensure_font().unwrap();
        let fig = adev_figure();
        let (w, h) = (800u32, 560u32);
        let mut buf = vec![0u8; (w * h * 3) as usize];
        let panels = [Panel::new(&fig).unwrap()];
        render(
            BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area(),
            &panels,
            1,
        )
        .unwrap();
        let pixels: Vec<[u8; 3]> = buf.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
        let non_white = pixels.iter().filter(|p| **p != [255, 255, 255]).count() as f64 / pixels.len() as f64;
        assert!((0.02..0.6).contains(&non_white), "{non_white} of the pixels drawn");
        // The three series colours (blue points, orange dashes, green line) all appear.
        for c in &COLOURS[..3] {
            assert!(pixels.contains(&[c.0, c.1, c.2]), "colour {c:?} missing");
        }
        // Band: light blue, the series colour mixed 18 % over white, somewhere.
        let band = |p: &[u8; 3]| p[2] > 220 && p[0] > 180 && p[0] < 240 && p[2] > p[0] + 10;
        assert!(pixels.iter().any(band), "no band pixels");
    }

    #[test]
    fn bad_points_are_skipped_and_bad_figures_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let mut fig = adev_figure();
        fig.series[0].y[3] = f64::NAN;
        fig.series[0].y[4] = -1.0;
        fig.series[1].x[0] = 0.0;
        fig.series[2].y[5] = f64::INFINITY;
        fig.series[0].band.as_mut().unwrap().0[7] = 0.0;
        draw(&fig, &dir.path().join("skipped.svg")).unwrap();
        let p = Panel::new(&fig).unwrap();
        assert_eq!(
            p.lines[0].len(),
            2,
            "the NaN and the negative value split the first series"
        );
        // The band depends on x, lo and hi only: the zero lo at 7 splits it, the bad y values do not.
        assert_eq!(p.bands[0].len(), 2);
        assert_eq!(p.lines[0].iter().map(Vec::len).sum::<usize>(), 18);
        assert_eq!(p.lines[1][0].len(), 19);
        assert_eq!(p.lines[2].len(), 2);

        let mut empty = adev_figure();
        empty.series.clear();
        let e = draw(&empty, &dir.path().join("e.svg")).unwrap_err().to_string();
        assert!(e.contains("no series"), "{e}");
        assert!(!dir.path().join("e.svg").exists());

        let mut all_bad = residual_figure("x");
        all_bad.log_y = true;
        all_bad.series[0].y = vec![-1.0; 60];
        let e = draw(&all_bad, &dir.path().join("b.png")).unwrap_err().to_string();
        assert!(e.contains("no drawable points") && e.contains("log axis"), "{e}");

        let mut ragged = residual_figure("x");
        ragged.series[0].y.pop();
        let e = draw(&ragged, &dir.path().join("r.svg")).unwrap_err().to_string();
        assert!(e.contains("60 x values but 59 y values"), "{e}");

        let e = draw(&adev_figure(), &dir.path().join("adev.pdf"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("'.pdf'") && e.contains(".svg or .png"), "{e}");
        assert!(draw_panels(&[], 2, &dir.path().join("n.svg")).is_err());
    }

    #[test]
    fn long_series_are_reduced_to_their_envelope() {
        let n = 1_000_000;
        let x: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3).collect();
        let y: Vec<f64> = x
            .iter()
            .map(|t| (t * 7.0).sin() + if *t == 123.456 { 5.0 } else { 0.0 })
            .collect();
        let fig = Figure {
            title: "long".into(),
            x_label: "t (s)".into(),
            y_label: "y".into(),
            log_x: false,
            log_y: false,
            series: vec![Series {
                label: "estimate".into(),
                band: Some((y.iter().map(|v| v - 0.1).collect(), y.iter().map(|v| v + 0.1).collect())),
                x,
                y,
                style: Style::Line,
            }],
        };
        let p = Panel::new(&fig).unwrap();
        let line = &p.lines[0][0];
        assert!(line.len() <= 2 * BUCKETS, "{}", line.len());
        // The extremes survive, the single spike included, and x stays in order.
        let max = line.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let min = line.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        assert_eq!(max, 5.0 + (123.456f64 * 7.0).sin());
        assert!(min < -0.9999);
        assert!(line.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(p.bands[0][0].iter().any(|b| (b.2 - (max + 0.1)).abs() < 1e-12));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("long.svg");
        draw(&fig, &path).unwrap();
        let size = std::fs::metadata(&path).unwrap().len();
        assert!(size < 1_000_000, "{size} bytes");
    }

    #[test]
    fn missing_font_names_the_paths_and_the_package() {
        let e = find_font(&[PathBuf::from("/nonexistent/a.ttf"), PathBuf::from("/nonexistent/b.ttf")])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/nonexistent/a.ttf, /nonexistent/b.ttf")
                && e.contains("fonts-dejavu-core")
                && e.contains("RATECTL_FONT"),
            "{e}"
        );
    }

    #[test]
    fn labels_and_ranges() {
        assert_eq!(decade_label(1e-3), "10⁻³");
        assert_eq!(decade_label(1.0), "10⁰");
        assert_eq!(decade_label(1e12), "10¹²");
        let f = linear_labels(&(-0.0011..0.0013));
        assert_eq!([f(&-0.0008), f(&0.0), f(&0.0012)], ["-0.0008", "0.0000", "0.0012"]);
        let f = linear_labels(&(-300.0..300.0));
        assert_eq!([f(&-200.0), f(&1e-14), f(&100.0)], ["-200", "0", "100"]);
        let f = linear_labels(&(0.0..2e-5));
        assert_eq!([f(&0.0), f(&1.5e-5)], ["0", "1.50e-5"]);
        let r = axis_range(&[0.003, 40.0], true);
        assert!((r.start / 1e-3 - 1.0).abs() < 1e-8 && (r.end / 100.0 - 1.0).abs() < 1e-8);
        assert_eq!(decades(&r), 5);
        let r = axis_range(&[2.0, 2.0], false);
        assert!(r.start < 2.0 && r.end > 2.0);
    }

    /// Not a check: renders the sample figures to /tmp for a look (`cargo test -- --ignored plot_samples`).
    #[test]
    #[ignore]
    fn plot_samples() {
        draw(&adev_figure(), Path::new("/tmp/plot-sample.png")).unwrap();
        draw(&adev_figure(), Path::new("/tmp/plot-sample.svg")).unwrap();
        let figs: Vec<Figure> = ["x", "y", "z"].iter().map(|a| residual_figure(a)).collect();
        draw_panels(&figs, 2, Path::new("/tmp/plot-sample-panels.png")).unwrap();
        let t: Vec<f64> = (0..300_000).map(|i| i as f64 * 1e-3).collect();
        let truth: Vec<f64> = t.iter().map(|t| 0.004 * (t / 20.0).sin()).collect();
        let est: Vec<f64> = truth
            .iter()
            .zip(&t)
            .map(|(v, t)| v + 0.0015 * (t * 1.7).sin())
            .collect();
        let kalman = Figure {
            title: "gx bias instability".into(),
            x_label: "t (s)".into(),
            y_label: "bias (deg/s)".into(),
            log_x: false,
            log_y: false,
            series: vec![
                Series {
                    label: "estimate ±3σ".into(),
                    x: t.clone(),
                    y: est.clone(),
                    band: Some((
                        est.iter().map(|v| v - 0.0048).collect(),
                        est.iter().map(|v| v + 0.0048).collect(),
                    )),
                    style: Style::Line,
                },
                Series {
                    label: "truth".into(),
                    x: t,
                    y: truth,
                    band: None,
                    style: Style::Dashed,
                },
            ],
        };
        draw_panels(&[kalman.clone(), kalman], 1, Path::new("/tmp/plot-sample-kalman.png")).unwrap();
    }
}
