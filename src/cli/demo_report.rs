//! The demo's report: per-robot figures from the replay clients' `results.csv` (the poses the daemon published),
//! the offline comparison tables of `mcl-dlf eval`, `report.md`, `summary.json` and plots. Reading and
//! formatting only.

use anyhow::{Context, Result};
use mcl_dlf::eval::stats::ErrorStats;
use plotters::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One robot's run.
#[derive(Debug, Clone)]
pub struct RobotRun {
    /// Robot id.
    pub id: String,
    /// Query drive.
    pub session: String,
    /// Whether the robot was kidnapped mid-drive.
    pub kidnapped: bool,
    /// The replay client's report folder.
    pub dir: PathBuf,
}

/// One published fix as the replay client recorded it.
#[derive(Debug, Clone)]
pub struct FixRow {
    /// Status name.
    pub status: String,
    /// `fine` or `coarse`.
    pub source: String,
    /// Estimate (x, y).
    pub xy: [f64; 2],
    /// Ground truth (x, y).
    pub gt: [f64; 2],
    /// Planar position error, m.
    pub error_m: f64,
    /// Yaw error, deg.
    pub error_yaw_deg: f64,
    /// Ground-truth travel since the start of the stream, m.
    pub travel_m: f64,
    /// After the kidnapping.
    pub kidnapped: bool,
}

/// Reads a replay client's `results.csv` by column name.
pub fn read_fixes(path: &Path) -> Result<Vec<FixRow>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column {name}", path.display()))
    };
    let (st, so, x, y, gx, gy, e, ey, tr, kd) = (
        col("status")?,
        col("source")?,
        col("x")?,
        col("y")?,
        col("gt_x")?,
        col("gt_y")?,
        col("error_m")?,
        col("error_yaw_deg")?,
        col("travel_m")?,
        col("kidnapped")?,
    );
    let mut out = Vec::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| -> Result<f64> {
            f.get(i)
                .and_then(|v| v.parse().ok())
                .with_context(|| format!("{} line {}: bad column {i}", path.display(), n + 2))
        };
        out.push(FixRow {
            status: f.get(st).unwrap_or(&"").to_string(),
            source: f.get(so).unwrap_or(&"").to_string(),
            xy: [num(x)?, num(y)?],
            gt: [num(gx)?, num(gy)?],
            error_m: num(e)?,
            error_yaw_deg: num(ey)?,
            travel_m: num(tr)?,
            kidnapped: f.get(kd).is_some_and(|v| *v == "1" || *v == "true"),
        });
    }
    Ok(out)
}

/// Per-robot figures.
#[derive(Debug, Clone, Serialize)]
pub struct RobotSummary {
    /// Robot id.
    pub robot: String,
    /// Query drive.
    pub session: String,
    /// Fixes received.
    pub fixes: usize,
    /// Share of fixes refined by the fine stage.
    pub fine_share: f64,
    /// Position error over every fix (m).
    pub position: ErrorStats,
    /// Yaw error over every fix (deg).
    pub yaw: ErrorStats,
    /// Position error over the fixes reported `tracking` (m).
    pub position_tracking: ErrorStats,
    /// Share of fixes reported `tracking`.
    pub tracking_share: f64,
    /// Ground-truth travel until the first `tracking` fix within 3 m of the truth, m.
    pub first_fix_travel_m: Option<f64>,
    /// Kidnapped robots: travel after the kidnapping until `tracking` within 3 m of the truth again, m.
    pub kidnap_recovery_m: Option<f64>,
    /// Kidnapped robots: whether the daemon reported `lost` after the kidnapping.
    pub kidnap_detected: Option<bool>,
}

/// A fix counts as localized when tracking and within this distance of the truth, metres.
pub const LOCALIZED_M: f64 = 3.0;

