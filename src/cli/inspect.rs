//! `mcl-dlf inspect PATH [--json] [--format F]`: describes a scan file (format, points, bounds, range statistics)
//! or a session folder (layout, scans, poses, time span, skipped scans, first-scan statistics); an NCLT root with
//! several dates is described date by date. Every output says the frame its bounds are in. Argument parsing and
//! printing only; the library reads and computes.

use anyhow::{Context, Result};
use clap::Args;
use mcl_dlf::cloud::stats::CloudStats;
use mcl_dlf::cloud::{CloudFormat, read_cloud};
use mcl_dlf::dataset::{self, OpenOptions};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// Arguments of `inspect`.
#[derive(Args, Debug)]
pub struct InspectArgs {
    /// A scan file (.bin, .pcd, .ply, .xyz32) or a session folder (NCLT, KITTI odometry, UMH/ARVC).
    pub path: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Scan file format, overriding the guess from the name: nclt, nclt-hits, kitti, xyz32, pcd, ply.
    #[arg(long)]
    pub format: Option<CloudFormat>,
    /// For NCLT sessions, keep the files' NED-style frame instead of converting to REP-103.
    #[arg(long)]
    pub no_rep103: bool,
}

fn fmt3(v: Option<[f32; 3]>) -> String {
    v.map_or("-".into(), |v| {
        format!("({:.2}, {:.2}, {:.2})", v[0], v[1], v[2])
    })
}

fn fmt1(v: Option<f32>) -> String {
    v.map_or("-".into(), |v| format!("{v:.2}"))
}

fn print_stats(s: &CloudStats) {
    println!("  bounds    {} .. {}", fmt3(s.min), fmt3(s.max));
    println!(
        "  range     min {} m, median {} m, max {} m, {:.1} % within 50 m",
        fmt1(s.range_min),
        fmt1(s.range_median),
        fmt1(s.range_max),
        s.percent_within_50m.unwrap_or(0.0)
    );
    if let Some([lo, hi]) = s.intensity {
        println!("  intensity {lo} .. {hi}");
    }
    if let Some([lo, hi]) = s.ring {
        println!("  ring      {lo} .. {hi}");
    }
}

/// `n` and the noun, plural unless `n` is 1 ("1 scan", "2 scans").
pub fn count(n: usize, noun: &str) -> String {
    if n == 1 {
        format!("1 {noun}")
    } else {
        format!("{n} {noun}s")
    }
}

/// The frame a scan file's points are in: the file's own axes (NCLT files: x forward, y right, z down).
fn scan_frame(format: CloudFormat) -> &'static str {
    match format {
        CloudFormat::Nclt | CloudFormat::NcltHits => {
            "the file's own axes: NCLT sensor frame, x forward, y right, z down (a session converts to REP-103)"
        }
        _ => "the file's own axes",
    }
}

/// A stamp in nanoseconds as UTC date and time (`2012-01-15 12:39:55.280 UTC`) when it lies after 1971, else
/// as seconds from zero (KITTI's `times.txt` counts from the first scan).
pub fn fmt_stamp(ns: i64) -> String {
    const YEAR_NS: i64 = 365 * 86_400 * 1_000_000_000;
    if ns < YEAR_NS {
        return format!("{:.3} s", ns as f64 * 1e-9);
    }
    let secs = ns.div_euclid(1_000_000_000);
    let ms = ns.rem_euclid(1_000_000_000) / 1_000_000;
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}.{ms:03} UTC",
        sod / 3600,
        sod % 3600 / 60,
        sod % 60
    )
}

/// Runs `inspect`.
pub fn run(args: InspectArgs) -> Result<()> {
    if args.path.is_dir() {
        let dates = dataset::nclt::dates(&args.path).unwrap_or_default();
        if dates.len() > 1 {
            return inspect_nclt_root(&args, &dates);
        }
        return inspect_session(&args, &args.path).map(|v| {
            if let Some(v) = v {
                println!("{v}");
            }
        });
    }
    let r = read_cloud(&args.path, args.format)?;
    let stats = CloudStats::of(&r.cloud);
    if args.json {
        let mut v = json!({
            "path": args.path,
            "format": r.format.name(),
            "frame": scan_frame(r.format),
            "points": stats.points,
            "non_finite_dropped": r.non_finite_dropped,
            "skipped_bytes": r.skipped_bytes,
        });
        merge(&mut v, serde_json::to_value(&stats)?);
        println!("{v}");
    } else {
        println!(
            "{}: {} scan, {}",
            args.path.display(),
            r.format,
            count(stats.points, "point")
        );
        if r.non_finite_dropped > 0 || r.skipped_bytes > 0 {
            println!(
                "  dropped   {} non-finite points, {} bytes skipped",
                r.non_finite_dropped, r.skipped_bytes
            );
        }
        println!("  frame     {}", scan_frame(r.format));
        print_stats(&stats);
    }
    Ok(())
}

