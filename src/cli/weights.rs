//! `mcl-dlf weights init|info`: make freshly initialised MinkUNeXt weights, or show a weights file's metadata.
//! (`weights import --pth` is wired by the lead once the `.pth` reader lands: it is
//! `net::pth::read_pth_state_dict` followed by `MinkUNeXt::from_state_dict` and `net::weights::save`.)

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use mcl_dlf::net::{MinkConfig, MinkUNeXt, weights};
use std::path::PathBuf;

/// Arguments of `weights`.
#[derive(Args, Debug)]
pub struct WeightsArgs {
    #[command(subcommand)]
    pub action: WeightsAction,
}

/// What `weights` does.
#[derive(Subcommand, Debug)]
pub enum WeightsAction {
    /// Write Kaiming-initialised weights (the reference's initialisation) as safetensors.
    Init {
        /// Architecture: paper (512-d, official widths), small (×0.5, 256-d) or tiny (×0.25, 128-d).
        #[arg(long, default_value = "tiny")]
        config: MinkConfig,
        /// Seed of the initialisation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output safetensors file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Print a weights file's metadata (config, name, provenance) and entry count.
    Info {
        /// A safetensors weights file.
        path: PathBuf,
    },
}

/// Runs `weights`.
pub fn run(args: WeightsArgs) -> Result<()> {
    match args.action {
        WeightsAction::Init { config, seed, out } => {
            let model = MinkUNeXt::init(config, seed)?;
            let name = format!("minkunext-{config}-init-{seed}");
            weights::save(&model, &out, &name, &format!("kaiming init, seed {seed}"))
                .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} ({config}, seed {seed})", out.display());
        }
        WeightsAction::Info { path } => {
            let (info, entries) = weights::read(&path)?;
            let params: usize = entries.iter().map(|(_, t)| t.elem_count()).sum();
            println!(
                "{}: config {}, name {}, provenance {}, {} entries, {} values",
                path.display(),
                info.config,
                info.name,
                info.provenance,
                entries.len(),
                params
            );
        }
    }
    Ok(())
}
