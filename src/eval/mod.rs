//! Offline evaluation with the paper's protocol: each query drive is replayed through the [`Localizer`] (its
//! odometry drives the filter, an update every metre, global re-initialisation every `reinit_every` updates), and
//! every update is scored against ground truth as an [`UpdateRecord`].
//!
//! Records are the interface: [`stats::summarize`] and [`report::write_report`] take a list of them, so the
//! daemon's replay client and the demo produce the same `results.csv`, `summary.json`, `tables.md` and plots.
//! Nothing under `src/` other than the CLI uses this module; it must not be a dependency of the localizer.

pub mod plots;
pub mod report;
pub mod stats;

use crate::dataset::{DatasetError, Session};
use crate::geometry::{Pose, planar_error, pose_from_xy_yaw, yaw_of};
use crate::localizer::fine::FineError;
use crate::localizer::{
    FineMethod, FineStage, Fix, FixSource, Localizer, LocalizerConfig, OdometryEvent,
    OdometryIssue, SkipReason, Status,
};
use crate::map::MapError;
use crate::mcl::MapNodes;
use crate::net::descriptor::PlaceDescriptor;
use crate::register::Method;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use thiserror::Error;

/// Errors of an evaluation run.
#[derive(Debug, Error)]
pub enum EvalError {
    /// Opening or reading a session failed.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// Opening the map failed.
    #[error(transparent)]
    Map(#[from] MapError),
    /// A query session without odometry cannot drive the localizer.
    #[error(
        "session {0}: no odometry (odometry_mu_100hz.csv or equivalent) to drive the localizer"
    )]
    NoOdometry(String),
    /// A query session without ground truth cannot be scored.
    #[error("session {0}: no ground truth to score against")]
    NoGroundTruth(String),
    /// An option is out of range or not available.
    #[error("invalid option --{name}: {reason}")]
    InvalidOption {
        /// Option name.
        name: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A fine stage for one of the methods could not be built.
    #[error("fine stage: {0}")]
    Fine(#[from] FineError),
    /// Writing a report file failed.
    #[error("{path}: {reason}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
}

/// A planar pose with its error against ground truth.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScoredPose {
    /// Map-frame x, metres.
    pub x: f64,
    /// Map-frame y, metres.
    pub y: f64,
    /// Heading, radians.
    pub yaw: f64,
    /// Planar position error, metres.
    pub error_m: f64,
    /// Absolute yaw error, degrees.
    pub error_deg: f64,
}

impl ScoredPose {
    /// Scores `estimate` against `truth`.
    pub fn score(estimate: &Pose, truth: &Pose) -> Self {
        let e = planar_error(estimate, truth);
        Self {
            x: estimate.translation.x,
            y: estimate.translation.y,
            yaw: yaw_of(estimate),
            error_m: e.position_m,
            error_deg: e.yaw_deg,
        }
    }
}

/// Timings of one update, milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct RecordTiming {
    /// Descriptor (preprocessing + network).
    pub descriptor_ms: f64,
    /// MCL update.
    pub mcl_ms: f64,
    /// Fine registration, when it ran.
    pub fine_ms: Option<f64>,
}

/// One fine method's result on one update: the output of that method's own localizer (the one the daemon runs
/// with that method), on the same scan as the record.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FineRecord {
    /// The method (`icp`, `dlf`, `dlf+icp`, `fpfh`, `fpfh+icp`).
    pub method: String,
    /// The pose the localizer outputs with this method: the fine pose when accepted, else the coarse one.
    pub output: ScoredPose,
    /// Whether the fine pose was accepted.
    pub accepted: bool,
    /// The fine pose, when the registration produced one (accepted or not).
    pub fine: Option<ScoredPose>,
    /// Why it was rejected (short name, see `FineRejection::name`), when it was.
    pub rejection: Option<String>,
    /// Fitness of the last stage.
    pub fitness: f64,
    /// RMSE of the last stage, metres.
    pub rmse: f64,
    /// Inliers of the last stage.
    pub inliers: usize,
    /// Wall time of this method's refinement, milliseconds.
    pub ms: f64,
    /// Of which matching + RANSAC + ICP (the fine step without the network and preprocessing), milliseconds.
    pub register_ms: f64,
    /// The status this method's localizer published for the update.
    #[serde(default = "initializing")]
    pub status: Status,
    /// This method's localizer's own coarse estimate.
    #[serde(default)]
    pub coarse: Option<ScoredPose>,
}

