//! `mcl-dlf simulate`: synthetic campus sessions in the NCLT layout, a one-scan preview picture, realism figures
//! and a scans-per-second benchmark. Argument handling only; the work is in `mcl_dlf::sim`.

use anyhow::{Context, Result, bail};
use clap::Args;
use mcl_dlf::geometry::pose_from_xyz_rpy;
use mcl_dlf::sim::{self, Conditions, Lidar, SensorKind, SimError, SimOptions, World, stats};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `simulate`.
#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// World preset: tiny (~100 m, tests), demo (~300 m), campus (~800 m).
    #[arg(long, default_value = "demo")]
    pub world: String,
    /// Seed of the world, the drives and the noise (same seed ⇒ same bytes).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (sessions), or the PNG file with --preview.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Sensor: vlp16, hdl32e, hdl64e (KITTI's), os1-128 (1024 columns) or os1-128:2048.
    #[arg(long, default_value = "hdl32e")]
    pub sensor: String,
    /// Metres of travel between scans.
    #[arg(long, default_value_t = 0.5)]
    pub scan_spacing: f64,
    /// Scans per second instead of spacing (10 = the sensor's full rate).
    #[arg(long)]
    pub scan_rate: Option<f64>,
    /// Sensor mounting on the body, REP-103: x,y,z (m),roll,pitch,yaw (deg). Default 0,0,0.95,0,0,0.
    #[arg(long, allow_hyphen_values = true)]
    pub mount: Option<String>,
    /// Replace an existing non-empty output folder (atomically: new folder renamed into place).
    #[arg(long)]
    pub force: bool,
    /// Only the first N drives of the preset's plan.
    #[arg(long)]
    pub drives: Option<usize>,
    /// Render one scan bird's-eye to --out (PNG) instead of writing sessions.
    #[arg(long)]
    pub preview: bool,
    /// Month of the preview / stats / bench scene (1–12).
    #[arg(long, default_value_t = 7)]
    pub month: u8,
    /// Preview sensor position and heading in the world: x,y,yaw(deg). Default: the network node nearest the centre.
    #[arg(long, allow_hyphen_values = true)]
    pub at: Option<String>,
    /// Print realism figures (points per scan, fraction within 50 m, ground and foliage by month) and exit.
    #[arg(long)]
    pub stats: bool,
    /// Benchmark: render N scans along the first drive and print scans per second.
    #[arg(long)]
    pub bench: Option<usize>,
    /// Print a JSON summary instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Parses `n` comma-separated numbers of option `--name`.
fn numbers(name: &'static str, text: &str, n: usize) -> Result<Vec<f64>, SimError> {
    let v: Result<Vec<f64>, _> = text.split(',').map(|t| t.trim().parse::<f64>()).collect();
    match v {
        Ok(v) if v.len() == n && v.iter().all(|x| x.is_finite()) => Ok(v),
        _ => Err(SimError::InvalidOption {
            name,
            reason: format!("{text:?} is not {n} comma-separated numbers"),
        }),
    }
}

fn options(args: &SimulateArgs) -> Result<SimOptions, SimError> {
    let sensor = SensorKind::parse(&args.sensor)
        .ok_or_else(|| SimError::UnknownSensor(args.sensor.clone()))?;
    let mount = match &args.mount {
        Some(text) => {
            let m = numbers("mount", text, 6)?;
            pose_from_xyz_rpy(
                m[0],
                m[1],
                m[2],
                m[3].to_radians(),
                m[4].to_radians(),
                m[5].to_radians(),
            )
        }
        None => sim::default_mount(),
    };
    let opts = SimOptions {
        sensor,
        scan_spacing: args.scan_spacing,
        scan_rate: args.scan_rate,
        mount,
        replace: args.force,
        max_drives: args.drives,
    };
    opts.validate()?;
    Ok(opts)
}

