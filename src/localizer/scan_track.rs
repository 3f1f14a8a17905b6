//! Scan-rate tracking: between two MCL updates, every scan of a tracked robot is registered against a local map
//! built from the clouds of the map nodes around its estimate (point-to-plane ICP, warm-started from the fused
//! pose `T_map_odom · T_odom_base`, a Huber kernel), and an accepted registration becomes a fix of its own.
//!
//! The MCL and fine-stage updates keep running every `update_distance` as the monitor: tracking is armed only by
//! an update that leaves the robot `tracking` with an accepted fine registration, and disarmed by any other
//! update, by `max_failures` rejected registrations in a row, or by an update whose pose disagrees with the
//! tracked one by more than `max_disagreement_m` (the robot is handed back to the MCL; a kidnapping is then
//! found by the usual rules). One exception: an update the tracker leaves `tracking` whose registrations were all
//! rejected registers its own scan as tracking does, and an accepted one is that update's fix; tracking then stays
//! armed for up to `max_failures` − 1 such updates in a row. This module holds the local map and the decision; the localizer feeds it.
//!
//! Off the map (the estimate farther than [`OFF_MAP_M`] from every node) a scan that the map's clouds reject is
//! registered against the robot's own recent scans instead: LiDAR odometry over a sliding window of keyframes, one
//! per `keyframe_m` of travel, each placed at its accepted registration. Such a fix is [`Anchor::OwnScans`]; its
//! covariance grows with the travel since the last fix anchored to the map (`drift_per_m`), and the first scan
//! that the map accepts again re-attaches the track. A kidnapping on the map never reaches this fallback. Where
//! tracking was disarmed off the map, an update held on dead reckoning starts a new chain of own scans from the
//! held pose ([`ScanTracker::seed_off_map`]), within `max_odometry_m` of the last fix anchored to the map.

use crate::cloud::PointCloud;
use crate::cloud::filters::try_voxel_downsample;
use crate::cloud::normals::{NormalParams, estimate_normals};
use crate::geometry::Pose;
use crate::localizer::fine::FineStage;
use crate::localizer::tracker::OFF_MAP_M;
use crate::mcl::MapNodes;
use crate::register::RegistrationError;
use crate::register::icp::{IcpParams, IcpResult, RobustKernel};
use crate::register::local_map::{LocalMap, LocalMapError, Neighbourhood};
use nalgebra::{Matrix6, Point3};
use std::collections::VecDeque;
use std::fmt;

/// `[localizer.scan_tracking]`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScanTrackingConfig {
    /// Register every scan of a tracked robot between MCL updates and publish a fix for it.
    pub enabled: bool,
    /// Voxel of the scan before registration, metres.
    pub scan_voxel: f32,
    /// Spacing of the local map's points (one per voxel of this size), metres.
    pub map_voxel: f32,
    /// Map nodes whose clouds make up the local map: the ones nearest to the estimate.
    pub nodes: usize,
    /// The estimate's travel after which the local map's nodes are chosen again, metres.
    pub refresh_m: f64,
    /// Correspondence distance (also the search cell's size), metres.
    pub max_correspondence_m: f64,
    /// Search cells around a point's own: 1, 7 or 27 (`one`, `seven`, `twentyseven`).
    pub neighbourhood: Neighbourhood,
    /// Huber kernel scale on the point-to-plane residual, metres.
    pub huber_m: f64,
    /// Gauss–Newton iteration limit.
    pub max_iterations: usize,
    /// A registration is accepted when this share of the scan's points has a correspondence, at least (on the
    /// tiny world a June scan against January nodes scored 0.41–0.47 where it was, 0.08 after a kidnapping).
    pub min_fitness: f64,
    /// ...and when it moves the warm start by at most this, metres (the odometry between two scans is
    /// centimetres off; a larger correction is a wrong convergence).
    pub max_correction_m: f64,
    /// Rejected registrations in a row after which tracking is disarmed until the next confirming update.
    pub max_failures: usize,
    /// An MCL update whose pose is farther than this from the tracked pose disarms tracking, metres.
    pub max_disagreement_m: f64,
    /// Off the map, register a scan that the map rejects against the robot's own recent scans (LiDAR odometry),
    /// so that tracking goes on through a stretch the mapping drives did not cover.
    pub off_map_odometry: bool,
    /// Own scans kept for that: the last ones accepted, one per `keyframe_m` of travel.
    pub keyframes: usize,
    /// See `keyframes`, metres.
    pub keyframe_m: f64,
    /// A registration against the own scans is accepted when this share of the scan's points has a
    /// correspondence, at least (a scan against its own predecessors scores far above one against months-old
    /// map clouds).
    pub odometry_min_fitness: f64,
    /// Position standard deviation that a fix against the own scans adds per metre driven since the last fix
    /// anchored to the map (LiDAR odometry's drift), metres per metre; its yaw adds a twentieth of it in radians.
    pub drift_per_m: f64,
    /// Travel off the map after which the own scans are no longer registered against (at `drift_per_m`, the
    /// position's standard deviation has grown to `drift_per_m · max_odometry_m`): tracking then disarms, and
    /// the tracker's dead-reckoning hold and its rules for a robot that does not come back apply, metres.
    pub max_odometry_m: f64,
}