fn initializing() -> Status {
    Status::Initializing
}

impl FineRecord {
    /// Scores the fix of a localizer running `method` against `truth`.
    pub fn of_fix(method: &str, fix: &Fix, truth: &Pose) -> Self {
        let est = &fix.estimate;
        let coarse = ScoredPose::score(&pose_from_xy_yaw(est.x, est.y, est.yaw), truth);
        let o = fix.fine.as_ref();
        Self {
            method: method.to_string(),
            output: ScoredPose::score(&fix.pose, truth),
            // An update whose accepted fine pose disagreed with the scan-tracked pose (farther than
            // max_correction_m) publishes its scan's tracked registration; its fine registration was accepted
            // all the same.
            accepted: fix.source == FixSource::Fine
                || (fix.source == FixSource::Tracked && o.is_some_and(|o| o.accepted())),
            fine: o.and_then(|o| o.pose).map(|p| ScoredPose::score(&p, truth)),
            rejection: o
                .and_then(|o| o.rejection.as_ref())
                .map(|r| r.name().to_string()),
            fitness: o.map_or(0.0, |o| o.fitness),
            rmse: o.map_or(0.0, |o| o.rmse),
            inliers: o.map_or(0, |o| o.inliers),
            ms: o.map_or(0.0, |o| o.timing.total_ms),
            register_ms: o.map_or(0.0, |o| {
                o.timing.matching_ms + o.timing.ransac_ms + o.timing.icp_ms
            }),
            status: fix.status,
            coarse: Some(coarse),
        }
    }
}

/// One scored localization update.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UpdateRecord {
    /// Query drive.
    pub session: String,
    /// Update number within the drive, from 1.
    pub update: usize,
    /// Updates since the last global (re-)initialisation, from 1 (the paper's iteration).
    pub iteration: usize,
    /// Scan index within the drive.
    pub scan_index: usize,
    /// Scan stamp, nanoseconds.
    pub stamp_ns: i64,
    /// Ground truth (x, y, yaw).
    pub truth: [f64; 3],
    /// The coarse (particle filter) estimate.
    pub coarse: ScoredPose,
    /// The fine (registration) estimate, when fine registration ran; for a tracked fix, the tracked pose.
    pub fine: Option<ScoredPose>,
    /// A fix of scan tracking between two updates (its `coarse` is the last update's estimate).
    #[serde(default)]
    pub tracked: bool,
    /// The run's first method's localizer gave no fix for this scan, another method's did (scan tracking
    /// between updates runs per localizer): `coarse`, `fine` and `status` are from the first method's
    /// localizer that did, and the record counts only in the per-method figures ([`UpdateRecord::leads`]).
    #[serde(default)]
    pub secondary: bool,
    /// Localizer status after the update.
    pub status: Status,
    /// Indoor flag of the scan, when the drive has `segments.csv`.
    pub indoor: Option<bool>,
    /// Distance from the ground truth to the nearest map node, metres (large: the robot is off the map).
    pub truth_to_map_m: f64,
    /// Spread of the dominant particle cluster, metres.
    pub spread_m: f64,
    /// Effective sample size after the update.
    pub n_eff: f64,
    /// Descriptor distance of the best place-recognition match.
    #[serde(default)]
    pub match_distance: Option<f32>,
    /// Place recognition supported the estimate (a match near it, within the support distance).
    #[serde(default)]
    pub recognised: bool,
    /// Timings.
    pub timing: RecordTiming,
    /// Every evaluated fine method's result, in the order of the run's method list (empty without a fine stage).
    #[serde(default)]
    pub fine_methods: Vec<FineRecord>,
}

impl UpdateRecord {
    /// Whether the record is the first method's (every record but a [`UpdateRecord::secondary`] one): the run's
    /// coarse, fine and status figures count these.
    pub fn leads(&self) -> bool {
        !self.secondary
    }
}

