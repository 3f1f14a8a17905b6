//! What every PNG of the project shares: the font (DejaVu Sans, embedded in the binary and drawn by plotters'
//! `ab_glyph` backend, so text renders on a machine without font files), text styles, the series palette, and
//! small helpers for square metric charts.
//!
//! Drawing helpers only: no file formats, no data of ours. Every plot function calls [`fonts`] before it draws
//! text (plotters fails a text draw when no font is registered).

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};
use std::sync::OnceLock;

/// The font family every plot uses (registered by [`fonts`]).
pub const FAMILY: &str = "sans-serif";
/// Title size, pixels.
pub const TITLE_PX: u32 = 26;
/// Axis-description size, pixels.
pub const AXIS_PX: u32 = 18;
/// Tick-label and legend size, pixels.
pub const LABEL_PX: u32 = 15;

/// Colours for drives / robots / series, cycled (the matplotlib "tab10" order).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The embedded font did not parse (a broken build, never a user's input).
#[derive(Debug, Clone, Copy, thiserror::Error)]
#[error("the embedded plot font (DejaVu Sans) could not be loaded")]
pub struct FontUnavailable;

/// Registers DejaVu Sans (regular and bold) as [`FAMILY`] once per process.
pub fn fonts() -> Result<(), FontUnavailable> {
    static DONE: OnceLock<Result<(), FontUnavailable>> = OnceLock::new();
    *DONE.get_or_init(|| {
        register_font(FAMILY, FontStyle::Normal, dejavu::sans::regular())
            .map_err(|_| FontUnavailable)?;
        register_font(FAMILY, FontStyle::Bold, dejavu::sans::bold()).map_err(|_| FontUnavailable)
    })
}

/// The title style.
pub fn title_style() -> TextStyle<'static> {
    (FAMILY, TITLE_PX).into_font().style(FontStyle::Bold).into()
}

/// Draws `title` at the top of `area`, a few pixels below its edge, and returns the area below it.
pub fn titled<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
) -> Result<DrawingArea<DB, Shift>, DrawingAreaErrorKind<DB::ErrorType>> {
    area.margin(6, 0, 0, 0).titled(title, title_style())
}

/// The style of axis descriptions ("x (m)").
pub fn axis_style() -> TextStyle<'static> {
    (FAMILY, AXIS_PX).into_font().into()
}

/// The style of tick labels and legend entries.
pub fn label_style() -> TextStyle<'static> {
    (FAMILY, LABEL_PX).into_font().into()
}

/// Planar bounds of points with a margin, squared up so that metres are equal on both axes
/// (`(x0, x1, y0, y1)`; a unit square around the origin when no point is finite).
pub fn square_bounds(pts: impl Iterator<Item = (f64, f64)>, margin: f64) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in pts {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !x0.is_finite() {
        return (-1.0, 1.0, -1.0, 1.0);
    }
    let half = ((x1 - x0).max(y1 - y0) / 2.0 + margin).max(1.0);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    (cx - half, cx + half, cy - half, cy + half)
}

/// Widens the narrower side of `b` so that one metre spans as many pixels on both axes of a `w` × `h` pixel
/// plotting area.
pub fn fit_aspect(b: (f64, f64, f64, f64), w: u32, h: u32) -> (f64, f64, f64, f64) {
    let (dx, dy) = (b.1 - b.0, b.3 - b.2);
    let (w, h) = (f64::from(w.max(1)), f64::from(h.max(1)));
    if dx / w > dy / h {
        let half = dx / w * h / 2.0;
        let c = (b.2 + b.3) / 2.0;
        (b.0, b.1, c - half, c + half)
    } else {
        let half = dy / h * w / 2.0;
        let c = (b.0 + b.1) / 2.0;
        (c - half, c + half, b.2, b.3)
    }
}

/// Grid lines every `step` metres inside the bounds, as line segments.
pub fn grid_lines(b: (f64, f64, f64, f64), step: f64) -> Vec<[(f64, f64); 2]> {
    let mut out = Vec::new();
    let mut x = (b.0 / step).ceil() * step;
    while x <= b.1 {
        out.push([(x, b.2), (x, b.3)]);
        x += step;
    }
    let mut y = (b.2 / step).ceil() * step;
    while y <= b.3 {
        out.push([(b.0, y), (b.1, y)]);
        y += step;
    }
    out
}

/// A "nice" tick step (1, 2 or 5 × 10^k) for about `n` ticks over `span`.
pub fn nice_step(span: f64, n: usize) -> f64 {
    let raw = (span / n.max(1) as f64).abs().max(f64::MIN_POSITIVE);
    let p = 10f64.powf(raw.log10().floor());
    let f = raw / p;
    p * if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    }
}

/// Pixel margins of a chart: outer margin, x-label area (bottom), y-label area (left).
pub const MARGIN_PX: u32 = 12;
/// Height of the x-label area, pixels.
pub const X_LABEL_AREA_PX: u32 = 50;
/// Width of the y-label area, pixels.
pub const Y_LABEL_AREA_PX: u32 = 70;

/// The plotting area's size in pixels of a chart drawn with [`MARGIN_PX`], [`X_LABEL_AREA_PX`] and
/// [`Y_LABEL_AREA_PX`] on an area of `dim` pixels (after its title).
pub fn plot_px(dim: (u32, u32)) -> (u32, u32) {
    (
        dim.0.saturating_sub(2 * MARGIN_PX + Y_LABEL_AREA_PX),
        dim.1.saturating_sub(2 * MARGIN_PX + X_LABEL_AREA_PX),
    )
}

