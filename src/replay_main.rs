//! `mcl-dlf-replay`: the replay client under its own name (the same code as `mcl-dlf replay`).

#[allow(dead_code)]
#[path = "cli/replay.rs"]
mod replay;

use clap::Parser;

fn main() -> std::process::ExitCode {
    replay::main_with(replay::ReplayArgs::parse())
}
