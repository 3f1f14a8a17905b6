//! The coarse-to-fine pipeline for **one** robot: odometry in, scans in, map-frame pose estimates out.
//!
//! It composes three parts and nothing else: a [`PlaceDescriptor`] (scan → global descriptor), the topological
//! [`ParticleFilter`] over the map's nodes, and an optional [`fine::FineStage`] that registers the scan against the
//! nearest map node and replaces the coarse pose by `T_map_node · T_node_query` (the fine pose is never fed back
//! into the particles, as in the paper). It does no I/O and knows nothing of IPC, files or other robots; the daemon and `eval` drive it.
//!
//! Frames follow REP-105: the localizer keeps `T_map_odom`, so every odometry pose can be turned into a fused
//! map pose `T_map_odom · T_odom_base` between fixes.

pub mod calibrate;
pub mod config;
pub mod fine;
pub(crate) mod gate;
pub mod scan_track;
pub(crate) mod tracker;

pub use config::{ConfigError, LocalizerConfig};
pub use fine::{FineConfig, FineGuess, FineMethod, FineOutcome, FineRejection, FineStage};
pub use gate::OdometryIssue;
pub(crate) use gate::{Admitted, OdometryGate, OdometryLimits};
pub use scan_track::{Anchor, ScanTrackingConfig, TrackRejection, Tracked};
pub use tracker::Recognition;
pub(crate) use tracker::{Action as TrackerAction, Evidence, Tracker, TrackerRules};

use crate::cloud::PointCloud;
use crate::geometry::{Pose, StampNs, pose_from_xy_yaw, wrap_angle, yaw_of};
use crate::mcl::estimate::Estimate;
use crate::mcl::{MapNodes, MclError, OdometryDelta, ParticleFilter};
use crate::net::descriptor::PlaceDescriptor;
use crate::register::Method;
use std::sync::Arc;
use std::time::Instant;

/// Localization status of a robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// No update has run yet.
    Initializing,
    /// Updates run, the particles have not converged.
    Converging,
    /// The estimate has converged and is being tracked.
    Tracking,
    /// A tracked estimate diverged; global re-initialisation follows.
    Lost,
    /// Tracked, but this update found no support for the estimate (no accepted fine registration, no
    /// place-recognition match near it within the support distance): off the map, or a changed scene.
    /// `lost_after_unsupported` such updates in a row make the robot `Lost`.
    Unconfirmed,
}

/// Where a fix came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FixSource {
    /// The particle filter's estimate.
    Coarse,
    /// The coarse estimate refined by scan registration.
    Fine,
    /// A scan between two updates registered against the local map around the tracked pose
    /// (`[localizer.scan_tracking]`).
    Tracked,
}

/// Result of feeding one odometry message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OdometryEvent {
    /// The first message: the reference for later increments.
    First,
    /// The increment was accumulated.
    Applied,
    /// The increment was not applied; the message becomes the new reference.
    Rejected(OdometryIssue),
}

/// Why a scan did not produce an update.
#[derive(Debug, Clone, PartialEq)]
pub enum SkipReason {
    /// Not enough travel since the last update.
    NotDue { travelled_m: f64 },
    /// Too few finite points.
    TooFewPoints { got: usize, need: usize },
    /// No odometry has been received yet.
    NoOdometry,
    /// The descriptor could not be computed.
    Descriptor(String),
    /// The filter refused the input.
    Filter(String),
    /// Tracking is armed and this scan between updates was registered, but the registration was rejected.
    Tracking(TrackRejection),
    /// The pose hint was refused: too many of its checked fixes had no place-recognition match nearby. The
    /// filter is back in global localization and this update's fix must not be used.
    HintRefused {
        /// Fixes checked.
        checks: usize,
        /// Of which without a nearby match.
        misses: usize,
    },
}

/// Quality figures of a fix.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Quality {
    /// Spread of the dominant particle cluster, metres.
    pub spread_m: f64,
    /// Spread of all particles, metres.
    pub global_spread_m: f64,
    /// Share of weight in the dominant cluster.
    pub cluster_weight: f64,
    /// Effective sample size after the update.
    pub n_eff: f64,
    /// Map node nearest to the estimate.
    pub nearest_node: usize,
    /// Descriptor distance of the best place-recognition match (`None`: no candidates).
    pub best_match_distance: Option<f32>,
    /// What place recognition said about the estimate (the `support_candidates` best matches no further in
    /// descriptor space than the support distance: one within `support_radius_m` of it, all elsewhere, or
    /// none at all).
    pub recognition: Recognition,
}

/// Timings of one update, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct UpdateTiming {
    /// Descriptor (preprocessing + network).
    pub descriptor_ms: f64,
    /// Motion + observation + resampling + estimate.
    pub mcl_ms: f64,
    /// Fine registration (0 when it did not run).
    pub fine_ms: f64,
}

/// One localization fix.
#[derive(Debug, Clone, PartialEq)]
pub struct Fix {
    /// Stamp of the scan the fix is based on.
    pub stamp_ns: StampNs,
    /// Pose of the robot base in the map frame.
    pub pose: Pose,
    /// The map → odom correction after this fix.
    pub t_map_odom: Pose,
    /// Covariance over (x, y, z, roll, pitch, yaw), row-major.
    pub covariance: [[f64; 6]; 6],
    /// Status after the fix.
    pub status: Status,
    /// Coarse or fine.
    pub source: FixSource,
    /// Quality figures.
    pub quality: Quality,
    /// The raw filter estimate.
    pub estimate: Estimate,
    /// Count of updates since the localizer started.
    pub update_index: usize,
    /// Timings.
    pub timing: UpdateTiming,
    /// The yaw of the heading between the previous and this coarse position, corrected by the odometry's direction
    /// of travel (the paper's initial guess for ICP); `None` after a (re-)initialisation or without enough travel.
    pub heading_yaw: Option<f64>,
    /// The fine stage's outcome (accepted, or why the fix stayed coarse); `None` when it did not run.
    pub fine: Option<FineOutcome>,
}

impl Fix {
    /// The input of a fine refinement of this fix: the coarse pose, the heading yaw and the nearest node.
    pub(crate) fn fine_guess(&self) -> FineGuess {
        FineGuess {
            coarse: pose_from_xy_yaw(self.estimate.x, self.estimate.y, self.estimate.yaw),
            heading_yaw: self.heading_yaw,
            node: self.quality.nearest_node,
        }
    }
}

/// The per-robot pipeline: coarse update → refinement → `Tracker::step`.
pub struct Localizer {
    config: LocalizerConfig,
    nodes: Arc<MapNodes>,
    descriptor: Arc<dyn PlaceDescriptor>,
    filter: ParticleFilter,
    /// The odometry gate (the same rules as the daemon's IPC side) and the reference message.
    gate: OdometryGate,
    pending: Pose,
    travelled: f64,
    t_map_odom: Pose,
    updates: usize,
    /// The status machine.
    tracker: Tracker,
    fine: Option<Arc<FineStage>>,
    /// The previous update's coarse (x, y), cleared by (re-)initialisation.
    prev_coarse: Option<[f64; 2]>,
    /// Descriptor distance up to which a match near the estimate supports it (the config's, else the map's
    /// calibration; infinite without either).
    support_distance: f32,
    /// Scan-rate tracking between updates (with a fine stage and `scan_tracking.enabled`).
    scan_tracker: Option<scan_track::ScanTracker>,
    /// The last update's quality figures and filter estimate, which a tracked fix carries on.
    last_update: Option<(Quality, Estimate)>,
    /// Whether the last update's relocalization candidate (a place match away from the estimate) was verified.
    candidate_verified: bool,
}

