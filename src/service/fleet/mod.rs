//! Beyond one host: the daemon's robots over zenoh, and several daemons that share one fleet.
//!
//! - [`config`]: the `[zenoh]` section.
//! - `decode`: a remote robot's bytes as messages, with the error codes of iceoryx2's faults (pure).
//! - `ownership`: which daemon owns which remote robot, and who takes over a dead daemon's robots (pure).
//! - `link`: the zenoh session, its declarations and the mailboxes its callbacks fill for the IPC thread.
//! - [`session`]: what the daemon, `mcl-dlf router` and `mcl-dlf watch` share: the session config, a status read back.
//!
//! The daemon's IPC thread ([`super::daemon`]) drives all of it; a remote robot is the same `Robot` as a local
//! one, with other ports ([`super::ports`]). The key expressions are `mcl_dlf_proto::fleet_keys`.

pub mod config;
pub(crate) mod decode;
pub(crate) mod link;
pub(crate) mod ownership;
pub mod session;

pub use link::FleetError;
