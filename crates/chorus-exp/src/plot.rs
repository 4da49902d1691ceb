//! PNG figures in the style of the thesis: white background, one fixed colour per algorithm,
//! mean lines with a translucent ±std band, axis labels, a title and a legend.
//!
//! Everything is drawn with [`plotters`] into an in-memory RGB buffer and encoded with the
//! [`png`] crate, so no system library (fontconfig, freetype) is needed: text uses DejaVu Sans,
//! compiled in from the `dejavu` crate (Bitstream Vera licence, DejaVu changes in the public
//! domain) and registered with plotters' `ab_glyph` text renderer.
//!
//! Input handling, common to every function: non-finite values (NaN, ±inf) are skipped, never
//! drawn, and never make a function panic. Inputs with nothing left to draw give an axis-only
//! figure (unit axis ranges) rather than an error; malformed inputs (mismatched lengths, a
//! heat map whose `values` is not `rows * cols` long) give [`PlotError::InvalidInput`].

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::stats;

/// Size in pixels of [`curves_png`] and [`strip_png`] figures.
pub const CURVES_SIZE: (u32, u32) = (800, 500);
/// Size in pixels of [`heatmap_png`] figures.
pub const HEATMAP_SIZE: (u32, u32) = (600, 550);

/// The font family name under which the bundled font is registered with plotters.
const FONT: &str = "sans-serif";
const TITLE_SIZE: u32 = 22;
const DESC_SIZE: u32 = 17;
const LABEL_SIZE: u32 = 14;
const GRID: RGBColor = RGBColor(225, 225, 225);
const MISSING: RGBColor = RGBColor(215, 215, 215);

/// What can go wrong while making a figure.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The input data cannot be plotted as given (e.g. mismatched lengths).
    #[error("invalid plot input: {0}")]
    InvalidInput(String),
    /// plotters failed while drawing into the in-memory image.
    #[error("drawing failed: {0}")]
    Draw(String),
    /// The PNG file could not be created or written.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        /// The file that was being written.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The image could not be encoded as PNG.
    #[error("cannot encode {} as PNG: {message}", path.display())]
    Encode {
        /// The file that was being written.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// The bundled font could not be registered with plotters.
    #[error("the bundled font could not be loaded")]
    Font,
}

fn draw_err(e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// One learning curve: the mean over runs of one algorithm at each `x`, with the standard
/// deviation drawn as a translucent band `mean ± std`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Curve {
    /// Legend entry; also picks the colour (see [`algorithm_colour`]).
    pub label: String,
    /// The x coordinates (e.g. environment steps).
    pub x: Vec<f64>,
    /// The mean at each x; must be as long as `x`.
    pub mean: Vec<f64>,
    /// The standard deviation at each x: as long as `x`, or empty for no band.
    pub std: Vec<f64>,
    /// An explicit band `(low, high)` at each x (e.g. a confidence interval of the median),
    /// drawn instead of `mean ± std` when not empty; as long as `x`.
    pub band: Vec<(f64, f64)>,
}

impl Curve {
    /// A curve from runs already aligned on the grid `x` (one vector per run, as returned by
    /// [`stats::align_last`]), with the mean and std over runs from [`stats::band`].
    pub fn from_aligned(label: impl Into<String>, x: &[f64], runs_aligned: &[Vec<f64>]) -> Self {
        let (mut mean, mut std) = stats::band(runs_aligned);
        mean.resize(x.len(), f64::NAN);
        std.resize(x.len(), 0.0);
        Curve {
            label: label.into(),
            x: x.to_vec(),
            mean,
            std,
            band: Vec::new(),
        }
    }
}

/// The per-run values of one group in a [`strip_png`] figure.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Strip {
    /// The group's name under its column; also picks the colour (see [`algorithm_colour`]).
    pub label: String,
    /// One value per run (e.g. final return).
    pub values: Vec<f64>,
}

