//! The demo's report: per-robot figures from the replay clients' `results.csv` (the poses the daemon published),
//! the checks that fail the demo ([`failures`]), the offline comparison tables of `mcl-dlf eval`, `report.md`
//! (one document, one H1, every plot embedded with its caption), `summary.json` and plots. Reading and
//! formatting only.

use anyhow::{Context, Result};
use mcl_dlf::eval::stats::ErrorStats;
use mcl_dlf::plot::{
    LEGEND_ROW_PX, Mark, PALETTE, axis_style, draw_legend, fonts, label_style, legend_row,
    metric_chart, square_bounds, titled_metric_area,
};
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
    /// Scans the replay client streamed (from its last progress line; 0 when unknown).
    pub scans: usize,
    /// The drive's ground truth (x, y), metres: drawn even when the robot got no fix.
    pub truth: Vec<[f64; 2]>,
}

/// The files a demo run used and wrote, listed in the report.
#[derive(Debug, Clone)]
pub struct DemoFiles {
    /// The simulated world (NCLT layout).
    pub world: PathBuf,
    /// The map file.
    pub map: PathBuf,
    /// The MinkUNeXt weights (deep local features).
    pub weights: PathBuf,
    /// The daemon's configuration.
    pub config: PathBuf,
    /// The logs folder (daemon, replay clients, eval).
    pub logs: PathBuf,
    /// The offline evaluation's folder, when it ran.
    pub offline: Option<PathBuf>,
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
    /// Scans streamed by the replay client.
    pub scans: usize,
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
    /// Kidnapped robots: whether the daemon withdrew its `tracking` claim after the kidnapping and before it
    /// recovered (it reported `lost`, `converging` or `unconfirmed`), rather than tracking the wrong place.
    pub kidnap_detected: Option<bool>,
    /// Kidnapped robots: whether one of those statuses was `lost`.
    pub kidnap_lost_reported: Option<bool>,
    /// Kidnapped robots: fixes after the kidnapping reported `tracking` more than [`LOCALIZED_M`] from the truth
    /// (the daemon had not yet noticed).
    pub kidnap_wrong_tracking: Option<usize>,
}

/// A fix counts as localized when tracking and within this distance of the truth, metres.
pub const LOCALIZED_M: f64 = 3.0;

/// Figures of one robot's fixes.
pub fn summarize_robot(r: &RobotRun, fixes: &[FixRow]) -> RobotSummary {
    let n = fixes.len().max(1) as f64;
    let localized = |f: &FixRow| f.status == "tracking" && f.error_m <= LOCALIZED_M;
    let first_fix_travel_m = fixes.iter().find(|f| localized(f)).map(|f| f.travel_m);
    let kidnap = r.kidnapped.then(|| kidnap_figures(fixes, localized));
    let (kidnap_recovery_m, kidnap_detected, kidnap_lost_reported, kidnap_wrong_tracking) =
        match kidnap {
            Some(k) => (
                k.recovery_m,
                Some(k.detected),
                Some(k.lost_reported),
                Some(k.wrong_tracking),
            ),
            None => (None, None, None, None),
        };
    RobotSummary {
        robot: r.id.clone(),
        session: r.session.clone(),
        scans: r.scans,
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
        kidnap_lost_reported,
        kidnap_wrong_tracking,
    }
}

/// What happened after a kidnapping.
struct KidnapFigures {
    recovery_m: Option<f64>,
    detected: bool,
    lost_reported: bool,
    wrong_tracking: usize,
}

