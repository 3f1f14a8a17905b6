//! One module per subcommand: its clap arguments and its `run`. Library code does the work.

pub mod calibrate;
pub mod demo;
pub mod demo_report;
pub mod describe;
pub mod eval;
pub mod inspect;
pub mod map;
pub mod register;
pub mod replay;
pub mod router;
pub mod serve;
pub mod simulate;
pub mod train;
pub mod watch;
pub mod weights;

/// Creates the folder an output file goes into (`out/scan.png` in a fresh clone has no `out/` yet).
pub fn create_parent(file: &std::path::Path) -> anyhow::Result<()> {
    if let Some(dir) = file.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| {
            anyhow::anyhow!(
                "{}: cannot create the folder for {}: {}",
                dir.display(),
                file.display(),
                mcl_dlf::errors::io_reason(&e)
            )
        })?;
    }
    Ok(())
}