/// Figures of one robot's fixes.
pub fn summarize_robot(r: &RobotRun, fixes: &[FixRow]) -> RobotSummary {
    let n = fixes.len().max(1) as f64;
    let localized = |f: &FixRow| f.status == "tracking" && f.error_m <= LOCALIZED_M;
    let first_fix_travel_m = fixes.iter().find(|f| localized(f)).map(|f| f.travel_m);
    let (kidnap_recovery_m, kidnap_detected) = if r.kidnapped {
        let after: Vec<&FixRow> = fixes.iter().filter(|f| f.kidnapped).collect();
        let start = after.first().map_or(0.0, |f| f.travel_m);
        // Recovery: the first localized fix after which the robot stays localized for five fixes.
        let rec = (0..after.len()).find(|&i| {
            after[i..].iter().take(5).all(|f| localized(f)) && after.len() - i >= 5.min(after.len())
        });
        (
            rec.map(|i| after[i].travel_m - start),
            Some(after.iter().any(|f| f.status == "lost")),
        )
    } else {
        (None, None)
    };
    RobotSummary {
        robot: r.id.clone(),
        session: r.session.clone(),
        fixes: fixes.len(),
        fine_share: fixes.iter().filter(|f| f.source == "fine").count() as f64 / n,
        position: ErrorStats::of(fixes.iter().map(|f| f.error_m)),
        yaw: ErrorStats::of(fixes.iter().map(|f| f.error_yaw_deg)),
        position_tracking: ErrorStats::of(
            fixes
                .iter()
                .filter(|f| f.status == "tracking")
                .map(|f| f.error_m),
        ),
        tracking_share: fixes.iter().filter(|f| f.status == "tracking").count() as f64 / n,
        first_fix_travel_m,
        kidnap_recovery_m,
        kidnap_detected,
    }
}

fn fmt_stats(s: &ErrorStats) -> String {
    if s.count == 0 {
        "–".into()
    } else {
        format!("{:.2} / {:.2}", s.median, s.mean)
    }
}

fn opt_m(v: Option<f64>) -> String {
    v.map_or("never".into(), |v| format!("{v:.1} m"))
}

/// The per-robot table (markdown).
pub fn robots_table(rs: &[RobotSummary], fine: &str) -> String {
    let mut t = format!(
        "| Robot | Drive | Fixes | Fine share | MCL-{} position m (median / mean) | yaw deg | tracking | \
         position while tracking m | first fix after | kidnap recovery |\n|---|---|---:|---:|---|---|---:|---|---|---|\n",
        fine.to_uppercase()
    );
    for r in rs {
        t += &format!(
            "| {} | {} | {} | {:.0} % | {} | {} | {:.0} % | {} | {} | {} |\n",
            r.robot,
            r.session,
            r.fixes,
            100.0 * r.fine_share,
            fmt_stats(&r.position),
            fmt_stats(&r.yaw),
            100.0 * r.tracking_share,
            fmt_stats(&r.position_tracking),
            opt_m(r.first_fix_travel_m),
            match (r.kidnap_recovery_m, r.kidnap_detected) {
                (None, None) => "–".to_string(),
                (rec, det) => format!(
                    "{} (lost reported: {})",
                    opt_m(rec),
                    if det == Some(true) { "yes" } else { "no" }
                ),
            }
        );
    }
    t
}

/// Trajectories of every robot over the map's nodes (PNG).
pub fn plot_robots(
    out: &Path,
    map_xy: &[[f64; 2]],
    robots: &[(String, Vec<FixRow>)],
) -> Result<()> {
    let pts = map_xy
        .iter()
        .copied()
        .chain(robots.iter().flat_map(|(_, f)| f.iter().map(|r| r.gt)));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for [x, y] in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return Ok(());
    }
    let root = BitMapBackend::new(out, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let pad = 5.0;
    let mut chart = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(x0 - pad..x1 + pad, y0 - pad..y1 + pad)?;
    chart.draw_series(
        map_xy
            .iter()
            .map(|p| Circle::new((p[0], p[1]), 1, RGBColor(190, 190, 190).filled())),
    )?;
    let colours = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
    ];
    for (k, (_, fixes)) in robots.iter().enumerate() {
        let c = colours[k % colours.len()];
        chart.draw_series(LineSeries::new(
            fixes.iter().map(|f| (f.gt[0], f.gt[1])),
            BLACK.stroke_width(1),
        ))?;
        chart.draw_series(
            fixes
                .iter()
                .map(|f| Circle::new((f.xy[0], f.xy[1]), 2, c.filled())),
        )?;
    }
    root.present()?;
    Ok(())
}

