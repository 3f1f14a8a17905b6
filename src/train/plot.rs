//! The training curve as a PNG (plotters bitmap backend; no fonts on these machines, so no text): recall@1 in
//! blue, recall@1% in green, the loss (scaled to its maximum) in red, over the epochs, grid lines at 0.25 steps.

use super::trainer::EpochRecord;
use plotters::prelude::*;
use std::path::Path;

/// Draws the curves of `history` into `path`.
pub fn recall_curve(
    history: &[EpochRecord],
    path: &Path,
) -> Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(path, (640, 400)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = history.iter().map(|h| h.epoch).max().unwrap_or(1).max(1) as f64;
    let mut chart = ChartBuilder::on(&root)
        .margin(20)
        .build_cartesian_2d(0.0..n, 0.0..1.02)?;
    for k in 0..=4 {
        let y = k as f64 * 0.25;
        chart.draw_series(LineSeries::new([(0.0, y), (n, y)], RGBColor(220, 220, 220)))?;
    }
    let max_loss = history
        .iter()
        .map(|h| h.loss)
        .filter(|l| l.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let line = |f: &dyn Fn(&EpochRecord) -> f64| -> Vec<(f64, f64)> {
        history
            .iter()
            .filter(|h| f(h).is_finite())
            .map(|h| (h.epoch as f64, f(h)))
            .collect()
    };
    chart.draw_series(LineSeries::new(
        line(&|h| h.recall_at_1),
        BLUE.stroke_width(2),
    ))?;
    chart.draw_series(LineSeries::new(
        line(&|h| h.recall_at_1pct),
        GREEN.stroke_width(2),
    ))?;
    chart.draw_series(LineSeries::new(
        line(&|h| h.loss / max_loss),
        RED.stroke_width(2),
    ))?;
    root.present()?;
    Ok(())
}
