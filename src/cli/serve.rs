//! `mcl-dlf serve --config FILE [--map MAP] [--weights W] [--state-dir DIR]`: the localization daemon. Flags
//! override the config file; without a config file the documented defaults apply. Argument handling only: the
//! library's `service` module does the work.

use anyhow::{Context, Result};
use clap::Args;
use mcl_dlf::service::config::ServiceConfig;
use mcl_dlf::service::daemon::{Daemon, RunExit};
use mcl_dlf::service::shared_map::load_map_and_descriptor;
use std::path::PathBuf;

/// Arguments of `serve`.
#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Config file (TOML, every key documented in config/mcl-dlf.toml). Without it the defaults apply.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The map: a map file from `mcl-dlf map build`, or a recorded session folder (overrides map.path).
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// MinkUNeXt weights the map was built with (overrides `weights`; Scan Context maps take none).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Folder for state files (overrides `state_dir`).
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
}

/// Runs the daemon until SIGTERM or SIGINT.
pub fn run(args: ServeArgs) -> Result<()> {
    let mut config = ServiceConfig::load(args.config.as_deref())?;
    if let Some(m) = args.map {
        config.map.path = Some(m);
    }
    if let Some(w) = args.weights {
        config.weights = Some(w);
    }
    if let Some(s) = args.state_dir {
        config.state_dir = s;
    }
    config
        .validate()
        .map_err(|reason| anyhow::anyhow!("invalid configuration: {reason}"))?;
    let t0 = std::time::Instant::now();
    let map = load_map_and_descriptor(&config)?;
    tracing::info!(
        nodes = map.nodes.len(),
        map = map.map_id.as_str(),
        "map loaded in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let mut daemon = Daemon::new(config, map).context("starting the daemon")?;
    let exit = daemon.run()?;
    tracing::info!("stopping: {exit:?}");
    match exit {
        RunExit::Terminated | RunExit::Interrupted | RunExit::Stopped => Ok(()),
    }
}