/// Runs `simulate`.
pub fn run(args: SimulateArgs) -> Result<()> {
    let preset = sim::parse_preset(&args.world)?;
    let opts = options(&args)?;
    if !(1..=12).contains(&args.month) {
        bail!(
            "invalid option --month: {} is not a month (1–12)",
            args.month
        );
    }
    if args.preview {
        let out = args.out.clone().context("--preview needs --out scan.png")?;
        return preview(preset, &args, &opts, &out);
    }
    if args.stats || args.bench.is_some() {
        return measure(preset, &args, &opts);
    }
    let out = args.out.clone().context("--out DIR is required")?;
    let t0 = Instant::now();
    let summary = sim::generate(preset, args.seed, &opts, &out)?;
    let secs = t0.elapsed().as_secs_f64();
    if args.json {
        println!(
            "{}",
            serde_json::json!({"summary": summary, "seconds": secs})
        );
        return Ok(());
    }
    println!(
        "{} world, seed {}, written to {} in {secs:.1} s",
        preset.name(),
        args.seed,
        out.display()
    );
    println!(
        "{:<12} {:<8} {:>5} {:>9} {:>8} {:>7} {:>7} {:>9} {:>10}",
        "session",
        "role",
        "month",
        "length m",
        "time s",
        "scans",
        "indoor",
        "pts/scan",
        "drift m/km"
    );
    for d in &summary.drives {
        println!(
            "{:<12} {:<8} {:>5} {:>9.0} {:>8.0} {:>7} {:>7} {:>9.0} {:>10.2}",
            d.date,
            format!("{:?}", d.role).to_lowercase(),
            d.month,
            d.length_m,
            d.duration_s,
            d.scans,
            d.indoor_scans,
            d.mean_points,
            d.drift_m_per_km
        );
    }
    Ok(())
}

fn preview(
    preset: sim::WorldPreset,
    args: &SimulateArgs,
    opts: &SimOptions,
    out: &std::path::Path,
) -> Result<()> {
    let world = World::generate(preset, args.seed);
    let (x, y, yaw) = match &args.at {
        Some(text) => {
            let a = numbers("at", text, 3)?;
            (a[0], a[1], a[2].to_radians())
        }
        None => {
            let n = world
                .nodes
                .iter()
                .min_by(|a, b| a.xy[0].hypot(a.xy[1]).total_cmp(&b.xy[0].hypot(b.xy[1])))
                .context("world has no nodes")?;
            (n.xy[0], n.xy[1], 0.0)
        }
    };
    let z = world.ground.height(x as f32, y as f32) as f64 + sim::drives::AXLE_HEIGHT;
    let sensor = pose_from_xyz_rpy(x, y, z, 0.0, 0.0, yaw) * opts.mount;
    let mut cond = Conditions::for_month(args.month);
    cond.variant = args.month as u64;
    let scene = world.scene(&cond);
    let cloud = Lidar::new(opts.sensor).scan(&scene, &sensor, args.seed);
    let title = format!(
        "One simulated {} scan from above ({} world, month {}, {} points)",
        opts.sensor.name(),
        preset.name(),
        args.month,
        cloud.len()
    );
    super::create_parent(out)?;
    sim::preview::draw_scan(&cloud, 50.0, 1000, &title, out)?;
    println!(
        "preview of {} points ({} world, month {}) written to {}",
        cloud.len(),
        preset.name(),
        args.month,
        out.display()
    );
    Ok(())
}

fn measure(preset: sim::WorldPreset, args: &SimulateArgs, opts: &SimOptions) -> Result<()> {
    let world = World::generate(preset, args.seed);
    let lidar = Lidar::new(opts.sensor);
    if let Some(n) = args.bench {
        let poses = stats::sample_poses(&world, opts, n.max(1));
        let b = stats::bench(&world, &lidar, &poses, args.month);
        if args.json {
            println!("{}", serde_json::to_string(&b)?);
        } else {
            println!(
                "{} scans ({}, {} world, month {}) on {} threads: {:.2} s, {:.1} scans/s, {:.2} M rays/s, {:.0} points/scan",
                b.scans,
                opts.sensor.name(),
                preset.name(),
                args.month,
                b.threads,
                b.seconds,
                b.scans_per_s,
                b.rays_per_s / 1e6,
                b.points_per_scan
            );
        }
    }
    if args.stats {
        let poses = stats::sample_poses(&world, opts, 40);
        let months = [1u8, 2, 4, 6, 8, 10];
        let figs = stats::month_figures(&world, &lidar, &poses, &months);
        if args.json {
            println!("{}", serde_json::to_string(&figs)?);
        } else {
            println!(
                "{:>5} {:>10} {:>8} {:>8} {:>9} {:>8} {:>9} {:>8} {:>8}",
                "month",
                "pts/scan",
                "<=50 m",
                "ground",
                "foliage",
                "parked",
                "building",
                "r50 m",
                "r99 m"
            );
            for f in figs {
                println!(
                    "{:>5} {:>10.0} {:>8.3} {:>8.3} {:>9.0} {:>8.0} {:>9.0} {:>8.1} {:>8.1}",
                    f.month,
                    f.points_per_scan,
                    f.within_50m,
                    f.ground_fraction,
                    f.foliage_points_per_scan,
                    f.parked_points_per_scan,
                    f.building_points_per_scan,
                    f.median_range_m,
                    f.p99_range_m
                );
            }
        }
    }
    Ok(())
}