/// The fine methods an evaluation runs: one localizer per method, each the daemon's localizer with that
/// method's fine stage attached, all fed the same odometry and scans.
#[derive(Debug, Clone)]
pub struct FineEval {
    /// The fine stage (its settings, cache and network); methods other than its own get a stage of their own on
    /// the same map, network and cache of prepared targets ([`FineStage::with_method`]).
    pub stage: Arc<FineStage>,
    /// Methods, in report order; the first one's localizer fills the records' coarse, fine and status.
    pub methods: Vec<Method>,
}

impl FineEval {
    /// One localizer per method.
    fn localizers(
        &self,
        nodes: &Arc<MapNodes>,
        descriptor: &Arc<dyn PlaceDescriptor>,
        config: LocalizerConfig,
    ) -> Result<Vec<(String, Localizer)>, EvalError> {
        self.methods
            .iter()
            .map(|&m| {
                let method = FineMethod::Register(m);
                let stage = if self.stage.config().method == method {
                    self.stage.clone()
                } else {
                    Arc::new(self.stage.with_method(method)?)
                };
                let l = Localizer::new(nodes.clone(), descriptor.clone(), config).with_fine(stage);
                Ok((m.name().to_string(), l))
            })
            .collect()
    }
}

/// The replay protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Protocol {
    /// Re-initialise the particles on all nodes after this many updates (the paper: 20); 0 = never.
    pub reinit_every: usize,
    /// Only the first N scans of each drive (quick runs); `None` = all.
    pub max_scans: Option<usize>,
    /// Iterations (updates since initialisation) of the first cycle at which particles are snapshotted; 0 =
    /// right after initialisation.
    pub snapshot_iterations: [usize; 4],
}

impl Default for Protocol {
    fn default() -> Self {
        Self {
            reinit_every: 20,
            max_scans: None,
            snapshot_iterations: [0, 1, 10, 20],
        }
    }
}

/// The particles at one iteration (the paper's Fig. 4).
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// Updates since initialisation.
    pub iteration: usize,
    /// Particle positions and weights.
    pub particles: Vec<(f64, f64, f64)>,
    /// Ground truth (x, y) at that time.
    pub truth: (f64, f64),
    /// The estimate (x, y), when an update has run.
    pub estimate: Option<(f64, f64)>,
}

/// Everything one replayed drive produced.
#[derive(Debug, Clone, Default)]
pub struct SessionRun {
    /// Scored updates.
    pub records: Vec<UpdateRecord>,
    /// Scans that did not produce an update, by reason (`NotDue` is not counted).
    pub skipped: BTreeMap<String, usize>,
    /// Odometry messages not applied, by issue.
    pub odometry_rejected: BTreeMap<String, usize>,
    /// Particle snapshots of the first cycle.
    pub snapshots: Vec<Snapshot>,
    /// Ground-truth (x, y) of every scan, for trajectory plots.
    pub truth_path: Vec<(f64, f64)>,
}

/// A short name of a skip reason (the keys of [`SessionRun::skipped`]).
pub fn skip_name(r: &SkipReason) -> &'static str {
    match r {
        SkipReason::NotDue { .. } => "not_due",
        SkipReason::TooFewPoints { .. } => "too_few_points",
        SkipReason::NoOdometry => "no_odometry",
        SkipReason::Descriptor(_) => "descriptor",
        SkipReason::Filter(_) => "filter",
        SkipReason::HintRefused { .. } => "hint_refused",
        SkipReason::Tracking(_) => "tracking_rejected",
    }
}

/// A short name of an odometry issue (the keys of [`SessionRun::odometry_rejected`]).
pub fn odometry_issue_name(i: &OdometryIssue) -> &'static str {
    match i {
        OdometryIssue::NonFinite => "non_finite",
        OdometryIssue::SeqNotIncreasing { .. } => "seq_not_increasing",
        OdometryIssue::TimeNotIncreasing { .. } => "time_not_increasing",
        OdometryIssue::Gap { .. } => "gap",
        OdometryIssue::Jump { .. } => "jump",
    }
}

fn snapshot(
    l: &Localizer,
    iteration: usize,
    truth: &Pose,
    estimate: Option<(f64, f64)>,
) -> Snapshot {
    Snapshot {
        iteration,
        particles: l
            .filter()
            .particles()
            .iter()
            .map(|p| (p.x, p.y, p.weight))
            .collect(),
        truth: (truth.translation.x, truth.translation.y),
        estimate,
    }
}

