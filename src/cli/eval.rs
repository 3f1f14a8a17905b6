//! `mcl-dlf eval`: replays query drives through the localizer with the paper's protocol and writes the report.
//! Argument handling only; the work is in `mcl_dlf::eval`.

use anyhow::{Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use mcl_dlf::eval::plots::{plot_error_cdf, plot_snapshots, plot_trajectories};
use mcl_dlf::eval::report::{summary_json, write_report};
use mcl_dlf::eval::{FineEval, Protocol, replay_session_fine};
use mcl_dlf::localizer::{FineMethod, FineStage, LocalizerConfig};
use mcl_dlf::map::Map;
use mcl_dlf::map::descriptor::{build_descriptor, descriptor_for_map, parse_kind};
use mcl_dlf::net::MinkUNeXtDescriptor;
use mcl_dlf::net::descriptor::DescriptorKind;
use mcl_dlf::service::config::ServiceConfig;
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The map file (from `map build`).
    #[arg(long)]
    pub map: PathBuf,
    /// Dataset root holding the session folders.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Query sessions, comma separated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub sessions: Vec<String>,
    /// Descriptor (default: the map's).
    #[arg(long)]
    pub descriptor: Option<String>,
    /// Network weights: the global descriptor of a minkunext map (must be the ones it was built with) and the
    /// local features of dlf / dlf+icp (with a scancontext map they serve the local features only).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Fine registration: none, or a comma-separated list of icp, dlf, dlf+icp, fpfh, fpfh+icp, each evaluated
    /// on the same coarse updates (settings: `[localizer.fine]` of the daemon's `--config` file, or `[fine]` in a
    /// file of localizer keys).
    #[arg(long, value_delimiter = ',', default_value = "none")]
    pub fine: Vec<FineMethod>,
    /// Re-initialise the particles on all nodes every N updates (the paper: 20); 0 = continuous operation.
    #[arg(long, default_value_t = 20)]
    pub reinit_every: usize,
    /// Only the first N scans of each drive.
    #[arg(long)]
    pub max_scans: Option<usize>,
    /// Localizer / MCL settings: the daemon's config file (its `[localizer]` tables), or TOML with the localizer keys
    /// at the top level (`[mcl]`, `[fine]`); missing keys keep their defaults, unknown keys are an error.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the particle filter.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Report folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Print the summary as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The localizer settings of an `--config` file: the daemon's config file (any of its top-level keys present: its
/// `[localizer]` tables, the whole file checked as `serve` checks it), or a file with the localizer keys at the
/// top level. Unknown keys and
/// out-of-range values are errors that name the key.
pub(crate) fn read_localizer_config(path: &std::path::Path) -> Result<LocalizerConfig> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    const DAEMON_KEYS: [&str; 10] = [
        "localizer",
        "map",
        "weights",
        "state_dir",
        "ipc",
        "workers",
        "worker_nice",
        "robots",
        "resume",
        "metrics",
    ];
    let config = if DAEMON_KEYS.iter().any(|k| table.contains_key(*k)) {
        ServiceConfig::load(Some(path))?.localizer
    } else {
        let c: LocalizerConfig =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        c.validate("localizer")
            .map_err(|e| anyhow::anyhow!("{}: invalid configuration: {e}", path.display()))?;
        c
    };
    Ok(config)
}