/// Planar bounds `(x0, x1, y0, y1)`, metres.
pub type Bounds = (f64, f64, f64, f64);

/// What [`titled_metric_area`] gives: the area below the title and the widened bounds.
pub type TitledMetricArea<DB> = Result<
    (DrawingArea<DB, Shift>, Bounds),
    DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>,
>;

/// A chart in metres on both axes: `x (m)` / `y (m)` axis descriptions, tick labels, a light grid.
pub type MetricChart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws `title` at the top of `area` (a few pixels below its edge) and returns the area below it with `b` widened to equal metres per pixel
/// on both axes of the chart [`metric_chart`] builds there.
pub fn titled_metric_area<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    b: (f64, f64, f64, f64),
) -> TitledMetricArea<DB> {
    let below = area.margin(6, 0, 0, 0).titled(title, title_style())?;
    let (w, h) = plot_px(below.dim_in_pixel());
    Ok((below, fit_aspect(b, w, h)))
}

/// A chart over `b` (metres) on `area` with axis descriptions, tick labels and grid drawn.
pub fn metric_chart<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    b: (f64, f64, f64, f64),
) -> Result<MetricChart<'_, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
    let mut c = ChartBuilder::on(area)
        .margin(MARGIN_PX)
        .x_label_area_size(X_LABEL_AREA_PX)
        .y_label_area_size(Y_LABEL_AREA_PX)
        .build_cartesian_2d(b.0..b.1, b.2..b.3)?;
    let digits = if (b.1 - b.0).min(b.3 - b.2) >= 20.0 {
        0
    } else {
        1
    };
    let fmt = move |v: &f64| format!("{v:.digits$}");
    c.configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .x_label_formatter(&fmt)
        .y_label_formatter(&fmt)
        .axis_desc_style(axis_style())
        .label_style(label_style())
        .bold_line_style(RGBColor(225, 225, 225))
        .light_line_style(RGBColor(245, 245, 245))
        .draw()?;
    Ok(c)
}

/// Draws the series' legend (entries given with `.label(..).legend(..)`) in a framed white box.
pub fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    c: &mut ChartContext<'a, DB, CT>,
    pos: SeriesLabelPosition,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    c.configure_series_labels()
        .position(pos)
        .label_font(label_style())
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(120, 120, 120))
        .draw()
}

/// The mark of a [`legend_row`] entry.
#[derive(Debug, Clone, Copy)]
pub enum Mark {
    /// A filled square (a colour band, a density).
    Swatch(RGBColor),
    /// A short line (a series drawn as a line).
    Line(RGBColor),
    /// A filled dot.
    Dot(RGBColor),
    /// A ring.
    Ring(RGBColor),
    /// A cross.
    Cross(RGBColor),
}

/// Height of a [`legend_row`], pixels.
pub const LEGEND_ROW_PX: u32 = 30;

/// Draws a legend as one row of entries, left to right from `x0` pixels, on `area` (a strip of
/// [`LEGEND_ROW_PX`] taken off a figure, so that no legend covers data), and returns the area below it.
pub fn legend_row<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    x0: i32,
    entries: &[(Mark, String)],
) -> Result<DrawingArea<DB, Shift>, DrawingAreaErrorKind<DB::ErrorType>> {
    let (row, rest) = area.split_vertically(LEGEND_ROW_PX);
    let y = LEGEND_ROW_PX as i32 / 2;
    let style = label_style();
    let mut x = x0;
    for (mark, text) in entries {
        match *mark {
            Mark::Swatch(c) => {
                row.draw(&Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled()))?
            }
            Mark::Line(c) => row.draw(&PathElement::new(
                vec![(x, y), (x + 16, y)],
                c.stroke_width(3),
            ))?,
            Mark::Dot(c) => row.draw(&Circle::new((x + 7, y), 4, c.filled()))?,
            Mark::Ring(c) => row.draw(&Circle::new((x + 7, y), 5, c.stroke_width(2)))?,
            Mark::Cross(c) => row.draw(&Cross::new((x + 7, y), 5, c.stroke_width(2)))?,
        }
        x += 22;
        row.draw_text(text, &style.pos(Pos::new(HPos::Left, VPos::Center)), (x, y))?;
        let w = style
            .font
            .box_size(text)
            .map_or(8 * text.len() as u32, |b| b.0);
        x += w as i32 + 24;
    }
    Ok(rest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fonts_register_once_and_text_has_a_size() {
        fonts().unwrap();
        fonts().unwrap();
        let (w, h) = label_style()
            .font
            .box_size("error (m)")
            .expect("the registered font lays out text");
        assert!(w > 30 && h > 5, "{w} × {h}");
    }

    #[test]
    fn aspect_and_steps() {
        let b = fit_aspect((0.0, 100.0, 0.0, 100.0), 200, 100);
        assert!((b.1 - b.0 - 200.0).abs() < 1e-9 && (b.3 - b.2 - 100.0).abs() < 1e-9);
        let b = fit_aspect((0.0, 100.0, 0.0, 100.0), 100, 200);
        assert!((b.3 - b.2 - 200.0).abs() < 1e-9 && (b.0 - -0.0).abs() < 1e-9);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(nice_step(100.0, 10), 10.0));
        assert!(close(nice_step(33.0, 10), 5.0));
        assert!(close(nice_step(0.15, 10), 0.02));
        assert_eq!(
            square_bounds(std::iter::empty(), 1.0),
            (-1.0, 1.0, -1.0, 1.0)
        );
    }
}
