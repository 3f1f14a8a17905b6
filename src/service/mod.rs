//! The localization daemon (`mcl-dlf serve`): one resident map shared by many robots, fed over iceoryx2.
//!
//! - [`config`]: the TOML configuration with documented defaults.
//! - `shared_map`: loading the map and descriptor once (`shared_map::load_map_and_descriptor`).
//! - `wire`: wire ↔ library conversions and the input checks (pure).
//! - `robot`: one robot's localizer, inbox and worker on the compute pool.
//! - `outputs`: where a robot's poses go (iceoryx2, zenoh or both).
//! - `registry`: the one robot registry (the IPC thread's ports by robot, and the same robots for other threads).
//! - `session`: who may speak for a robot (per-robot session tokens with a lease; pure).
//! - `control`: the control protocol, a pure function of the request and a robot registry.
//! - `ports`: opening and draining the iceoryx2 ports (wake-up event, control server, per-robot services).
//! - `state`: the state file of saved robot poses, and what to resume from it.
//! - `handle`: the control plane's handle on the IPC thread (stop, reload, heartbeat, status line).
//! - `daemon`: the IPC thread, as wiring: a WaitSet on the wake-up event and the housekeeping tick.
//! - [`supervisor`]: the process: tokio control plane (signals, reload, systemd notify/watchdog, metrics).
//! - [`fleet`]: robots on other hosts over zenoh, and the daemons of one fleet (`[zenoh]`).
//! - `notify`: systemd notifications; `metrics`: Prometheus.
//! - [`ipc_env`]: iceoryx2's log routed through tracing, the iceoryx2 config in use, and why its folder is
//!   unusable.
//!
//! Nothing outside `service` imports it; it uses the localizer and never the other way round. It must never
//! panic or exit on client input: every bad input is answered with an `ErrorCode`.

pub mod config;
pub(crate) mod control;
pub(crate) mod daemon;
pub mod fleet;
#[doc(hidden)]
pub mod fuzzing;
pub(crate) mod handle;
pub mod ipc_env;
pub(crate) mod limits;
pub(crate) mod metrics;
pub(crate) mod notify;
pub(crate) mod outputs;
pub(crate) mod ports;
pub(crate) mod registry;
pub(crate) mod robot;
pub(crate) mod run_queue;
pub(crate) mod session;
pub(crate) mod shared_map;
pub(crate) mod state;
pub mod supervisor;
pub(crate) mod wire;

use std::path::PathBuf;
use thiserror::Error;

/// The iceoryx2 service flavour of the daemon: inter-process, with thread-safe ports (workers publish poses).
/// Clients may use plain `ipc::Service`; both meet on the same shared-memory services.
pub type Svc = iceoryx2::service::ipc_threadsafe::Service;

/// Errors that stop the daemon from starting or running (client input never produces one).
#[derive(Debug, Error)]
pub enum ServiceError {
    /// A file could not be read.
    #[error("{path}: {}", crate::errors::io_reason(.source))]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The config file is not valid.
    #[error("{path}: invalid configuration: {source}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// What is wrong, naming the key.
        #[source]
        source: config::ConfigError,
    },
    /// No map was configured.
    #[error("no map: set map.path in the config file or pass --map")]
    NoMap,
    /// The map path does not exist.
    #[error("{0}: map not found")]
    MapNotFound(PathBuf),
    /// The map could not be loaded.
    #[error("{path}: cannot load the map: {reason}")]
    Map {
        /// The map path.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The map file is corrupt, truncated or of another format version.
    #[error("cannot load the map file: {0}")]
    MapFile(#[source] crate::map::MapError),
    /// The map and the descriptor do not belong together (family, weights id or size).
    #[error("the map does not match the descriptor: {0}")]
    Mismatch(String),
    /// The map was built with MinkUNeXt and no weights were given.
    #[error(
        "{path}: the map was built with MinkUNeXt weights {weights_id}; pass them with --weights"
    )]
    NeedsWeights {
        /// The map file.
        path: PathBuf,
        /// The weights id recorded in the map.
        weights_id: String,
    },
    /// The weights file does not exist.
    #[error("{0}: weights not found")]
    WeightsNotFound(PathBuf),
    /// The weights file could not be loaded.
    #[error("{path}: cannot load the weights: {reason}")]
    Weights {
        /// The weights file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The state directory cannot be created or written (checked at start).
    #[error(
        "{path}: the state directory cannot be used ({}); pass --state-dir DIR or set state_dir in the config",
        crate::errors::io_reason(.source)
    )]
    StateDir {
        /// The folder.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A state file could not be written or read.
    #[error("{path}: state file: {reason}")]
    State {
        /// The state file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A feature this build of the daemon does not have yet.
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// An iceoryx2 call failed (creating the node, a service, a port or the WaitSet).
    #[error("iceoryx2: {what}: {reason}")]
    Ipc {
        /// What was being done.
        what: String,
        /// The iceoryx2 error.
        reason: String,
    },
    /// iceoryx2's resource folder belongs to another user.
    #[error(transparent)]
    IpcRoot(#[from] ipc_env::RootProblem),
    /// iceoryx2 does not accept the resource folder that `ipc.root_path` or `MCL_DLF_IPC_ROOT` names.
    #[error("ipc.root_path or MCL_DLF_IPC_ROOT: {0}")]
    IpcRootPath(#[from] mcl_dlf_proto::IpcRootError),
    /// A robot could not be added to the registry (registered already, or the registry is full).
    #[error("robot {robot}: {reason}")]
    Registry {
        /// The robot id.
        robot: String,
        /// Why.
        reason: String,
    },
    /// The zenoh transport could not be set up (`[zenoh]`).
    #[error(transparent)]
    Fleet(#[from] fleet::FleetError),
    /// The compute pool could not be built.
    #[error("worker pool: {0}")]
    Pool(String),
}

impl ServiceError {
    /// Shorthand for an iceoryx2 failure.
    pub fn ipc(what: impl Into<String>, e: impl std::fmt::Debug) -> Self {
        Self::Ipc {
            what: what.into(),
            reason: format!("{e:?}"),
        }
    }
}
