//! `mcl-dlf register SOURCE TARGET --method icp|fpfh|fpfh+icp|dlf|dlf+icp [--weights W] [--init x,y,z,yaw_deg]
//! [--voxel V] [--json]`:
//! registers two scan files and prints `T_target_source`, fitness, RMSE, inliers and time. Argument parsing and
//! printing only; `mcl_dlf::register` does the work.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcl_dlf::cloud::{CloudFormat, read_cloud};
use mcl_dlf::geometry::{pose_from_xyz_rpy, pose_to_4x4};
use mcl_dlf::localizer::fine::LocalLayer;
use mcl_dlf::net::MinkUNeXtDescriptor;
use mcl_dlf::register::{
    Features, IcpSource, IcpTargets, Method, PipelineConfig, Polish, Registration, register_clouds,
    register_features,
};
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
    /// Variant: icp (identity guess without --init), fpfh, fpfh+icp, dlf, dlf+icp (the last two need --weights).
    #[arg(long, default_value = "fpfh+icp")]
    pub method: Method,
    /// MinkUNeXt weights (safetensors) whose local features dlf / dlf+icp match.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Network layer of the local features.
    #[arg(long, default_value = "convtr5p8s2")]
    pub layer: LocalLayer,
    /// Initial guess of T_target_source as x,y,z (metres) and yaw (degrees); icp uses identity without it.
    #[arg(long, value_parser = parse_init, allow_hyphen_values = true)]
    pub init: Option<[f64; 4]>,
    /// ICP voxel size in metres (FPFH features use 1.5 × this).
    #[arg(long, default_value_t = 0.3)]
    pub voxel: f32,
    /// dlf / dlf+icp: voxel size of the network's input, metres (the library default). The network's cost
    /// grows with the voxel count: a full 122k-point KITTI scan within 50 m is 37k voxels at 0.1 m and 19k at
    /// 0.2 m, but 0.2 m leaves the shipped model's features too few inliers on KITTI 199 turned 180° → 198.
    #[arg(long, default_value_t = 0.1)]
    pub dlf_voxel: f32,
    /// dlf / dlf+icp: the network's grid, metres per coordinate unit (its first level; each further level doubles
    /// it, so the layer's cell is this × the layer's stride).
    #[arg(long, default_value_t = 0.01)]
    pub dlf_quantization: f64,
    /// dlf / dlf+icp: points beyond this range feed no local feature, metres.
    #[arg(long, default_value_t = 50.0)]
    pub dlf_range: f32,
    /// Feature matching: at most this many source features, spread evenly, are matched against every target
    /// feature (0 = all). The matching costs source × target × dim; RANSAC needs a few hundred good matches.
    #[arg(long, default_value_t = 6000)]
    pub max_match_points: usize,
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

/// `dlf` / `dlf+icp`: the network's local features of both clouds, mutual matching, RANSAC and (dlf+icp) the ICP
/// polish on the downsampled clouds.
fn register_dlf(
    net: &MinkUNeXtDescriptor,
    source: &mcl_dlf::cloud::PointCloud,
    target: &mcl_dlf::cloud::PointCloud,
    method: Method,
    layer: LocalLayer,
    cfg: &PipelineConfig,
) -> Result<(Registration, [usize; 2])> {
    let t0 = Instant::now();
    let features = |c: &mcl_dlf::cloud::PointCloud, what: &'static str| -> Result<Features> {
        let lf = net.local_features(&c.without_non_finite().0, layer.name())?;
        Ok(Features::new(what, lf.coords_m, lf.features, lf.dim)?)
    };
    let fs = features(source, "source local features")?;
    let ft = features(target, "target local features")?;
    let features_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let prepared = if method.uses_icp() {
        Some((IcpSource::new(source, cfg)?, IcpTargets::new(target, cfg)?))
    } else {
        None
    };
    let preprocess_ms = t1.elapsed().as_secs_f64() * 1e3;
    let polish = prepared.as_ref().map(|(s, t)| Polish::prepared(s, t, cfg));
    let mut r = register_features(&fs, &ft, &cfg.matching, &cfg.ransac, polish)?;
    r.timings.features_ms = features_ms;
    r.timings.preprocess_ms = preprocess_ms;
    r.timings.total_ms = t0.elapsed().as_secs_f64() * 1e3;
    Ok((r, [fs.len(), ft.len()]))
}

/// Runs `register`.
pub fn run(args: RegisterArgs) -> Result<()> {
    for (name, v) in [
        ("--voxel", args.voxel),
        ("--dlf-voxel", args.dlf_voxel),
        ("--dlf-range", args.dlf_range),
        ("--dlf-quantization", args.dlf_quantization as f32),
    ] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{name} must be positive, got {v}");
        }
    }
    let t0 = Instant::now();
    let source = read_cloud(&args.source, args.format)
        .context("reading the source scan")?
        .cloud;
    let target = read_cloud(&args.target, args.format)
        .context("reading the target scan")?
        .cloud;
    let read_ms = t0.elapsed().as_secs_f64() * 1e3;
    let init = args
        .init
        .map(|[x, y, z, yaw]| pose_from_xyz_rpy(x, y, z, 0.0, 0.0, yaw.to_radians()))
        .or_else(|| (args.method == Method::Icp).then(nalgebra::Isometry3::identity));
    let mut cfg = PipelineConfig::for_voxel(args.voxel);
    cfg.matching.max_points = args.max_match_points;
    let context = || {
        format!(
            "{} {} → {}",
            args.method,
            args.source.display(),
            args.target.display()
        )
    };
    let (r, features) = if args.method.needs_network() {
        let Some(w) = &args.weights else {
            bail!(
                "--method {} needs --weights W (the MinkUNeXt network for local features)",
                args.method
            );
        };
        let (model, _) = mcl_dlf::net::weights::load_any(w)
            .with_context(|| format!("loading weights {}", w.display()))?;
        let mut net = MinkUNeXtDescriptor::new(model);
        net.local.voxel = args.dlf_voxel;
        net.local.max_range = args.dlf_range;
        net.local.quantization = args.dlf_quantization;
        register_dlf(&net, &source, &target, args.method, args.layer, &cfg).with_context(context)?
    } else {
        if args.weights.is_some() {
            bail!(
                "--weights is only used by dlf and dlf+icp, not {}",
                args.method
            );
        }
        (
            register_clouds(&source, &target, args.method, init.as_ref(), &cfg)
                .with_context(context)?,
            [0, 0],
        )
    };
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
            "features": {"source": features[0], "target": features[1]},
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
        if features[0] > 0 {
            println!("features    {} source, {} target", features[0], features[1]);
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
