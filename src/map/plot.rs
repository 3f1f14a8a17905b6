//! A bird's-eye PNG of a map: one dot per node, coloured by mapping drive, on a 10 m grid. No text (the build has
//! no font backend). Drawing only; it reads nothing but the [`Map`] it is given.

use super::{Map, MapError};
use plotters::prelude::*;
use std::path::Path;

/// Colours for drives / series, cycled.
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

/// Planar bounds of points with a margin, squared up so that metres are equal on both axes.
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

/// Draws the map to a PNG of `size` pixels square.
pub fn plot_map(map: &Map, out: &Path, size: u32) -> Result<(), MapError> {
    let err = |e: String| MapError::Io {
        path: out.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let b = square_bounds(map.nodes().iter().map(|n| (n.x, n.y)), 5.0);
    let root = BitMapBackend::new(out, (size, size)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(b.0..b.1, b.2..b.3)
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(
            grid_lines(b, 10.0)
                .into_iter()
                .map(|l| PathElement::new(l.to_vec(), RGBColor(225, 225, 225))),
        )
        .map_err(|e| err(e.to_string()))?;
    chart
        .draw_series(map.nodes().iter().map(|n| {
            Circle::new(
                (n.x, n.y),
                2,
                PALETTE[n.drive as usize % PALETTE.len()].filled(),
            )
        }))
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}