impl Default for ScanTrackingConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            scan_voxel: 0.5,
            map_voxel: 0.25,
            nodes: 3,
            refresh_m: 1.0,
            max_correspondence_m: 0.5,
            neighbourhood: Neighbourhood::Seven,
            huber_m: 0.1,
            max_iterations: 15,
            min_fitness: 0.3,
            max_correction_m: 0.5,
            max_failures: 3,
            max_disagreement_m: 1.0,
            off_map_odometry: true,
            keyframes: 10,
            keyframe_m: 1.0,
            odometry_min_fitness: 0.6,
            drift_per_m: 0.02,
            max_odometry_m: 250.0,
        }
    }
}

/// Normals of the local map's points: 20 neighbours within 1 m, turned toward the node's sensor.
const MAP_NORMALS: NormalParams = NormalParams {
    k: 20,
    radius: Some(1.0),
    viewpoint: Point3::new(0.0, 0.0, 0.0),
};

/// Normals of the own keyframes (one point per `scan_voxel`, sparser than the map's clouds): 12 neighbours within
/// 1.5 m, turned toward the sensor.
const OWN_NORMALS: NormalParams = NormalParams {
    k: 12,
    radius: Some(1.5),
    viewpoint: Point3::new(0.0, 0.0, 0.0),
};

/// Smallest standard deviations a tracked fix claims (the map nodes' own error, and what ICP's Hessian leaves out:
/// correlated residuals): position, metres, and angles, radians.
/// Points (after the scan voxel) that a scan must keep to start a chain of own scans: a blocked or blinded
/// sensor's scan keeps a handful, a scene's thousands.
const MIN_SEED_POINTS: usize = 100;
const MIN_SIGMA_M: f64 = 0.02;
const MIN_SIGMA_RAD: f64 = 0.002;
/// Residual variance floor of the Hessian covariance (1 cm point-to-plane), m².
const MIN_RESIDUAL_VARIANCE: f64 = 1e-4;

/// Why a scan got no tracked fix.
#[derive(Debug, Clone, PartialEq)]
pub enum TrackRejection {
    /// Too few of the scan's points found a map point.
    LowFitness {
        /// Share of points with a correspondence.
        fitness: f64,
    },
    /// The registration moved the warm start too far.
    Correction {
        /// Distance moved, metres.
        metres: f64,
    },
    /// The registration failed (too few correspondences, a bad scan): the registration error's text.
    Failed(String),
    /// The local map could not be built (no node cloud near the estimate).
    NoLocalMap(String),
    /// Off the map for longer than `max_odometry_m` since the map last anchored a fix.
    OdometryTooLong {
        /// Metres driven since then.
        metres: f64,
    },
}