/// What the coarse stage of one update produced.
struct Coarse {
    fix: Fix,
    /// The filter's B best descriptor matches, nearest first.
    candidates: Vec<(usize, f32)>,
    /// The odometry increment since the previous update.
    increment: Pose,
    /// The fix is the tracker's held pose off the map (dead reckoning), not the particles' estimate.
    held: bool,
}

/// How the registration from the last accepted fix, moved by odometry, is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum FixStart {
    /// A tracked robot's prediction: `m` from that pose only, with the track gate's threshold
    /// ([`fine::FineQuery::refine_track`]).
    Track(Method),
    /// A pose hint under verification, a fix not yet confirmed as a track, or a prediction off the map: the
    /// configured method, judged as a place is.
    Place,
}

/// Travel below which consecutive coarse positions or an odometry increment do not define a heading, metres.
const MIN_HEADING_TRAVEL_M: f64 = 0.3;

/// The robot's yaw from the direction between consecutive coarse positions (`from` → `to`, map frame) and the
/// odometry increment `inc` over the same interval (`T_prev_base⁻¹ · T_base`): the travel direction in the map
/// minus its direction in the previous base frame gives the previous yaw, plus the increment's turn.
pub fn heading_yaw(from: [f64; 2], to: [f64; 2], inc: &Pose) -> Option<f64> {
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let (ox, oy) = (inc.translation.x, inc.translation.y);
    if dx.hypot(dy) < MIN_HEADING_TRAVEL_M || ox.hypot(oy) < MIN_HEADING_TRAVEL_M {
        return None;
    }
    Some(wrap_angle(dy.atan2(dx) - oy.atan2(ox) + yaw_of(inc)))
}

fn planar(p: &Pose) -> (f64, f64, f64) {
    (p.translation.x, p.translation.y, yaw_of(p))
}

impl Localizer {
    /// A localizer over a shared map and descriptor, initialised for global localization.
    pub fn new(
        nodes: Arc<MapNodes>,
        descriptor: Arc<dyn PlaceDescriptor>,
        config: LocalizerConfig,
    ) -> Self {
        let filter = ParticleFilter::new(nodes.clone(), config.mcl);
        let support_distance = config.support_distance(&nodes);
        Self {
            config,
            nodes,
            descriptor,
            filter,
            gate: OdometryGate::new(config.odometry_limits()),
            pending: Pose::identity(),
            travelled: 0.0,
            t_map_odom: Pose::identity(),
            updates: 0,
            tracker: Tracker::new(config.tracker_rules(None)),
            fine: None,
            prev_coarse: None,
            support_distance,
            scan_tracker: None,
            last_update: None,
            candidate_verified: false,
        }
    }

    /// Descriptor distance up to which a place-recognition match near the estimate supports it.
    pub fn support_distance(&self) -> f32 {
        self.support_distance
    }

    /// Attaches the shared fine stage: every update is then refined with its method (see [`FineConfig`]).
    pub fn with_fine(mut self, fine: Arc<FineStage>) -> Self {
        self.tracker = Tracker::new(self.config.tracker_rules(fine.config().method.method()));
        self.fine = Some(fine);
        self.scan_tracker = self.new_scan_tracker();
        self
    }

    /// A scan tracker when the config enables one and a fine stage (the map's clouds) is attached.
    fn new_scan_tracker(&self) -> Option<scan_track::ScanTracker> {
        if !self.config.scan_tracking.enabled || self.fine.is_none() {
            return None;
        }
        match scan_track::ScanTracker::new(self.config.scan_tracking) {
            Ok(t) => Some(t),
            Err(e) => {
                // The config was validated; a refusal here is logged and tracking stays off.
                tracing::warn!("scan tracking off: {e}");
                None
            }
        }
    }

    /// Whether scans between updates are being registered (scan tracking armed).
    pub fn scan_tracking(&self) -> bool {
        self.scan_tracker.as_ref().is_some_and(|t| t.armed())
    }

    fn disarm_scan_tracking(&mut self) {
        if let Some(t) = self.scan_tracker.as_mut() {
            t.forget();
        }
    }

    /// Off the map, an update that the tracker holds on dead reckoning while scan tracking is disarmed starts a
    /// new chain of the robot's own scans at the held pose ([`scan_track::ScanTracker::seed_off_map`]): the scans
    /// until the next update are then LiDAR odometry from it, not dead reckoning.
    /// Only from an update that verified the relocalization candidate (which armed tracking off the map skips),
    /// and not where that candidate was accepted: its scan matches a place on the map, as a robot carried there
    /// would, and a chain from the held pose would carry the old track on while the candidates' votes never came.
    fn seed_scan_tracking(&mut self, fix: &Fix, scan: &PointCloud) {
        if fix.status != Status::Unconfirmed
            || !self.tracker.held_off_map()
            || self.candidate_verified
        {
            return;
        }
        let Some(tracker) = self.scan_tracker.as_mut().filter(|t| !t.armed()) else {
            return;
        };
        let (clean, _) = scan.without_non_finite();
        match tracker.seed_off_map(&self.nodes, &clean, &fix.pose) {
            Ok(()) => tracing::debug!("off the map: scan tracking goes on from the held pose"),
            Err(why) => tracing::debug!(%why, "off the map: scan tracking not started again"),
        }
    }

    /// The attached fine stage.
    pub fn fine_stage(&self) -> Option<&Arc<FineStage>> {
        self.fine.as_ref()
    }

    /// Current status.
    pub fn status(&self) -> Status {
        self.tracker.status()
    }

    /// Whether the estimate continues a pose hint (an operator's, or a saved pose) that is still being verified:
    /// neither confirmed nor refused yet.
    pub fn verifying_hint(&self) -> bool {
        self.tracker.verifying_hint()
    }

    /// The particle filter (for snapshots and plots).
    pub fn filter(&self) -> &ParticleFilter {
        &self.filter
    }

    /// The current map → odom correction.
    pub fn t_map_odom(&self) -> Pose {
        self.t_map_odom
    }

    /// Whether the next scan would run an MCL update (odometry received and enough travel, or not yet
    /// initialised); lets a replay skip reading scans that would only be answered `NotDue`.
    pub fn update_due(&self) -> bool {
        self.gate.last().is_some()
            && (self.updates == 0
                || self.status() == Status::Initializing
                || self.travelled >= self.config.update_distance
                || self.scan_tracking())
    }

    /// Number of updates run.
    pub fn updates(&self) -> usize {
        self.updates
    }

    /// The fused map pose of an odometry pose: `T_map_odom · T_odom_base`.
    pub fn fused_pose(&self, t_odom_base: &Pose) -> Pose {
        self.t_map_odom * t_odom_base
    }

