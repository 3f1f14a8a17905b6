//! `mcl-dlf weights init|import|info`: make freshly initialised MinkUNeXt weights, convert an official PyTorch
//! checkpoint to safetensors, or show a weights file's metadata.

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use mcl_dlf::net::pth::read_pth_checkpoint;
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
    /// Convert an official MinkUNeXt / MCL-DLF PyTorch checkpoint (.pth, zip format; a plain state_dict or one
    /// nested under model_state_dict / state_dict / model) to safetensors, checking every name and shape.
    Import {
        /// The .pth checkpoint.
        #[arg(long)]
        pth: PathBuf,
        /// Architecture the checkpoint must match.
        #[arg(long, default_value = "paper")]
        config: MinkConfig,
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
            super::create_parent(&out)?;
            weights::save(&model, &out, &name, &format!("kaiming init, seed {seed}"))
                .with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {} ({config}, seed {seed})", out.display());
        }
        WeightsAction::Import { pth, config, out } => {
            let ckpt = read_pth_checkpoint(&pth)?;
            let n = ckpt.tensors.len();
            let model = MinkUNeXt::from_state_dict(config, ckpt.tensors).with_context(|| {
                format!("{} does not fit the {config} architecture", pth.display())
            })?;
            let stem = pth
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let provenance = format!(
                "imported from {}{}{}",
                pth.display(),
                ckpt.nested_key
                    .map(|k| format!(" (state_dict under '{k}')"))
                    .unwrap_or_default(),
                if ckpt.stripped_prefix {
                    ", 'module.' prefix stripped"
                } else {
                    ""
                }
            );
            super::create_parent(&out)?;
            weights::save(&model, &out, &stem, &provenance)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "{}: {n} entries imported as config {config} → {}",
                pth.display(),
                out.display()
            );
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
