//! Report plots (PNG, bitmap backend, text in the embedded font of [`crate::plot`]), each with a title, axes in
//! metres and a legend: trajectories (map nodes light grey, ground truth dark grey, coarse estimates as dots
//! coloured by drive, fine as crosses), the position-error CDF (MCL and each fine method's output; x up to
//! 20 m) and particle snapshots (the paper's Fig. 4: one panel per iteration, particles darker with weight,
//! ground truth green, estimate red).

use super::report::paper_name;
use super::{EvalError, Snapshot, UpdateRecord};
use crate::map::Map;
use crate::plot::{
    PALETTE, axis_style, draw_legend, fonts, label_style, metric_chart, square_bounds, title_style,
    titled_metric_area,
};
use plotters::prelude::*;
use std::path::Path;

fn perr(path: &Path) -> impl Fn(String) -> EvalError + '_ {
    move |reason| EvalError::Write {
        path: path.to_path_buf(),
        reason,
    }
}

/// The name of the method that filled the records' `fine` poses (the run's first fine method).
fn fine_name(records: &[UpdateRecord]) -> String {
    records
        .iter()
        .find_map(|r| r.fine_methods.first().map(|f| paper_name(&f.method)))
        .unwrap_or_else(|| "fine".into())
}

/// Trajectories of every drive: map nodes light grey, ground truth dark grey, coarse estimates coloured by drive.
pub fn plot_trajectories(
    out: &Path,
    map: &Map,
    truth: &[Vec<(f64, f64)>],
    records: &[UpdateRecord],
) -> Result<(), EvalError> {
    let e = perr(out);
    fonts().map_err(|x| e(x.to_string()))?;
    let b = square_bounds(
        map.nodes()
            .iter()
            .map(|n| (n.x, n.y))
            .chain(truth.iter().flatten().copied()),
        5.0,
    );
    let root = BitMapBackend::new(out, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let mut names: Vec<&str> = records.iter().map(|r| r.session.as_str()).collect();
    names.dedup();
    let fine = fine_name(records);
    let (area, b) = titled_metric_area(
        &root,
        &format!("Trajectories: MCL estimates (dots) and {fine} (crosses)"),
        b,
    )
    .map_err(|x| e(x.to_string()))?;
    let mut c = metric_chart(&area, b).map_err(|x| e(x.to_string()))?;
    let node = RGBColor(200, 200, 200);
    c.draw_series(
        map.nodes()
            .iter()
            .map(|n| Circle::new((n.x, n.y), 1, node.filled())),
    )
    .map_err(|x| e(x.to_string()))?
    .label("map nodes")
    .legend(move |(x, y)| Circle::new((x, y), 3, node.filled()));
    let gt = RGBColor(60, 60, 60);
    for (k, t) in truth.iter().enumerate() {
        let s = c
            .draw_series(std::iter::once(PathElement::new(
                t.clone(),
                gt.stroke_width(2),
            )))
            .map_err(|x| e(x.to_string()))?;
        if k == 0 {
            s.label("ground truth").legend(move |(x, y)| {
                PathElement::new(vec![(x - 8, y), (x + 8, y)], gt.stroke_width(2))
            });
        }
    }
    for (k, name) in names.iter().enumerate() {
        let col = PALETTE[k % PALETTE.len()];
        let rs = || {
            records
                .iter()
                .filter(move |r| r.session == *name && r.leads())
        };
        c.draw_series(rs().map(|r| Circle::new((r.coarse.x, r.coarse.y), 3, col.filled())))
            .map_err(|x| e(x.to_string()))?
            .label(format!("{name}: MCL"))
            .legend(move |(x, y)| Circle::new((x, y), 4, col.filled()));
        c.draw_series(
            rs().filter_map(|r| r.fine)
                .map(|f| Cross::new((f.x, f.y), 4, col.stroke_width(2))),
        )
        .map_err(|x| e(x.to_string()))?
        .label(format!("{name}: {fine}"))
        .legend(move |(x, y)| Cross::new((x, y), 5, col.stroke_width(2)));
    }
    draw_legend(&mut c, SeriesLabelPosition::UpperRight).map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))
}

/// Empirical CDF points (sorted value, cumulative share).
pub fn cdf(values: impl IntoIterator<Item = f64>) -> Vec<(f64, f64)> {
    let mut v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    v.into_iter()
        .enumerate()
        .map(|(i, x)| (x, (i + 1) as f64 / n))
        .collect()
}