/// The colour of an algorithm, the same in every figure: `qmix` blue, `qmix+lim` orange,
/// `qmix+jim` red, `qmix+lim+jim` green (case and surrounding spaces ignored); any other label
/// takes the `index`-th colour (cycling) of a fallback palette of further distinct colours.
pub fn algorithm_colour(label: &str, index: usize) -> RGBColor {
    const FALLBACK: [RGBColor; 6] = [
        RGBColor(148, 103, 189), // purple
        RGBColor(140, 86, 75),   // brown
        RGBColor(227, 119, 194), // pink
        RGBColor(127, 127, 127), // grey
        RGBColor(188, 189, 34),  // olive
        RGBColor(23, 190, 207),  // cyan
    ];
    match label.trim().to_ascii_lowercase().as_str() {
        "qmix" => RGBColor(31, 119, 180),
        "qmix+lim" => RGBColor(255, 127, 14),
        "qmix+jim" => RGBColor(214, 39, 40),
        "qmix+lim+jim" | "qmix+jim+lim" => RGBColor(44, 160, 44),
        _ => FALLBACK[index % FALLBACK.len()],
    }
}

fn ensure_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// Renders a `size` RGB image with `draw` and writes it to `path` as PNG.
fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError>,
) -> Result<(), PlotError> {
    ensure_font()?;
    let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    write_png(path, size, &buf)
}

fn write_png(path: &Path, (w, h): (u32, u32), rgb: &[u8]) -> Result<(), PlotError> {
    let io = |source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    };
    let encode = |e: png::EncodingError| match e {
        png::EncodingError::IoError(source) => io(source),
        e => PlotError::Encode {
            path: path.to_path_buf(),
            message: e.to_string(),
        },
    };
    let mut out = BufWriter::new(File::create(path).map_err(io)?);
    {
        let mut encoder = png::Encoder::new(&mut out, w, h);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(encode)?;
        writer.write_image_data(rgb).map_err(encode)?;
        writer.finish().map_err(encode)?;
    }
    out.flush().map_err(io)
}

/// `(min, max)` of the finite values, widened so that the range is never empty; `(0, 1)`
/// when there is none.
fn finite_range(values: impl IntoIterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        (0.0, 1.0)
    } else if hi - lo <= f64::EPSILON * lo.abs().max(hi.abs()).max(1.0) {
        let pad = (lo.abs() * 0.05).max(0.5);
        (lo - pad, hi + pad)
    } else {
        (lo, hi)
    }
}

/// The range widened by `frac` of its width on both sides.
fn padded((lo, hi): (f64, f64), frac: f64) -> (f64, f64) {
    let pad = (hi - lo) * frac;
    (lo - pad, hi + pad)
}

/// A linear f64 axis whose ticks (and grid lines) are exactly `ticks`, labelled by the
/// mesh's label formatter (plotters' own `WithKeyPoints` loses the custom formatting).
struct TickedAxis {
    inner: RangedCoordf64,
    ticks: Vec<f64>,
}

impl TickedAxis {
    fn new(lo: f64, hi: f64, ticks: Vec<f64>) -> Self {
        TickedAxis {
            inner: (lo..hi).into(),
            ticks,
        }
    }
}

impl Ranged for TickedAxis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }
}

/// Maximal runs of consecutive indices `i` with `ok(i)`.
fn segments(n: usize, ok: impl Fn(usize) -> bool) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = None;
    for i in 0..=n {
        match (start, i < n && ok(i)) {
            (None, true) => start = Some(i),
            (Some(s), false) => {
                out.push(s..i);
                start = None;
            }
            _ => {}
        }
    }
    out
}

