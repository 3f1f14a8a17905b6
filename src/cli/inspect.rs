//! `mcl-dlf inspect PATH [--json] [--format F]`: describes a scan file (format, points, bounds, range statistics)
//! or a session folder (layout, scans, poses, time span, skipped scans, first-scan statistics). Argument parsing
//! and printing only; the library reads and computes.

use anyhow::{Context, Result};
use clap::Args;
use mcl_dlf::cloud::stats::CloudStats;
use mcl_dlf::cloud::{CloudFormat, read_cloud};
use mcl_dlf::dataset::{self, OpenOptions};
use serde_json::{Value, json};
use std::path::PathBuf;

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

/// Runs `inspect`.
pub fn run(args: InspectArgs) -> Result<()> {
    if args.path.is_dir() {
        return inspect_session(&args);
    }
    let r = read_cloud(&args.path, args.format).context("reading scan")?;
    let stats = CloudStats::of(&r.cloud);
    if args.json {
        let mut v = json!({
            "path": args.path,
            "format": r.format.name(),
            "points": stats.points,
            "non_finite_dropped": r.non_finite_dropped,
            "skipped_bytes": r.skipped_bytes,
        });
        merge(&mut v, serde_json::to_value(&stats)?);
        println!("{v}");
    } else {
        println!(
            "{}: {} scan, {} points",
            args.path.display(),
            r.format,
            stats.points
        );
        if r.non_finite_dropped > 0 || r.skipped_bytes > 0 {
            println!(
                "  dropped   {} non-finite points, {} bytes skipped",
                r.non_finite_dropped, r.skipped_bytes
            );
        }
        print_stats(&stats);
    }
    Ok(())
}

fn merge(into: &mut Value, from: Value) {
    if let (Some(a), Value::Object(b)) = (into.as_object_mut(), from) {
        a.extend(b);
    }
}

fn inspect_session(args: &InspectArgs) -> Result<()> {
    let opts = OpenOptions {
        convert_to_rep103: !args.no_rep103,
        require_ground_truth: false,
    };
    let s = dataset::open_with(&args.path, &opts).context("opening session")?;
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
            "path": args.path,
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
        println!("{v}");
    } else {
        println!(
            "{}: {} session {:?}, {} scans ({} format)",
            args.path.display(),
            s.kind.name(),
            s.name,
            s.len(),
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
            "  skipped   {} scans outside the ground-truth span",
            s.skipped_outside_ground_truth
        );
        if let (Some((a, b)), Some(d)) = (span, duration_s) {
            println!("  time      {a} .. {b} ns ({d:.1} s)");
        }
        if !s.ground_truth.is_empty() {
            println!("  path      {path_length:.1} m along the ground truth");
        }
        println!("  first scan: {} points", stats.points);
        print_stats(&stats);
    }
    Ok(())
}
