//! `mcl-dlf map build|info|plot`: argument handling only; the work is in `mcl_dlf::map`.

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use mcl_dlf::map::builder::{BuildOptions, build_map};
use mcl_dlf::map::descriptor::{build_descriptor, build_scancontext, parse_kind};
use mcl_dlf::map::format::write_map;
use mcl_dlf::map::plot::plot_map;
use mcl_dlf::map::{Map, Preprocess};
use mcl_dlf::net::descriptor::DescriptorKind;
use mcl_dlf::net::scancontext::{BeamPattern, ScanContextConfig};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `map`.
#[derive(Args, Debug)]
pub struct MapArgs {
    #[command(subcommand)]
    pub command: MapCommand,
}

/// The `map` subcommands.
#[derive(Subcommand, Debug)]
pub enum MapCommand {
    /// Build a map from mapping drives: a node every --spacing metres of ground-truth travel.
    Build(BuildArgs),
    /// Print a map's nodes, descriptor size and weights id.
    Info(InfoArgs),
    /// Draw the map's nodes (coloured by drive) to a PNG.
    Plot(PlotArgs),
    /// Measure the fine stage's acceptance thresholds on the map's mapping drives and store them in the map
    /// (what `map build` does; for maps built before map format 2).
    Calibrate(super::calibrate::CalibrateArgs),
}

/// Arguments of `map build`.
#[derive(Args, Debug)]
pub struct BuildArgs {
    /// Dataset root holding the session folders.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Mapping sessions, comma separated (folder names under --dataset).
    #[arg(long, value_delimiter = ',', required = true)]
    pub sessions: Vec<String>,
    /// Descriptor: minkunext (needs --weights) or scancontext.
    #[arg(long, default_value = "scancontext")]
    pub descriptor: String,
    /// Network weights (safetensors) for minkunext.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Scan Context only, for robots whose sensor has fewer beams than the mapping sensor: keep only the points
    /// on these evenly spaced beams (`LOWER,UPPER,COUNT`, degrees above the sensor's horizontal plane), in the
    /// map and in every query (the map stores the pattern), so that both fill the descriptor's cells alike. Give
    /// the robots' beams that the mapping sensor also covers: `-15,1,9` for a VLP-16 (16 beams over ±15°) on an
    /// HDL-64E map (+2° to -24.3°), `-15,15,16` on a map of a sensor covering ±15°. The fine stage, too,
    /// registers only a query's points on them, and the map's acceptance thresholds are calibrated so (its
    /// mapping scans cropped to the pattern against the full node clouds). Default: every point.
    #[arg(
        long,
        value_delimiter = ',',
        value_name = "LOWER,UPPER",
        allow_hyphen_values = true
    )]
    pub sc_beams: Option<Vec<f32>>,
    /// With --sc-beams: the height of the sensor's origin in the scans' frame, metres (the simulator's mount and
    /// NCLT's Velodyne: 0.95 m above the body origin).
    #[arg(long, default_value_t = 0.95)]
    pub sc_sensor_z: f32,
    /// Scan Context: measure heights from the scans' origin plus this many metres (the reference
    /// implementation: 2 on KITTI's sensor frame), not from the ground each scan shows (the default).
    #[arg(long, value_name = "METRES", allow_hyphen_values = true)]
    pub sc_origin_height: Option<f32>,
    /// Output map file (.safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// Ground-truth travel between nodes, metres.
    #[arg(long, default_value_t = 1.0)]
    pub spacing: f64,
    /// Voxel size of the stored node clouds, metres.
    #[arg(long, default_value_t = Preprocess::default().voxel)]
    pub voxel: f32,
    /// Range crop of the stored node clouds, metres.
    #[arg(long, default_value_t = Preprocess::default().max_range)]
    pub max_range: f32,
    /// Ground-plane RANSAC threshold of the stored node clouds, metres (0 keeps the ground).
    #[arg(long, default_value_t = Preprocess::default().ground_threshold)]
    pub ground_threshold: f32,
    /// Print a JSON summary instead of a table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub calibration: super::calibrate::CalibrationArgs,
}

