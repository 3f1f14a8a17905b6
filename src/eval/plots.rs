//! Report plots (PNG, bitmap backend, no text since the build has no fonts): trajectories (ground truth as a grey
//! line, coarse estimates as dots coloured by drive, fine as crosses), the error CDF (coarse in blue, fine in
//! orange; x up to 20 m, grid every metre) and particle snapshots (the paper's Fig. 4: one panel per iteration,
//! particles darker with weight, ground truth green, estimate red).

use super::{EvalError, Snapshot, UpdateRecord};
use crate::map::Map;
use crate::map::plot::{PALETTE, grid_lines, square_bounds};
use plotters::prelude::*;
use std::path::Path;

fn perr(path: &Path) -> impl Fn(String) -> EvalError + '_ {
    move |reason| EvalError::Write {
        path: path.to_path_buf(),
        reason,
    }
}

/// Trajectories of every drive: map nodes light grey, ground truth dark grey, coarse estimates coloured by drive.
pub fn plot_trajectories(
    out: &Path,
    map: &Map,
    truth: &[Vec<(f64, f64)>],
    records: &[UpdateRecord],
) -> Result<(), EvalError> {
    let e = perr(out);
    let b = square_bounds(
        map.nodes()
            .iter()
            .map(|n| (n.x, n.y))
            .chain(truth.iter().flatten().copied()),
        5.0,
    );
    let root = BitMapBackend::new(out, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let mut c = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(b.0..b.1, b.2..b.3)
        .map_err(|x| e(x.to_string()))?;
    c.draw_series(
        grid_lines(b, 10.0)
            .into_iter()
            .map(|l| PathElement::new(l.to_vec(), RGBColor(235, 235, 235))),
    )
    .map_err(|x| e(x.to_string()))?;
    c.draw_series(
        map.nodes()
            .iter()
            .map(|n| Circle::new((n.x, n.y), 1, RGBColor(200, 200, 200).filled())),
    )
    .map_err(|x| e(x.to_string()))?;
    for t in truth {
        c.draw_series(std::iter::once(PathElement::new(
            t.clone(),
            RGBColor(60, 60, 60).stroke_width(2),
        )))
        .map_err(|x| e(x.to_string()))?;
    }
    let mut names: Vec<&str> = records.iter().map(|r| r.session.as_str()).collect();
    names.dedup();
    for r in records {
        let k = names.iter().position(|n| *n == r.session).unwrap_or(0);
        let col = PALETTE[k % PALETTE.len()];
        c.draw_series(std::iter::once(Circle::new(
            (r.coarse.x, r.coarse.y),
            3,
            col.filled(),
        )))
        .map_err(|x| e(x.to_string()))?;
        if let Some(f) = r.fine {
            c.draw_series(std::iter::once(Cross::new(
                (f.x, f.y),
                4,
                col.stroke_width(2),
            )))
            .map_err(|x| e(x.to_string()))?;
        }
    }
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

/// The position-error CDF of the coarse (blue) and fine (orange) estimates, x in [0, 20] m.
pub fn plot_error_cdf(out: &Path, records: &[UpdateRecord]) -> Result<(), EvalError> {
    let e = perr(out);
    let root = BitMapBackend::new(out, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    let mut c = ChartBuilder::on(&root)
        .margin(15)
        .build_cartesian_2d(0.0..20.0f64, 0.0..1.0f64)
        .map_err(|x| e(x.to_string()))?;
    let mut grid: Vec<[(f64, f64); 2]> = (0..=20)
        .map(|i| [(i as f64, 0.0), (i as f64, 1.0)])
        .collect();
    grid.extend((0..=10).map(|i| [(0.0, i as f64 / 10.0), (20.0, i as f64 / 10.0)]));
    c.draw_series(
        grid.into_iter()
            .map(|l| PathElement::new(l.to_vec(), RGBColor(230, 230, 230))),
    )
    .map_err(|x| e(x.to_string()))?;
    let series = [
        (cdf(records.iter().map(|r| r.coarse.error_m)), PALETTE[0]),
        (
            cdf(records.iter().filter_map(|r| r.fine.map(|f| f.error_m))),
            PALETTE[1],
        ),
    ];
    for (pts, col) in series {
        if pts.is_empty() {
            continue;
        }
        let mut stair = vec![(0.0, 0.0)];
        for &(x, y) in &pts {
            let last = stair.last().map_or(0.0, |p| p.1);
            stair.push((x.min(20.0), last));
            stair.push((x.min(20.0), y));
        }
        stair.push((20.0, stair.last().map_or(0.0, |p| p.1)));
        c.draw_series(std::iter::once(PathElement::new(
            stair,
            col.stroke_width(3),
        )))
        .map_err(|x| e(x.to_string()))?;
    }
    root.present().map_err(|x| e(x.to_string()))
}

/// Particle snapshots side by side, one panel per snapshot, over the map's extent.
pub fn plot_snapshots(out: &Path, map: &Map, snaps: &[Snapshot]) -> Result<(), EvalError> {
    let e = perr(out);
    if snaps.is_empty() {
        return Ok(());
    }
    let b = square_bounds(map.nodes().iter().map(|n| (n.x, n.y)), 5.0);
    let root = BitMapBackend::new(out, (500 * snaps.len() as u32, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(x.to_string()))?;
    for (panel, s) in root.split_evenly((1, snaps.len())).iter().zip(snaps) {
        let mut c = ChartBuilder::on(panel)
            .margin(8)
            .build_cartesian_2d(b.0..b.1, b.2..b.3)
            .map_err(|x| e(x.to_string()))?;
        c.draw_series(
            map.nodes()
                .iter()
                .map(|n| Circle::new((n.x, n.y), 1, RGBColor(215, 215, 215).filled())),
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
        if let Some(est) = s.estimate {
            c.draw_series(std::iter::once(Cross::new(est, 7, RED.stroke_width(3))))
                .map_err(|x| e(x.to_string()))?;
        }
    }
    root.present().map_err(|x| e(x.to_string()))
}