impl fmt::Display for TrackRejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::LowFitness { fitness } => write!(f, "tracking fitness {fitness:.3} is too low"),
            Self::Correction { metres } => {
                write!(f, "tracking moved the odometry's pose by {metres:.2} m")
            }
            Self::Failed(e) => write!(f, "tracking registration failed: {e}"),
            Self::NoLocalMap(why) => write!(f, "no local map: {why}"),
            Self::OdometryTooLong { metres } => write!(
                f,
                "{metres:.0} m off the map on LiDAR odometry, beyond max_odometry_m"
            ),
        }
    }
}

/// What an accepted scan registration was registered against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Anchor {
    /// The clouds of the map nodes around the estimate.
    Map,
    /// The robot's own recent scans, off the map (LiDAR odometry).
    OwnScans {
        /// Metres driven since the last fix anchored to the map.
        since_map_m: f64,
    },
}

/// An accepted scan registration.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracked {
    /// `T_map_base`.
    pub pose: Pose,
    /// Covariance over (x, y, z, roll, pitch, yaw), from the registration's Hessian.
    pub covariance: Matrix6<f64>,
    /// The registration.
    pub result: IcpResult,
    /// Points of the scan registered, and of the local map.
    pub scan_points: usize,
    /// Points of the local map (or of the own scans, off the map).
    pub map_points: usize,
    /// What it was registered against.
    pub anchor: Anchor,
}

/// One of the robot's own scans: downsampled, in the base frame, at its accepted registration `T_map_base`.
struct Keyframe {
    id: usize,
    pose: Pose,
    cloud: PointCloud,
}

/// The robot's own recent scans and the local map made of them (filled only when a scan needs it).
struct OwnScans {
    keyframes: VecDeque<Keyframe>,
    local: LocalMap,
    next_id: usize,
    /// Travel since the last fix anchored to the map, metres, and the last fix's pose.
    since_map_m: f64,
    last: Option<Pose>,
}

/// Whether tracking runs, and why not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    /// Waiting for an update that confirms the track.
    Disarmed,
    /// Every scan between updates is registered; the count of rejections in a row.
    Armed { failures: usize },
}

/// The tracking state of one robot: its local map and its mode.
pub(crate) struct ScanTracker {
    config: ScanTrackingConfig,
    local: LocalMap,
    refreshed_at: Option<[f64; 2]>,
    mode: Mode,
    /// Updates in a row that left the track neither confirmed nor refuted.
    unconfirmed: usize,
    own: OwnScans,
}

impl fmt::Debug for ScanTracker {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ScanTracker")
            .field("mode", &self.mode)
            .field("local", &self.local)
            .finish()
    }
}

impl ScanTracker {
    /// A disarmed tracker with an empty local map.
    pub(crate) fn new(config: ScanTrackingConfig) -> Result<Self, LocalMapError> {
        let local = LocalMap::new(
            config.max_correspondence_m as f32,
            config.map_voxel,
            config.neighbourhood,
        )?;
        let own = OwnScans {
            keyframes: VecDeque::new(),
            local: LocalMap::new(
                config.max_correspondence_m as f32,
                config.map_voxel,
                config.neighbourhood,
            )?,
            next_id: 0,
            since_map_m: 0.0,
            last: None,
        };
        Ok(Self {
            config,
            local,
            refreshed_at: None,
            mode: Mode::Disarmed,
            unconfirmed: 0,
            own,
        })
    }

    /// Whether an update's fine pose continues the track: within `max_correction_m` of the tracked pose, as a
    /// registration between updates must be.
    pub(crate) fn continues(&self, fine: &Pose, tracked: &Pose) -> bool {
        (fine.translation.vector - tracked.translation.vector).norm()
            <= self.config.max_correction_m
    }

    /// Whether the next scan between updates is registered.
    pub(crate) fn armed(&self) -> bool {
        matches!(self.mode, Mode::Armed { .. })
    }

