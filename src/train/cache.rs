//! The training clouds, preprocessed once per run: every scan of a training set read, decoded, cropped,
//! normalised, voxel-downsampled and ground-filtered a single time ([`GlobalPreprocess::filtered`]), optionally
//! turned to the map frame's heading (north-up training), and kept in memory. Augmentation and quantisation
//! run on these clouds at every step; nothing re-reads a file or re-runs the ground RANSAC between epochs.

use super::TrainError;
use super::trainer::ScanSet;
use crate::cloud::PointCloud;
use crate::dataset::Session;
use crate::geometry::yaw_of;
use crate::net::preprocess::GlobalPreprocess;
use rayon::prelude::*;

/// The filtered clouds of a scan set, in normalised units, index-aligned with the set.
#[derive(Debug, Clone, Default)]
pub struct CloudCache {
    clouds: Vec<PointCloud>,
}

/// How a cached cloud is turned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heading {
    /// As the sensor saw it.
    Sensor,
    /// Turned by its ground-truth yaw, so that x points along the map frame's x (north-up).
    Map,
}

impl CloudCache {
    /// Preprocesses every scan of `set` (in parallel); `tick` is called once per scan.
    pub fn build(
        pre: &GlobalPreprocess,
        sessions: &[Session],
        set: &ScanSet,
        heading: Heading,
        tick: &(dyn Fn() + Sync),
    ) -> Result<Self, TrainError> {
        let clouds = set
            .items
            .par_iter()
            .map(|&(s, i)| {
                let session = &sessions[s];
                let raw = session
                    .read_scan(i)
                    .map_err(|e| TrainError::Data(format!("{}: {e}", session.name)))?;
                let filtered = pre
                    .filtered(&raw)
                    .map_err(|e| TrainError::Data(format!("{} scan {i}: {e}", session.name)))?;
                let out = match heading {
                    Heading::Sensor => filtered,
                    Heading::Map => {
                        let gt = session.ground_truth.get(i).ok_or_else(|| {
                            TrainError::Data(format!(
                                "{} scan {i}: no ground-truth pose to turn it north-up",
                                session.name
                            ))
                        })?;
                        turned(&filtered, yaw_of(gt))
                    }
                };
                tick();
                Ok(out)
            })
            .collect::<Result<Vec<_>, TrainError>>()?;
        Ok(Self { clouds })
    }

    /// The cached cloud of item `i` of the set.
    pub fn get(&self, i: usize) -> &PointCloud {
        &self.clouds[i]
    }

    /// Number of clouds.
    pub fn len(&self) -> usize {
        self.clouds.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.clouds.is_empty()
    }

    /// Points held, in all clouds.
    pub fn points(&self) -> usize {
        self.clouds.iter().map(PointCloud::len).sum()
    }
}

/// `cloud` turned by `yaw` radians about z.
pub fn turned(cloud: &PointCloud, yaw: f64) -> PointCloud {
    let rot = nalgebra::Isometry3::rotation(nalgebra::Vector3::z() * yaw);
    cloud.transformed(&rot)
}
