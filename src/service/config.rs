//! The daemon's configuration: a TOML file (`config/mcl-dlf.toml` documents every key) whose every field has a
//! default, so a missing file or a partial one still gives a complete configuration; command-line flags override it.
//!
//! This module parses and checks settings; it must not open maps, ports or files other than the config file.

use super::ServiceError;
use crate::localizer::LocalizerConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Everything `mcl-dlf serve` reads from its config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// The map to serve.
    pub map: MapConfig,
    /// Network weights (MinkUNeXt safetensors); `None` means the built-in Scan Context descriptor.
    pub weights: Option<PathBuf>,
    /// Folder for state files (saved poses).
    pub state_dir: PathBuf,
    /// IPC limits.
    pub ipc: IpcConfig,
    /// Compute threads for the per-robot workers (0 = one per core).
    pub workers: usize,
    /// Nice value added to the worker threads (0..=19), so localization updates never delay the IPC thread's
    /// odometry answers when the cores are busy.
    pub worker_nice: i32,
    /// Robots served from the start (more can register at run time).
    pub robots: Vec<RobotConfig>,
    /// Per-robot localizer settings.
    pub localizer: LocalizerConfig,
    /// Resuming robots from the state file at start.
    pub resume: ResumeConfig,
    /// The optional Prometheus endpoint.
    pub metrics: MetricsConfig,
    /// The optional zenoh transport: robots on other hosts, and the daemons of one fleet.
    pub zenoh: super::fleet::config::ZenohConfig,
}

/// How saved poses are used at start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResumeConfig {
    /// Start robots from the poses saved at the last shutdown (when the map is the same).
    pub enabled: bool,
    /// Position standard deviation of a saved pose used as a prior, metres.
    pub sigma_xy: f64,
    /// Yaw standard deviation of a saved pose used as a prior, radians.
    pub sigma_yaw: f64,
    /// Seconds the drain at shutdown waits for running updates before the poses are saved.
    pub drain_timeout_s: f64,
    /// While serving, the state file is also written every this many seconds, so that a crash (SIGKILL, power
    /// loss) resumes from poses at most this old; 0 writes it at shutdown only.
    pub checkpoint_s: f64,
    /// A robot that was tracked (`tracking` or `unconfirmed`) at a save at most this many seconds before the
    /// restart resumes its track
    /// (status `unconfirmed` until an update supports it; its client's odometry carries the pose across the
    /// gap); after a longer stop, or without the saved odometry frame, the saved pose is a hint to verify
    /// (`converging` until confirmed). 0: always verify.
    pub track_within_s: f64,
}

impl Default for ResumeConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            sigma_xy: 2.0,
            sigma_yaw: 0.3,
            drain_timeout_s: 5.0,
            checkpoint_s: 5.0,
            track_within_s: 30.0,
        }
    }
}

/// The Prometheus metrics endpoint.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// `address:port` to serve `GET /metrics` on; must be a loopback address. Not set: no endpoint.
    pub listen: Option<String>,
}

impl MetricsConfig {
    /// The socket address, checked to be loopback.
    pub fn address(&self) -> Result<Option<std::net::SocketAddr>, String> {
        let Some(s) = &self.listen else {
            return Ok(None);
        };
        let a: std::net::SocketAddr = s
            .parse()
            .map_err(|e| format!("metrics.listen {s:?}: {e} (expected e.g. 127.0.0.1:9464)"))?;
        if !a.ip().is_loopback() {
            return Err(format!(
                "metrics.listen {s:?}: only loopback addresses are served"
            ));
        }
        Ok(Some(a))
    }
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            map: MapConfig::default(),
            weights: None,
            state_dir: default_state_dir(),
            ipc: IpcConfig::default(),
            workers: 0,
            worker_nice: 5,
            robots: Vec::new(),
            localizer: LocalizerConfig::default(),
            resume: ResumeConfig::default(),
            metrics: MetricsConfig::default(),
            zenoh: Default::default(),
        }
    }
}

/// The state directory when none is configured: `$STATE_DIRECTORY` under systemd (`StateDirectory=`; its first
/// entry), else `$XDG_STATE_HOME/mcl-dlf`, else `~/.local/state/mcl-dlf`: a folder the user owns, never one that
/// needs root.
pub fn default_state_dir() -> PathBuf {
    state_dir_from(|k| std::env::var_os(k))
}