fn kidnap_figures(fixes: &[FixRow], localized: impl Fn(&FixRow) -> bool) -> KidnapFigures {
    let after: Vec<&FixRow> = fixes.iter().filter(|f| f.kidnapped).collect();
    let start = after.first().map_or(0.0, |f| f.travel_m);
    // Recovery: the first localized fix after which the robot stays localized for five fixes.
    let rec = (0..after.len()).find(|&i| {
        after[i..].iter().take(5).all(|f| localized(f)) && after.len() - i >= 5.min(after.len())
    });
    let before_recovery = &after[..rec.unwrap_or(after.len())];
    KidnapFigures {
        recovery_m: rec.map(|i| after[i].travel_m - start),
        detected: before_recovery.iter().any(|f| f.status != "tracking"),
        lost_reported: before_recovery.iter().any(|f| f.status == "lost"),
        wrong_tracking: after
            .iter()
            .filter(|f| f.status == "tracking" && f.error_m > LOCALIZED_M)
            .count(),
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
        "| Robot | Drive | Scans streamed | Fixes | Fine share | MCL-{} position m (median / mean) | yaw deg | \
         tracking | position while tracking m | first fix after | kidnap recovery |\n\
         |---|---|---:|---:|---:|---|---|---:|---|---|---|\n",
        fine.to_uppercase()
    );
    for r in rs {
        t += &format!(
            "| {} | {} | {} | {} | {:.0} % | {} | {} | {:.0} % | {} | {} | {} |\n",
            r.robot,
            r.session,
            r.scans,
            r.fixes,
            100.0 * r.fine_share,
            fmt_stats(&r.position),
            fmt_stats(&r.yaw),
            100.0 * r.tracking_share,
            fmt_stats(&r.position_tracking),
            opt_m(r.first_fix_travel_m),
            match (
                r.kidnap_detected,
                r.kidnap_lost_reported,
                r.kidnap_wrong_tracking
            ) {
                (Some(det), Some(lost), Some(wrong)) => format!(
                    "{} ({}; {wrong} wrong `tracking` fixes)",
                    opt_m(r.kidnap_recovery_m),
                    match (det, lost) {
                        (_, true) => "lost reported",
                        (true, false) => "noticed, not reported lost",
                        (false, _) => "not noticed",
                    }
                ),
                _ => "–".to_string(),
            }
        );
    }
    t
}

/// The online median position error above which the demo fails, metres (measured: 0.01 m on the demo world,
/// 0.03 m on the tiny one).
pub const ONLINE_MEDIAN_BOUND_M: f64 = 0.5;

/// Why the demo failed, one reason per robot that did not localize: no fixes at all, never `tracking`, or a
/// median position error over [`ONLINE_MEDIAN_BOUND_M`]. Empty when every robot localized.
pub fn failures(rs: &[RobotSummary]) -> Vec<String> {
    let mut out = Vec::new();
    for r in rs {
        if r.fixes == 0 {
            out.push(format!(
                "robot {} ({}) got no fixes for its {} scans: the daemon published no pose update for it \
                 (starved or not registered; see the daemon's log)",
                r.robot, r.session, r.scans
            ));
        } else if r.tracking_share == 0.0 {
            out.push(format!(
                "robot {} ({}) never reported tracking in {} fixes",
                r.robot, r.session, r.fixes
            ));
        } else if r.position.median.is_nan() || r.position.median > ONLINE_MEDIAN_BOUND_M {
            out.push(format!(
                "robot {} ({}): online median position error {:.2} m is over the {ONLINE_MEDIAN_BOUND_M} m bound",
                r.robot, r.session, r.position.median
            ));
        }
    }
    out
}

/// Colour of a robot's series.
fn robot_colour(k: usize) -> RGBColor {
    [PALETTE[0], PALETTE[3], PALETTE[2], PALETTE[4]][k % 4]
}

/// The legend label of a robot's fixes in the trajectory plot (a robot with no fixes says so).
pub fn fixes_label(id: &str, fixes: usize) -> String {
    if fixes == 0 {
        format!("{id}: no fixes")
    } else {
        format!("{id}: {fixes} fixes")
    }
}

