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
    /// Train or fine-tune MinkUNeXt on mapping drives (positives/negatives from ground truth).
    Train(cli::train::TrainArgs),
    /// Place-recognition recall@1 / recall@1% of MinkUNeXt weights or Scan Context on recorded drives.
    Recall(cli::train::RecallArgs),
    /// Register two scans (icp, fpfh, fpfh+icp, dlf, dlf+icp) and print T_target_source, fitness, RMSE, inliers and time.
    Register(cli::register::RegisterArgs),
    /// Synthetic campus sessions in the NCLT layout (seasons, drives, odometry, LiDAR scans), or one preview scan.
    Simulate(cli::simulate::SimulateArgs),
    /// MinkUNeXt global descriptor of one scan: summary, voxels per tensor stride, timings (`--bench` for GFLOP/s).
    Describe(cli::describe::DescribeArgs),
    /// Network weights: `init` (Kaiming, seeded), `import` (an official .pth checkpoint) and `info`.
    Weights(cli::weights::WeightsArgs),
    /// Localization maps: build one from mapping drives, print its info, plot it.
    Map(cli::map::MapArgs),
    /// Replay query drives through the localizer and score them against ground truth (the paper's tables).
    Eval(cli::eval::EvalArgs),
    /// The localization daemon: one resident map, many robots over iceoryx2 shared memory.
    Serve(cli::serve::ServeArgs),
    /// Stream a recorded drive into the running daemon (iceoryx2, or zenoh from another host) and score its poses.
    Replay(cli::replay::ReplayArgs),
    /// A zenoh router for a fleet that spans hosts (robots and daemons connect to it).
    Router(cli::router::RouterArgs),
    /// The fleet's state over zenoh: each robot's status as the daemon that holds it publishes it.
    Watch(cli::watch::WatchArgs),
    /// The whole system on its embedded default: simulated campus → map → daemon → two robots over IPC → tables.
    Demo(cli::demo::DemoArgs),
}

fn main() -> ExitCode {
    single_threaded_candle_ops();
    let cli = Cli::parse();
    // The demo draws its own progress; library logs below warnings would only break its lines.
    let default_level = if matches!(cli.command, Command::Demo(_)) {
        "warn"
    } else {
        "info"
    };
    cli::replay::init_logging(default_level);
    let result = match cli.command {
        Command::Inspect(args) => cli::inspect::run(args),
        Command::Train(args) => cli::train::run_train(args),
        Command::Recall(args) => cli::train::run_recall(args),
        Command::Register(args) => cli::register::run(args),
        Command::Simulate(args) => cli::simulate::run(args),
        Command::Describe(args) => cli::describe::run(args),
        Command::Weights(args) => cli::weights::run(args),
        Command::Map(args) => cli::map::run(args),
        Command::Eval(args) => cli::eval::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Demo(args) => cli::demo::run(args),
        Command::Router(args) => cli::router::run(args),
        Command::Watch(args) => cli::watch::run(args),
        Command::Replay(args) => return cli::replay::main_with(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", mcl_dlf::errors::error_text(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

/// Candle's element-wise ops run on their own pool of pinned, spinning threads beside rayon's. On two cores
/// that pool and rayon's (which runs the sparse convolutions, where the arithmetic is) fight for the same CPUs:
/// on a busy machine 12 training batches took 10.4 s forward and 36.5 s backward with it, 6.2 s and 16.6 s
/// without (`mcl-dlf train`, session 7). Unless the user chose a
/// count, candle runs its element-wise ops on the calling thread. Called first thing in `main`, before any
/// other thread exists.
fn single_threaded_candle_ops() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: no other thread runs yet, so nothing reads the environment concurrently.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}