/// `s` without trailing zeros after a decimal point (and without a bare trailing point).
fn trim_decimals(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// A short number for tick and cell labels: integers below a million without decimals,
/// others to about 3 significant digits, very large or small ones as e.g. `2.5e6`.
fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if v.fract() == 0.0 && a < 1e6 {
        format!("{v:.0}")
    } else if (1e-3..1e5).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 4) as usize;
        trim_decimals(&format!("{v:.decimals$}")).to_string()
    } else {
        let s = format!("{v:.2e}");
        match s.split_once('e') {
            Some((mantissa, exp)) => format!("{}e{exp}", trim_decimals(mantissa)),
            None => s,
        }
    }
}

/// Learning curves: for each [`Curve`], its mean as a line and `mean ± std` as a translucent
/// band in the algorithm's colour (see [`algorithm_colour`]), with a legend, axis labels and a
/// title, as an 800×500 PNG at `path`.
///
/// Points whose `x` or `mean` is not finite are skipped: the line (and band) breaks there; a
/// non-finite `std` only breaks the band. An empty `curves`, or curves with no finite point,
/// give axis-only figures (a curve with no point still gets its legend entry).
///
/// # Errors
/// [`PlotError::InvalidInput`] when a curve's `mean` is not as long as its `x`, or its `std`
/// is neither as long nor empty; [`PlotError::Io`] when `path` cannot be written.
pub fn curves_png(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    curves: &[Curve],
) -> Result<(), PlotError> {
    for c in curves {
        if c.mean.len() != c.x.len()
            || !(c.std.is_empty() || c.std.len() == c.x.len())
            || !(c.band.is_empty() || c.band.len() == c.x.len())
        {
            return Err(PlotError::InvalidInput(format!(
                "curve {:?}: x, mean and std have lengths {}, {} and {} (std may be empty)",
                c.label,
                c.x.len(),
                c.mean.len(),
                c.std.len()
            )));
        }
    }
    let std_at = |c: &Curve, i: usize| c.std.get(i).copied().unwrap_or(0.0);
    // (low, high) of the band at point i, if it has a finite one
    let band_at = |c: &Curve, i: usize| -> Option<(f64, f64)> {
        if let Some(&(lo, hi)) = c.band.get(i) {
            return (lo.is_finite() && hi.is_finite()).then_some((lo, hi));
        }
        let s = c.std.get(i).copied()?;
        s.is_finite()
            .then(|| (c.mean[i] - s.abs(), c.mean[i] + s.abs()))
    };
    let point_ok = |c: &Curve, i: usize| c.x[i].is_finite() && c.mean[i].is_finite();
    let x_range = finite_range(curves.iter().flat_map(|c| {
        (0..c.x.len())
            .filter(move |&i| point_ok(c, i))
            .map(move |i| c.x[i])
    }));
    let y_range = padded(
        finite_range(curves.iter().flat_map(|c| {
            (0..c.x.len())
                .filter(move |&i| point_ok(c, i))
                .flat_map(move |i| {
                    let s = std_at(c, i);
                    let s = if s.is_finite() { s.abs() } else { 0.0 };
                    let (lo, hi) = band_at(c, i).unwrap_or((c.mean[i] - s, c.mean[i] + s));
                    [lo.min(c.mean[i]), hi.max(c.mean[i])]
                })
        })),
        0.05,
    );

    render(path, CURVES_SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, TITLE_SIZE))
            .margin(15)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(x_range.0..x_range.1, y_range.0..y_range.1)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(GRID)
            .x_desc(x_label)
            .y_desc(y_label)
            .axis_desc_style((FONT, DESC_SIZE))
            .label_style((FONT, LABEL_SIZE))
            .x_label_formatter(&|v| fmt_num(*v))
            .y_label_formatter(&|v| fmt_num(*v))
            .draw()
            .map_err(draw_err)?;

        // Bands first, so that every mean line lies on top of every band.
        for (k, c) in curves.iter().enumerate() {
            let colour = algorithm_colour(&c.label, k);
            if c.std.is_empty() && c.band.is_empty() {
                continue;
            }
            let band_ok = |i: usize| point_ok(c, i) && band_at(c, i).is_some();
            for seg in segments(c.x.len(), band_ok) {
                let upper = seg.clone().map(|i| (c.x[i], band_at(c, i).unwrap().1));
                let lower = seg.rev().map(|i| (c.x[i], band_at(c, i).unwrap().0));
                let polygon: Vec<(f64, f64)> = upper.chain(lower).collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(polygon, colour.mix(0.2))))
                    .map_err(draw_err)?;
            }
        }
        for (k, c) in curves.iter().enumerate() {
            let colour = algorithm_colour(&c.label, k);
            let segs = segments(c.x.len(), |i| point_ok(c, i));
            // The first (possibly empty) series carries the legend entry.
            let first = segs.first().cloned().unwrap_or(0..0);
            chart
                .draw_series(LineSeries::new(
                    first.map(|i| (c.x[i], c.mean[i])),
                    colour.stroke_width(2),
                ))
                .map_err(draw_err)?
                .label(c.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], colour.stroke_width(3))
                });
            for seg in segs.into_iter().skip(1) {
                // A lone point between gaps would be invisible as a line: mark it.
                if seg.len() == 1 {
                    let i = seg.start;
                    chart
                        .draw_series(std::iter::once(Circle::new(
                            (c.x[i], c.mean[i]),
                            2,
                            colour.filled(),
                        )))
                        .map_err(draw_err)?;
                }
                chart
                    .draw_series(LineSeries::new(
                        seg.map(|i| (c.x[i], c.mean[i])),
                        colour.stroke_width(2),
                    ))
                    .map_err(draw_err)?;
            }
        }
        if !curves.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(160, 160, 160))
                .label_font((FONT, LABEL_SIZE))
                .draw()
                .map_err(draw_err)?;
        }
        Ok(())
    })
}