/// Trajectories of every robot over the map's nodes (PNG): ground truth as a line, fixes as dots, a legend entry
/// per robot ("no fixes" for a robot that got none).
pub fn plot_robots(
    out: &Path,
    map_xy: &[[f64; 2]],
    robots: &[(&RobotRun, &[FixRow])],
) -> Result<()> {
    fonts()?;
    let truth = |r: &RobotRun, f: &[FixRow]| -> Vec<(f64, f64)> {
        if r.truth.is_empty() {
            f.iter().map(|x| (x.gt[0], x.gt[1])).collect()
        } else {
            r.truth.iter().map(|p| (p[0], p[1])).collect()
        }
    };
    let b = square_bounds(
        map_xy
            .iter()
            .map(|p| (p[0], p[1]))
            .chain(robots.iter().flat_map(|(r, f)| truth(r, f))),
        5.0,
    );
    let root = BitMapBackend::new(out, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let (area, b) = titled_metric_area(&root, "Online: the daemon's fixes over the map", b)?;
    let mut chart = metric_chart(&area, b)?;
    let node = RGBColor(190, 190, 190);
    chart
        .draw_series(
            map_xy
                .iter()
                .map(|p| Circle::new((p[0], p[1]), 1, node.filled())),
        )?
        .label(format!("map nodes ({})", map_xy.len()))
        .legend(move |(x, y)| Circle::new((x, y), 3, node.filled()));
    for (k, (r, fixes)) in robots.iter().enumerate() {
        let c = robot_colour(k);
        let gt = c.mix(0.35);
        chart
            .draw_series(LineSeries::new(truth(r, fixes), gt.stroke_width(3)))?
            .label(format!("{}: ground truth ({})", r.id, r.session))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x - 8, y), (x + 8, y)], gt.stroke_width(3))
            });
        chart
            .draw_series(
                fixes
                    .iter()
                    .map(|f| Circle::new((f.xy[0], f.xy[1]), 2, c.filled())),
            )?
            .label(fixes_label(&r.id, fixes.len()))
            .legend(move |(x, y)| Circle::new((x, y), 4, c.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    root.present()?;
    Ok(())
}

/// Status colours of the error plot's band.
const STATUS_COLOURS: [(&str, RGBColor); 4] = [
    ("initializing", RGBColor(160, 160, 160)),
    ("converging", RGBColor(255, 170, 40)),
    ("tracking", RGBColor(60, 170, 60)),
    ("lost", RGBColor(214, 39, 40)),
];

fn status_colour(s: &str) -> RGBColor {
    STATUS_COLOURS
        .iter()
        .find(|(n, _)| *n == s)
        .map_or(RGBColor(230, 230, 230), |(_, c)| *c)
}

/// Upper end of the error axis: the decade above the largest error, at least 10 m (nothing is clipped).
pub fn error_axis_top(errors: impl Iterator<Item = f64>) -> f64 {
    let max = errors.filter(|e| e.is_finite()).fold(0.0f64, f64::max);
    10f64.powf(max.max(1.0).log10().floor() + 1.0).max(10.0)
}

/// Position error against travelled distance, one panel per robot (PNG), log scale, with the published status
/// as a colour band under each panel.
pub fn plot_error_over_distance(out: &Path, robots: &[(&RobotRun, &[FixRow])]) -> Result<()> {
    fonts()?;
    let max_t = robots
        .iter()
        .flat_map(|(_, f)| f.iter().map(|r| r.travel_m))
        .fold(1.0f64, f64::max);
    let top = error_axis_top(robots.iter().flat_map(|(_, f)| f.iter().map(|r| r.error_m)));
    let n = robots.len().max(1);
    let root =
        BitMapBackend::new(out, (1200, 60 + LEGEND_ROW_PX + 340 * n as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = mcl_dlf::plot::titled(
        &root,
        "Online position error over the distance driven, per robot",
    )?;
    // The legend as a row under the title: in a panel it would cover the errors.
    let mut entries: Vec<(Mark, String)> = robots
        .iter()
        .enumerate()
        .map(|(k, (r, _))| {
            (
                Mark::Line(robot_colour(k)),
                format!("{}: error of each fix", r.id),
            )
        })
        .collect();
    entries.extend(
        STATUS_COLOURS
            .iter()
            .map(|(name, col)| (Mark::Swatch(*col), format!("band: {name}"))),
    );
    let x0 = (mcl_dlf::plot::MARGIN_PX + mcl_dlf::plot::Y_LABEL_AREA_PX) as i32;
    let root = legend_row(&root, x0, &entries)?;
    for ((k, (r, fixes)), panel) in robots.iter().enumerate().zip(root.split_evenly((n, 1))) {
        let (main, band) = panel.split_vertically(panel.dim_in_pixel().1.saturating_sub(60));
        let c = robot_colour(k);
        let caption = if fixes.is_empty() {
            format!("{} ({}): no fixes", r.id, r.session)
        } else {
            format!("{} ({}): {} fixes", r.id, r.session, fixes.len())
        };
        let mut chart = ChartBuilder::on(&main)
            .caption(caption, axis_style())
            .margin(mcl_dlf::plot::MARGIN_PX)
            .x_label_area_size(0)
            .y_label_area_size(mcl_dlf::plot::Y_LABEL_AREA_PX)
            .build_cartesian_2d(0.0..max_t, (0.01f64..top).log_scale())?;
        chart
            .configure_mesh()
            .y_desc("position error (m)")
            .axis_desc_style(axis_style())
            .label_style(label_style())
            .bold_line_style(RGBColor(225, 225, 225))
            .light_line_style(RGBColor(245, 245, 245))
            .draw()?;
        chart.draw_series(LineSeries::new(
            fixes.iter().map(|f| (f.travel_m, f.error_m.max(0.01))),
            c.stroke_width(2),
        ))?;
        let mut strip = ChartBuilder::on(&band)
            .margin_left(mcl_dlf::plot::MARGIN_PX)
            .margin_right(mcl_dlf::plot::MARGIN_PX)
            .x_label_area_size(35)
            .y_label_area_size(mcl_dlf::plot::Y_LABEL_AREA_PX)
            .build_cartesian_2d(0.0..max_t, 0.0..1.0f64)?;
        strip
            .configure_mesh()
            .disable_y_mesh()
            .disable_y_axis()
            .disable_x_mesh()
            .x_desc("distance driven (m)")
            .axis_desc_style(label_style())
            .label_style(label_style())
            .draw()?;
        strip.draw_series(fixes.windows(2).map(|w| {
            Rectangle::new(
                [(w[0].travel_m, 0.0), (w[1].travel_m, 1.0)],
                status_colour(&w[0].status).filled(),
            )
        }))?;
    }
    root.present()?;
    Ok(())
}

/// Shifts every markdown heading of `md` down by `levels` (`## A` → `### A` for 1) and drops its first H1 line
/// (the embedded document's own title).
pub fn demote_headings(md: &str, levels: usize) -> String {
    let mut out = String::new();
    let mut dropped = false;
    for line in md.lines() {
        if !dropped && line.starts_with("# ") {
            dropped = true;
            continue;
        }
        if line.starts_with('#') {
            out.push_str(&"#".repeat(levels));
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

fn figure(md: &mut String, n: &mut usize, path: &str, alt: &str, caption: &str) {
    *n += 1;
    md.push_str(&format!("\n![{alt}]({path})\n\n*Figure {n}: {caption}*\n"));
}

/// What [`write`] produced: the report's path, the per-robot summaries and why the demo failed (empty: it did
/// not).
pub struct Written {
    /// `report.md`.
    pub report: PathBuf,
    /// Per-robot figures.
    pub robots: Vec<RobotSummary>,
    /// The overall online position error.
    pub overall: ErrorStats,
    /// [`failures`] of the robots.
    pub failures: Vec<String>,
}

/// Writes `report.md`, `summary.json` and the plots.
#[allow(clippy::too_many_arguments)]
pub fn write(
    out: &Path,
    files: &DemoFiles,
    robots: &[RobotRun],
    fine: &str,
    robots_s: f64,
    total_s: f64,
    notes: &str,
) -> Result<Written> {
    let map = mcl_dlf::map::Map::open(&files.map)?;
    let map_xy: Vec<[f64; 2]> = map.nodes().iter().map(|n| [n.x, n.y]).collect();
    let mut summaries = Vec::new();
    let mut all = Vec::new();
    for r in robots {
        let fixes = read_fixes(&r.dir.join("results.csv"))?;
        summaries.push(summarize_robot(r, &fixes));
        all.push(fixes);
    }
    let pairs: Vec<(&RobotRun, &[FixRow])> =
        robots.iter().zip(all.iter().map(Vec::as_slice)).collect();
    plot_robots(&out.join("trajectories.png"), &map_xy, &pairs)?;
    plot_error_over_distance(&out.join("error_over_distance.png"), &pairs)?;
    let overall_pos = ErrorStats::of(all.iter().flat_map(|f| f.iter().map(|r| r.error_m)));
    let overall_yaw = ErrorStats::of(all.iter().flat_map(|f| f.iter().map(|r| r.error_yaw_deg)));
    let failed = failures(&summaries);
    let mut md = String::from("# mcl-dlf demo report\n\n");
    if failed.is_empty() {
        md += &format!(
            "**Result: every robot localized** (each got fixes, reported tracking, and its online median position \
             error is within {ONLINE_MEDIAN_BOUND_M} m).\n\n"
        );
    } else {
        md += "**Result: FAILED.**\n\n";
        for f in &failed {
            md += &format!("- {f}\n");
        }
        md += "\n";
    }
    md += notes;
    md += "\n\n## Files\n\n| What | Path |\n|---|---|\n";
    let mut file_row = |what: &str, p: &Path| md += &format!("| {what} | `{}` |\n", p.display());
    file_row("World (simulated drives, NCLT layout)", &files.world);
    file_row("Map", &files.map);
    file_row("Weights (deep local features)", &files.weights);
    file_row("Daemon configuration", &files.config);
    file_row("Logs (daemon, replay clients, eval)", &files.logs);
    if let Some(o) = &files.offline {
        file_row(
            "Offline evaluation (results.csv, summary.json, tables.md, plots)",
            o,
        );
    }
    md += "\n## Online: the daemon over iceoryx2, one replay client per robot\n\n";
    md += &robots_table(&summaries, fine);
    md += &format!(
        "\nOverall MCL-{}: position {} m, yaw {} deg (median / mean over {} fixes). Robots streamed in {:.0} s.\n",
        fine.to_uppercase(),
        fmt_stats(&overall_pos),
        fmt_stats(&overall_yaw),
        overall_pos.count,
        robots_s
    );
    let mut n = 0;
    figure(
        &mut md,
        &mut n,
        "trajectories.png",
        "online trajectories",
        "the poses the daemon published for each robot (dots) over the map's nodes (grey) and the robot's \
         ground truth (light line). A robot without fixes is listed in the legend as \"no fixes\".",
    );
    figure(
        &mut md,
        &mut n,
        "error_over_distance.png",
        "online error over distance",
        "each robot's position error (log scale, metres) against the distance driven; the band under each panel \
         is the status the daemon published (grey initializing, orange converging, green tracking, red lost).",
    );
    let mut summary = serde_json::json!({});
    if let Some(dir) = &files.offline {
        let tables = std::fs::read_to_string(dir.join("tables.md"))
            .with_context(|| format!("reading {}", dir.join("tables.md").display()))?;
        md += "\n## Offline: `mcl-dlf eval` on the same drives (no kidnapping), every fine pipeline\n\n";
        md += &demote_headings(&tables, 1);
        let rel = |f: &str| {
            let p = dir.join(f);
            p.strip_prefix(out).unwrap_or(&p).display().to_string()
        };
        for (f, alt, caption) in [
            (
                "trajectory.png",
                "offline trajectories",
                "offline: MCL's estimates (dots) and the first fine method's accepted poses (crosses) per drive, \
                 over the map's nodes and the ground truth.",
            ),
            (
                "error_cdf.png",
                "offline error CDF",
                "offline: the share of updates whose position error is below x, for MCL and for each fine \
                 method's output pose.",
            ),
            (
                "particles.png",
                "particles",
                "offline: the particle filter after its first updates on the first drive (darker = heavier; \
                 green circle ground truth, red cross estimate).",
            ),
        ] {
            if dir.join(f).is_file() {
                figure(&mut md, &mut n, &rel(f), alt, caption);
            }
        }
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
        obj.insert("failures".into(), serde_json::to_value(&failed)?);
        obj.insert("demo_seconds".into(), serde_json::json!(total_s));
    }
    let report = out.join("report.md");
    std::fs::write(&report, &md).with_context(|| format!("writing {}", report.display()))?;
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok(Written {
        report,
        robots: summaries,
        overall: overall_pos,
        failures: failed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(fixes: usize, tracking: f64, median: f64) -> RobotSummary {
        let stats = ErrorStats::of(std::iter::repeat_n(median, fixes));
        RobotSummary {
            robot: "bravo".into(),
            session: "2025-06-15".into(),
            scans: 761,
            fixes,
            fine_share: 0.0,
            position: stats,
            yaw: stats,
            position_tracking: stats,
            tracking_share: tracking,
            first_fix_travel_m: None,
            kidnap_recovery_m: None,
            kidnap_detected: None,
            kidnap_lost_reported: None,
            kidnap_wrong_tracking: None,
        }
    }

    #[test]
    fn a_robot_without_fixes_tracking_or_accuracy_fails_the_demo() {
        assert!(failures(&[summary(100, 0.9, 0.02)]).is_empty());
        let f = failures(&[summary(0, 0.0, f64::NAN)]);
        assert_eq!(f.len(), 1);
        assert!(
            f[0].contains("bravo") && f[0].contains("no fixes") && f[0].contains("761 scans"),
            "{f:?}"
        );
        assert!(failures(&[summary(50, 0.0, 0.02)])[0].contains("never reported tracking"));
        assert!(failures(&[summary(50, 0.5, 3.0)])[0].contains("over the 0.5 m bound"));
        assert_eq!(fixes_label("bravo", 0), "bravo: no fixes");
    }

    fn fix(travel_m: f64, status: &str, error_m: f64) -> FixRow {
        FixRow {
            status: status.into(),
            source: "fine".into(),
            xy: [travel_m, error_m],
            gt: [travel_m, 0.0],
            error_m,
            error_yaw_deg: 0.1,
            travel_m,
            kidnapped: false,
        }
    }

    fn run(id: &str) -> RobotRun {
        RobotRun {
            id: id.into(),
            session: "2025-06-15".into(),
            kidnapped: false,
            dir: PathBuf::new(),
            scans: 100,
            truth: (0..=100).map(|i| [f64::from(i), 0.0]).collect(),
        }
    }

    /// Pixels of `img` in the rows `rows` equal to `c`.
    fn pixels_of(img: &image::RgbImage, rows: std::ops::Range<u32>, c: RGBColor) -> usize {
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == [c.0, c.1, c.2])
            .count()
    }

    #[test]
    fn the_error_plot_has_a_panel_per_robot_with_the_status_as_a_colour_band() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("error_over_distance.png");
        // alpha: converging for the first 20 m, tracking to 80 m, then lost; bravo: no fixes at all.
        let fixes: Vec<FixRow> = (0..=100)
            .map(|i| {
                let t = f64::from(i);
                let status = match i {
                    0..20 => "converging",
                    20..80 => "tracking",
                    _ => "lost",
                };
                fix(t, status, if status == "tracking" { 0.05 } else { 20.0 })
            })
            .collect();
        let (a, b) = (run("alpha"), run("bravo"));
        plot_error_over_distance(&png, &[(&a, &fixes), (&b, &[])]).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1200, 60 + LEGEND_ROW_PX + 2 * 340));
        let dark = |rows: std::ops::Range<u32>| {
            rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
                .filter(|&(x, y)| {
                    img.get_pixel(x, y)
                        .0
                        .iter()
                        .map(|&v| u32::from(v))
                        .sum::<u32>()
                        < 300
                })
                .count()
        };
        assert!(dark(0..40) > 300, "no title text");
        // Under the title, a legend row with one swatch (15 × 13 pixels) per status; below it the panels split
        // the rest evenly, each ending in a 60-pixel band whose upper part is the status strip.
        let half = img.height() / 2 + 30;
        let (green, orange, red) = (
            pixels_of(&img, 0..half, status_colour("tracking")),
            pixels_of(&img, 0..half, status_colour("converging")),
            pixels_of(&img, 0..half, status_colour("lost")),
        );
        // 60 % / 20 % / 20 % of about 1100 pixels of distance, some 25 rows high.
        assert!(green > 2 * orange.max(red), "{green} {orange} {red}");
        assert!(orange > 1000 && red > 1000, "{orange} {red}");
        // bravo's panel: no band.
        for s in ["tracking", "converging", "lost"] {
            let n = pixels_of(&img, half..img.height(), status_colour(s));
            assert_eq!(n, 0, "pixels of {s} under a robot without fixes");
        }
    }

    #[test]
    fn embedded_tables_lose_their_title_and_go_down_a_level() {
        let md = demote_headings("# Title\n\ntext\n\n## On the map\n| a |\n", 1);
        assert_eq!(md, "\ntext\n\n### On the map\n| a |\n");
        assert_eq!(error_axis_top([0.3, 150.0].into_iter()), 1000.0);
        assert_eq!(error_axis_top([0.3].into_iter()), 10.0);
    }

    fn kidnapped(travel_m: f64, status: &str, error_m: f64) -> FixRow {
        FixRow {
            kidnapped: true,
            ..fix(travel_m, status, error_m)
        }
    }

    #[test]
    fn a_kidnapping_is_noticed_when_tracking_is_withdrawn_before_the_recovery() {
        let mut r = run("bravo");
        r.kidnapped = true;
        // Two stale `tracking` fixes, then converging, then five localized fixes from 14 m on.
        let mut fixes = vec![fix(0.0, "tracking", 0.02), fix(1.0, "tracking", 0.02)];
        fixes.extend(
            [(10.0, "tracking", 40.0), (11.0, "tracking", 41.0)]
                .map(|(t, s, e)| kidnapped(t, s, e)),
        );
        fixes.extend((12..14).map(|t| kidnapped(f64::from(t), "converging", 30.0)));
        fixes.extend((14..20).map(|t| kidnapped(f64::from(t), "tracking", 0.05)));
        let s = summarize_robot(&r, &fixes);
        assert_eq!(s.kidnap_recovery_m, Some(4.0));
        assert_eq!(s.kidnap_detected, Some(true));
        assert_eq!(s.kidnap_lost_reported, Some(false));
        assert_eq!(s.kidnap_wrong_tracking, Some(2));
        let table = robots_table(&[s], "icp");
        assert!(
            table.contains("4.0 m (noticed, not reported lost; 2 wrong `tracking` fixes)"),
            "{table}"
        );

        // Tracking the wrong place all along, then jumping back without a word: not noticed.
        let mut silent: Vec<FixRow> = (10..14)
            .map(|t| kidnapped(f64::from(t), "tracking", 40.0))
            .collect();
        silent.extend((14..20).map(|t| kidnapped(f64::from(t), "tracking", 0.05)));
        let s = summarize_robot(&r, &silent);
        assert_eq!(
            (s.kidnap_detected, s.kidnap_wrong_tracking),
            (Some(false), Some(4))
        );
        // A `lost` after the recovery does not count as noticing the kidnapping.
        silent.push(kidnapped(20.0, "lost", 50.0));
        assert_eq!(summarize_robot(&r, &silent).kidnap_detected, Some(false));
        // Not kidnapped: no kidnap figures.
        assert_eq!(summarize_robot(&run("alpha"), &fixes).kidnap_detected, None);
    }
}
