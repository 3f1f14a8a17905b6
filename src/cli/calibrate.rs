//! `map build`'s fine-stage calibration and `mcl-dlf map calibrate`: argument handling and printing; the work
//! is in `mcl_dlf::localizer::calibrate`.

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use mcl_dlf::localizer::calibrate::{CalibrationOptions, calibrate_map};
use mcl_dlf::localizer::{FineConfig, FineStage};
use mcl_dlf::map::acceptance::{Criterion, FineCalibration, TRACK_WRONG_QUANTILE};
use mcl_dlf::map::format::{map_bytes, write_map};
use mcl_dlf::map::{Map, MapData};
use mcl_dlf::net::MinkUNeXtDescriptor;
use mcl_dlf::register::Method;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The calibration options shared by `map build` and `map calibrate`.
#[derive(Args, Debug, Clone)]
pub struct CalibrationArgs {
    /// Map nodes whose mapping scans calibrate the fine stage's acceptance thresholds (each registered against
    /// a true revisit and its far look-alikes, per method); 0 skips the calibration.
    #[arg(long, default_value_t = 100)]
    pub calibration_samples: usize,
    /// Look-alikes per sampled node (its best descriptor matches beyond 25 m, 10 m apart): the false pairs
    /// that set each threshold. Several, so that a 1 % rate is resolved on a small map.
    #[arg(long, default_value_t = 3)]
    pub calibration_lookalikes: usize,
    /// Methods to calibrate, comma separated. Default: icp and fpfh+icp, plus dlf and dlf+icp when a network is
    /// given (--local-weights, or --weights of a minkunext map).
    #[arg(long, value_delimiter = ',')]
    pub calibrate: Vec<Method>,
    /// Share of wrong registrations a calibrated threshold may let through.
    #[arg(long, default_value_t = 0.01)]
    pub false_accept: f64,
    /// Network weights for the deep local features of dlf / dlf+icp (default: --weights, if any).
    #[arg(long)]
    pub local_weights: Option<PathBuf>,
    /// Daemon or localizer config whose [localizer.fine] settings (voxel, ICP, RANSAC) the calibration runs with.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// Arguments of `map calibrate`.
#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// The map file (rewritten in place unless --out is given).
    pub map: PathBuf,
    /// Dataset root holding the map's mapping drives.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Output map file (default: the input, replaced atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub calibration: CalibrationArgs,
}

/// Measures the calibration of `data` (not yet written; `out` names it) and stores it in `data`'s metadata.
/// `weights` is the map's own network, if any (the default local-feature network).
pub fn calibrate_data(
    data: &mut MapData,
    out: &Path,
    dataset: &Path,
    weights: Option<&Path>,
    a: &CalibrationArgs,
) -> Result<()> {
    if a.calibration_samples == 0 {
        return Ok(());
    }
    let map = Arc::new(Map::from_bytes(out, map_bytes(out, data)?)?);
    let fine = match &a.config {
        Some(p) => super::eval::read_localizer_config(p)?.fine,
        None => FineConfig::default(),
    };
    let local = match a.local_weights.as_deref().or(weights) {
        Some(w) => {
            let (model, _) = mcl_dlf::net::weights::load_any(w)
                .with_context(|| format!("loading the local-feature network {}", w.display()))?;
            Some(Arc::new(MinkUNeXtDescriptor::new(model)))
        }
        None => None,
    };
    let methods: Vec<Method> = if a.calibrate.is_empty() {
        let mut m = vec![Method::Icp, Method::FpfhIcp];
        if local.is_some() {
            m.extend([Method::Dlf, Method::DlfIcp]);
        }
        m
    } else {
        a.calibrate.clone()
    };
    if let Some(m) = methods
        .iter()
        .find(|m| m.needs_network())
        .filter(|_| local.is_none())
    {
        anyhow::bail!("--calibrate {m} needs the local-feature network: give --local-weights W");
    }
    let stage = FineStage::new(
        map,
        local,
        FineConfig {
            method: mcl_dlf::localizer::FineMethod::None,
            ..fine
        },
    )?;
    let opts = CalibrationOptions {
        samples: a.calibration_samples,
        lookalikes: a.calibration_lookalikes,
        false_accept: a.false_accept,
        ..CalibrationOptions::default()
    };
    let bar = ProgressBar::new(a.calibration_samples.min(data.nodes.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("calibrating {pos}/{len} nodes [{elapsed_precise}]")
            .context("progress template")?,
    );
    let t0 = Instant::now();
    let c = calibrate_map(&stage, dataset, &methods, &opts, &|| bar.inc(1))?;
    bar.finish_and_clear();
    tracing::info!(
        seconds = t0.elapsed().as_secs_f64(),
        methods = methods.len(),
        "fine stage calibrated"
    );
    data.meta.fine_calibration = Some(c);
    Ok(())
}

/// Runs `map calibrate`.
pub fn run(a: CalibrateArgs) -> Result<()> {
    let map = Map::open(&a.map)?;
    let mut data = map.to_data();
    drop(map);
    let out = a.out.clone().unwrap_or_else(|| a.map.clone());
    calibrate_data(&mut data, &out, &a.dataset, None, &a.calibration)?;
    write_map(&out, &data)?;
    if let Some(c) = &data.meta.fine_calibration {
        print!("{}", describe(c));
    }
    println!("calibrated map → {}", out.display());
    Ok(())
}

/// The calibration as text, one line per method.
pub fn describe(c: &FineCalibration) -> String {
    let mut s = format!(
        "fine-stage calibration (guesses {:.1} m / {:.0}° off; right = within {:.1} m):\n",
        c.guess_offset_m, c.guess_yaw_deg, c.correct_within_m
    );
    for m in &c.methods {
        let (name, t) = match m.criterion {
            Criterion::Fitness => ("min_fitness", m.min_fitness.map(|v| format!("{v:.3}"))),
            Criterion::Inliers => ("min_inliers", m.min_inliers.map(|v| v.to_string())),
        };
        let q = |right| {
            [0.05, 0.5, 0.95]
                .map(|p| {
                    m.quantile(right, p)
                        .map_or("-".into(), |v| format!("{v:.3}"))
                })
                .join(" / ")
        };
        s += &format!(
            "  {:<9} {name} {} (≤ {:.0} % of wrong registrations pass); accepts {:.0} % of {} true pairs; \
             right {} [5/50/95 %: {}], wrong {} [{}]\n",
            m.method,
            t.unwrap_or_else(|| "-".into()),
            100.0 * m.false_accept,
            100.0 * m.true_accept,
            m.true_pairs,
            m.right.len(),
            q(true),
            m.wrong.len(),
            q(false),
        );
        if let Some(t) = m.track_min_fitness() {
            s += &format!(
                "  {:<9} track_min_fitness {t:.3} (from a tracked pose, within the track gate: the {:.0} % \
                 quantile of the wrong ones)\n",
                "",
                100.0 * TRACK_WRONG_QUANTILE
            );
        }
    }
    s
}