    /// Back to global localization (kidnapped robot, the paper's periodic re-initialisation).
    pub fn reset_global(&mut self) {
        self.filter.init_global();
        self.tracker.reset();
        self.prev_coarse = None;
        self.disarm_scan_tracking();
    }

    /// The odometry comes from a new stream (a new client process for the robot, whose odometry frame and
    /// stamps start afresh): its next message is the reference, as the first one was. Travel accumulated so far
    /// stays; the filter keeps its estimate.
    pub fn restart_odometry(&mut self) {
        self.gate = OdometryGate::new(self.config.odometry_limits());
        self.disarm_scan_tracking();
    }

    fn particles_around(&mut self, p: &Pose, sigma_xy: f64, sigma_yaw: f64) {
        let (x, y, yaw) = planar(p);
        let count = (self.nodes.len() * self.config.mcl.particles_per_node.max(1)).clamp(500, 5000);
        self.filter
            .init_around(x, y, yaw, sigma_xy, sigma_yaw, count);
        self.prev_coarse = None;
        self.disarm_scan_tracking();
    }

    /// Starts from a pose hint (an operator's initial pose, or a saved pose) instead of the whole map. The
    /// status is `converging` while the hint is verified against place recognition (see `tracker`); a hint
    /// that fails is dropped for global localization and that update answers [`SkipReason::HintRefused`].
    pub fn set_pose_hint(&mut self, map_pose: &Pose, sigma_xy: f64, sigma_yaw: f64) {
        self.particles_around(map_pose, sigma_xy, sigma_yaw);
        self.tracker.verify_hint(*map_pose);
    }

    /// Resumes the track of a robot that was tracked at `map_pose` just before a restart, with its odometry going
    /// on (see `Tracker::resume_track`): the particles start around it as after a relocalization
    /// (`relocalize_sigma_xy`, `relocalize_sigma_yaw`), the status is `unconfirmed` until an update supports it.
    /// The odometry reference that follows (the saved odometry pose) may be up to `max_gap_s` before the
    /// stream's next message: the restart's gap, bridged once (`OdometryGate::bridge_next_gap`), so that the
    /// travel meanwhile moves the track.
    pub fn resume_track(&mut self, map_pose: &Pose, max_gap_s: f64) {
        let (sxy, syaw) = (
            self.config.relocalize_sigma_xy,
            self.config.relocalize_sigma_yaw,
        );
        self.particles_around(map_pose, sxy, syaw);
        self.tracker.resume_track(*map_pose);
        self.gate = OdometryGate::new(self.config.odometry_limits());
        self.gate.bridge_next_gap(max_gap_s);
    }

    /// Feeds one odometry pose `T_odom_base`; implausible increments are reported and not applied.
    pub fn on_odometry(&mut self, stamp: StampNs, t_odom_base: &Pose) -> OdometryEvent {
        match self.gate.admit(None, stamp, t_odom_base) {
            Ok(Admitted::First) => OdometryEvent::First,
            Ok(Admitted::Increment {
                increment,
                distance_m,
            }) => {
                self.pending *= increment;
                self.travelled += distance_m;
                OdometryEvent::Applied
            }
            Err(issue) => OdometryEvent::Rejected(issue),
        }
    }

    /// Feeds one scan (sensor frame = base frame, REP-103). Runs an update when enough odometry travel has
    /// accumulated (or for the first scan), otherwise says why not: the coarse stage (descriptor, MCL), the
    /// refinement (fine registration at the estimate, and a relocalization candidate when the tracker asks for
    /// one), then the tracker's step and its action.
    pub fn on_scan(&mut self, stamp: StampNs, scan: &PointCloud) -> Result<Fix, SkipReason> {
        let t_odom_base = match self.check_due(scan) {
            Err(SkipReason::NotDue { travelled_m }) if self.scan_tracking() => {
                return self.track_scan(stamp, scan, travelled_m);
            }
            due => due?,
        };
        let tracked_before = self.scan_tracking().then(|| self.t_map_odom * t_odom_base);
        let mut fix = self.update(stamp, scan, t_odom_base, tracked_before)?;
        self.last_update = Some((fix.quality, fix.estimate));
        // An update's fine pose farther from the tracked one than a scan's registration may move it (a far node's
        // registration off in height, say) is not taken as the track's confirmation: its scan is registered as
        // the track's, as when no registration was accepted.
        let continued = fix.source == FixSource::Fine
            && tracked_before.as_ref().is_some_and(|before| {
                self.scan_tracker
                    .as_ref()
                    .is_some_and(|t| t.continues(&fix.pose, before))
            });
        if let Some(before) = tracked_before
            && matches!(fix.status, Status::Tracking | Status::Unconfirmed)
            && !continued
        {
            self.track_unconfirmed_update(&mut fix, scan, &before, &t_odom_base);
            return Ok(fix);
        }
        let confirmed = fix.status == Status::Tracking && fix.source == FixSource::Fine;
        if let Some(t) = self.scan_tracker.as_mut()
            && let Some(gap) = t.after_update(confirmed, &fix.pose, tracked_before.as_ref())
        {
            tracing::debug!(
                metres = gap,
                "scan tracking disagrees with the update: handed back to the MCL"
            );
        }
        self.seed_scan_tracking(&fix, scan);
        Ok(fix)
    }

    /// An update while scan tracking is armed that the tracker left `tracking` but whose registrations were all
    /// rejected (the ICP from the tracked pose against the nearest node, then the configured method), or whose
    /// accepted one lies more than `max_correction_m` from the tracked pose: its scan is
    /// registered against the local map as a scan between updates is, and an accepted registration is the fix
    /// (`Tracked`) instead of the coarse pose; tracking stays armed for up to `max_failures` − 1 such updates in a
    /// row. Off the map, where the tracker holds the track `unconfirmed` on dead reckoning (an `unconfirmed`
    /// update on the map is contradicted and disarms), the registration (against the map's clouds, or the robot's
    /// own scans) is the fix instead of the dead-reckoned one, and such updates do not count: the tracker's hold
    /// bounds them. A rejected one disarms tracking and the coarse (or held) fix stands.
    fn track_unconfirmed_update(
        &mut self,
        fix: &mut Fix,
        scan: &PointCloud,
        before: &Pose,
        t_odom_base: &Pose,
    ) {
        let (Some(tracker), Some(stage)) = (self.scan_tracker.as_mut(), self.fine.as_ref()) else {
            return;
        };
        let (clean, _) = scan.without_non_finite();
        let outcome = tracker.track(stage, &self.nodes, &clean, before);
        let keep = match (&outcome, fix.status) {
            (Ok(_), Status::Unconfirmed) => self.tracker.held_off_map(),
            (Ok(_), _) => tracker.after_unconfirmed_update(),
            (Err(_), _) => false,
        };
        match outcome {
            Ok(tracked) if keep => {
                self.tracker.held_at(tracked.pose);
                publish_tracked(fix, &tracked, t_odom_base);
                self.t_map_odom = fix.t_map_odom;
            }
            outcome => {
                tracing::debug!(
                    tracked = outcome.is_ok(),
                    "an update without an accepted registration: scan tracking disarmed"
                );
                tracker.after_update(false, &fix.pose, None);
            }
        }
    }