fn state_dir_from(var: impl Fn(&str) -> Option<std::ffi::OsString>) -> PathBuf {
    let set = |k: &str| var(k).filter(|v| !v.is_empty());
    if let Some(v) = set("STATE_DIRECTORY") {
        let first = v
            .to_string_lossy()
            .split(':')
            .next()
            .unwrap_or("")
            .to_string();
        if !first.is_empty() {
            return PathBuf::from(first);
        }
    }
    if let Some(v) = set("XDG_STATE_HOME") {
        return Path::new(&v).join("mcl-dlf");
    }
    match set("HOME") {
        Some(h) => Path::new(&h).join(".local/state/mcl-dlf"),
        None => PathBuf::from("mcl-dlf-state"),
    }
}

/// Where the map comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapConfig {
    /// A map file built by `mcl-dlf map build` (memory-mapped), or a recorded session folder (NCLT, KITTI or UMH
    /// layout) whose ground-truth poses become Scan Context map nodes in memory.
    pub path: Option<PathBuf>,
    /// Spacing of map nodes along a session folder's trajectory, metres (map files carry their own).
    pub node_spacing_m: f64,
}

impl Default for MapConfig {
    fn default() -> Self {
        Self {
            path: None,
            node_spacing_m: 2.0,
        }
    }
}

/// Limits of the IPC layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IpcConfig {
    /// Scans with more points are rejected (`too_many_points`).
    pub max_points: usize,
    /// Most robots served at once.
    pub max_robots: usize,
    /// Most client processes notifying the daemon at once (size of the wake-up event service).
    pub max_clients: usize,
    /// Slots of each robot's odometry subscriber queue (odometry beyond it between wake-ups is lost, oldest first).
    pub odometry_buffer: usize,
    /// Checked scans that wait for a robot's worker. A scan arriving at a full queue pushes the oldest waiting one
    /// out, which is answered with `scan_dropped`: 1 keeps only the newest scan (the lowest latency).
    pub scan_queue_depth: usize,
    /// Memory of all robots' waiting scans together, MiB. A scan that would pass it is refused with
    /// `memory_limit` (it bounds what `max_robots` × `scan_queue_depth` × `max_points` may add up to).
    pub max_queued_mib: usize,
    /// Resident memory of the daemon, MiB, above which a register of a new robot is refused with
    /// `memory_limit` (measured every housekeeping tick; the robots already served keep being served).
    /// 0: no bound.
    pub max_resident_mib: usize,
    /// Most glibc malloc arenas (`mallopt(M_ARENA_MAX)`, set once at start, before the worker threads exist): each
    /// thread that allocates otherwise gets an arena of its own, up to 8 per core, whose freed pages stay resident.
    /// 0: the allocator's default. The environment's `MALLOC_ARENA_MAX`, where set, wins.
    pub allocator_arenas: usize,
    /// Interval of the housekeeping tick (dead-client cleanup, statistics), seconds.
    pub housekeeping_s: f64,
    /// How long a robot's session stays with a client that has gone silent, seconds: until then a register
    /// without the session's token is refused (`session_held`), afterwards it takes the robot over.
    pub session_lease_s: f64,
    /// iceoryx2's resource folder (nodes, services, sockets), an absolute path; its shared memory gets a prefix
    /// of its own (`mcl_dlf_proto::shm_prefix`). Clients name the same folder in `MCL_DLF_IPC_ROOT`. Unset: the
    /// daemon's own `MCL_DLF_IPC_ROOT`, else iceoryx2's own config (`/tmp/iceoryx2/` by default). Read at start;
    /// a reload keeps the folder in use.
    pub root_path: Option<String>,
}

impl Default for IpcConfig {
    fn default() -> Self {
        Self {
            max_points: 300_000,
            max_robots: 16,
            max_clients: 64,
            odometry_buffer: 64,
            scan_queue_depth: 1,
            max_queued_mib: 512,
            max_resident_mib: 0,
            allocator_arenas: 2,
            housekeeping_s: 1.0,
            session_lease_s: 10.0,
            root_path: None,
        }
    }
}

/// A robot served from the start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Its id (`[A-Za-z0-9_-]`, 1–31 bytes).
    pub id: String,
    /// Optional initial-pose hint in the map: x, y (m), yaw (rad).
    #[serde(default)]
    pub initial_pose: Option<[f64; 3]>,
    /// Position standard deviation of the hint, metres.
    #[serde(default = "default_sigma_xy")]
    pub sigma_xy: f64,
    /// Yaw standard deviation of the hint, radians.
    #[serde(default = "default_sigma_yaw")]
    pub sigma_yaw: f64,
}