/// The deterministic horizontal offset of the `j`-th run in a strip: a golden-ratio sequence
/// spread over `±0.15` of a column's width, so dots rarely overlap and figures are reproducible.
fn jitter(j: usize) -> f64 {
    ((j as f64 * 0.618_033_988_749_895).fract() - 0.5) * 0.3
}

/// Per-run final performance: one column per [`Strip`] (labelled under the axis), each run a
/// dot in the group's colour (see [`algorithm_colour`]) with a deterministic horizontal
/// jitter, and a short black horizontal bar at the group's mean, as an 800×500 PNG at `path`.
///
/// Non-finite values are skipped (a group with none keeps its empty column); an empty
/// `groups` gives an axis-only figure.
///
/// # Errors
/// [`PlotError::Io`] when `path` cannot be written.
pub fn strip_png(
    path: &Path,
    title: &str,
    y_label: &str,
    groups: &[Strip],
) -> Result<(), PlotError> {
    let n = groups.len();
    let y_range = padded(
        finite_range(groups.iter().flat_map(|g| g.values.iter().copied())),
        0.08,
    );
    let x_max = n.max(1) as f64 - 0.5;
    let centres: Vec<f64> = (0..n).map(|i| i as f64).collect();

    render(path, CURVES_SIZE, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, TITLE_SIZE))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(TickedAxis::new(-0.5, x_max, centres), y_range.0..y_range.1)
            .map_err(draw_err)?;
        let label_of = |v: &f64| {
            let i = v.round();
            if (v - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < n {
                groups[i as usize].label.clone()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(GRID)
            .y_desc(y_label)
            .axis_desc_style((FONT, DESC_SIZE))
            .label_style((FONT, LABEL_SIZE))
            .x_label_style((FONT, DESC_SIZE))
            .x_label_formatter(&label_of)
            .y_label_formatter(&|v| fmt_num(*v))
            .draw()
            .map_err(draw_err)?;

        for (i, g) in groups.iter().enumerate() {
            let colour = algorithm_colour(&g.label, i);
            let finite: Vec<f64> = g.values.iter().copied().filter(|v| v.is_finite()).collect();
            chart
                .draw_series(finite.iter().enumerate().map(|(j, &v)| {
                    Circle::new((i as f64 + jitter(j), v), 5, colour.mix(0.75).filled())
                }))
                .map_err(draw_err)?;
            if !finite.is_empty() {
                let m = stats::mean(&finite);
                let x = i as f64;
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x - 0.25, m), (x + 0.25, m)],
                        BLACK.stroke_width(3),
                    )))
                    .map_err(draw_err)?;
            }
        }
        Ok(())
    })
}

