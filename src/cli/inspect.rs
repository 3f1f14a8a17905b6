//! `mcl-dlf inspect PATH [--json]`.

use anyhow::{Context, Result};
use clap::Args;
use mcl_dlf::cloud::nclt::read_velodyne_sync;
use std::path::PathBuf;

/// Arguments of `inspect`.
#[derive(Args, Debug)]
pub struct InspectArgs {
    /// A scan file or a session folder.
    pub path: PathBuf,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `inspect`.
pub fn run(args: InspectArgs) -> Result<()> {
    let cloud = read_velodyne_sync(&args.path).with_context(|| "reading scan")?;
    if args.json {
        println!(
            "{}",
            serde_json::json!({"format": "nclt", "points": cloud.len()})
        );
    } else {
        println!("format nclt, {} points", cloud.len());
    }
    Ok(())
}