/// Right end of the CDF's x axis, metres: larger errors are drawn at this edge.
pub const CDF_MAX_M: f64 = 20.0;

/// The series of the error CDF: `(legend label, position errors)`: MCL's coarse estimate, then each fine method's
/// output pose (fine when accepted, else coarse), or the records' fine poses when no method list is recorded.
pub fn cdf_series(records: &[UpdateRecord]) -> Vec<(String, Vec<f64>)> {
    let mut out = vec![(
        "MCL (coarse)".to_string(),
        records
            .iter()
            .filter(|r| r.leads())
            .map(|r| r.coarse.error_m)
            .collect::<Vec<_>>(),
    )];
    let methods: Vec<String> = records
        .iter()
        .find(|r| r.leads())
        .map(|r| r.fine_methods.iter().map(|f| f.method.clone()).collect())
        .unwrap_or_default();
    if methods.is_empty() {
        let fine: Vec<f64> = records
            .iter()
            .filter(|r| r.leads())
            .filter_map(|r| r.fine.map(|f| f.error_m))
            .collect();
        if !fine.is_empty() {
            out.push(("fine".into(), fine));
        }
    }
    for m in methods {
        let v: Vec<f64> = records
            .iter()
            .filter_map(|r| r.fine_methods.iter().find(|f| f.method == m))
            .map(|f| f.output.error_m)
            .collect();
        out.push((format!("{} output", paper_name(&m)), v));
    }
    out
}