    /// One scan between updates while scan tracking is armed: registered against the local map from the fused
    /// pose; an accepted registration moves `T_map_odom` and is a [`FixSource::Tracked`] fix.
    fn track_scan(
        &mut self,
        stamp: StampNs,
        scan: &PointCloud,
        travelled_m: f64,
    ) -> Result<Fix, SkipReason> {
        let (Some(tracker), Some(stage), Some((_, t_odom_base)), Some((quality, estimate))) = (
            self.scan_tracker.as_mut(),
            self.fine.as_ref(),
            self.gate.last(),
            self.last_update,
        ) else {
            return Err(SkipReason::NotDue { travelled_m });
        };
        let t0 = Instant::now();
        let (clean, _) = scan.without_non_finite();
        // The same floor as an update's: a sparse scan is skipped, not registered.
        if clean.len() < self.config.min_scan_points {
            return Err(SkipReason::TooFewPoints {
                got: clean.len(),
                need: self.config.min_scan_points,
            });
        }
        let guess = self.t_map_odom * t_odom_base;
        let tracked = tracker
            .track(stage, &self.nodes, &clean, &guess)
            .map_err(SkipReason::Tracking)?;
        self.t_map_odom = tracked.pose * t_odom_base.inverse();
        let covariance = covariance_rows(&tracked.covariance);
        Ok(Fix {
            stamp_ns: stamp,
            pose: tracked.pose,
            t_map_odom: self.t_map_odom,
            covariance,
            status: self.tracker.status(),
            source: FixSource::Tracked,
            quality: Quality {
                nearest_node: self
                    .nodes
                    .nearest_node([tracked.pose.translation.x, tracked.pose.translation.y])
                    .0,
                ..quality
            },
            estimate,
            update_index: self.updates,
            timing: UpdateTiming {
                fine_ms: t0.elapsed().as_secs_f64() * 1e3,
                ..UpdateTiming::default()
            },
            heading_yaw: None,
            fine: None,
        })
    }

    /// One MCL update of a due scan: the coarse stage, the refinement, the tracker's step and its action.
    /// `tracked` is the fused pose while scan tracking is armed: the refinement starts there.
    fn update(
        &mut self,
        stamp: StampNs,
        scan: &PointCloud,
        t_odom_base: Pose,
        tracked: Option<Pose>,
    ) -> Result<Fix, SkipReason> {
        self.candidate_verified = false;
        let (clean, _) = scan.without_non_finite();
        let was_tracking = matches!(
            self.tracker.status(),
            Status::Tracking | Status::Unconfirmed
        );
        let mut coarse = self.coarse_update(stamp, &clean, t_odom_base)?;
        let stage = self.fine.clone();
        let mut query = stage.as_ref().map(|s| s.query(&clean));
        // Off the map with scan tracking armed, the update's global registrations are not run: the configured
        // method from the held pose (its start is the tracked pose the ICP below tries first, the nearest node
        // more than 5 m away), and the relocalization candidate (a place-recognition match elsewhere on the map,
        // which an off-map scan only resembles). Their 100-400 ms would drop the scans that scan tracking
        // registers meanwhile; a kidnapped robot's scans stop registering against its own, tracking disarms, and
        // the next updates verify candidates again.
        let off_map_tracked = coarse.held && tracked.is_some();
        if let (Some(stage), Some(q)) = (&stage, query.as_mut())
            && (was_tracking || coarse.fix.estimate.converged || !stage.config().only_when_tracking)
        {
            let t = Instant::now();
            let from_fix = match tracked {
                Some(pose) => self.refine_tracked(q, &pose),
                None => self
                    .predicted_from_fix(stage.config(), &coarse.increment)
                    .and_then(|(guess, start)| match start {
                        FixStart::Track(m) => Some(q.refine_track(m, &guess)),
                        FixStart::Place => q.refine(&guess),
                    }),
            }
            .filter(|o| o.accepted());
            if let Some(outcome) = from_fix.or_else(|| {
                (!off_map_tracked)
                    .then(|| q.refine(&coarse.fix.fine_guess()))
                    .flatten()
            }) {
                coarse.fix.timing.fine_ms = t.elapsed().as_secs_f64() * 1e3;
                apply_fine(&mut coarse.fix, outcome, &t_odom_base);
                self.t_map_odom = coarse.fix.t_map_odom;
            }
        }
        let mut evidence = self.evidence(&coarse);
        let mut relocated = None;
        if !off_map_tracked
            && self.tracker.wants_candidate(&evidence)
            && let (Some(stage), Some(q)) = (&stage, query.as_mut())
        {
            relocated = self.verify_candidate(stage, q, &coarse);
            evidence.candidate = relocated.as_ref().and_then(|o| o.pose);
        }
        self.candidate_verified = evidence.candidate.is_some();
        let step = self.tracker.step(&evidence);
        let mut fix = coarse.fix;
        fix.status = step.status;
        fix.quality.recognition = evidence.recognition;
        match step.action {
            TrackerAction::None => {}
            TrackerAction::Reseed(p) => {
                // The verified place is where the robot is; the fix is that registration.
                let (sxy, syaw) = (
                    self.config.relocalize_sigma_xy,
                    self.config.relocalize_sigma_yaw,
                );
                self.particles_around(&p, sxy, syaw);
                if let Some(outcome) = relocated {
                    apply_fine(&mut fix, outcome, &t_odom_base);
                    self.t_map_odom = fix.t_map_odom;
                }
            }
            TrackerAction::ReinitGlobal => {
                self.filter.init_global();
                self.prev_coarse = None;
            }
            TrackerAction::RefuseHint { checks, misses } => {
                self.filter.init_global();
                self.prev_coarse = None;
                return Err(SkipReason::HintRefused { checks, misses });
            }
        }
        Ok(fix)
    }

    /// An update's first registration while scan tracking is armed: ICP from the tracked pose against the node
    /// nearest to it, judged by the map's ICP acceptance, whatever the configured method. The tracked pose is
    /// centimetres off, so a global method's matching and RANSAC (and DLF's network) would only cost time; when
    /// this one is rejected the configured method runs from the coarse estimate, as without tracking.
    fn refine_tracked(&self, q: &mut fine::FineQuery<'_>, pose: &Pose) -> Option<FineOutcome> {
        // The configured method `none` registers nothing.
        self.fine.as_ref()?.config().method.method()?;
        let (node, distance) = self
            .nodes
            .nearest_node([pose.translation.x, pose.translation.y]);
        let guess = FineGuess {
            coarse: *pose,
            heading_yaw: None,
            node,
        };
        // From the tracked pose only: its yaw is right to a fraction of a degree, and ICP from the yaw
        // hypotheses (4 more starts, 40-60 ms where the first fails, as it does off the map) cannot rescue it.
        // Off the map the node is more than 5 m away and overlaps the scan in part: a low fitness there is no
        // changed scene at the right place, and the track gate does not apply (scan tracking holds the pose).
        Some(if distance > tracker::OFF_MAP_M {
            q.refine_from(Method::Icp, &guess)
        } else {
            q.refine_track(Method::Icp, &guess)
        })
    }