/// Arguments of `map info`.
#[derive(Args, Debug)]
pub struct InfoArgs {
    /// The map file.
    pub map: PathBuf,
    /// Print JSON (keys nodes, descriptor_dim, weights_id, …).
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `map plot`.
#[derive(Args, Debug)]
pub struct PlotArgs {
    /// The map file.
    pub map: PathBuf,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Panel size in pixels: the image holds two square panels side by side (nodes by drive, node density).
    #[arg(long, default_value_t = 1000)]
    pub size: u32,
}

/// Runs `map`.
pub fn run(args: MapArgs) -> Result<()> {
    match args.command {
        MapCommand::Build(a) => build(a),
        MapCommand::Info(a) => info(a),
        MapCommand::Calibrate(a) => super::calibrate::run(a),
        MapCommand::Plot(a) => {
            let map = Map::open(&a.map)?;
            super::create_parent(&a.out)?;
            plot_map(&map, &a.out, a.size.clamp(100, 4000))?;
            println!("{} nodes drawn to {}", map.len(), a.out.display());
            Ok(())
        }
    }
}

fn build(a: BuildArgs) -> Result<()> {
    let kind = parse_kind(&a.descriptor)?;
    let heights = match a.sc_origin_height {
        Some(offset) => ScanContextConfig {
            sensor_height: offset,
            ..ScanContextConfig::reference()
        },
        None => ScanContextConfig::default(),
    };
    let (descriptor, weights_id) = match (&a.sc_beams, kind) {
        (None, DescriptorKind::Scancontext) if a.weights.is_none() => build_scancontext(heights)?,
        (None, _) => build_descriptor(kind, a.weights.as_deref())?,
        (Some(range), DescriptorKind::Scancontext) => {
            let &[lower_deg, upper_deg, count] = range.as_slice() else {
                bail!("invalid option --sc-beams: give LOWER,UPPER,COUNT (got {range:?})")
            };
            if !(count >= 2.0 && count.fract() == 0.0) {
                bail!(
                    "invalid option --sc-beams: COUNT must be a whole number of at least 2 (got {count})"
                )
            }
            build_scancontext(ScanContextConfig {
                beams: Some(BeamPattern {
                    lower_deg,
                    upper_deg,
                    count: count as u32,
                    origin_z: a.sc_sensor_z,
                }),
                ..heights
            })?
        }
        (Some(_), DescriptorKind::Minkunext) => {
            bail!("invalid option --sc-beams: it applies to --descriptor scancontext only")
        }
    };
    let opts = BuildOptions {
        spacing: a.spacing,
        preprocess: Preprocess {
            voxel: a.voxel,
            max_range: a.max_range,
            ground_threshold: a.ground_threshold,
            ..Preprocess::default()
        },
    };
    let bar = ProgressBar::new_spinner();
    bar.set_style(
        ProgressStyle::with_template("{spinner} {pos} nodes {per_sec} [{elapsed_precise}]")
            .context("progress template")?,
    );
    let t0 = Instant::now();
    let mut data = build_map(
        &a.dataset,
        &a.sessions,
        descriptor.as_ref(),
        &weights_id,
        &opts,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    super::calibrate::calibrate_data(
        &mut data,
        &a.out,
        &a.dataset,
        a.weights.as_deref(),
        &a.calibration,
    )?;
    write_map(&a.out, &data)?;
    let secs = t0.elapsed().as_secs_f64();
    let points = data.cloud_points.len() / 3;
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "nodes": data.nodes.len(), "descriptor_dim": data.descriptor_dim,
                "weights_id": weights_id, "cloud_points": points, "seconds": secs,
                "out": a.out,
            })
        );
    } else {
        println!(
            "{} nodes from {} drive{}, {}-d descriptors ({weights_id}), {points} cloud points, {secs:.1} s → {}",
            data.nodes.len(),
            a.sessions.len(),
            if a.sessions.len() == 1 { "" } else { "s" },
            data.descriptor_dim,
            a.out.display()
        );
        if let Some(c) = &data.meta.fine_calibration {
            print!("{}", super::calibrate::describe(c));
        }
    }
    Ok(())
}

