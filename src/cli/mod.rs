//! One module per subcommand: its clap arguments and its `run`. Library code does the work.

pub mod inspect;
pub mod serve;
pub mod simulate;
