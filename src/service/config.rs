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
}

impl Default for ResumeConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            sigma_xy: 2.0,
            sigma_yaw: 0.3,
            drain_timeout_s: 5.0,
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
            state_dir: PathBuf::from("/var/lib/mcl-dlf"),
            ipc: IpcConfig::default(),
            workers: 0,
            worker_nice: 5,
            robots: Vec::new(),
            localizer: LocalizerConfig::default(),
            resume: ResumeConfig::default(),
            metrics: MetricsConfig::default(),
        }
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
    /// Interval of the housekeeping tick (dead-client cleanup, statistics), seconds.
    pub housekeeping_s: f64,
}

impl Default for IpcConfig {
    fn default() -> Self {
        Self {
            max_points: 300_000,
            max_robots: 16,
            max_clients: 64,
            odometry_buffer: 64,
            housekeeping_s: 1.0,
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
        let cfg: Self = toml::from_str(&text).map_err(|e| ServiceError::Config {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        cfg.validate().map_err(|reason| ServiceError::Config {
            path: path.to_path_buf(),
            reason,
        })?;
        Ok(cfg)
    }

    /// Checks value ranges; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.ipc.max_points == 0 {
            return Err("ipc.max_points must be > 0".into());
        }
        if self.ipc.max_robots == 0 || self.ipc.max_robots > 1024 {
            return Err("ipc.max_robots must be in 1..=1024".into());
        }
        if self.ipc.max_clients == 0 {
            return Err("ipc.max_clients must be > 0".into());
        }
        if self.ipc.odometry_buffer == 0 {
            return Err("ipc.odometry_buffer must be > 0".into());
        }
        if !(self.ipc.housekeeping_s.is_finite() && self.ipc.housekeeping_s > 0.0) {
            return Err("ipc.housekeeping_s must be a positive number".into());
        }
        if !(self.map.node_spacing_m.is_finite() && self.map.node_spacing_m > 0.0) {
            return Err("map.node_spacing_m must be a positive number".into());
        }
        if !(0..=19).contains(&self.worker_nice) {
            return Err("worker_nice must be in 0..=19".into());
        }
        let r = &self.resume;
        if !(r.sigma_xy.is_finite()
            && r.sigma_xy > 0.0
            && r.sigma_yaw.is_finite()
            && r.sigma_yaw > 0.0)
        {
            return Err("resume.sigma_xy and resume.sigma_yaw must be positive numbers".into());
        }
        if !(r.drain_timeout_s.is_finite() && r.drain_timeout_s >= 0.0) {
            return Err("resume.drain_timeout_s must be a number >= 0".into());
        }
        self.metrics.address()?;
        if self.robots.len() > self.ipc.max_robots {
            return Err(format!(
                "{} robots configured but ipc.max_robots is {}",
                self.robots.len(),
                self.ipc.max_robots
            ));
        }
        for r in &self.robots {
            mcl_dlf_proto::RobotId::new(&r.id).map_err(|e| format!("robots.id {:?}: {e}", r.id))?;
            if !(r.sigma_xy > 0.0 && r.sigma_yaw > 0.0) {
                return Err(format!(
                    "robots {:?}: sigma_xy and sigma_yaw must be > 0",
                    r.id
                ));
            }
            if let Some(p) = r.initial_pose
                && p.iter().any(|v| !v.is_finite())
            {
                return Err(format!("robots {:?}: initial_pose must be finite", r.id));
            }
        }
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
        assert_eq!(cfg, ServiceConfig::default());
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
}