/// Position error against travelled distance for every robot (PNG).
pub fn plot_error_over_distance(out: &Path, robots: &[(String, Vec<FixRow>)]) -> Result<()> {
    let max_t = robots
        .iter()
        .flat_map(|(_, f)| f.iter().map(|r| r.travel_m))
        .fold(1.0f64, f64::max);
    let root = BitMapBackend::new(out, (1200, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    // No axis labels: the bitmap backend is built without font support.
    let mut chart = ChartBuilder::on(&root)
        .margin(10)
        .build_cartesian_2d(0.0..max_t, (0.01f64..100.0).log_scale())?;
    let colours = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
    ];
    for (k, (_, fixes)) in robots.iter().enumerate() {
        let c = colours[k % colours.len()];
        chart.draw_series(LineSeries::new(
            fixes
                .iter()
                .map(|f| (f.travel_m, f.error_m.clamp(0.01, 100.0))),
            c.stroke_width(1),
        ))?;
    }
    root.present()?;
    Ok(())
}

/// Writes `report.md`, `summary.json` and the plots; returns the markdown.
#[allow(clippy::too_many_arguments)]
pub fn write(
    out: &Path,
    map_path: &Path,
    robots: &[RobotRun],
    fine: &str,
    offline_dir: Option<&Path>,
    robots_s: f64,
    total_s: f64,
    notes: &str,
) -> Result<String> {
    let map = mcl_dlf::map::Map::open(map_path)?;
    let map_xy: Vec<[f64; 2]> = map.nodes().iter().map(|n| [n.x, n.y]).collect();
    let mut summaries = Vec::new();
    let mut all = Vec::new();
    for r in robots {
        let fixes = read_fixes(&r.dir.join("results.csv"))?;
        summaries.push(summarize_robot(r, &fixes));
        all.push((r.id.clone(), fixes));
    }
    plot_robots(&out.join("trajectories.png"), &map_xy, &all)?;
    plot_error_over_distance(&out.join("error_over_distance.png"), &all)?;
    let overall_pos = ErrorStats::of(all.iter().flat_map(|(_, f)| f.iter().map(|r| r.error_m)));
    let overall_yaw = ErrorStats::of(
        all.iter()
            .flat_map(|(_, f)| f.iter().map(|r| r.error_yaw_deg)),
    );
    let mut md = String::from("# mcl-dlf demo report\n\n");
    md += notes;
    md += "\n\n## Online: the daemon over iceoryx2, one replay client per robot\n\n";
    md += &robots_table(&summaries, fine);
    md += &format!(
        "\nOverall MCL-{}: position {} m, yaw {} deg (median / mean over {} fixes). Robots streamed in {:.0} s.\n",
        fine.to_uppercase(),
        fmt_stats(&overall_pos),
        fmt_stats(&overall_yaw),
        overall_pos.count,
        robots_s
    );
    md +=
        "\n![trajectories](trajectories.png)\n\n![error over distance](error_over_distance.png)\n";
    let mut summary = serde_json::json!({});
    if let Some(dir) = offline_dir {
        let tables = std::fs::read_to_string(dir.join("tables.md")).unwrap_or_default();
        md += "\n## Offline: `mcl-dlf eval` on the same drives (no kidnapping), every fine pipeline\n\n";
        md += &tables;
        if let Ok(text) = std::fs::read_to_string(dir.join("summary.json")) {
            summary = serde_json::from_str(&text).unwrap_or(summary);
        }
    }
    md += &format!("\nTotal demo time {total_s:.0} s.\n");
    if let Some(obj) = summary.as_object_mut() {
        obj.insert("robots".into(), serde_json::to_value(&summaries)?);
        obj.insert(
            "online_overall".into(),
            serde_json::json!({"fine": fine, "position_m": overall_pos, "yaw_deg": overall_yaw}),
        );
        obj.insert(
            "kidnap_recovery_m".into(),
            serde_json::to_value(summaries.iter().find_map(|s| s.kidnap_recovery_m))?,
        );
        obj.insert("demo_seconds".into(), serde_json::json!(total_s));
    }
    std::fs::write(out.join("report.md"), &md)?;
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(md)
}
