//! `mcl-dlf map build|info|plot`: argument handling only; the work is in `mcl_dlf::map`.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use mcl_dlf::map::builder::{BuildOptions, build_map};
use mcl_dlf::map::descriptor::{build_descriptor, parse_kind};
use mcl_dlf::map::format::write_map;
use mcl_dlf::map::plot::plot_map;
use mcl_dlf::map::{Map, Preprocess};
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
    let (descriptor, weights_id) = build_descriptor(kind, a.weights.as_deref())?;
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
    let data = build_map(
        &a.dataset,
        &a.sessions,
        descriptor.as_ref(),
        &weights_id,
        &opts,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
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
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "nodes": map.len(), "descriptor_dim": map.descriptor_dim(),
                "weights_id": meta.weights_id, "descriptor_kind": meta.descriptor_kind,
                "format_version": mcl_dlf::map::FORMAT_VERSION, "spacing": meta.spacing,
                "preprocess": meta.preprocess, "drives": meta.drives, "nodes_per_drive": per_drive,
                "cloud_points": map.cloud_points(), "bytes": bytes,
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
    Ok(())
}
