//! `mcl-dlf serve --config FILE [--map MAP] [--weights W] [--state-dir DIR]`: the localization daemon. Flags
//! override the config file; without a config file the documented defaults apply. Argument handling only: the
//! library's `service::supervisor` does the work.

use anyhow::Result;
use clap::Args;
use mcl_dlf::service::supervisor::{Overrides, serve};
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
    /// Folder for the state file of saved robot poses (overrides `state_dir`).
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
}

/// Runs the daemon until SIGTERM or SIGINT (SIGHUP reloads); exits 0 after saving the robots' poses.
pub fn run(args: ServeArgs) -> Result<()> {
    let overrides = Overrides {
        map: args.map,
        weights: args.weights,
        state_dir: args.state_dir,
    };
    let exit = serve(args.config, overrides)?;
    tracing::info!("stopped: {exit:?}");
    Ok(())
}