/// The position-error CDF of MCL and of each fine method's output, x in [0, 20] m.
pub fn plot_error_cdf(out: &Path, records: &[UpdateRecord]) -> Result<(), EvalError> {
    let e = perr(out);
    fonts().map_err(|x| e(x.to_string()))?;
    let root = BitMapBackend::new(out, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let mut c = ChartBuilder::on(&root)
        .caption(
            format!("Position error CDF over {} updates", records.len()),
            title_style(),
        )
        .margin(crate::plot::MARGIN_PX)
        .x_label_area_size(crate::plot::X_LABEL_AREA_PX)
        .y_label_area_size(crate::plot::Y_LABEL_AREA_PX)
        .build_cartesian_2d(0.0..CDF_MAX_M, 0.0..1.0f64)
        .map_err(|x| e(x.to_string()))?;
    c.configure_mesh()
        .x_desc(format!(
            "position error (m; errors over {CDF_MAX_M:.0} m at the right edge)"
        ))
        .y_desc("share of updates")
        .axis_desc_style(axis_style())
        .label_style(label_style())
        .bold_line_style(RGBColor(225, 225, 225))
        .light_line_style(RGBColor(245, 245, 245))
        .draw()
        .map_err(|x| e(x.to_string()))?;
    for (k, (label, errs)) in cdf_series(records).into_iter().enumerate() {
        let col = PALETTE[k % PALETTE.len()];
        let pts = cdf(errs);
        let mut stair = vec![(0.0, 0.0)];
        for &(x, y) in &pts {
            let last = stair.last().map_or(0.0, |p| p.1);
            stair.push((x.min(CDF_MAX_M), last));
            stair.push((x.min(CDF_MAX_M), y));
        }
        stair.push((CDF_MAX_M, stair.last().map_or(0.0, |p| p.1)));
        let label = if pts.is_empty() {
            format!("{label}: no updates")
        } else {
            label
        };
        c.draw_series(std::iter::once(PathElement::new(
            stair,
            col.stroke_width(3),
        )))
        .map_err(|x| e(x.to_string()))?
        .label(label)
        .legend(move |(x, y)| {
            PathElement::new(vec![(x - 10, y), (x + 10, y)], col.stroke_width(3))
        });
    }
    draw_legend(&mut c, SeriesLabelPosition::LowerRight).map_err(|x| e(x.to_string()))?;
    root.present().map_err(|x| e(x.to_string()))
}

/// Particle snapshots side by side, one panel per snapshot, over the map's extent.
pub fn plot_snapshots(out: &Path, map: &Map, snaps: &[Snapshot]) -> Result<(), EvalError> {
    let e = perr(out);
    if snaps.is_empty() {
        return Ok(());
    }
    fonts().map_err(|x| e(x.to_string()))?;
    let b = square_bounds(map.nodes().iter().map(|n| (n.x, n.y)), 5.0);
    let root = BitMapBackend::new(
        out,
        (560 * snaps.len() as u32, 620 + crate::plot::LEGEND_ROW_PX),
    )
    .into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let root = crate::plot::titled(
        &root,
        "Particles after the first updates (darker = heavier)",
    )
    .map_err(|x| e(x.to_string()))?;
    let node = RGBColor(215, 215, 215);
    // One legend for every panel, in a row under the title (in a panel it would cover particles).
    use crate::plot::Mark;
    let entries = [
        (Mark::Dot(RGBColor(150, 150, 150)), "map nodes".to_string()),
        (
            Mark::Dot(RGBColor(40, 40, 255)),
            "particles (darker = heavier)".to_string(),
        ),
        (Mark::Ring(GREEN), "ground truth".to_string()),
        (Mark::Cross(RED), "estimate".to_string()),
    ];
    let root = crate::plot::legend_row(&root, 90, &entries).map_err(|x| e(x.to_string()))?;
    for (panel, s) in root.split_evenly((1, snaps.len())).iter().zip(snaps) {
        let (area, b) = titled_metric_area(
            panel,
            &format!("iteration {}: {} particles", s.iteration, s.particles.len()),
            b,
        )
        .map_err(|x| e(x.to_string()))?;
        let mut c = metric_chart(&area, b).map_err(|x| e(x.to_string()))?;
        c.draw_series(
            map.nodes()
                .iter()
                .map(|n| Circle::new((n.x, n.y), 1, node.filled())),
        )
        .map_err(|x| e(x.to_string()))?;
        let wmax = s
            .particles
            .iter()
            .map(|p| p.2)
            .fold(f64::MIN_POSITIVE, f64::max);
        c.draw_series(s.particles.iter().map(|&(x, y, w)| {
            let shade = (200.0 * (1.0 - (w / wmax).sqrt())) as u8;
            Circle::new((x, y), 2, RGBColor(shade, shade, 255).filled())
        }))
        .map_err(|x| e(x.to_string()))?;
        c.draw_series(std::iter::once(Circle::new(
            s.truth,
            7,
            GREEN.stroke_width(3),
        )))
        .map_err(|x| e(x.to_string()))?;
        c.draw_series(
            s.estimate
                .map(|est| Cross::new(est, 7, RED.stroke_width(3))),
        )
        .map_err(|x| e(x.to_string()))?;
    }
    root.present().map_err(|x| e(x.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::tests::record;

    /// Dark pixels (luminance below 128) of `png` inside the rows `rows` and columns `cols`.
    fn dark_pixels(png: &Path, rows: std::ops::Range<u32>, cols: std::ops::Range<u32>) -> usize {
        let img = image::open(png).unwrap().to_luma8();
        rows.flat_map(|y| cols.clone().map(move |x| (x, y)))
            .filter(|&(x, y)| x < img.width() && y < img.height() && img.get_pixel(x, y)[0] < 128)
            .count()
    }

    #[test]
    fn the_error_cdf_has_a_title_axis_labels_and_a_legend() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("error_cdf.png");
        let rs: Vec<UpdateRecord> = (0..40)
            .map(|i| record("2025-06-15", 0.1 * f64::from(i), 1.0, None))
            .collect();
        plot_error_cdf(&png, &rs).unwrap();
        // The title is centred in the top 40 rows: a blank band there means no font backend.
        let title = dark_pixels(&png, 0..40, 250..650);
        assert!(title > 300, "{title} dark pixels in the title band");
        // The y-axis description ("share of updates") lies in the leftmost 30 columns.
        let y_desc = dark_pixels(&png, 150..450, 0..30);
        assert!(
            y_desc > 100,
            "{y_desc} dark pixels where the y-axis description goes"
        );
        // The x-axis description lies in the bottom 25 rows.
        let x_desc = dark_pixels(&png, 575..600, 150..750);
        assert!(
            x_desc > 200,
            "{x_desc} dark pixels where the x-axis description goes"
        );
        // An empty series still appears in the legend.
        assert_eq!(cdf_series(&rs).len(), 1);
    }

    #[test]
    fn a_blank_image_has_no_dark_pixels() {
        // The counter itself: a white PNG of the same size counts none.
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("blank.png");
        let root = BitMapBackend::new(&png, (900, 600)).into_drawing_area();
        root.fill(&WHITE).unwrap();
        root.present().unwrap();
        drop(root);
        assert_eq!(dark_pixels(&png, 0..40, 250..650), 0);
    }
}