    /// After an MCL update with output `pose`: armed when `confirmed` (tracking, fine registration accepted) and
    /// the pose agrees with where tracking had the robot (`tracked`, the fused pose before the update's own
    /// correction); disarmed otherwise. Returns the disagreement that disarmed it, if that was the reason.
    pub(crate) fn after_update(
        &mut self,
        confirmed: bool,
        pose: &Pose,
        tracked: Option<&Pose>,
    ) -> Option<f64> {
        let gap = tracked
            .filter(|_| self.armed())
            .map(|t| (t.translation.vector - pose.translation.vector).norm())
            .filter(|&d| d > self.config.max_disagreement_m);
        self.unconfirmed = 0;
        if confirmed && gap.is_none() {
            self.mode = Mode::Armed { failures: 0 };
            self.own.anchored(pose, tracked);
        } else {
            self.disarm();
        }
        gap
    }

    /// Back to nothing known (a reset, a pose hint, a new odometry stream): disarmed, and the travel since the
    /// map last anchored a fix is forgotten, so no chain of own scans can start again before the map anchors one.
    pub(crate) fn forget(&mut self) {
        self.disarm();
        self.own.since_map_m = 0.0;
        self.own.last = None;
    }

    /// Off the map with tracking disarmed, an update that the tracker holds on dead reckoning at `pose`
    /// (`T_map_base`): a new chain of own scans starts there with `scan` (base frame) its first keyframe, and
    /// tracking is armed, so the scans that follow are LiDAR odometry from the held pose instead of dead
    /// reckoning. Refused on the map, when `off_map_odometry` is off, when no fix was anchored to the map since
    /// the last [`Self::forget`], and when the travel since then (the last chain's, then the straight line to
    /// `pose`) is beyond `max_odometry_m`.
    pub(crate) fn seed_off_map(
        &mut self,
        nodes: &MapNodes,
        scan: &PointCloud,
        pose: &Pose,
    ) -> Result<(), TrackRejection> {
        if !self.config.off_map_odometry || self.config.keyframes == 0 || !off_map(nodes, pose) {
            return Err(TrackRejection::NoLocalMap(
                "a chain of own scans starts only off the map".into(),
            ));
        }
        let Some(last) = self.own.last else {
            return Err(TrackRejection::NoLocalMap(
                "no fix anchored to the map since the track started".into(),
            ));
        };
        let since_map_m =
            self.own.since_map_m + (last.translation.vector - pose.translation.vector).norm();
        if since_map_m > self.config.max_odometry_m {
            return Err(TrackRejection::OdometryTooLong {
                metres: since_map_m,
            });
        }
        let cloud = try_voxel_downsample(scan, self.config.scan_voxel)
            .map_err(|e| TrackRejection::NoLocalMap(e.to_string()))?;
        if cloud.len() < MIN_SEED_POINTS {
            return Err(TrackRejection::NoLocalMap(format!(
                "a scan of {} voxels cannot start a chain of own scans",
                cloud.len()
            )));
        }
        self.disarm();
        let own = &mut self.own;
        own.since_map_m = since_map_m;
        own.last = Some(*pose);
        own.keyframes.push_back(Keyframe {
            id: own.next_id,
            pose: *pose,
            cloud,
        });
        own.next_id += 1;
        self.mode = Mode::Armed { failures: 0 };
        Ok(())
    }

    /// After an update that neither confirmed the track (no registration accepted) nor refuted it (still
    /// `tracking`, and the scan's own registration accepted): stays armed unless this is the `max_failures`-th
    /// such update in a row. Returns whether it is still armed.
    pub(crate) fn after_unconfirmed_update(&mut self) -> bool {
        if let Mode::Armed { .. } = self.mode {
            self.unconfirmed += 1;
            if self.unconfirmed >= self.config.max_failures.max(1) {
                self.disarm();
            }
        }
        self.armed()
    }