fn merge(into: &mut Value, from: Value) {
    if let (Some(a), Value::Object(b)) = (into.as_object_mut(), from) {
        a.extend(b);
    }
}

/// An NCLT root with several dates: each date's session, one after the other (`--json`: one object with a
/// `sessions` array).
fn inspect_nclt_root(args: &InspectArgs, dates: &[String]) -> Result<()> {
    if !args.json {
        println!(
            "{}: NCLT root with {}: {}",
            args.path.display(),
            count(dates.len(), "date"),
            dates.join(", ")
        );
    }
    let mut all = Vec::new();
    for d in dates {
        if let Some(v) = inspect_session(args, &args.path.join(d))? {
            all.push(v);
        }
    }
    if args.json {
        println!(
            "{}",
            json!({"path": args.path, "format": "nclt", "dates": dates, "sessions": all})
        );
    }
    Ok(())
}

/// Describes one session: prints the text, or returns the JSON object with `--json`.
fn inspect_session(args: &InspectArgs, path: &Path) -> Result<Option<Value>> {
    let opts = OpenOptions {
        convert_to_rep103: !args.no_rep103,
        require_ground_truth: false,
    };
    let s = dataset::open_with(path, &opts).context("opening the session")?;
    let frame = if s.kind.name() == "nclt" && args.no_rep103 {
        "the files' NCLT frames (--no-rep103): x forward, y right, z down"
    } else {
        "REP-103: x forward, y left, z up"
    };
    let span = s.time_span();
    let duration_s = span.map(|(a, b)| (b - a) as f64 * 1e-9);
    let path_length: f64 = s
        .ground_truth
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum();
    let first = s.read_scan_report(0).context("reading the first scan")?;
    let stats = CloudStats::of(&first.cloud);
    if args.json {
        let v = json!({
            "path": path,
            "frame": frame,
            "format": s.kind.name(),
            "scan_format": s.scan_format.name(),
            "name": s.name,
            "scans": s.len(),
            "poses": s.ground_truth.len(),
            "ground_truth_rows": s.gt_rows,
            "odometry_poses": s.odometry.as_ref().map_or(0, Vec::len),
            "indoor_scans": s.segments.as_ref().map(|v| v.iter().filter(|&&b| b).count()),
            "skipped_outside_ground_truth": s.skipped_outside_ground_truth,
            "dropped_gt_rows": s.dropped_gt_rows,
            "time_start_ns": span.map(|t| t.0),
            "time_end_ns": span.map(|t| t.1),
            "duration_s": duration_s,
            "ground_truth_path_m": path_length,
            "rep103": !args.no_rep103,
            "first_scan": serde_json::to_value(&stats)?,
        });
        return Ok(Some(v));
    } else {
        println!(
            "{}: {} session {:?}, {} ({} format)",
            path.display(),
            s.kind.name(),
            s.name,
            count(s.len(), "scan"),
            s.scan_format
        );
        println!(
            "  poses     {} ground truth ({} rows, {} dropped), {} odometry",
            s.ground_truth.len(),
            s.gt_rows,
            s.dropped_gt_rows,
            s.odometry.as_ref().map_or(0, Vec::len)
        );
        println!(
            "  skipped   {} outside the ground-truth span",
            count(s.skipped_outside_ground_truth, "scan")
        );
        if let (Some((a, b)), Some(d)) = (span, duration_s) {
            println!(
                "  time      {} .. {} ({d:.1} s)",
                fmt_stamp(a),
                fmt_stamp(b)
            );
        }
        if !s.ground_truth.is_empty() {
            println!("  path      {path_length:.1} m along the ground truth");
        }
        println!("  frame     {frame}");
        println!("  first scan: {}", count(stats.points, "point"));
        print_stats(&stats);
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_and_counts_read_as_words() {
        assert_eq!(
            fmt_stamp(1_326_652_795_280_148_000),
            "2012-01-15 18:39:55.280 UTC"
        );
        assert_eq!(fmt_stamp(0), "0.000 s");
        assert_eq!(fmt_stamp(10_500_000_000), "10.500 s");
        assert_eq!(
            fmt_stamp(1_735_689_600_000_000_000),
            "2025-01-01 00:00:00.000 UTC"
        );
        assert_eq!(count(1, "scan"), "1 scan");
        assert_eq!(count(2, "scan"), "2 scans");
    }
}