fn info(a: InfoArgs) -> Result<()> {
    let map = Map::open(&a.map)?;
    let meta = map.meta();
    let per_drive: Vec<usize> = (0..meta.drives.len())
        .map(|d| map.nodes().iter().filter(|n| n.drive as usize == d).count())
        .collect();
    let bytes = std::fs::metadata(&a.map).map(|m| m.len()).unwrap_or(0);
    let cal = map.descriptor_calibration();
    let default_rate = mcl_dlf::localizer::LocalizerConfig::default().support_false_accept;
    let threshold = cal.threshold(default_rate);
    let quantiles = |f: &dyn Fn(f64) -> Option<f32>| -> Vec<Option<f32>> {
        [0.05, 0.25, 0.5, 0.75, 0.95]
            .iter()
            .map(|&q| f(q))
            .collect()
    };
    let calibration = serde_json::json!({
        "true_pairs": cal.true_distances.len(),
        "false_pairs": cal.false_distances.len(),
        "true_quantiles_5_25_50_75_95": quantiles(&|q| cal.true_quantile(q)),
        "false_quantiles_5_25_50_75_95": quantiles(&|q| cal.false_quantile(q)),
        "support_false_accept": default_rate,
        "support_max_distance": threshold,
        "true_accept": threshold.and_then(|t| cal.true_accept(t)),
    });
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "nodes": map.len(), "descriptor_dim": map.descriptor_dim(),
                "weights_id": meta.weights_id, "descriptor_kind": meta.descriptor_kind,
                "format_version": mcl_dlf::map::FORMAT_VERSION, "spacing": meta.spacing,
                "preprocess": meta.preprocess, "drives": meta.drives, "nodes_per_drive": per_drive,
                "cloud_points": map.cloud_points(), "bytes": bytes,
                "descriptor_calibration": calibration,
                "fine_calibration": meta.fine_calibration.as_ref().map(|c| serde_json::json!({
                    "correct_within_m": c.correct_within_m, "guess_offset_m": c.guess_offset_m,
                    "guess_yaw_deg": c.guess_yaw_deg,
                    "methods": c.methods.iter().map(|m| serde_json::json!({
                        "method": m.method, "criterion": m.criterion, "false_accept": m.false_accept,
                        "min_fitness": m.min_fitness, "min_inliers": m.min_inliers,
                        "true_accept": m.true_accept, "wrong_accepted": m.wrong_accepted,
                        "true_pairs": m.true_pairs, "false_pairs": m.false_pairs,
                        "right": m.right.len(), "wrong": m.wrong.len(),
                    })).collect::<Vec<_>>(),
                })),
            })
        );
        return Ok(());
    }
    println!("map          {}", a.map.display());
    println!("nodes        {}", map.len());
    println!(
        "descriptor   {:?}, {} values",
        meta.descriptor_kind,
        map.descriptor_dim()
    );
    println!("weights id   {}", meta.weights_id);
    println!("spacing      {} m", meta.spacing);
    println!(
        "cloud points {} ({} bytes on disk)",
        map.cloud_points(),
        bytes
    );
    for (d, n) in meta.drives.iter().zip(per_drive) {
        println!("  drive {d}: {n} nodes");
    }
    let fmt = |v: Vec<Option<f32>>| {
        v.iter()
            .map(|x| x.map_or("-".into(), |x| format!("{x:.4}")))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    println!(
        "descriptor calibration (distance quantiles 5 / 25 / 50 / 75 / 95 %):\n  \
         same place, other drive ({} pairs): {}\n  look-alike ≥ 25 m away ({} pairs): {}",
        cal.true_distances.len(),
        fmt(quantiles(&|q| cal.true_quantile(q))),
        cal.false_distances.len(),
        fmt(quantiles(&|q| cal.false_quantile(q))),
    );
    match threshold {
        Some(t) => println!(
            "  support distance {t:.4} (passes {:.0} % of look-alikes, {} of revisits)",
            100.0 * default_rate,
            cal.true_accept(t)
                .map_or("no".into(), |s| format!("{:.0} %", 100.0 * s)),
        ),
        None => println!("  support distance: none (no look-alike pairs on this map)"),
    }
    match &meta.fine_calibration {
        Some(c) => print!("{}", super::calibrate::describe(c)),
        None => println!(
            "fine-stage calibration: none (the localizer uses the config's thresholds; `mcl-dlf map calibrate` adds it)"
        ),
    }
    Ok(())
}