    /// Registers `scan` (base frame) from the warm start `guess` (`T_map_base`) against the local map around it;
    /// off the map, one that the map rejects against the robot's own recent scans.
    pub(crate) fn track(
        &mut self,
        stage: &FineStage,
        nodes: &MapNodes,
        scan: &PointCloud,
        guess: &Pose,
    ) -> Result<Tracked, TrackRejection> {
        let cloud = try_voxel_downsample(scan, self.config.scan_voxel)
            .map_err(|e| TrackRejection::NoLocalMap(e.to_string()))?;
        let on_map = self
            .refresh(stage, nodes, [guess.translation.x, guess.translation.y])
            .and_then(|()| self.register(&cloud, guess, Anchor::Map));
        let outcome = match on_map {
            Err(_) if self.config.off_map_odometry && off_map(nodes, guess) => {
                self.register_own(&cloud, guess)
            }
            outcome => outcome,
        };
        if let Ok(tracked) = &outcome {
            self.remember(cloud, tracked);
        }
        self.note(outcome.is_ok());
        outcome
    }

    /// Registers against the own scans, inserting into their local map the keyframes it does not hold yet.
    fn register_own(
        &mut self,
        cloud: &PointCloud,
        guess: &Pose,
    ) -> Result<Tracked, TrackRejection> {
        let own = &mut self.own;
        let since_map_m = own.since_map_m
            + own.last.map_or(0.0, |p| {
                (p.translation.vector - guess.translation.vector).norm()
            });
        if since_map_m > self.config.max_odometry_m {
            return Err(TrackRejection::OdometryTooLong {
                metres: since_map_m,
            });
        }
        for k in &own.keyframes {
            if own.local.contains(k.id) {
                continue;
            }
            let normals = estimate_normals(&k.cloud, &OWN_NORMALS);
            own.local
                .insert(k.id, &k.pose, &k.cloud.points, &normals.normals)
                .map_err(|e| TrackRejection::NoLocalMap(e.to_string()))?;
        }
        if own.local.is_empty() {
            return Err(TrackRejection::NoLocalMap(
                "off the map, and no own scan kept yet".into(),
            ));
        }
        self.register(cloud, guess, Anchor::OwnScans { since_map_m })
    }

    /// After an accepted registration: the travel since the map last anchored a fix, and a keyframe when the
    /// robot has moved `keyframe_m` since the last one (the oldest beyond `keyframes` go).
    fn remember(&mut self, cloud: PointCloud, tracked: &Tracked) {
        let own = &mut self.own;
        own.since_map_m = match tracked.anchor {
            Anchor::Map => 0.0,
            Anchor::OwnScans { since_map_m } => since_map_m,
        };
        own.last = Some(tracked.pose);
        if !self.config.off_map_odometry || self.config.keyframes == 0 {
            return;
        }
        let due = own.keyframes.back().is_none_or(|k| {
            (k.pose.translation.vector - tracked.pose.translation.vector).norm()
                >= self.config.keyframe_m
        });
        if !due {
            return;
        }
        own.keyframes.push_back(Keyframe {
            id: own.next_id,
            pose: tracked.pose,
            cloud,
        });
        own.next_id += 1;
        while own.keyframes.len() > self.config.keyframes {
            if let Some(old) = own.keyframes.pop_front() {
                own.local.remove(old.id);
            }
        }
    }

    /// Counts a registration's outcome: `max_failures` rejections in a row disarm.
    fn note(&mut self, accepted: bool) {
        if let Mode::Armed { failures } = &mut self.mode {
            if accepted {
                *failures = 0;
            } else {
                *failures += 1;
                if *failures >= self.config.max_failures {
                    self.disarm();
                }
            }
        }
    }

    /// Disarmed: the own scans go too (the next track may start anywhere, a kidnapped robot's among them). The
    /// travel since the map last anchored a fix stays, for [`Self::seed_off_map`]; [`Self::forget`] drops it.
    fn disarm(&mut self) {
        self.mode = Mode::Disarmed;
        self.unconfirmed = 0;
        let own = &mut self.own;
        own.keyframes.clear();
        own.local.clear();
    }

