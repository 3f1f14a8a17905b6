//! The training curve as a PNG: validation recall@1 and recall@1% (left axis) and the mean training loss (right
//! axis, its own scale) over the epochs, with a title, axis descriptions and a legend row above the chart.

use super::trainer::EpochRecord;
use crate::plot::{
    MARGIN_PX, Mark, X_LABEL_AREA_PX, Y_LABEL_AREA_PX, axis_style, fonts, label_style, legend_row,
    titled,
};
use plotters::prelude::*;
use std::path::Path;

/// Colour of the recall@1 line.
pub const RECALL_1: RGBColor = RGBColor(31, 119, 180);
/// Colour of the recall@1% line.
pub const RECALL_1PCT: RGBColor = RGBColor(44, 160, 44);
/// Colour of the loss line.
pub const LOSS: RGBColor = RGBColor(214, 39, 40);

/// Draws the curves of `history` into `path` (800 × 480 pixels).
pub fn recall_curve(
    history: &[EpochRecord],
    path: &Path,
) -> Result<(), Box<dyn std::error::Error>> {
    fonts()?;
    let root = BitMapBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = titled(&root, "Training: validation recall and loss per epoch")?;
    let area = legend_row(
        &area,
        (MARGIN_PX + Y_LABEL_AREA_PX) as i32,
        &[
            (Mark::Line(RECALL_1), "recall@1 (left)".into()),
            (Mark::Line(RECALL_1PCT), "recall@1% (left)".into()),
            (Mark::Line(LOSS), "mean training loss (right)".into()),
        ],
    )?;
    let n = history.iter().map(|h| h.epoch).max().unwrap_or(1).max(1) as f64;
    let max_loss = history
        .iter()
        .map(|h| h.loss)
        .filter(|l| l.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-9)
        * 1.1;
    let mut chart = ChartBuilder::on(&area)
        .margin(MARGIN_PX)
        .x_label_area_size(X_LABEL_AREA_PX)
        .y_label_area_size(Y_LABEL_AREA_PX)
        .right_y_label_area_size(Y_LABEL_AREA_PX)
        .build_cartesian_2d(0.0..n, 0.0..1.02)?
        .set_secondary_coord(0.0..n, 0.0..max_loss);
    let epochs = (n as usize + 1).min(21);
    chart
        .configure_mesh()
        .x_desc("epoch (0: the initial network, BatchNorm statistics estimated)")
        .y_desc("validation recall")
        .x_labels(epochs)
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.2}"))
        .axis_desc_style(axis_style())
        .label_style(label_style())
        .bold_line_style(RGBColor(225, 225, 225))
        .light_line_style(RGBColor(245, 245, 245))
        .draw()?;
    chart
        .configure_secondary_axes()
        .y_desc("loss")
        .y_label_formatter(&|v| format!("{v:.2}"))
        .axis_desc_style(axis_style())
        .label_style(label_style())
        .draw()?;
    let line = |f: &dyn Fn(&EpochRecord) -> f64| -> Vec<(f64, f64)> {
        history
            .iter()
            .filter(|h| f(h).is_finite())
            .map(|h| (h.epoch as f64, f(h)))
            .collect()
    };
    for (points, colour) in [
        (line(&|h| h.recall_at_1), RECALL_1),
        (line(&|h| h.recall_at_1pct), RECALL_1PCT),
    ] {
        chart.draw_series(LineSeries::new(points.clone(), colour.stroke_width(3)))?;
        chart.draw_series(
            points
                .into_iter()
                .map(|p| Circle::new(p, 4, colour.filled())),
        )?;
    }
    let loss = line(&|h| h.loss);
    chart.draw_secondary_series(LineSeries::new(loss.clone(), LOSS.stroke_width(3)))?;
    chart.draw_secondary_series(loss.into_iter().map(|p| Circle::new(p, 4, LOSS.filled())))?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::LEGEND_ROW_PX;
    use crate::train::trainer::EpochRecord;

    /// The height of the title and legend strips above the chart, pixels.
    const HEADER_PX: u32 = 40 + LEGEND_ROW_PX;

    fn record(epoch: usize, loss: f64, r1: f64, r1pct: f64) -> EpochRecord {
        EpochRecord {
            epoch,
            loss,
            recall_at_1: r1,
            recall_at_1pct: r1pct,
            lr: 1e-3,
            seconds: 1.0,
            time: Default::default(),
        }
    }

    #[test]
    fn the_curve_has_a_title_a_legend_and_its_three_lines() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("c.png");
        let h = [
            record(0, f64::NAN, 0.14, 0.34),
            record(1, 0.74, 0.30, 0.72),
            record(2, 0.56, 0.53, 0.77),
            record(3, 0.42, 0.78, 0.92),
        ];
        recall_curve(&h, &png).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (800, 480));
        let count = |rows: std::ops::Range<u32>, f: &dyn Fn([u8; 3]) -> bool| {
            rows.flat_map(|y| (0..800).map(move |x| (x, y)))
                .filter(|&(x, y)| f(img.get_pixel(x, y).0))
                .count()
        };
        let dark = |p: [u8; 3]| p.iter().map(|&v| u32::from(v)).sum::<u32>() < 300;
        assert!(count(0..40, &dark) > 300, "no title text");
        assert!(count(40..HEADER_PX, &dark) > 300, "no legend text");
        // Each series is drawn in its colour below the header (the legend marks alone are 16 × 3 pixels).
        for c in [RECALL_1, RECALL_1PCT, LOSS] {
            let n = count(HEADER_PX..480, &|p| p == [c.0, c.1, c.2]);
            assert!(n > 500, "{n} pixels of {c:?}");
        }
        // Axis descriptions and tick labels: text in the left and right label areas.
        let side = |cols: std::ops::Range<u32>| {
            (HEADER_PX..480)
                .flat_map(|y| cols.clone().map(move |x| (x, y)))
                .filter(|&(x, y)| dark(img.get_pixel(x, y).0))
                .count()
        };
        assert!(side(0..Y_LABEL_AREA_PX) > 200, "no left axis text");
        assert!(side(800 - Y_LABEL_AREA_PX..800) > 200, "no right axis text");
    }
}
