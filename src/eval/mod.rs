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
use crate::localizer::{
    FineOutcome, FineStage, FixSource, Localizer, LocalizerConfig, OdometryEvent, OdometryIssue,
    SkipReason, Status,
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

/// One fine method's result on one update.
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
}

impl FineRecord {
    /// Scores an outcome against `truth`; `coarse` is the update's scored coarse pose.
    pub fn of(o: &FineOutcome, coarse: ScoredPose, truth: &Pose) -> Self {
        let fine = o.pose.map(|p| ScoredPose::score(&p, truth));
        let accepted = o.accepted();
        Self {
            method: o.method.name().to_string(),
            output: if accepted {
                fine.unwrap_or(coarse)
            } else {
                coarse
            },
            accepted,
            fine,
            rejection: o.rejection.as_ref().map(|r| r.name().to_string()),
            fitness: o.fitness,
            rmse: o.rmse,
            inliers: o.inliers,
            ms: o.timing.total_ms,
            register_ms: o.timing.matching_ms + o.timing.ransac_ms + o.timing.icp_ms,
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
    /// The fine (registration) estimate, when fine registration ran.
    pub fine: Option<ScoredPose>,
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
    /// Timings.
    pub timing: RecordTiming,
    /// Every evaluated fine method's result, in the order of the run's method list (empty without a fine stage).
    #[serde(default)]
    pub fine_methods: Vec<FineRecord>,
}

/// The fine methods an evaluation runs on every update, all on the same coarse filter.
#[derive(Debug, Clone)]
pub struct FineEval {
    /// The shared fine stage (its settings, cache and network).
    pub stage: Arc<FineStage>,
    /// Methods, in report order; the first one fills the records' `fine` pose.
    pub methods: Vec<Method>,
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

/// Replays one query drive; with `fine`, every update is also refined by each of its methods (the localizer
/// itself stays coarse, so every method sees the same coarse updates). `tick` is called once per scan.
pub fn replay_session_fine(
    session: &Session,
    nodes: Arc<MapNodes>,
    descriptor: Arc<dyn PlaceDescriptor>,
    config: LocalizerConfig,
    protocol: &Protocol,
    fine: Option<&FineEval>,
    tick: &dyn Fn(),
) -> Result<SessionRun, EvalError> {
    let odometry = session
        .odometry
        .as_ref()
        .ok_or_else(|| EvalError::NoOdometry(session.name.clone()))?;
    if session.ground_truth.len() != session.len() {
        return Err(EvalError::NoGroundTruth(session.name.clone()));
    }
    let fine_ref = fine;
    let mut l = Localizer::new(nodes.clone(), descriptor, config);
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
            .push(snapshot(&l, 0, &session.ground_truth[0], None));
    }
    let mut iteration = 0usize;
    let mut first_cycle = true;
    let n = protocol
        .max_scans
        .map_or(session.len(), |m| m.min(session.len()));
    for (i, odo) in odometry.iter().enumerate().take(n) {
        tick();
        let stamp = session.scans[i].stamp_ns;
        if let OdometryEvent::Rejected(issue) = l.on_odometry(stamp, odo) {
            *run.odometry_rejected
                .entry(odometry_issue_name(&issue).into())
                .or_default() += 1;
        }
        if !l.update_due() {
            continue;
        }
        let cloud = session.read_scan(i)?;
        let fix = match l.on_scan(stamp, &cloud) {
            Ok(f) => f,
            Err(SkipReason::NotDue { .. }) => continue,
            Err(r) => {
                *run.skipped.entry(skip_name(&r).into()).or_default() += 1;
                continue;
            }
        };
        iteration += 1;
        let truth = &session.ground_truth[i];
        // The filter's estimate is the coarse pose; a fine fix's pose is the refined one.
        let est = &fix.estimate;
        let coarse = ScoredPose::score(&pose_from_xy_yaw(est.x, est.y, est.yaw), truth);
        let mut fine = (fix.source == FixSource::Fine).then(|| ScoredPose::score(&fix.pose, truth));
        let mut fine_ms = None;
        let mut fine_methods = Vec::new();
        if let Some(fe) = fine_ref.filter(|f| !f.methods.is_empty())
            && (fix.status == Status::Tracking || !fe.stage.config().only_when_tracking)
        {
            let (clean, _) = cloud.without_non_finite();
            let outcomes = fe.stage.refine_many(&fe.methods, &clean, &fix.fine_guess());
            fine_methods = outcomes
                .iter()
                .map(|o| FineRecord::of(o, coarse, truth))
                .collect();
            if let Some(o) = outcomes.first() {
                fine_ms = Some(o.timing.total_ms);
                fine = fine_methods
                    .first()
                    .and_then(|r| r.accepted.then_some(r.fine).flatten());
            }
        }
        run.records.push(UpdateRecord {
            session: session.name.clone(),
            update: run.records.len() + 1,
            iteration,
            scan_index: i,
            stamp_ns: stamp,
            truth: [truth.translation.x, truth.translation.y, yaw_of(truth)],
            coarse,
            fine,
            status: fix.status,
            indoor: session.segments.as_ref().and_then(|s| s.get(i).copied()),
            truth_to_map_m: nodes
                .nearest_node([truth.translation.x, truth.translation.y])
                .1,
            spread_m: fix.quality.spread_m,
            n_eff: fix.quality.n_eff,
            timing: RecordTiming {
                descriptor_ms: fix.timing.descriptor_ms,
                mcl_ms: fix.timing.mcl_ms,
                fine_ms,
            },
            fine_methods,
        });
        if first_cycle && snap_at.contains(&iteration) {
            run.snapshots
                .push(snapshot(&l, iteration, truth, Some((coarse.x, coarse.y))));
        }
        if protocol.reinit_every > 0 && iteration >= protocol.reinit_every {
            l.reset_global();
            iteration = 0;
            first_cycle = false;
        }
    }
    Ok(run)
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
            status: Status::Tracking,
            indoor,
            truth_to_map_m: 0.5,
            spread_m: 1.0,
            n_eff: 10.0,
            timing: RecordTiming {
                descriptor_ms: 2.0,
                mcl_ms: 1.0,
                fine_ms: None,
            },
            fine_methods: Vec::new(),
        }
    }
}