/// The viridis colour map at `t` in `[0, 1]` (clamped), by linear interpolation between
/// nine samples of matplotlib's table.
fn viridis(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 9] = [
        (68.0, 1.0, 84.0),
        (71.0, 44.0, 122.0),
        (59.0, 81.0, 139.0),
        (44.0, 113.0, 142.0),
        (33.0, 144.0, 141.0),
        (39.0, 173.0, 129.0),
        (92.0, 200.0, 99.0),
        (170.0, 220.0, 50.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let h = t * (STOPS.len() - 1) as f64;
    let lo = (h.floor() as usize).min(STOPS.len() - 2);
    let f = h - lo as f64;
    let (a, b) = (STOPS[lo], STOPS[lo + 1]);
    let mix = |p: f64, q: f64| (p + f * (q - p)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Key points at the centres of `n` unit cells, at most about ten of them.
fn cell_centres(n: usize) -> Vec<f64> {
    let step = n.div_ceil(10).max(1);
    (0..n).step_by(step).map(|i| i as f64 + 0.5).collect()
}

/// Heat map of a `rows × cols` grid of `values` (row-major: `values[r * cols + c]`), e.g. the
/// climbing game's reward landscape: column `c` along the x axis (agent 0's position), row `r`
/// along the y axis (agent 1's, row 0 at the bottom). Cells are coloured with viridis between
/// the smallest and largest finite value, shown by a colour bar on the right; on grids of at
/// most 100 cells each cell is also labelled with its value. Non-finite cells are light grey.
/// The result is a 600×550 PNG at `path`.
///
/// # Errors
/// [`PlotError::InvalidInput`] when `rows` or `cols` is 0 or `values.len() != rows * cols`;
/// [`PlotError::Io`] when `path` cannot be written.
pub fn heatmap_png(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    rows: usize,
    cols: usize,
    values: &[f64],
) -> Result<(), PlotError> {
    if rows == 0 || cols == 0 || rows.checked_mul(cols) != Some(values.len()) {
        return Err(PlotError::InvalidInput(format!(
            "heat map of {rows} x {cols} cells needs {} values, got {}",
            rows.saturating_mul(cols),
            values.len()
        )));
    }
    let (vmin, vmax) = finite_range(values.iter().copied());
    let colour_of = |v: f64| {
        if v.is_finite() {
            viridis((v - vmin) / (vmax - vmin))
        } else {
            MISSING
        }
    };
    let annotate = rows * cols <= 100;

    render(path, HEATMAP_SIZE, |root| {
        let (main, bar) = root.split_horizontally(HEATMAP_SIZE.0 - 110);
        let mut chart = ChartBuilder::on(&main)
            .caption(title, (FONT, TITLE_SIZE))
            .margin(15)
            .margin_right(5)
            .x_label_area_size(50)
            .y_label_area_size(60)
            .build_cartesian_2d(
                TickedAxis::new(0.0, cols as f64, cell_centres(cols)),
                TickedAxis::new(0.0, rows as f64, cell_centres(rows)),
            )
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .axis_desc_style((FONT, DESC_SIZE))
            .label_style((FONT, LABEL_SIZE))
            .x_label_formatter(&|v| format!("{}", v.floor()))
            .y_label_formatter(&|v| format!("{}", v.floor()))
            .draw()
            .map_err(draw_err)?;
        chart
            .draw_series((0..rows).flat_map(|r| {
                (0..cols).map(move |c| {
                    let (x, y) = (c as f64, r as f64);
                    Rectangle::new(
                        [(x, y), (x + 1.0, y + 1.0)],
                        colour_of(values[r * cols + c]).filled(),
                    )
                })
            }))
            .map_err(draw_err)?;
        if annotate {
            let size = if rows.max(cols) <= 5 { 18 } else { 12 };
            chart
                .draw_series(
                    (0..rows)
                        .flat_map(|r| (0..cols).map(move |c| (r, c)))
                        .filter(|&(r, c)| values[r * cols + c].is_finite())
                        .map(|(r, c)| {
                            let v = values[r * cols + c];
                            let RGBColor(cr, cg, cb) = colour_of(v);
                            let luma = 0.299 * cr as f64 + 0.587 * cg as f64 + 0.114 * cb as f64;
                            let ink = if luma > 140.0 { BLACK } else { WHITE };
                            let style = (FONT, size)
                                .into_font()
                                .color(&ink)
                                .pos(Pos::new(HPos::Center, VPos::Center));
                            Text::new(fmt_num(v), (c as f64 + 0.5, r as f64 + 0.5), style)
                        }),
                )
                .map_err(draw_err)?;
        }

        // Colour bar, vertically aligned with the heat map's plotting area.
        let (_, y_px) = chart.plotting_area().get_pixel_range();
        let top = y_px.start.max(0) as u32;
        let bottom = (HEATMAP_SIZE.1 as i32 - y_px.end).max(0) as u32;
        let mut cbar = ChartBuilder::on(&bar)
            .margin_top(top)
            .margin_bottom(bottom)
            .margin_left(10)
            .margin_right(5)
            .right_y_label_area_size(65)
            .build_cartesian_2d(0.0..1.0, vmin..vmax)
            .map_err(draw_err)?;
        cbar.configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .label_style((FONT, LABEL_SIZE))
            // Leading spaces keep the tick mark from reading as a minus sign.
            .y_label_formatter(&|v| format!("  {}", fmt_num(*v)))
            .y_labels(6)
            .draw()
            .map_err(draw_err)?;
        const STEPS: usize = 128;
        cbar.draw_series((0..STEPS).map(|k| {
            let t0 = k as f64 / STEPS as f64;
            let t1 = (k + 1) as f64 / STEPS as f64;
            Rectangle::new(
                [
                    (0.0, vmin + t0 * (vmax - vmin)),
                    (1.0, vmin + t1 * (vmax - vmin)),
                ],
                viridis((t0 + t1) / 2.0).filled(),
            )
        }))
        .map_err(draw_err)?;
        cbar.draw_series(std::iter::once(Rectangle::new(
            [(0.0, vmin), (1.0, vmax)],
            BLACK.stroke_width(1),
        )))
        .map_err(draw_err)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_formatted_short() {
        let cases = [
            (0.0, "0"),
            (-30.0, "-30"),
            (45000.0, "45000"),
            (2_500_000.0, "2.5e6"),
            (3e6, "3e6"),
            (0.5, "0.5"),
            (1.25, "1.25"),
            (-0.125, "-0.125"),
            (123.456, "123"),
            (1e-5, "1e-5"),
        ];
        for (v, want) in cases {
            assert_eq!(fmt_num(v), want, "{v}");
        }
    }

    #[test]
    fn segments_split_at_gaps() {
        let ok = [true, true, false, true, false, false, true];
        assert_eq!(segments(ok.len(), |i| ok[i]), vec![0..2, 3..4, 6..7]);
        assert!(segments(0, |_| true).is_empty());
    }

    #[test]
    fn viridis_ends_and_clamps() {
        assert_eq!(viridis(0.0), RGBColor(68, 1, 84));
        assert_eq!(viridis(1.0), RGBColor(253, 231, 37));
        assert_eq!(viridis(7.0), viridis(1.0));
        assert_eq!(viridis(f64::NAN), viridis(0.0));
    }
}