/// Replays one query drive through a fresh localizer (coarse only); `tick` is called once per scan.
pub fn replay_session(
    session: &Session,
    nodes: Arc<MapNodes>,
    descriptor: Arc<dyn PlaceDescriptor>,
    config: LocalizerConfig,
    protocol: &Protocol,
    tick: &dyn Fn(),
) -> Result<SessionRun, EvalError> {
    replay_session_fine(session, nodes, descriptor, config, protocol, None, tick)
}

/// Replays one query drive; with `fine`, through one localizer per method (exactly the daemon's localizer with
/// that method: fine stage, support, tracking confirmation and relocalization included), else through a
/// coarse-only one. Every localizer gets the same odometry and scans; a record per scan that any of them gave a
/// fix for (the first one's, else marked `secondary`), with every method's output in `fine_methods`. `tick` is
/// called once per scan.
pub fn replay_session_fine(
    session: &Session,
    nodes: Arc<MapNodes>,
    descriptor: Arc<dyn PlaceDescriptor>,
    config: LocalizerConfig,
    protocol: &Protocol,
    fine: Option<&FineEval>,
    tick: &dyn Fn(),
) -> Result<SessionRun, EvalError> {
    let odometry = drive_odometry(session)?;
    let mut runs = match fine.filter(|f| !f.methods.is_empty()) {
        Some(fe) => fe.localizers(&nodes, &descriptor, config)?,
        None => vec![(
            String::new(),
            Localizer::new(nodes.clone(), descriptor, config),
        )],
    };
    let with_fine = fine.is_some_and(|f| !f.methods.is_empty());
    let mut run = SessionRun {
        truth_path: session
            .ground_truth
            .iter()
            .map(|p| (p.translation.x, p.translation.y))
            .collect(),
        ..SessionRun::default()
    };
    let snap_at = protocol.snapshot_iterations;
    if snap_at.contains(&0) {
        run.snapshots
            .push(snapshot(&runs[0].1, 0, &session.ground_truth[0], None));
    }
    let mut iteration = 0usize;
    let mut first_cycle = true;
    let n = protocol
        .max_scans
        .map_or(session.len(), |m| m.min(session.len()));
    for (i, odo) in odometry.iter().enumerate().take(n) {
        tick();
        let stamp = session.scans[i].stamp_ns;
        feed_odometry(&mut runs, stamp, odo, &mut run.odometry_rejected);
        if !runs.iter().any(|(_, l)| l.update_due()) {
            continue;
        }
        let cloud = session.read_scan(i)?;
        let fixes: Vec<Result<Fix, SkipReason>> = runs
            .iter_mut()
            .map(|(_, l)| l.on_scan(stamp, &cloud))
            .collect();
        if let Err(r) = &fixes[0]
            && !matches!(r, SkipReason::NotDue { .. })
        {
            *run.skipped.entry(skip_name(r).into()).or_default() += 1;
        }
        // The first method's fix, else (scan tracking in another method's localizer) the first there is.
        let Some((lead, fix)) = fixes
            .iter()
            .enumerate()
            .find_map(|(k, f)| f.as_ref().ok().map(|f| (k, f)))
        else {
            continue;
        };
        let secondary = lead > 0;
        if !secondary && fix.source != FixSource::Tracked {
            iteration += 1;
        }
        let truth = &session.ground_truth[i];
        let fine_methods = if with_fine {
            fine_records(&runs, &fixes, truth)
        } else {
            Vec::new()
        };
        run.records.push(UpdateRecord {
            secondary,
            ..record(
                session,
                &nodes,
                run.records.len() + 1,
                iteration,
                i,
                fix,
                fine_methods,
            )
        });
        if secondary {
            continue;
        }
        if first_cycle && snap_at.contains(&iteration) {
            let est = &fix.estimate;
            run.snapshots
                .push(snapshot(&runs[0].1, iteration, truth, Some((est.x, est.y))));
        }
        if protocol.reinit_every > 0 && iteration >= protocol.reinit_every {
            runs.iter_mut().for_each(|(_, l)| l.reset_global());
            iteration = 0;
            first_cycle = false;
        }
    }
    Ok(run)
}

