//! Synthetic campus simulator: a procedural world that changes with the seasons, drives on its path network, and
//! LiDAR scans rendered by ray casting (parry3d BVH, rayon), written in the NCLT on-disk layout so that the same
//! readers serve simulated and real data.
//!
//! Entry points: [`generate`] writes whole sessions; [`World::generate`] + [`World::scene`] + [`Lidar::scan`]
//! render scans at arbitrary poses and months in memory (REP-103 sensor frame) without touching files.
//! Everything is a pure function of (preset, seed, options): same inputs ⇒ byte-identical output.
//! This module must not read datasets or depend on the localizer; it only produces data.

pub mod drives;
pub mod lidar;
pub mod preview;
pub mod rng;
pub mod stats;
pub mod world;
pub mod writer;

pub use drives::{DriveSamples, DriveSpec, Role, ScanTrigger, plan_drives, sample_drive};
pub use lidar::{Lidar, SensorKind};
pub use world::{Conditions, Material, ObjectClass, Primitive, Scene, Solid, World, WorldPreset};
pub use writer::{DriveSummary, SimSummary, generate, nclt_from_rep103_pose};

use crate::cloud::CloudError;
use crate::geometry::{Pose, pose_from_xyz_rpy};
use std::path::PathBuf;
use thiserror::Error;

/// Errors of the simulator. Each names the offending argument or path.
#[derive(Debug, Error)]
pub enum SimError {
    /// The preset name is not one of tiny, demo, campus.
    #[error("unknown world preset {0:?} (expected tiny, demo or campus)")]
    UnknownPreset(String),
    /// The sensor name is not known.
    #[error("unknown sensor {0:?} (expected hdl32e, hdl64e, os1-128 or os1-128:2048)")]
    UnknownSensor(String),
    /// An option is out of range.
    #[error("invalid option --{name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The output folder exists and is not empty (pass `replace` to swap it atomically).
    #[error(
        "output folder {0} already exists and is not empty (use --force to replace it atomically)"
    )]
    OutputExists(PathBuf),
    /// A file-system operation failed.
    #[error("{path}: {source}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
    /// Writing a scan failed.
    #[error(transparent)]
    Cloud(#[from] CloudError),
    /// Encoding world.json or drawing a picture failed.
    #[error("{path}: {reason}")]
    Encode {
        /// Path involved.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
}

impl SimError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Options of a simulation run (every field has a default).
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    /// Sensor model.
    pub sensor: SensorKind,
    /// Metres of travel between scans (> 0). Ignored when `scan_rate` is set.
    pub scan_spacing: f64,
    /// Scans per second instead of spacing (10 = full rate).
    pub scan_rate: Option<f64>,
    /// Sensor pose on the robot body (REP-103, `T_body_sensor`).
    pub mount: Pose,
    /// Replace an existing non-empty output folder (atomically) instead of refusing.
    pub replace: bool,
    /// Only the first N drives of the plan (quick runs); `None` = all.
    pub max_drives: Option<usize>,
}

/// Default sensor mounting: 0.95 m above the body origin (which is 0.3 m above the ground), level, facing forward.
pub fn default_mount() -> Pose {
    pose_from_xyz_rpy(0.0, 0.0, 0.95, 0.0, 0.0, 0.0)
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            sensor: SensorKind::HDL32E,
            scan_spacing: 0.5,
            scan_rate: None,
            mount: default_mount(),
            replace: false,
            max_drives: None,
        }
    }
}

impl SimOptions {
    /// Checks ranges; returns the scan trigger.
    pub fn validate(&self) -> Result<ScanTrigger, SimError> {
        match self.sensor {
            SensorKind::Vlp16 { azimuth_steps }
            | SensorKind::Hdl32e { azimuth_steps }
            | SensorKind::Hdl64e { azimuth_steps }
                if !(90..=20_000).contains(&azimuth_steps) =>
            {
                return Err(SimError::InvalidOption {
                    name: "sensor",
                    reason: format!("{azimuth_steps} azimuth steps is not in 90..=20000"),
                });
            }
            SensorKind::Os1_128 { columns } if ![512, 1024, 2048].contains(&columns) => {
                return Err(SimError::InvalidOption {
                    name: "sensor",
                    reason: format!("OS1-128 columns must be 512, 1024 or 2048, not {columns}"),
                });
            }
            _ => {}
        }
        if let Some(rate) = self.scan_rate {
            if !(rate.is_finite() && rate > 0.0 && rate <= 100.0) {
                return Err(SimError::InvalidOption {
                    name: "scan-rate",
                    reason: format!("{rate} Hz is not in (0, 100]"),
                });
            }
            return Ok(ScanTrigger::Rate(rate));
        }
        if !(self.scan_spacing.is_finite() && self.scan_spacing > 0.0) {
            return Err(SimError::InvalidOption {
                name: "scan-spacing",
                reason: format!(
                    "{} m must be a positive number of metres",
                    self.scan_spacing
                ),
            });
        }
        Ok(ScanTrigger::Spacing(self.scan_spacing))
    }
}

/// Parses a preset name into a [`WorldPreset`], with the error the CLI shows.
pub fn parse_preset(name: &str) -> Result<WorldPreset, SimError> {
    WorldPreset::parse(name).ok_or_else(|| SimError::UnknownPreset(name.to_string()))
}
