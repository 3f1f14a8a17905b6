//! `mcl-dlf register SOURCE TARGET --method icp|fpfh|fpfh+icp [--init x,y,z,yaw_deg] [--voxel V] [--json]`:
//! registers two scan files and prints `T_target_source`, fitness, RMSE, inliers and time. Argument parsing and
//! printing only; `mcl_dlf::register` does the work.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcl_dlf::cloud::{CloudFormat, read_cloud};
use mcl_dlf::geometry::{pose_from_xyz_rpy, pose_to_4x4};
use mcl_dlf::register::{Method, PipelineConfig, register_clouds};
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `register`.
#[derive(Args, Debug)]
pub struct RegisterArgs {
    /// The scan to align (.bin, .pcd, .ply, .xyz32, NCLT).
    pub source: PathBuf,
    /// The scan to align to.
    pub target: PathBuf,
    /// Variant: icp (needs --init), fpfh, fpfh+icp (dlf and dlf+icp need the network and are not available here).
    #[arg(long, default_value = "fpfh+icp")]
    pub method: Method,
    /// Initial guess of T_target_source as x,y,z (metres) and yaw (degrees); icp uses identity without it.
    #[arg(long, value_parser = parse_init, allow_hyphen_values = true)]
    pub init: Option<[f64; 4]>,
    /// ICP voxel size in metres (features use 1.5 × this).
    #[arg(long, default_value_t = 0.3)]
    pub voxel: f32,
    /// Scan file format of both files, overriding the guess from the names.
    #[arg(long)]
    pub format: Option<CloudFormat>,
    /// Print one JSON object (`transform` 4×4 row-major, `fitness`, `rmse`, `inliers`, `time_ms`).
    #[arg(long)]
    pub json: bool,
}

fn parse_init(s: &str) -> Result<[f64; 4], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, z, yaw] if v.iter().all(|a| a.is_finite()) => Ok([*x, *y, *z, *yaw]),
        _ => Err(format!(
            "expected x,y,z,yaw_deg (4 finite numbers), got {s:?}"
        )),
    }
}

/// Runs `register`.
pub fn run(args: RegisterArgs) -> Result<()> {
    if args.voxel.is_nan() || args.voxel <= 0.0 {
        bail!("--voxel must be positive, got {}", args.voxel);
    }
    let t0 = Instant::now();
    let source = read_cloud(&args.source, args.format)
        .with_context(|| format!("reading source {}", args.source.display()))?
        .cloud;
    let target = read_cloud(&args.target, args.format)
        .with_context(|| format!("reading target {}", args.target.display()))?
        .cloud;
    let read_ms = t0.elapsed().as_secs_f64() * 1e3;
    let init = args
        .init
        .map(|[x, y, z, yaw]| pose_from_xyz_rpy(x, y, z, 0.0, 0.0, yaw.to_radians()))
        .or_else(|| (args.method == Method::Icp).then(nalgebra::Isometry3::identity));
    let cfg = PipelineConfig::for_voxel(args.voxel);
    let r =
        register_clouds(&source, &target, args.method, init.as_ref(), &cfg).with_context(|| {
            format!(
                "{} {} → {}",
                args.method,
                args.source.display(),
                args.target.display()
            )
        })?;
    let m = pose_to_4x4(&r.transform);
    if args.json {
        let out = json!({
            "method": args.method.name(),
            "transform": m,
            "fitness": r.fitness,
            "rmse": r.rmse,
            "inliers": r.inliers,
            "iterations": r.iterations,
            "correspondences": r.correspondences,
            "time_ms": r.timings.total_ms,
            "read_ms": read_ms,
            "timings": r.timings,
        });
        println!("{out}");
    } else {
        println!("method      {}", args.method);
        println!("T_target_source");
        for row in m.chunks(4) {
            println!(
                "  {:>12.6} {:>12.6} {:>12.6} {:>12.6}",
                row[0], row[1], row[2], row[3]
            );
        }
        println!("fitness     {:.4}", r.fitness);
        println!("rmse        {:.4} m", r.rmse);
        println!("inliers     {}", r.inliers);
        println!("iterations  {}", r.iterations);
        if r.correspondences > 0 {
            println!("matches     {}", r.correspondences);
        }
        let t = &r.timings;
        println!(
            "time        {:.1} ms (preprocess {:.1}, features {:.1}, matching {:.1}, ransac {:.1}, icp {:.1}; reading {:.1})",
            t.total_ms,
            t.preprocess_ms,
            t.features_ms,
            t.matching_ms,
            t.ransac_ms,
            t.icp_ms,
            read_ms
        );
    }
    Ok(())
}
