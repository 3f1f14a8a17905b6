//! The `mcl-dlf` command line: argument parsing and dispatch only; each subcommand lives in `cli/`.

mod cli;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// MCL-DLF: coarse-to-fine 3D LiDAR localization with deep local features.
#[derive(Parser, Debug)]
#[command(name = "mcl-dlf", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Describe a scan file or a session folder (format, points, bounds, ranges, time span, poses).
    Inspect(cli::inspect::InspectArgs),
    /// Synthetic campus sessions in the NCLT layout (seasons, drives, odometry, LiDAR scans), or one preview scan.
    Simulate(cli::simulate::SimulateArgs),
    /// The localization daemon: one resident map, many robots over iceoryx2 shared memory.
    Serve(cli::serve::ServeArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect(args) => cli::inspect::run(args),
        Command::Simulate(args) => cli::simulate::run(args),
        Command::Serve(args) => cli::serve::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