    /// The first registration start of a local method (ICP) while the tracker remembers the last accepted fine
    /// fix: that fix moved by this update's odometry `increment`, against the node nearest to it; with how it
    /// is registered.
    fn predicted_from_fix(
        &self,
        config: &FineConfig,
        increment: &Pose,
    ) -> Option<(FineGuess, FixStart)> {
        // Global methods (dlf, fpfh) need no start, and a second registration would double their cost; while a
        // hint is verified they register against the node at the hint's prediction first (the particles may have
        // drifted to a look-alike), and against the estimate's only when that fails.
        if config.method.method().is_none_or(|m| m.is_global()) && !self.tracker.verifying_hint() {
            return None;
        }
        let predicted = self.tracker.predicted_pose(increment)?;
        let (node, distance) = self
            .nodes
            .nearest_node([predicted.translation.x, predicted.translation.y]);
        let guess = FineGuess {
            coarse: predicted,
            heading_yaw: None,
            node,
        };
        // The prediction of an accepted fix on the map gets the track gate, also a single one while converging:
        // that fix passed the place threshold (a false accept at most 1 % of the time), and a registration that
        // stays within the gate of it moved by odometry is the same evidence a track's is. The place threshold
        // is measured on the map's own sensor: a query from another sensor scores lower at the right place (a
        // VLP-16 against an HDL-64E map: 0.53-0.76 where the map's threshold is 0.72), and with every update held
        // to it a robot that found its place lost it again at the next one. A hint (a claim from outside, not
        // yet verified) and a prediction off the map (the node more than 5 m away, overlapping the scan in part)
        // are registered as a place is (the configured method and thresholds).
        let start = match config.method.method() {
            Some(m) if !self.tracker.verifying_hint() && distance <= tracker::OFF_MAP_M => {
                FixStart::Track(m)
            }
            _ => FixStart::Place,
        };
        Some((guess, start))
    }

    /// The checks before an update: odometry received, enough travel, enough finite points; gives `T_odom_base`.
    fn check_due(&self, scan: &PointCloud) -> Result<Pose, SkipReason> {
        let Some((_, t_odom_base)) = self.gate.last() else {
            return Err(SkipReason::NoOdometry);
        };
        if self.updates > 0
            && self.status() != Status::Initializing
            && self.travelled < self.config.update_distance
        {
            return Err(SkipReason::NotDue {
                travelled_m: self.travelled,
            });
        }
        let finite = scan
            .points
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .count();
        if finite < self.config.min_scan_points {
            return Err(SkipReason::TooFewPoints {
                got: finite,
                need: self.config.min_scan_points,
            });
        }
        Ok(t_odom_base)
    }

    /// The coarse stage: descriptor, MCL predict (the pending odometry) and update, the estimate; the fix is
    /// the coarse one with the status before this update.
    fn coarse_update(
        &mut self,
        stamp: StampNs,
        clean: &PointCloud,
        t_odom_base: Pose,
    ) -> Result<Coarse, SkipReason> {
        let t0 = Instant::now();
        let descriptor = self
            .descriptor
            .describe(clean)
            .map_err(|e| SkipReason::Descriptor(e.to_string()))?;
        let descriptor_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let (dx, dy, dyaw) = planar(&self.pending);
        self.filter
            .predict(&OdometryDelta { dx, dy, dyaw })
            .map_err(|e: MclError| SkipReason::Filter(e.to_string()))?;
        let increment = self.pending;
        self.pending = Pose::identity();
        self.travelled = 0.0;
        let held = self.held_prediction(&increment);
        let stats = match held {
            Some(_) => self.filter.hold(&descriptor),
            None => self.filter.update(&descriptor),
        }
        .map_err(|e| SkipReason::Filter(e.to_string()))?;
        let est = self.filter.estimate();
        let mcl_ms = t1.elapsed().as_secs_f64() * 1e3;
        self.updates += 1;
        let pose = held.unwrap_or_else(|| pose_from_xy_yaw(est.x, est.y, est.yaw));
        let at = [pose.translation.x, pose.translation.y];
        self.t_map_odom = pose * t_odom_base.inverse();
        let nearest_node = self.nodes.nearest_node(at).0;
        let heading = self
            .prev_coarse
            .and_then(|from| heading_yaw(from, at, &increment));
        self.prev_coarse = Some(at);
        let fix = Fix {
            stamp_ns: stamp,
            pose,
            t_map_odom: self.t_map_odom,
            covariance: covariance_6x6(&est),
            status: self.tracker.status(),
            source: FixSource::Coarse,
            quality: Quality {
                spread_m: est.spread_m,
                global_spread_m: est.global_spread_m,
                cluster_weight: est.cluster_weight,
                n_eff: stats.n_eff,
                nearest_node,
                best_match_distance: stats.candidates.first().map(|c| c.1),
                recognition: Recognition::Nowhere,
            },
            estimate: est,
            update_index: self.updates,
            timing: UpdateTiming {
                descriptor_ms,
                mcl_ms,
                fine_ms: 0.0,
            },
            heading_yaw: heading,
            fine: None,
        };
        Ok(Coarse {
            fix,
            candidates: stats.candidates,
            increment,
            held: held.is_some(),
        })
    }

    /// The pose hint under verification, or a tracked robot's last fix, moved by the odometry (`increment`
    /// included), when it lies off the map (farther than [`tracker::OFF_MAP_M`] from every node): there the map
    /// observes nothing, and an observation step would only move the particles toward the nearest look-alike
    /// places on the map (a particle near a node outweighs one off the map). The filter then only predicts, and
    /// the fix is this dead-reckoned pose.
    fn held_prediction(&self, increment: &Pose) -> Option<Pose> {
        self.tracker.held_prediction(increment).filter(|p| {
            self.nodes
                .nearest_node([p.translation.x, p.translation.y])
                .1
                > tracker::OFF_MAP_M
        })
    }

    /// Whether any of the `k` best descriptor matches lies within `radius` of `at`.
    fn matched_near(
        &self,
        candidates: &[(usize, f32)],
        k: usize,
        at: [f64; 2],
        radius: f64,
    ) -> bool {
        candidates.iter().take(k.max(1)).any(|&(j, _)| {
            let [nx, ny] = self.nodes.position(j);
            (nx - at[0]).hypot(ny - at[1]) <= radius
        })
    }

    /// What place recognition says about the estimate at `at`: among the `support_candidates` best matches,
    /// those within the support distance in descriptor space; one within `support_radius_m` is support.
    fn recognition(&self, candidates: &[(usize, f32)], at: [f64; 2]) -> Recognition {
        let k = self.config.support_candidates.max(1);
        let mut close = candidates
            .iter()
            .take(k)
            .filter(|c| c.1 <= self.support_distance)
            .peekable();
        if close.peek().is_none() {
            return Recognition::Nowhere;
        }
        let radius = self.config.support_radius_m;
        if close.any(|&(j, _)| {
            let [nx, ny] = self.nodes.position(j);
            (nx - at[0]).hypot(ny - at[1]) <= radius
        }) {
            Recognition::Here
        } else {
            Recognition::Elsewhere
        }
    }

