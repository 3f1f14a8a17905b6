//! `mcl-dlf-replay`: the replay client under its own name (the same code as `mcl-dlf replay`).

#[allow(dead_code)]
#[path = "cli/replay.rs"]
mod replay;

use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = replay::ReplayArgs::parse();
    replay::init_logging("warn");
    replay::main_with(args)
}