fn default_sigma_xy() -> f64 {
    3.0
}

fn default_sigma_yaw() -> f64 {
    0.5
}

/// What is wrong with a configuration; every variant names the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Not TOML, a value of the wrong type, or an unknown key (the parser's message names it).
    #[error("{0}")]
    Parse(#[source] toml::de::Error),
    /// A value out of its range.
    #[error("{key} = {got} is out of range: allowed {allowed}")]
    OutOfRange {
        /// The key (`ipc.max_robots`).
        key: String,
        /// The value given.
        got: String,
        /// The allowed range.
        allowed: &'static str,
    },
    /// A value that is not acceptable for another reason.
    #[error("{key}: {reason}")]
    Invalid {
        /// The key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A `[localizer]` setting.
    #[error(transparent)]
    Localizer(#[from] crate::localizer::ConfigError),
}

fn check(
    key: &str,
    got: impl ToString,
    ok: bool,
    allowed: &'static str,
) -> Result<(), ConfigError> {
    if ok {
        return Ok(());
    }
    Err(ConfigError::OutOfRange {
        key: key.to_string(),
        got: got.to_string(),
        allowed,
    })
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    check(key, v, v.is_finite() && v > 0.0, "a finite number > 0")
}

impl ServiceConfig {
    /// Reads a config file; `None` gives the defaults.
    pub fn load(path: Option<&Path>) -> Result<Self, ServiceError> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path).map_err(|source| ServiceError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let config_err = |source| ServiceError::Config {
            path: path.to_path_buf(),
            source,
        };
        let mut cfg: Self = toml::from_str(&text).map_err(|e| config_err(ConfigError::Parse(e)))?;
        cfg.validate().map_err(config_err)?;
        // Paths written in the file are relative to the file's folder (flags stay relative to the working one).
        let base = path.parent().unwrap_or(Path::new(""));
        let table: toml::Table = toml::from_str(&text).unwrap_or_default();
        let rel = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(w) = cfg.weights.as_mut() {
            rel(w);
        }
        if let Some(m) = cfg.map.path.as_mut() {
            rel(m);
        }
        if table.contains_key("state_dir") {
            rel(&mut cfg.state_dir);
        }
        Ok(cfg)
    }

    /// Checks value ranges; the error names the key and the allowed range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ipc = &self.ipc;
        if let Some(root) = &ipc.root_path {
            mcl_dlf_proto::normalized_root(root).map_err(|e| ConfigError::Invalid {
                key: "ipc.root_path".into(),
                reason: e.to_string(),
            })?;
        }
        check(
            "ipc.max_points",
            ipc.max_points,
            ipc.max_points > 0,
            "an integer >= 1",
        )?;
        let n = ipc.max_robots;
        check("ipc.max_robots", n, (1..=1024).contains(&n), "1 to 1024")?;
        check(
            "ipc.max_clients",
            ipc.max_clients,
            ipc.max_clients > 0,
            "an integer >= 1",
        )?;
        let n = ipc.odometry_buffer;
        check("ipc.odometry_buffer", n, n > 0, "an integer >= 1")?;
        let n = ipc.scan_queue_depth;
        check("ipc.scan_queue_depth", n, (1..=64).contains(&n), "1 to 64")?;
        let n = ipc.max_queued_mib;
        check(
            "ipc.max_queued_mib",
            n,
            (1..=1 << 20).contains(&n),
            "1 to 1048576",
        )?;
        let n = ipc.max_resident_mib;
        check(
            "ipc.max_resident_mib",
            n,
            n <= 1 << 30,
            "0 (no bound) to 1073741824",
        )?;
        let n = ipc.allocator_arenas;
        check(
            "ipc.allocator_arenas",
            n,
            n <= 1024,
            "0 (the allocator's default) to 1024",
        )?;
        // Both become a `Duration`, which holds no more than u64 seconds: bounded well below that.
        let t = ipc.housekeeping_s;
        check(
            "ipc.housekeeping_s",
            t,
            t > 0.0 && t <= 3600.0,
            "0 < s <= 3600",
        )?;
        let t = ipc.session_lease_s;
        check(
            "ipc.session_lease_s",
            t,
            t > 0.0 && t <= 86_400.0,
            "0 < s <= 86400",
        )?;
        positive("map.node_spacing_m", self.map.node_spacing_m)?;
        let nice = self.worker_nice;
        check("worker_nice", nice, (0..=19).contains(&nice), "0 to 19")?;
        let r = &self.resume;
        positive("resume.sigma_xy", r.sigma_xy)?;
        positive("resume.sigma_yaw", r.sigma_yaw)?;
        let t = r.drain_timeout_s;
        check(
            "resume.drain_timeout_s",
            t,
            (0.0..=3600.0).contains(&t),
            "0 to 3600",
        )?;
        let t = r.checkpoint_s;
        check(
            "resume.checkpoint_s",
            t,
            (0.0..=86_400.0).contains(&t),
            "0 to 86400",
        )?;
        let t = r.track_within_s;
        check(
            "resume.track_within_s",
            t,
            (0.0..=3600.0).contains(&t),
            "0 to 3600",
        )?;
        self.metrics
            .address()
            .map_err(|reason| ConfigError::Invalid {
                key: "metrics.listen".into(),
                reason,
            })?;
        self.zenoh
            .validate()
            .map_err(|(key, reason)| ConfigError::Invalid { key, reason })?;
        let n = self.robots.len();
        check(
            "robots",
            n,
            n <= ipc.max_robots,
            "at most ipc.max_robots entries",
        )?;
        for r in &self.robots {
            let key = |name: &str| format!("robots[{:?}].{name}", r.id);
            mcl_dlf_proto::RobotId::new(&r.id).map_err(|e| ConfigError::Invalid {
                key: format!("robots.id {:?}", r.id),
                reason: e.to_string(),
            })?;
            positive(&key("sigma_xy"), r.sigma_xy)?;
            positive(&key("sigma_yaw"), r.sigma_yaw)?;
            if let Some(p) = r.initial_pose {
                check(
                    &key("initial_pose"),
                    format!("{p:?}"),
                    p.iter().all(|v| v.is_finite()),
                    "finite numbers",
                )?;
            }
        }
        self.localizer.validate("localizer")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_parses_and_equals_the_defaults_it_documents() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/mcl-dlf.toml"));
        let cfg = ServiceConfig::load(Some(path)).unwrap();
        // Every key at its default but `weights`, which names the shipped model (relative to the file).
        let model = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/../models/minkunext-tiny-sim.safetensors"
        ));
        assert!(model.is_file(), "{}", model.display());
        assert_eq!(
            cfg,
            ServiceConfig {
                weights: Some(model.to_path_buf()),
                ..ServiceConfig::default()
            }
        );
    }

    #[test]
    fn the_shipped_fleet_config_turns_on_zenoh_and_nothing_else() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/config/fleet.toml"));
        let cfg = ServiceConfig::load(Some(path)).unwrap();
        assert!(cfg.zenoh.enabled);
        assert_eq!(
            cfg.zenoh.mode,
            super::super::fleet::config::ZenohMode::Client
        );
        assert_eq!(cfg.zenoh.connect, ["tcp/127.0.0.1:7447"]);
        let mut rest = cfg.clone();
        rest.zenoh = ServiceConfig::default().zenoh;
        assert_eq!(rest, ServiceConfig::default());
    }

    #[test]
    fn the_state_dir_defaults_to_systemd_then_the_user() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| std::ffi::OsString::from(v))
            }
        };
        let all = env(&[
            ("STATE_DIRECTORY", "/var/lib/mcl-dlf:/var/lib/other"),
            ("XDG_STATE_HOME", "/x"),
            ("HOME", "/home/u"),
        ]);
        assert_eq!(state_dir_from(all), PathBuf::from("/var/lib/mcl-dlf"));
        let xdg = env(&[("XDG_STATE_HOME", "/x"), ("HOME", "/home/u")]);
        assert_eq!(state_dir_from(xdg), PathBuf::from("/x/mcl-dlf"));
        let home = env(&[("STATE_DIRECTORY", ""), ("HOME", "/home/u")]);
        assert_eq!(
            state_dir_from(home),
            PathBuf::from("/home/u/.local/state/mcl-dlf")
        );
    }

    #[test]
    fn paths_in_the_file_are_relative_to_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(
            &p,
            "weights = \"w.safetensors\"\nstate_dir = \"st\"\n[map]\npath = \"/abs.map\"\n",
        )
        .unwrap();
        let c = ServiceConfig::load(Some(&p)).unwrap();
        assert_eq!(c.weights, Some(dir.path().join("w.safetensors")));
        assert_eq!(c.state_dir, dir.path().join("st"));
        assert_eq!(c.map.path, Some(PathBuf::from("/abs.map")));
    }

    #[test]
    fn missing_keys_take_defaults_and_bad_values_name_the_key() {
        let cfg: ServiceConfig = toml::from_str("[ipc]\nmax_points = 5\n").unwrap();
        assert_eq!(cfg.ipc.max_points, 5);
        assert_eq!(cfg.ipc.max_robots, 16);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[[robots]]\nid = \"a/b\"\n").unwrap();
        let e = ServiceConfig::load(Some(&p)).unwrap_err().to_string();
        assert!(e.contains("robots.id") && e.contains("c.toml"), "{e}");
        std::fs::write(&p, "[ipc]\nmax_pointz = 5\n").unwrap();
        let e = ServiceConfig::load(Some(&p)).unwrap_err().to_string();
        assert!(e.contains("max_pointz"), "{e}");
        assert!(ServiceConfig::load(None).is_ok());
        std::fs::write(&p, "[metrics]\nlisten = \"0.0.0.0:9464\"\n").unwrap();
        let e = ServiceConfig::load(Some(&p)).unwrap_err().to_string();
        assert!(
            e.contains("metrics.listen") && e.contains("loopback"),
            "{e}"
        );
        std::fs::write(&p, "[metrics]\nlisten = \"127.0.0.1:9464\"\n").unwrap();
        let c = ServiceConfig::load(Some(&p)).unwrap();
        assert_eq!(c.metrics.address().unwrap().unwrap().port(), 9464);
        std::fs::write(&p, "[resume]\nsigma_xy = -1.0\n").unwrap();
        let e = ServiceConfig::load(Some(&p)).unwrap_err().to_string();
        assert!(e.contains("resume.sigma_xy"), "{e}");
    }

    #[test]
    fn every_section_refuses_unknown_keys_and_out_of_range_values() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        let load = |text: &str| {
            std::fs::write(&p, text).unwrap();
            ServiceConfig::load(Some(&p))
                .map(|_| ())
                .map_err(|e| e.to_string())
        };
        for (text, key) in [
            ("workerz = 2\n", "workerz"),
            ("[map]\nnode_spacing = 2.0\n", "node_spacing"),
            ("[ipc]\nmax_robot = 3\n", "max_robot"),
            ("[resume]\nenable = true\n", "enable"),
            ("[metrics]\nlisten_on = \"127.0.0.1:1\"\n", "listen_on"),
            ("[[robots]]\nid = \"r1\"\nsigma = 1.0\n", "sigma"),
            ("[localizer]\nupdate_distanse = 1.0\n", "update_distanse"),
            (
                "[localizer.mcl]\nb_closests = 10\n",
                "localizer.mcl.b_closests",
            ),
            (
                "[localizer.mcl.motion_noise]\nrot = 1.0\n",
                "localizer.mcl.motion_noise.rot",
            ),
            ("[localizer.fine]\nmin_fitnes = 0.5\n", "min_fitnes"),
        ] {
            let e = load(text).unwrap_err();
            assert!(e.contains(key) && e.contains("c.toml"), "{text:?}: {e}");
        }
        for (text, key, range) in [
            ("[ipc]\nmax_robots = 0\n", "ipc.max_robots", "1 to 1024"),
            (
                "[ipc]\nscan_queue_depth = 0\n",
                "ipc.scan_queue_depth",
                "1 to 64",
            ),
            (
                "[ipc]\nmax_queued_mib = 0\n",
                "ipc.max_queued_mib",
                "1 to 1048576",
            ),
            ("worker_nice = 40\n", "worker_nice", "0 to 19"),
            (
                "[localizer]\nmax_speed = 0.0\n",
                "localizer.max_speed",
                "> 0",
            ),
            (
                "[localizer.mcl]\nparticles_per_node = 0\n",
                "localizer.mcl.particles_per_node",
                "1 to 1000",
            ),
            (
                "[localizer.mcl]\nlikelihood_floor = 2.0\n",
                "localizer.mcl.likelihood_floor",
                "0 to 1",
            ),
            ("[localizer.fine]\nvoxel = -0.3\n", "voxel", "positive"),
            (
                "[ipc]\nroot_path = \"run/mcl-dlf\"\n",
                "ipc.root_path",
                "not an absolute path",
            ),
            (
                "[ipc]\nroot_path = \"/run/my folder\"\n",
                "ipc.root_path",
                "letters, digits",
            ),
        ] {
            let e = load(text).unwrap_err();
            assert!(e.contains(key) && e.contains(range), "{text:?}: {e}");
        }
    }
}