    /// What the update says about the track (the candidate is looked for afterwards, if the tracker asks).
    fn evidence(&self, c: &Coarse) -> Evidence {
        let est = &c.fix.estimate;
        let fine_pose = c
            .fix
            .fine
            .as_ref()
            .filter(|o| o.accepted())
            .and_then(|o| o.pose);
        // Support: the fine registration accepted, or place recognition agreeing with the estimate. Either one
        // alone fails now and then on a correct track (a changed scene, an aliased place); a kidnapped robot
        // loses both at once, and off the map nothing is recognised at all.
        let recognition = self.recognition(&c.candidates, [est.x, est.y]);
        // A pose hint is checked against the same global matches (the descriptor is computed once).
        let at = [c.fix.pose.translation.x, c.fix.pose.translation.y];
        let hint_agrees = c.candidates.is_empty()
            || self.matched_near(
                &c.candidates,
                tracker::HINT_TOP_K,
                at,
                tracker::HINT_RADIUS_M,
            );
        let off_map = self.nodes.nearest_node(at).1 > tracker::OFF_MAP_M;
        Evidence {
            converged: est.converged,
            fine_pose,
            fine_rejected: c.fix.fine.as_ref().is_some_and(|o| !o.accepted()),
            recognition,
            increment: c.increment,
            candidate: None,
            hint_agrees,
            off_map,
        }
    }

    /// Registers the scan against the best place-recognition candidates away from the estimate (outside
    /// `support_radius_m`): the best one for a tracked robot, up to `candidate_places` distinct places for one
    /// without a track; the first accepted outcome.
    fn verify_candidate(
        &self,
        stage: &FineStage,
        q: &mut fine::FineQuery<'_>,
        c: &Coarse,
    ) -> Option<FineOutcome> {
        let est = &c.fix.estimate;
        let untracked = !self.tracker.holds_track();
        let places = if untracked {
            self.config.candidate_places
        } else {
            1
        };
        let candidates = distinct_places(
            c.candidates
                .iter()
                .map(|&(j, _)| (j, self.nodes.position(j))),
            [est.x, est.y],
            self.config.support_radius_m,
            places,
        );
        let verified = candidates.iter().find_map(|&j| {
            // The robot's heading at a candidate is unknown: a local method (ICP) also starts from the node's
            // reverse yaw, for a drive the other way along the mapping drive; global methods ignore guesses.
            let coarse = stage.node_pose(j);
            let guess = FineGuess {
                coarse,
                heading_yaw: Some(wrap_angle(yaw_of(&coarse) + std::f64::consts::PI)),
                node: j,
            };
            let log = |o: &FineOutcome| {
                tracing::debug!(
                    node = j,
                    method = o.method.name(),
                    fitness = o.fitness,
                    pose = ?o.pose.map(|p| [p.translation.x, p.translation.y, yaw_of(&p)]),
                    rejection = ?o.rejection,
                    "relocalization candidate registered"
                );
            };
            q.refine(&guess)
                .inspect(log)
                .filter(|o| o.accepted())
                .or_else(|| {
                    // A robot without a track: the candidate is the right place to within place recognition's
                    // radius, often metres from the node, where ICP does not converge; a global method needs no
                    // guess.
                    let m = stage.search_method().filter(|_| untracked)?;
                    Some(q.refine_search(m, &guess))
                        .inspect(log)
                        .filter(|o| o.accepted())
                })
        });
        tracing::debug!(
            candidates = ?candidates,
            verified = verified.is_some(),
            "unsupported update: relocalization candidates checked"
        );
        verified
    }
}

/// Up to `places` nodes of `matches` (best first, with their positions), each farther than `radius` from
/// `estimate` and from every node already taken: the best match of each distinct place.
fn distinct_places(
    matches: impl Iterator<Item = (usize, [f64; 2])>,
    estimate: [f64; 2],
    radius: f64,
    places: usize,
) -> Vec<usize> {
    let far =
        |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) > radius * radius;
    let mut taken: Vec<(usize, [f64; 2])> = Vec::with_capacity(places);
    for (j, at) in matches {
        if taken.len() >= places {
            break;
        }
        if far(at, estimate) && taken.iter().all(|&(_, t)| far(at, t)) {
            taken.push((j, at));
        }
    }
    taken.into_iter().map(|(j, _)| j).collect()
}

/// Records a fine outcome in a fix: when accepted, the fix's pose becomes the fine pose, its source `Fine`, its
/// covariance the registration's ([`fine_covariance`]) and its `t_map_odom` follows from the fine pose; otherwise
/// the fix stays coarse and carries the reason.
pub(crate) fn apply_fine(fix: &mut Fix, outcome: FineOutcome, t_odom_base: &Pose) {
    if let (true, Some(pose)) = (outcome.accepted(), outcome.pose) {
        fix.pose = pose;
        fix.source = FixSource::Fine;
        fix.t_map_odom = pose * t_odom_base.inverse();
        fix.covariance = fine_covariance(&outcome, &fix.covariance);
    }
    fix.fine = Some(outcome);
}

/// Smallest position standard deviation a fine fix claims, metres (the map nodes' own pose error).
const FINE_MIN_SIGMA_XY_M: f64 = 0.05;
/// Lever arm that turns a position error into a yaw error, metres (a typical distance of the matched points).
const FINE_YAW_LEVER_M: f64 = 10.0;

/// The covariance of an accepted fine fix: σ_xy = max(inlier RMSE, 5 cm) / √fitness (fewer matched points, less
/// certainty) in x and y, σ_yaw = σ_xy / 10 m, uncorrelated; z, roll and pitch keep the coarse values. A
/// registration has no covariance of its own here, so this is a scale, not a calibrated estimate.
pub(crate) fn fine_covariance(outcome: &FineOutcome, coarse: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
    let sigma_xy = outcome.rmse.max(FINE_MIN_SIGMA_XY_M) / outcome.fitness.clamp(0.05, 1.0).sqrt();
    let sigma_yaw = sigma_xy / FINE_YAW_LEVER_M;
    let mut c = [[0.0; 6]; 6];
    for i in 2..5 {
        c[i][i] = coarse[i][i];
    }
    c[0][0] = sigma_xy * sigma_xy;
    c[1][1] = sigma_xy * sigma_xy;
    c[5][5] = sigma_yaw * sigma_yaw;
    c
}

/// The planar (x, y, yaw) covariance of the estimate embedded in 6×6 over (x, y, z, roll, pitch, yaw); z, roll
/// and pitch are not observed by the planar filter and get a wide variance.
fn covariance_6x6(est: &Estimate) -> [[f64; 6]; 6] {
    let mut c = [[0.0; 6]; 6];
    let map = [0usize, 1, 5];
    for (i, &a) in map.iter().enumerate() {
        for (j, &b) in map.iter().enumerate() {
            c[a][b] = est.covariance[i][j];
        }
    }
    c[2][2] = 1.0;
    c[3][3] = 0.1;
    c[4][4] = 0.1;
    c
}

/// An update's fix becomes its scan's tracked registration: pose, `T_map_odom`, covariance, source.
fn publish_tracked(fix: &mut Fix, tracked: &Tracked, t_odom_base: &Pose) {
    fix.pose = tracked.pose;
    fix.source = FixSource::Tracked;
    fix.t_map_odom = tracked.pose * t_odom_base.inverse();
    fix.covariance = covariance_rows(&tracked.covariance);
}