/// Runs `eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let methods: Vec<_> = a.fine.iter().filter_map(|m| m.method()).collect();
    if methods.len() < a.fine.len() && !methods.is_empty() {
        bail!("invalid option --fine: none cannot be combined with other methods");
    }
    // The settings first: a typo stops the run before anything is loaded.
    let mut config = match &a.config {
        Some(p) => read_localizer_config(p)?,
        None => LocalizerConfig::default(),
    };
    let map = Arc::new(Map::open(&a.map)?);
    let kind = match &a.descriptor {
        Some(d) => parse_kind(d)?,
        None => map.meta().descriptor_kind,
    };
    let global_weights = match kind {
        DescriptorKind::Minkunext => a.weights.as_deref(),
        DescriptorKind::Scancontext => None,
    };
    // A map's own descriptor is rebuilt as the map names it (a Scan Context elevation range).
    let (descriptor, weights_id) = if kind == map.meta().descriptor_kind {
        descriptor_for_map(kind, global_weights, &map.meta().weights_id)?
    } else {
        build_descriptor(kind, global_weights)?
    };
    map.check_descriptor(kind, &weights_id)?;
    let nodes = Arc::new(map.nodes_for_mcl()?);
    config.mcl.seed = a.seed;
    let fine = if methods.is_empty() {
        None
    } else {
        let local = if methods.iter().any(|m| m.needs_network()) {
            let w = a.weights.as_deref().ok_or_else(|| {
                anyhow::anyhow!(
                    "--fine dlf / dlf+icp needs --weights W (the local-feature network)"
                )
            })?;
            let (model, _) = mcl_dlf::net::weights::load_any(w)?;
            Some(Arc::new(MinkUNeXtDescriptor::new(model)))
        } else {
            None
        };
        config.fine.method = FineMethod::Register(methods[0]);
        let stage = Arc::new(FineStage::new(map.clone(), local, config.fine)?);
        Some(FineEval {
            stage,
            methods: methods.clone(),
        })
    };
    let protocol = Protocol {
        reinit_every: a.reinit_every,
        max_scans: a.max_scans,
        ..Protocol::default()
    };
    let mut records = Vec::new();
    let mut truth = Vec::new();
    let mut skipped = serde_json::Map::new();
    let mut rejected = serde_json::Map::new();
    let mut first_snapshots = None;
    for name in &a.sessions {
        let session = mcl_dlf::dataset::open(&a.dataset.join(name))?;
        let bar = ProgressBar::new(session.len() as u64);
        bar.set_style(ProgressStyle::with_template(
            "{msg} {bar:30} {pos}/{len} scans [{elapsed_precise}<{eta}]",
        )?);
        bar.set_message(name.clone());
        let run = replay_session_fine(
            &session,
            nodes.clone(),
            descriptor.clone(),
            config,
            &protocol,
            fine.as_ref(),
            &|| bar.inc(1),
        )?;
        bar.finish_and_clear();
        skipped.insert(name.clone(), serde_json::to_value(&run.skipped)?);
        rejected.insert(name.clone(), serde_json::to_value(&run.odometry_rejected)?);
        if first_snapshots.is_none() {
            first_snapshots = Some(run.snapshots.clone());
        }
        truth.push(run.truth_path.clone());
        records.extend(run.records);
    }
    let fine_names: Vec<&str> = a.fine.iter().map(|m| m.name()).collect();
    let cache = fine.as_ref().map(|f| f.stage.cache_stats());
    let extra = serde_json::json!({
        "map": a.map, "weights_id": weights_id, "fine": fine_names.join(","), "reinit_every": a.reinit_every,
        "seed": a.seed, "skipped": skipped, "odometry_rejected": rejected, "fine_config": config.fine,
        "fine_cache": cache,
    });
    let title = if methods.is_empty() {
        "MCL-DLF coarse localization".to_string()
    } else {
        format!("MCL-DLF localization (fine: {})", fine_names.join(", "))
    };
    let summary = write_report(&a.out, &records, &title, extra)?;
    plot_trajectories(&a.out.join("trajectory.png"), &map, &truth, &records)?;
    plot_error_cdf(&a.out.join("error_cdf.png"), &records)?;
    if let Some(s) = first_snapshots {
        plot_snapshots(&a.out.join("particles.png"), &map, &s)?;
    }
    if a.json {
        println!("{}", summary_json(&summary));
    } else {
        print!(
            "{}",
            std::fs::read_to_string(a.out.join("tables.md")).unwrap_or_default()
        );
        println!("report in {}", a.out.display());
    }
    Ok(())
}
