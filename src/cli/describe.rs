//! `mcl-dlf describe --weights W SCAN [--json] [--bench N]`: one MinkUNeXt global descriptor of a scan, with the
//! voxel counts per tensor stride and timings; `--bench` adds the network benchmark (GFLOP per pass, achieved
//! GFLOP/s per conv layer and for the whole pass, against a dense GEMM timed in the same run).

use anyhow::{Context, Result};
use clap::Args;
use mcl_dlf::cloud::nclt::nclt_to_rep103_points;
use mcl_dlf::cloud::{CloudFormat, PointCloud, read_cloud};
use mcl_dlf::net::minkunext::SparseInput;
use mcl_dlf::net::{GlobalPreprocess, MinkUNeXtDescriptor, bench, weights};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `describe`.
#[derive(Args, Debug)]
pub struct DescribeArgs {
    /// MinkUNeXt weights (safetensors; the config is read from its metadata).
    #[arg(long)]
    pub weights: PathBuf,
    /// A scan file (NCLT, KITTI, xyz32, PCD, PLY; chosen by extension and folder, or by --format).
    pub scan: PathBuf,
    /// Scan format, overriding detection: nclt, kitti, xyz32, pcd, ply.
    #[arg(long)]
    pub format: Option<CloudFormat>,
    /// Use the paper text's fixed-scale normalisation (÷50 m) instead of the reference's unit ball.
    #[arg(long)]
    pub paper_text: bool,
    /// Print one JSON object (keys descriptor, descriptor_dim, voxels, timing_ms).
    #[arg(long)]
    pub json: bool,
    /// Also benchmark: N timed forwards, per-layer conv rates and a dense GEMM reference.
    #[arg(long, value_name = "N")]
    pub bench: Option<usize>,
}

/// Reads a scan in any supported format; NCLT files are turned to REP-103 (z up) like every session reader does.
fn read_scan(path: &Path, format: Option<CloudFormat>) -> Result<PointCloud> {
    let report = read_cloud(path, format).with_context(|| format!("reading {}", path.display()))?;
    Ok(match report.format {
        CloudFormat::Nclt => nclt_to_rep103_points(&report.cloud),
        _ => report.cloud,
    })
}

/// Runs `describe`.
pub fn run(args: DescribeArgs) -> Result<()> {
    let (model, info) = weights::load_any(&args.weights)?;
    let mut desc = MinkUNeXtDescriptor::new(model);
    if args.paper_text {
        desc.global = GlobalPreprocess::paper_text();
    }
    let cloud = read_scan(&args.scan, args.format)?;
    let t0 = Instant::now();
    let coords = desc.global.voxelize(&cloud)?;
    let t1 = Instant::now();
    let input = SparseInput::from_clouds(&[coords])?;
    let t2 = Instant::now();
    let fast = desc.fast_net()?;
    let ts = Instant::now();
    let d = fast.descriptors(&input)?;
    let t3 = Instant::now();
    let d = d.into_iter().next().unwrap_or_default();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    let voxels: serde_json::Map<String, serde_json::Value> = input
        .pyramid
        .voxels()
        .into_iter()
        .map(|(s, n)| (s.to_string(), n.into()))
        .collect();
    let timing = serde_json::json!({
        "preprocess": ms(t0, t1), "kernel_maps": ms(t1, t2), "weights_snapshot": ms(t2, ts),
        "forward": ms(ts, t3), "total": ms(t0, t3)
    });
    let report = args
        .bench
        .map(|reps| bench::run(&desc.model, &input, reps.max(1)))
        .transpose()?;
    if args.json {
        let mut obj = serde_json::json!({
            "descriptor": d, "descriptor_dim": d.len(), "voxels": voxels, "timing_ms": timing,
            "config": info.config, "points": cloud.len(),
        });
        if let Some(r) = &report {
            obj["bench"] = serde_json::to_value(r)?;
        }
        println!("{obj}");
        return Ok(());
    }
    let norm = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    let (lo, hi) = d
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    println!(
        "weights     {} (config {}, {})",
        args.weights.display(),
        info.config,
        info.provenance
    );
    println!(
        "scan        {} ({} points)",
        args.scan.display(),
        cloud.len()
    );
    println!(
        "descriptor  {} values, L2 norm {norm:.4}, min {lo:.4}, max {hi:.4}",
        d.len()
    );
    print!("voxels     ");
    for (s, n) in input.pyramid.voxels() {
        print!(" ts{s}: {n}");
    }
    println!();
    println!(
        "timing ms   preprocess {:.1}, kernel maps {:.1}, weights snapshot {:.1}, forward {:.1}, total {:.1}",
        ms(t0, t1),
        ms(t1, t2),
        ms(t2, ts),
        ms(ts, t3),
        ms(t0, t3)
    );
    if let Some(r) = report {
        println!("{}", r.table());
    }
    Ok(())
}