    /// ICP of the (downsampled) scan from `guess` against the local map of the map's clouds or, for
    /// [`Anchor::OwnScans`], of the own scans, and the acceptance tests.
    fn register(
        &self,
        cloud: &PointCloud,
        guess: &Pose,
        anchor: Anchor,
    ) -> Result<Tracked, TrackRejection> {
        let params = IcpParams {
            max_correspondence_distance: self.config.max_correspondence_m,
            max_iterations: self.config.max_iterations,
            kernel: RobustKernel::Huber(self.config.huber_m),
            min_update: 1e-4,
            ..IcpParams::default()
        };
        let (target, min_fitness) = match anchor {
            Anchor::Map => (&self.local, self.config.min_fitness),
            Anchor::OwnScans { .. } => (&self.own.local, self.config.odometry_min_fitness),
        };
        let result = target
            .align(&cloud.points, guess, &params)
            .map_err(|e: RegistrationError| TrackRejection::Failed(e.to_string()))?;
        if result.fitness < min_fitness {
            return Err(TrackRejection::LowFitness {
                fitness: result.fitness,
            });
        }
        let metres = (result.transform.translation.vector - guess.translation.vector).norm();
        if metres > self.config.max_correction_m {
            return Err(TrackRejection::Correction { metres });
        }
        let mut covariance = result.covariance(MIN_RESIDUAL_VARIANCE);
        let drift = match anchor {
            Anchor::Map => 0.0,
            Anchor::OwnScans { since_map_m } => self.config.drift_per_m * since_map_m,
        };
        for i in 0..6 {
            let floor = if i < 3 {
                MIN_SIGMA_M.hypot(drift)
            } else {
                MIN_SIGMA_RAD.hypot(drift / 20.0)
            };
            covariance[(i, i)] += floor * floor;
        }
        Ok(Tracked {
            pose: result.transform,
            covariance,
            scan_points: cloud.len(),
            map_points: target.len(),
            result,
            anchor,
        })
    }

    /// Chooses the local map's nodes again when the estimate has moved `refresh_m` since the last choice: the
    /// `nodes` nearest to `at`; the clouds of new ones go in, the others out.
    fn refresh(
        &mut self,
        stage: &FineStage,
        nodes: &MapNodes,
        at: [f64; 2],
    ) -> Result<(), TrackRejection> {
        let moved = self
            .refreshed_at
            .is_none_or(|p| (p[0] - at[0]).hypot(p[1] - at[1]) >= self.config.refresh_m);
        if !moved && !self.local.is_empty() {
            return Ok(());
        }
        let want = nodes.nearest_nodes(at, self.config.nodes.max(1));
        let stale: Vec<usize> = self.local.sources().filter(|s| !want.contains(s)).collect();
        for s in stale {
            self.local.remove(s);
        }
        for &n in &want {
            if self.local.contains(n) {
                continue;
            }
            // Prepared once per node for every robot (the fine stage's node cache).
            let cloud = stage
                .tracking_cloud(n, self.config.map_voxel, &MAP_NORMALS)
                .map_err(|e| TrackRejection::NoLocalMap(e.to_string()))?;
            let Some(node_pose) = stage.map().nodes().get(n).map(|node| node.pose()) else {
                return Err(TrackRejection::NoLocalMap(format!(
                    "node {n} is not in the map"
                )));
            };
            self.local
                .insert(n, &node_pose, &cloud.points, &cloud.normals)
                .map_err(|e| TrackRejection::NoLocalMap(e.to_string()))?;
        }
        self.refreshed_at = Some(at);
        if self.local.is_empty() {
            return Err(TrackRejection::NoLocalMap(
                "the nearest nodes have no points".into(),
            ));
        }
        Ok(())
    }
}

impl OwnScans {
    /// A confirming update anchored the track to the map at `pose`, where the track had the robot at `tracked`:
    /// the own scans move with that correction (they drifted with the track), and the travel since the map
    /// starts again.
    fn anchored(&mut self, pose: &Pose, tracked: Option<&Pose>) {
        if let Some(before) = tracked
            && !self.keyframes.is_empty()
        {
            let correction = pose * before.inverse();
            for k in &mut self.keyframes {
                k.pose = correction * k.pose;
            }
            self.local.clear();
        }
        self.since_map_m = 0.0;
        self.last = Some(*pose);
    }
}