/// The drive's per-scan odometry; a drive without it, or without ground truth for every scan, cannot be
/// evaluated.
fn drive_odometry(session: &Session) -> Result<&[Pose], EvalError> {
    let odometry = session
        .odometry
        .as_ref()
        .ok_or_else(|| EvalError::NoOdometry(session.name.clone()))?;
    if session.ground_truth.len() != session.len() {
        return Err(EvalError::NoGroundTruth(session.name.clone()));
    }
    Ok(odometry)
}

/// Feeds one odometry pose to every localizer; the first one's refusals are counted by issue.
fn feed_odometry(
    runs: &mut [(String, Localizer)],
    stamp: i64,
    odo: &Pose,
    rejected: &mut BTreeMap<String, usize>,
) {
    for (k, (_, l)) in runs.iter_mut().enumerate() {
        if let OdometryEvent::Rejected(issue) = l.on_odometry(stamp, odo)
            && k == 0
        {
            *rejected
                .entry(odometry_issue_name(&issue).into())
                .or_default() += 1;
        }
    }
}

/// Each method's localizer's fix on this scan, scored (a localizer that did not update is left out).
fn fine_records(
    runs: &[(String, Localizer)],
    fixes: &[Result<Fix, SkipReason>],
    truth: &Pose,
) -> Vec<FineRecord> {
    runs.iter()
        .zip(fixes)
        .filter_map(|((name, _), f)| f.as_ref().ok().map(|f| FineRecord::of_fix(name, f, truth)))
        .collect()
}

/// The record of the first localizer's fix on scan `i`.
fn record(
    session: &Session,
    nodes: &MapNodes,
    update: usize,
    iteration: usize,
    i: usize,
    fix: &Fix,
    fine_methods: Vec<FineRecord>,
) -> UpdateRecord {
    let truth = &session.ground_truth[i];
    // The filter's estimate is the coarse pose; a fine fix's pose is the refined one.
    let est = &fix.estimate;
    let coarse = ScoredPose::score(&pose_from_xy_yaw(est.x, est.y, est.yaw), truth);
    let tracked = fix.source == FixSource::Tracked;
    let fine =
        (fix.source == FixSource::Fine || tracked).then(|| ScoredPose::score(&fix.pose, truth));
    UpdateRecord {
        session: session.name.clone(),
        update,
        iteration,
        scan_index: i,
        stamp_ns: session.scans[i].stamp_ns,
        truth: [truth.translation.x, truth.translation.y, yaw_of(truth)],
        coarse,
        fine,
        tracked,
        secondary: false,
        status: fix.status,
        indoor: session.segments.as_ref().and_then(|s| s.get(i).copied()),
        truth_to_map_m: nodes
            .nearest_node([truth.translation.x, truth.translation.y])
            .1,
        spread_m: fix.quality.spread_m,
        n_eff: fix.quality.n_eff,
        match_distance: fix.quality.best_match_distance,
        recognised: fix.quality.recognition == crate::localizer::Recognition::Here,
        timing: RecordTiming {
            descriptor_ms: fix.timing.descriptor_ms,
            mcl_ms: fix.timing.mcl_ms,
            fine_ms: fix.fine.as_ref().map(|o| o.timing.total_ms),
        },
        fine_methods,
    }
}

/// The pose of a record's coarse estimate.
pub fn coarse_pose(r: &UpdateRecord) -> Pose {
    pose_from_xy_yaw(r.coarse.x, r.coarse.y, r.coarse.yaw)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A record with the given coarse errors (for statistics and report tests).
    pub(crate) fn record(
        session: &str,
        error_m: f64,
        error_deg: f64,
        indoor: Option<bool>,
    ) -> UpdateRecord {
        UpdateRecord {
            session: session.into(),
            update: 1,
            iteration: 1,
            scan_index: 0,
            stamp_ns: 0,
            truth: [0.0, 0.0, 0.0],
            coarse: ScoredPose {
                x: error_m,
                y: 0.0,
                yaw: error_deg.to_radians(),
                error_m,
                error_deg,
            },
            fine: None,
            tracked: false,
            secondary: false,
            status: Status::Tracking,
            indoor,
            truth_to_map_m: 0.5,
            spread_m: 1.0,
            n_eff: 10.0,
            match_distance: Some(0.1),
            recognised: true,
            timing: RecordTiming {
                descriptor_ms: 2.0,
                mcl_ms: 1.0,
                fine_ms: None,
            },
            fine_methods: Vec::new(),
        }
    }
}