/// A 6×6 covariance as the fix's rows.
fn covariance_rows(m: &nalgebra::Matrix6<f64>) -> [[f64; 6]; 6] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_from_xyz_rpy;
    use crate::mcl::search::DescriptorMatrix;
    use crate::net::scancontext::{ScanContext, ScanContextConfig};
    use nalgebra::Point3;

    /// A room-like scan around a position: walls of a 40 m square with a few pillars, seen from `at`.
    fn scan_at(at: [f64; 2]) -> PointCloud {
        let mut pts = Vec::new();
        let pillars = [[5.0, 5.0], [-8.0, 3.0], [2.0, -12.0], [14.0, -6.0]];
        for k in 0..720 {
            let a = k as f64 * std::f64::consts::TAU / 720.0;
            for z in [-1.0, 0.0, 1.0, 2.0] {
                let wall = 20.0 / a.cos().abs().max(a.sin().abs());
                pts.push(Point3::new(
                    (wall * a.cos() - at[0]) as f32,
                    (wall * a.sin() - at[1]) as f32,
                    z as f32,
                ));
            }
        }
        for p in pillars {
            for k in 0..60 {
                let a = k as f64 * std::f64::consts::TAU / 60.0;
                for z in 0..12 {
                    pts.push(Point3::new(
                        (p[0] + 0.4 * a.cos() - at[0]) as f32,
                        (p[1] + 0.4 * a.sin() - at[1]) as f32,
                        z as f32 * 0.3,
                    ));
                }
            }
        }
        PointCloud::from_points(pts)
    }

    fn localizer() -> Localizer {
        let sc = Arc::new(ScanContext::new(ScanContextConfig::default()).unwrap());
        let xy: Vec<[f64; 2]> = (-10..=10).map(|i| [i as f64, 0.0]).collect();
        let desc: Vec<f32> = xy
            .iter()
            .flat_map(|&p| sc.describe(&scan_at(p)).unwrap())
            .collect();
        let nodes = Arc::new(MapNodes::new(xy, DescriptorMatrix::new(desc, sc.dim())).unwrap());
        Localizer::new(nodes, sc, LocalizerConfig::default())
    }

    #[test]
    fn icp_starts_from_the_last_fine_fix_moved_by_odometry_while_it_is_recent() {
        let mut l = localizer();
        let icp = FineConfig {
            method: FineMethod::Register(crate::register::Method::Icp),
            ..FineConfig::default()
        };
        let increment = pose_from_xyz_rpy(3.0, 0.5, 0.0, 0.0, 0.0, 0.2);
        assert_eq!(l.predicted_from_fix(&icp, &increment), None, "no fix yet");
        // The tracker accepted a fine fix at (2, 0) facing 0.1 rad.
        let fix = pose_from_xyz_rpy(2.0, 0.0, 0.0, 0.0, 0.0, 0.1);
        let evidence = |converged| Evidence {
            converged,
            fine_pose: Some(fix),
            fine_rejected: false,
            recognition: Recognition::Here,
            increment: Pose::identity(),
            candidate: None,
            hint_agrees: true,
            off_map: false,
        };
        // While converging, a single accepted fix's prediction already gets the track gate.
        l.tracker.step(&evidence(false));
        assert_eq!(l.status(), Status::Converging);
        let (_, start) = l.predicted_from_fix(&icp, &increment).unwrap();
        assert_eq!(start, FixStart::Track(crate::register::Method::Icp));
        // Tracking: ICP from the prediction alone, with the track gate's threshold.
        l.tracker.step(&evidence(true));
        assert_eq!(l.status(), Status::Tracking);
        let (guess, start) = l.predicted_from_fix(&icp, &increment).unwrap();
        assert_eq!(start, FixStart::Track(crate::register::Method::Icp));
        // Off the map (20 m beside the nodes) the same track's prediction is registered as a place is.
        let sideways = pose_from_xyz_rpy(0.0, 20.0, 0.0, 0.0, 0.0, 0.0);
        let (_, start) = l.predicted_from_fix(&icp, &sideways).unwrap();
        assert_eq!(start, FixStart::Place);
        let want = fix * increment;
        assert!((guess.coarse.translation.vector - want.translation.vector).norm() < 1e-12);
        assert!((yaw_of(&guess.coarse) - 0.3).abs() < 1e-12);
        assert_eq!(guess.heading_yaw, None);
        // Nodes lie at x = -10..10 on y = 0: the nearest to the prediction (≈ 4.9, 0.8) is x = 5.
        assert_eq!(l.nodes.position(guess.node), [5.0, 0.0]);
        // A global method needs no start; after a re-initialisation the coarse estimate decides.
        assert_eq!(
            l.predicted_from_fix(&FineConfig::default(), &increment),
            None
        );
        l.reset_global();
        assert_eq!(l.predicted_from_fix(&icp, &increment), None);
        // A pose hint is not a track: registered from its prediction as a place is.
        l.set_pose_hint(&fix, 1.0, 0.1);
        let (_, start) = l
            .predicted_from_fix(&icp, &increment)
            .expect("the hint's prediction");
        assert_eq!(start, FixStart::Place);
    }

    #[test]
    fn a_hint_off_the_map_is_dead_reckoned_and_the_particles_are_not_pulled_to_the_map() {
        let mut l = localizer();
        // Nodes lie on y = 0; the robot starts 5.5 m beside them (off the map, beyond OFF_MAP_M) and drives
        // along them. A particle within max_node_distance (3 m) of a node outweighs one off the map 1000 to 1,
        // so observation steps would pull the cloud (σ 1.5 m) onto the nodes.
        let hint = pose_from_xyz_rpy(-8.0, 5.5, 0.0, 0.0, 0.0, 0.0);
        l.on_odometry(0, &Pose::identity());
        l.set_pose_hint(&hint, 1.5, 0.05);
        for step in 0..=10 {
            let stamp = step as i64 * 200_000_000;
            let odom = pose_from_xyz_rpy(step as f64, 0.0, 0.0, 0.0, 0.0, 0.0);
            if step > 0 {
                assert_eq!(l.on_odometry(stamp, &odom), OdometryEvent::Applied);
            }
            let fix = l
                .on_scan(stamp, &scan_at([-8.0 + step as f64, 5.5]))
                .unwrap();
            let want = hint * odom;
            let err = (fix.pose.translation.vector - want.translation.vector).norm();
            assert!(
                err < 1e-9,
                "update {step}: the fix is {err} m from the hint's dead reckoning"
            );
            assert_eq!(fix.status, Status::Converging);
            assert_eq!(fix.source, FixSource::Coarse);
            let fused = l.fused_pose(&odom);
            assert!((fused.translation.vector - want.translation.vector).norm() < 1e-9);
        }
        // The particles were only moved by the odometry: their mean stays off the map with the robot.
        let mean_y = l.filter().particles().iter().map(|p| p.y).sum::<f64>()
            / l.filter().particles().len() as f64;
        assert!(
            mean_y > 4.5,
            "particles pulled toward the nodes: mean y {mean_y}"
        );
    }

    #[test]
    fn a_tracked_robot_driving_off_the_map_is_dead_reckoned_and_not_lost() {
        let mut l = localizer();
        // Tracked 4.5 m beside the end of the nodes (x = 10, y = 0), the robot drives away from the map: 1 m per
        // update along y, off the map from the first update on (OFF_MAP_M is 5 m), for twice lost_after_updates
        // updates and more. No fine stage runs; the scans are of the map's scene, so place recognition would
        // contradict the track (matches elsewhere) if it were consulted.
        let start = pose_from_xyz_rpy(10.0, 4.5, 0.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2);
        l.resume_track(&start, 30.0);
        l.on_odometry(0, &Pose::identity());
        let lost_after = l.config.lost_after_updates;
        let updates = 2 * lost_after + 2;
        for step in 1..=updates {
            let stamp = step as i64 * 200_000_000;
            let odom = pose_from_xyz_rpy(step as f64, 0.0, 0.0, 0.0, 0.0, 0.0);
            assert_eq!(l.on_odometry(stamp, &odom), OdometryEvent::Applied);
            let fix = l.on_scan(stamp, &scan_at([-15.0, 15.0])).unwrap();
            assert_ne!(fix.status, Status::Lost, "update {step}");
            let want = start * odom;
            let err = (fix.pose.translation.vector - want.translation.vector).norm();
            assert!(err < 1e-9, "update {step}: {err} m from the dead reckoning");
            assert_eq!(fix.status, Status::Unconfirmed, "update {step}");
        }
        // The particles were only moved by the odometry off the map: their mean is out there with the robot.
        let mean_y = l.filter().particles().iter().map(|p| p.y).sum::<f64>()
            / l.filter().particles().len() as f64;
        assert!(
            mean_y > 8.0,
            "particles pulled toward the nodes: mean y {mean_y}"
        );
    }

    #[test]
    fn odometry_sanity_checks() {
        let mut l = localizer();
        assert_eq!(l.on_odometry(0, &Pose::identity()), OdometryEvent::First);
        let p = pose_from_xyz_rpy(0.5, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert_eq!(l.on_odometry(100_000_000, &p), OdometryEvent::Applied);
        assert!(matches!(
            l.on_odometry(100_000_000, &p),
            OdometryEvent::Rejected(OdometryIssue::TimeNotIncreasing { .. })
        ));
        let far = pose_from_xyz_rpy(50.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!(matches!(
            l.on_odometry(200_000_000, &far),
            OdometryEvent::Rejected(OdometryIssue::Jump { .. })
        ));
        assert!(matches!(
            l.on_odometry(10_000_000_000, &far),
            OdometryEvent::Rejected(OdometryIssue::Gap { .. })
        ));
        let mut nan = far;
        nan.translation.x = f64::NAN;
        assert_eq!(
            l.on_odometry(10_100_000_000, &nan),
            OdometryEvent::Rejected(OdometryIssue::NonFinite)
        );
        // Only the 0.5 m increment was applied.
        assert!((l.travelled - 0.5).abs() < 1e-12);
    }

    #[test]
    fn scans_update_every_metre_and_skip_with_reasons() {
        let mut l = localizer();
        assert_eq!(
            l.on_scan(0, &scan_at([0.0, 0.0])).unwrap_err(),
            SkipReason::NoOdometry
        );
        l.on_odometry(0, &pose_from_xyz_rpy(-4.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        let few = PointCloud::from_points(vec![Point3::new(1.0, 0.0, 0.0); 10]);
        assert!(matches!(
            l.on_scan(0, &few),
            Err(SkipReason::TooFewPoints { got: 10, .. })
        ));
        let first = l.on_scan(0, &scan_at([-4.0, 0.0])).unwrap();
        assert_eq!(first.update_index, 1);
        let mut last = first;
        for step in 1..=8 {
            let x = -4.0 + step as f64 * 0.5;
            let stamp = step as i64 * 400_000_000;
            l.on_odometry(stamp, &pose_from_xyz_rpy(x, 0.0, 0.0, 0.0, 0.0, 0.0));
            match l.on_scan(stamp, &scan_at([x, 0.0])) {
                Ok(fix) => last = fix,
                Err(SkipReason::NotDue { travelled_m }) => assert!(travelled_m < 1.0),
                Err(e) => panic!("{e:?}"),
            }
        }
        assert_eq!(last.update_index, 5, "one update per metre of travel");
        assert_ne!(l.status(), Status::Initializing);
        // The fused pose of the latest odometry equals the fix pose.
        let fused = l.fused_pose(&pose_from_xyz_rpy(0.0, 0.0, 0.0, 0.0, 0.0, 0.0));
        assert!((fused.translation.vector - last.pose.translation.vector).norm() < 1e-9);
        l.reset_global();
        assert_eq!(l.status(), Status::Initializing);
    }

    #[test]
    fn candidates_are_the_best_match_of_each_distinct_place_away_from_the_estimate() {
        // Best first: node 0 is at the estimate; 1 and 2 are one place 40 m away, 3 is 4 m from that place,
        // 4 another place, 5 a third one and 6 a fourth.
        let matches = [
            (0, [1.0, 0.0]),
            (1, [40.0, 0.0]),
            (2, [41.0, 0.0]),
            (3, [44.0, 0.0]),
            (4, [0.0, 30.0]),
            (5, [-50.0, 0.0]),
            (6, [0.0, -60.0]),
        ];
        let take = |places| distinct_places(matches.into_iter(), [0.0, 0.0], 10.0, places);
        assert_eq!(take(1), vec![1]);
        assert_eq!(take(3), vec![1, 4, 5]);
        assert_eq!(take(10), vec![1, 4, 5, 6]);
        // With a radius of 3 m, node 3 (4 m from node 1) is a place of its own, and node 0 is still too close
        // to the estimate.
        assert_eq!(
            distinct_places(matches.into_iter(), [0.0, 0.0], 3.0, 3),
            vec![1, 3, 4]
        );
    }
}

#[cfg(test)]
mod heading_tests {
    use super::*;
    use crate::geometry::pose_from_xyz_rpy;

    #[test]
    fn heading_yaw_from_coarse_travel_and_odometry() {
        // The robot at yaw 30° drives 1 m forward while turning by 10°: map travel along 30°.
        let a = 30f64.to_radians();
        let inc = pose_from_xyz_rpy(1.0, 0.0, 0.0, 0.0, 0.0, 10f64.to_radians());
        let h = heading_yaw([2.0, 3.0], [2.0 + a.cos(), 3.0 + a.sin()], &inc).expect("heading");
        assert!((h - 40f64.to_radians()).abs() < 1e-9, "{}", h.to_degrees());
        // Driving backwards along the same map direction: the robot faces the other way.
        let back = pose_from_xyz_rpy(-1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let h = heading_yaw([2.0, 3.0], [2.0 + a.cos(), 3.0 + a.sin()], &back).expect("heading");
        assert!((wrap_angle(h - a - std::f64::consts::PI)).abs() < 1e-9);
        // Too little travel: no heading.
        assert_eq!(heading_yaw([0.0, 0.0], [0.1, 0.0], &inc), None);
        assert_eq!(heading_yaw([0.0, 0.0], [1.0, 0.0], &Pose::identity()), None);
    }
}