/// Whether `at` is off the map: farther than [`OFF_MAP_M`] from every node.
fn off_map(nodes: &MapNodes, at: &Pose) -> bool {
    nodes.nearest_node([at.translation.x, at.translation.y]).1 > OFF_MAP_M
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xyz_rpy;

    #[test]
    fn armed_by_a_confirming_update_and_disarmed_by_anything_else() {
        let mut t = ScanTracker::new(ScanTrackingConfig::default()).expect("tracker");
        let at = |x: f64| pose_from_xyz_rpy(x, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!(!t.armed());
        // Not confirmed (coarse, or not tracking): stays disarmed.
        assert_eq!(t.after_update(false, &at(0.0), None), None);
        assert!(!t.armed());
        assert_eq!(t.after_update(true, &at(0.0), None), None);
        assert!(t.armed());
        // Two rejections, then an accepted registration: the count starts again.
        t.note(false);
        t.note(false);
        t.note(true);
        t.note(false);
        t.note(false);
        assert!(t.armed(), "{:?}", t.mode);
        t.note(false);
        assert!(!t.armed(), "three rejections in a row disarm");
        // Armed again; a confirming update 0.8 m from the tracked pose keeps it armed, one 1.5 m away disarms
        // and says so.
        assert_eq!(t.after_update(true, &at(1.0), None), None);
        assert_eq!(t.after_update(true, &at(1.0), Some(&at(1.8))), None);
        assert!(t.armed());
        let gap = t.after_update(true, &at(2.0), Some(&at(3.5)));
        assert!(gap.is_some_and(|g| (g - 1.5).abs() < 1e-9), "{gap:?}");
        assert!(!t.armed());
        // Disarmed, the tracked pose is not compared: the next confirming update arms.
        assert_eq!(t.after_update(true, &at(2.0), Some(&at(9.0))), None);
        assert!(t.armed());
        assert_eq!(t.after_update(false, &at(2.0), None), None);
        assert!(!t.armed());
    }

    #[test]
    fn updates_that_neither_confirm_nor_refute_keep_it_armed_for_max_failures_minus_one() {
        let mut t = ScanTracker::new(ScanTrackingConfig::default()).expect("tracker");
        let at = pose_from_xyz_rpy(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!(!t.after_unconfirmed_update(), "disarmed stays disarmed");
        t.after_update(true, &at, None);
        assert!(t.after_unconfirmed_update());
        assert!(t.after_unconfirmed_update());
        // A confirming update starts the count again.
        t.after_update(true, &at, None);
        assert!(t.after_unconfirmed_update());
        assert!(t.after_unconfirmed_update());
        // Accepted scans between them do not: the third such update in a row disarms.
        t.note(true);
        assert!(!t.after_unconfirmed_update());
        assert!(!t.armed());
    }

    /// Nodes along x from 0 to 20 m, one per metre.
    fn nodes_along_x() -> MapNodes {
        let xy: Vec<[f64; 2]> = (0..=20).map(|i| [i as f64, 0.0]).collect();
        let desc = crate::mcl::search::DescriptorMatrix::new(vec![1.0; xy.len() * 2], 2);
        MapNodes::new(xy, desc).expect("nodes")
    }

    fn scan() -> PointCloud {
        PointCloud::from_points(
            (0..400)
                .map(|k| Point3::new((k % 20) as f32, (k / 20) as f32, 0.0))
                .collect(),
        )
    }

    #[test]
    fn a_chain_of_own_scans_starts_again_off_the_map_within_max_odometry_m_of_the_last_map_fix() {
        let config = ScanTrackingConfig {
            max_odometry_m: 30.0,
            ..ScanTrackingConfig::default()
        };
        let mut t = ScanTracker::new(config).expect("tracker");
        let nodes = nodes_along_x();
        let at = |x: f64, y: f64| pose_from_xyz_rpy(x, y, 0.0, 0.0, 0.0, 0.0);
        // Nothing anchored to the map yet: no chain, wherever.
        assert!(t.seed_off_map(&nodes, &scan(), &at(10.0, 12.0)).is_err());
        // Anchored by a confirming update at (20, 0), then disarmed.
        t.after_update(true, &at(20.0, 0.0), None);
        t.after_update(false, &at(20.0, 0.0), None);
        assert!(!t.armed());
        // On the map (4 m from a node): refused.
        assert!(t.seed_off_map(&nodes, &scan(), &at(10.0, 4.0)).is_err());
        assert!(!t.armed());
        // A blinded sensor's scan (a handful of voxels): refused.
        let blind = PointCloud::from_points(vec![Point3::new(0.3, 0.0, 0.0); 50]);
        assert!(t.seed_off_map(&nodes, &blind, &at(20.0, 24.0)).is_err());
        assert!(!t.armed());
        // Off the map, 24 m from the last map fix: armed, the one keyframe at the held pose, the travel counted.
        t.seed_off_map(&nodes, &scan(), &at(20.0, 24.0))
            .expect("seeded");
        assert!(t.armed());
        assert_eq!(t.own.keyframes.len(), 1);
        assert_eq!(t.own.keyframes[0].pose, at(20.0, 24.0));
        assert!((t.own.since_map_m - 24.0).abs() < 1e-9);
        // Disarmed again 8 m farther on: 32 m in all is beyond max_odometry_m.
        t.after_update(false, &at(0.0, 0.0), None);
        assert!(matches!(
            t.seed_off_map(&nodes, &scan(), &at(20.0, 32.0)),
            Err(TrackRejection::OdometryTooLong { metres }) if (metres - 32.0).abs() < 1e-9
        ));
        // A confirming update anchors the travel again; forgetting drops it.
        t.after_update(true, &at(20.0, 0.0), None);
        t.forget();
        assert!(!t.armed());
        assert!(t.seed_off_map(&nodes, &scan(), &at(20.0, 10.0)).is_err());
        // Off: never.
        let mut off = ScanTracker::new(ScanTrackingConfig {
            off_map_odometry: false,
            ..config
        })
        .expect("tracker");
        off.after_update(true, &at(20.0, 0.0), None);
        off.after_update(false, &at(20.0, 0.0), None);
        assert!(off.seed_off_map(&nodes, &scan(), &at(20.0, 10.0)).is_err());
    }

    #[test]
    fn a_confirming_update_moves_the_own_scans_with_its_correction() {
        let mut t = ScanTracker::new(ScanTrackingConfig::default()).expect("tracker");
        let nodes = nodes_along_x();
        let at = |x: f64, y: f64| pose_from_xyz_rpy(x, y, 0.0, 0.0, 0.0, 0.0);
        t.after_update(true, &at(20.0, 0.0), None);
        t.after_update(false, &at(20.0, 0.0), None);
        t.seed_off_map(&nodes, &scan(), &at(20.0, 10.0))
            .expect("seeded");
        // The map puts the robot 0.3 m farther along y than the track had it: the keyframe moves by as much,
        // and the travel since the map is zero again.
        t.after_update(true, &at(20.0, 12.3), Some(&at(20.0, 12.0)));
        let k = t.own.keyframes[0].pose.translation.vector;
        assert!(
            (k - at(20.0, 10.3).translation.vector).norm() < 1e-9,
            "{k:?}"
        );
        assert_eq!(t.own.since_map_m, 0.0);
    }

    #[test]
    fn a_local_map_that_cannot_exist_is_refused() {
        let bad = ScanTrackingConfig {
            map_voxel: 1.0,
            max_correspondence_m: 0.5,
            ..ScanTrackingConfig::default()
        };
        assert!(matches!(
            ScanTracker::new(bad),
            Err(LocalMapError::DedupOverCell { .. })
        ));
    }
}
