//! One module per subcommand: its clap arguments and its `run`. Library code does the work.

pub mod demo;
pub mod demo_report;
pub mod describe;
pub mod eval;
pub mod inspect;
pub mod map;
pub mod register;
pub mod replay;
pub mod serve;
pub mod simulate;
pub mod train;
pub mod weights;
