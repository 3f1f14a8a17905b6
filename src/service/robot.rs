//! One robot inside the daemon: its localizer, the inbox the IPC thread fills (a bounded scan queue, odometry
//! queue, control commands), the worker that drains it on the compute pool, and the pose publisher both write to.
//!
//! The IPC thread only takes short locks here (inbox, published state); the localizer lock is held by the worker
//! alone, so a slow update never stalls odometry handling or other robots. This module must not read IPC ports.

use super::limits::{Reservation, ScanQueue};
use super::outputs::PoseOutputs;
use super::run_queue::{Rounds, RunQueue};
use super::shared_map::SharedMap;
use super::state::LastState;
use super::wire::{
    covariance_to_wire, pose_to_wire, quality_to_wire, source_to_wire, status_to_wire,
};
use crate::cloud::PointCloud;
use crate::geometry::{Pose, StampNs};
use crate::localizer::{Fix, Localizer, LocalizerConfig, OdometryEvent, SkipReason, Status};
use mcl_dlf_proto::{
    ErrorCode, PROTOCOL_VERSION, PoseEstimate, PoseSource, RobotId, RobotStatus, WireQuality,
};
use prometheus_client::metrics::histogram::Histogram;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

/// Odometry messages queued before the IPC thread wakes the worker for them alone.
pub const ODOMETRY_BATCH: usize = 32;

/// A control command for the worker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Back to global localization.
    ResetGlobal,
    /// A new client took the robot over: its odometry is a new stream (its first message is the new reference;
    /// the filter keeps its estimate). The daemon follows it with a [`Command::Hint`] at the last pose when the
    /// robot was tracked: the two streams are not continuous.
    NewOdometryStream,
    /// Start from a pose hint in the map.
    Hint {
        /// `T_map_base`.
        pose: Pose,
        /// Position σ, metres.
        sigma_xy: f64,
        /// Yaw σ, radians.
        sigma_yaw: f64,
    },
    /// Resume the track at a pose the robot was tracked at just before a restart (`T_map_base`), its odometry
    /// going on: `unconfirmed` until an update supports it.
    ResumeTrack {
        /// `T_map_base`.
        pose: Pose,
        /// The longest gap between the saved odometry and the stream's next message that still moves the
        /// track (the restart's gap), seconds.
        max_gap_s: f64,
    },
}

/// How a saved pose starts a robot again after a restart.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Prior {
    /// The track goes on (it was tracked at a recent save, and its odometry continues, up to `max_gap_s`
    /// seconds after the saved odometry).
    Track {
        /// Seconds.
        max_gap_s: f64,
    },
    /// A pose hint to verify, with its spread.
    Hint {
        /// Position σ, metres.
        sigma_xy: f64,
        /// Yaw σ, radians.
        sigma_yaw: f64,
    },
}

/// A checked scan waiting for the worker, holding its share of the daemon's scan memory until it is dropped.
#[derive(Debug)]
pub struct ScanJob {
    cloud: PointCloud,
    stamp_ns: StampNs,
    seq: u64,
    _memory: Reservation,
}

impl ScanJob {
    /// A scan of `cloud` (points in `base_link`) with its header's stamp and seq, holding `memory`.
    pub(crate) fn new(cloud: PointCloud, stamp_ns: StampNs, seq: u64, memory: Reservation) -> Self {
        Self {
            cloud,
            stamp_ns,
            seq,
            _memory: memory,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct OdomJob {
    stamp_ns: StampNs,
    seq: u64,
    pose: Pose,
}

/// The robot's localizer on the shared map (the pose-hint check is the localizer's, see
/// `localizer::tracker`).
fn new_localizer(map: &SharedMap, config: LocalizerConfig) -> Localizer {
    let l = Localizer::new(map.nodes.clone(), map.descriptor.clone(), config);
    match &map.fine {
        Some(stage) => l.with_fine(stage.clone()),
        None => l,
    }
}

/// What one worker round processes.
struct Round {
    replacement: Option<Localizer>,
    commands: Vec<Command>,
    odometry: Vec<OdomJob>,
    scan: Option<ScanJob>,
}

impl Rounds for Robot {
    fn round(&self) -> bool {
        self.work_once()
    }
    /// Light: no scan waits, or the robot is scan-tracked (its scans are registered against the local map, and
    /// its updates refine from the tracked pose with ICP).
    fn light(&self) -> bool {
        self.tracked() || lock(&self.inbox).scans.is_empty()
    }
    fn tracked(&self) -> bool {
        self.scan_tracked.load(Ordering::Relaxed)
    }
}

#[derive(Default)]
struct Inbox {
    /// A localizer on a reloaded map, swapped in by the worker before anything else.
    replacement: Option<Localizer>,
    scans: ScanQueue<ScanJob>,
    odometry: VecDeque<OdomJob>,
    commands: Vec<Command>,
}

/// Counters of one robot (read by status requests).
#[derive(Debug, Default)]
pub struct Counters {
    /// Scans received.
    pub scans_received: AtomicU64,
    /// Scans pushed out of a full queue by a newer one before the worker took them.
    pub scans_dropped: AtomicU64,
    /// Scans rejected as bad input.
    pub scans_rejected: AtomicU64,
    /// Scans the worker took up (updated or skipped).
    pub scans_processed: AtomicU64,
    /// Odometry messages received.
    pub odometry_received: AtomicU64,
    /// Odometry messages rejected.
    pub odometry_rejected: AtomicU64,
    /// Pose estimates published.
    pub poses_published: AtomicU64,
    /// Messages and control requests for the robot refused for a wrong session token.
    pub wrong_session_token: AtomicU64,
    /// Error code of the latest rejected input.
    pub last_error: AtomicU32,
}

/// What the published estimates are built from; guarded together with the publisher so estimates go out in
/// seq order.
struct Published {
    publisher: PoseOutputs,
    seq: u64,
    t_map_odom: Pose,
    status: Status,
    fix_stamp_ns: StampNs,
    covariance: [f64; 36],
    quality: WireQuality,
    last_pose: Pose,
    last_stamp_ns: StampNs,
    updates: u64,
    /// A saved map pose to anchor `T_map_odom` on at the next odometry message (resume after a restart).
    anchor: Option<Pose>,
    /// The last pose continues a pose hint or saved pose that is still being verified (a restart may resume it).
    on_prior: bool,
}

/// One robot served by the daemon.
pub struct Robot {
    id: RobotId,
    localizer: Mutex<Localizer>,
    inbox: Mutex<Inbox>,
    scheduled: AtomicBool,
    /// Whether scan tracking is armed, as of the worker's last round (the run queue's lane).
    scan_tracked: AtomicBool,
    /// The daemon's run queue this robot takes turns on.
    run_queue: Arc<RunQueue<Robot>>,
    published: Mutex<Published>,
    /// Counters.
    pub counters: Counters,
    /// Wall time of each localization update, seconds (exported by the metrics endpoint).
    update_latency: Histogram,
}

/// Locks a mutex, recovering the data if a panicking thread poisoned it (the state stays usable: every critical
/// section leaves it consistent).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn wide_covariance() -> [f64; 36] {
    let mut c = [0.0; 36];
    for (i, v) in [1e4, 1e4, 1e2, 1.0, 1.0, 10.0].into_iter().enumerate() {
        c[i * 6 + i] = v;
    }
    c
}

impl Robot {
    /// A robot in global localization, publishing on `publisher` and timing its updates into `update_latency`.
    pub fn new(
        id: RobotId,
        map: &SharedMap,
        config: LocalizerConfig,
        publisher: PoseOutputs,
        update_latency: Histogram,
        run_queue: Arc<RunQueue<Robot>>,
    ) -> Self {
        Self {
            id,
            localizer: Mutex::new(new_localizer(map, config)),
            inbox: Mutex::new(Inbox::default()),
            scheduled: AtomicBool::new(false),
            scan_tracked: AtomicBool::new(false),
            run_queue,
            published: Mutex::new(Published {
                publisher,
                seq: 0,
                t_map_odom: Pose::identity(),
                status: Status::Initializing,
                fix_stamp_ns: 0,
                covariance: wide_covariance(),
                quality: WireQuality::default(),
                last_pose: Pose::identity(),
                last_stamp_ns: 0,
                updates: 0,
                anchor: None,
                on_prior: false,
            }),
            counters: Counters::default(),
            update_latency,
        }
    }

    /// The robot's id.
    pub fn id(&self) -> &RobotId {
        &self.id
    }

    /// Current status.
    pub fn status(&self) -> Status {
        lock(&self.published).status
    }

    fn publish(
        &self,
        p: &mut Published,
        source: PoseSource,
        error: ErrorCode,
        stamp_ns: StampNs,
        input_seq: u64,
        pose: Pose,
    ) {
        p.seq += 1;
        let est = PoseEstimate {
            protocol_version: PROTOCOL_VERSION,
            status: status_to_wire(p.status) as u32,
            source: source as u32,
            error: error as u32,
            robot_id: self.id,
            seq: p.seq,
            input_seq,
            stamp_ns,
            fix_stamp_ns: p.fix_stamp_ns,
            pose: pose_to_wire(&pose),
            covariance: p.covariance,
            quality: p.quality,
        };
        match p.publisher.send(est) {
            Ok(()) => {
                self.counters
                    .poses_published
                    .fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => tracing::warn!(robot = self.id.as_str(), "publishing a pose failed: {e}"),
        }
    }

    /// IPC thread: a checked odometry message. Publishes the fused pose `T_map_odom · T_odom_base` and queues the
    /// message for the worker; returns true when [`ODOMETRY_BATCH`] messages wait (schedule the worker then; a
    /// scan or the housekeeping tick drains smaller batches, so the workers do not wake per message).
    pub fn on_odometry(&self, stamp_ns: StampNs, seq: u64, t_odom_base: Pose) -> bool {
        self.counters
            .odometry_received
            .fetch_add(1, Ordering::Relaxed);
        {
            let mut p = lock(&self.published);
            if let Some(a) = p.anchor.take() {
                p.t_map_odom = a * t_odom_base.inverse();
            }
            let fused = p.t_map_odom * t_odom_base;
            p.last_pose = fused;
            p.last_stamp_ns = stamp_ns;
            self.publish(
                &mut p,
                PoseSource::Odometry,
                ErrorCode::Ok,
                stamp_ns,
                seq,
                fused,
            );
        }
        let mut inbox = lock(&self.inbox);
        inbox.odometry.push_back(OdomJob {
            stamp_ns,
            seq,
            pose: t_odom_base,
        });
        inbox.odometry.len() >= ODOMETRY_BATCH
    }

    /// IPC thread: an odometry message the gate refused but took as its new reference (a jump, already answered
    /// with a rejection). Queued for the worker without publishing anything, so that the localizer's gate sees
    /// the same reference.
    pub fn rebase_odometry(&self, stamp_ns: StampNs, seq: u64, t_odom_base: Pose) {
        lock(&self.inbox).odometry.push_back(OdomJob {
            stamp_ns,
            seq,
            pose: t_odom_base,
        });
    }

    /// True when odometry, a scan or a command waits for the worker.
    pub fn has_pending(&self) -> bool {
        let inbox = lock(&self.inbox);
        !inbox.scans.is_empty()
            || !inbox.odometry.is_empty()
            || !inbox.commands.is_empty()
            || inbox.replacement.is_some()
    }

    /// Whether a worker task is queued or running for this robot (the drain at shutdown waits for none).
    pub fn busy(&self) -> bool {
        self.scheduled.load(Ordering::Acquire)
    }

    /// IPC thread, on a reload with another map: the worker swaps in a localizer on the new map (global
    /// localization) before its next input; odometry keeps being fused with identity until the first fix.
    pub fn replace_map(&self, map: &SharedMap, config: LocalizerConfig) {
        let fresh = new_localizer(map, config);
        {
            let mut p = lock(&self.published);
            p.status = Status::Initializing;
            p.t_map_odom = Pose::identity();
            p.anchor = None;
            p.covariance = wide_covariance();
            p.quality = WireQuality::default();
        }
        let mut inbox = lock(&self.inbox);
        inbox.commands.clear();
        inbox.replacement = Some(fresh);
    }

    /// IPC thread, at start: the robot was at `pose` (map frame, odometry stamp `stamp_ns`) when the daemon last
    /// saved it. With `prior` [`Prior::Track`] its track goes on (status `unconfirmed` until an update supports
    /// it); with [`Prior::Hint`] the pose is a hint to verify (status `converging` until an update confirms it).
    ///
    /// With the saved `T_map_odom`, the robot's odometry at the save (`T_odom_base = T_map_odom⁻¹ · pose`) goes to
    /// the localizer as its odometry reference, and the fused pose continues with that `T_map_odom`: when the
    /// same client streams on (its saved session token), the travel between the save and its first message after
    /// the restart moves the filter instead of being lost. A new client's odometry is a new stream (a takeover
    /// restarts the reference, [`Command::NewOdometryStream`], and makes the pose a prior). Without it, the next odometry message anchors the
    /// fused pose at `pose`.
    pub fn resume(&self, pose: Pose, stamp_ns: StampNs, t_map_odom: Option<Pose>, prior: Prior) {
        self.command(match prior {
            Prior::Track { max_gap_s } => Command::ResumeTrack { pose, max_gap_s },
            Prior::Hint {
                sigma_xy,
                sigma_yaw,
            } => Command::Hint {
                pose,
                sigma_xy,
                sigma_yaw,
            },
        });
        let mut p = lock(&self.published);
        p.last_pose = pose;
        match t_map_odom {
            Some(t) => {
                p.t_map_odom = t;
                p.anchor = None;
                drop(p);
                self.rebase_odometry(stamp_ns, 0, t.inverse() * pose);
            }
            None => p.anchor = Some(pose),
        }
    }

    /// The last published pose, its input stamp, status and update count (what the state file keeps).
    pub fn last_state(&self) -> LastState {
        let p = lock(&self.published);
        LastState {
            pose: p.last_pose,
            stamp_ns: p.last_stamp_ns,
            status: p.status,
            updates: p.updates,
            on_prior: p.on_prior,
            t_map_odom: p.t_map_odom,
        }
    }

    /// IPC thread: a checked scan, queued behind at most `depth - 1` others. Every scan it pushes out of the full
    /// queue is counted as dropped and answered with a `scan_dropped` rejection; returns how many.
    pub fn on_scan(&self, job: ScanJob, depth: usize) -> usize {
        self.counters.scans_received.fetch_add(1, Ordering::Relaxed);
        let dropped = lock(&self.inbox).scans.push(job, depth);
        for old in &dropped {
            self.counters.scans_dropped.fetch_add(1, Ordering::Relaxed);
            let mut p = lock(&self.published);
            let pose = p.last_pose;
            self.publish(
                &mut p,
                PoseSource::Rejection,
                ErrorCode::ScanDropped,
                old.stamp_ns,
                old.seq,
                pose,
            );
        }
        dropped.len()
    }

    /// Counts a message or control request refused for a wrong session token.
    pub fn note_wrong_session_token(&self) {
        self.counters
            .wrong_session_token
            .fetch_add(1, Ordering::Relaxed);
    }

    /// A rejected input: counted and answered with a `rejection` estimate carrying the error code.
    pub fn reject(&self, error: ErrorCode, is_scan: bool, stamp_ns: StampNs, input_seq: u64) {
        if is_scan {
            self.counters.scans_received.fetch_add(1, Ordering::Relaxed);
            self.counters.scans_rejected.fetch_add(1, Ordering::Relaxed);
        } else {
            self.counters
                .odometry_received
                .fetch_add(1, Ordering::Relaxed);
            self.counters
                .odometry_rejected
                .fetch_add(1, Ordering::Relaxed);
        }
        if error == ErrorCode::WrongSessionToken {
            self.note_wrong_session_token();
        }
        self.counters
            .last_error
            .store(error as u32, Ordering::Relaxed);
        let mut p = lock(&self.published);
        let pose = p.last_pose;
        self.publish(
            &mut p,
            PoseSource::Rejection,
            error,
            stamp_ns,
            input_seq,
            pose,
        );
    }

    /// Queues a control command; the status changes at once so a status request right after sees it.
    pub fn command(&self, cmd: Command) {
        {
            let mut p = lock(&self.published);
            (p.status, p.on_prior) = match cmd {
                Command::ResetGlobal => (Status::Initializing, false),
                Command::Hint { .. } => (Status::Converging, true),
                Command::ResumeTrack { .. } => (Status::Unconfirmed, false),
                Command::NewOdometryStream => (p.status, p.on_prior),
            };
            if cmd == Command::NewOdometryStream {
                // Another odometry frame: the fused pose continues from where the robot was last published.
                p.anchor = Some(p.last_pose);
            }
        }
        lock(&self.inbox).commands.push(cmd);
    }

    /// Makes sure the robot is queued for a worker round (at most one queued or running round per robot).
    pub fn schedule(self: &Arc<Self>, pool: &rayon::ThreadPool) {
        if !self.scheduled.swap(true, Ordering::AcqRel) {
            self.run_queue.push(Arc::clone(self), pool);
        }
    }

    /// Takes what one round processes: the replacement, the commands, the odometry up to the scan, the scan.
    /// `None` when the inbox is empty (the robot is then no longer scheduled, unless a message raced in).
    fn take_round(&self) -> Option<Round> {
        let mut inbox = lock(&self.inbox);
        let replacement = inbox.replacement.take();
        let scan = inbox.scans.pop();
        let cut = match &scan {
            // Odometry up to the scan's stamp goes in before the scan; later odometry waits for the next.
            Some(s) => inbox.odometry.partition_point(|o| o.stamp_ns <= s.stamp_ns),
            None => inbox.odometry.len(),
        };
        let odometry: Vec<OdomJob> = inbox.odometry.drain(..cut).collect();
        let commands = std::mem::take(&mut inbox.commands);
        if replacement.is_some() || scan.is_some() || !odometry.is_empty() || !commands.is_empty() {
            return Some(Round {
                replacement,
                commands,
                odometry,
                scan,
            });
        }
        self.scheduled.store(false, Ordering::Release);
        None
    }

    /// Worker: one round (at most one scan update), then back to the end of the run queue if more waits, so
    /// robots take turns on the pool. True when the robot needs another round.
    fn work_once(&self) -> bool {
        let Some(round) = self.take_round() else {
            // A message may have arrived between the check and the store; take it if no one else does.
            return self.has_pending() && !self.scheduled.swap(true, Ordering::AcqRel);
        };
        self.process(round);
        // Still scheduled: another round if anything arrived meanwhile, else release.
        if self.has_pending() {
            return true;
        }
        self.scheduled.store(false, Ordering::Release);
        self.has_pending() && !self.scheduled.swap(true, Ordering::AcqRel)
    }

    /// Runs one round on the localizer: the replacement, the commands, the odometry, the scan update.
    fn process(&self, round: Round) {
        let Round {
            replacement,
            commands,
            odometry,
            scan,
        } = round;
        let mut guard = lock(&self.localizer);
        if let Some(fresh) = replacement {
            *guard = fresh;
        }
        let loc = &mut *guard;
        for cmd in commands {
            match cmd {
                Command::ResetGlobal => loc.reset_global(),
                Command::NewOdometryStream => loc.restart_odometry(),
                Command::Hint {
                    pose,
                    sigma_xy,
                    sigma_yaw,
                } => loc.set_pose_hint(&pose, sigma_xy, sigma_yaw),
                Command::ResumeTrack { pose, max_gap_s } => loc.resume_track(&pose, max_gap_s),
            }
        }
        for o in odometry {
            // The IPC side ran the same gate: what it refused never got here, except a jump, which is
            // handed on only so that this gate takes it as its reference too.
            if let OdometryEvent::Rejected(issue) = loc.on_odometry(o.stamp_ns, &o.pose) {
                tracing::debug!(
                    robot = self.id.as_str(),
                    seq = o.seq,
                    "odometry not applied: {issue:?}"
                );
            }
        }
        if let Some(scan) = scan {
            let t0 = std::time::Instant::now();
            match loc.on_scan(scan.stamp_ns, &scan.cloud) {
                Ok(fix) => {
                    let on_prior = loc.verifying_hint();
                    tracing::debug!(
                        robot = self.id.as_str(),
                        seq = scan.seq,
                        status = ?fix.status,
                        source = ?fix.source,
                        x = fix.pose.translation.x,
                        y = fix.pose.translation.y,
                        on_prior,
                        fine = ?fix.fine.as_ref().map(|o| (o.node, o.fitness, o.inliers, &o.rejection)),
                        "update"
                    );
                    self.publish_fix(&fix, scan.seq, loc.updates() as u64, on_prior);
                    self.update_latency.observe(t0.elapsed().as_secs_f64());
                }
                Err(SkipReason::HintRefused { checks, misses }) => {
                    self.hint_refused(checks, misses)
                }
                Err(skip) => {
                    tracing::trace!(
                        robot = self.id.as_str(),
                        "scan {} skipped: {skip:?}",
                        scan.seq
                    )
                }
            }
            // Counted after the answer went out: a client that sees the count also has the fix.
            self.counters
                .scans_processed
                .fetch_add(1, Ordering::Relaxed);
        }
        self.scan_tracked
            .store(loc.scan_tracking(), Ordering::Relaxed);
    }

    /// The localizer refused the pose hint (its fixes disagree with place recognition): back in global
    /// localization, nothing published for that update.
    fn hint_refused(&self, checks: usize, misses: usize) {
        tracing::warn!(
            robot = self.id.as_str(),
            "pose hint rejected: {misses} of {checks} fixes disagree with place recognition; global localization"
        );
        let mut p = lock(&self.published);
        p.status = Status::Initializing;
        p.anchor = None;
        p.on_prior = false;
    }

    fn publish_fix(&self, fix: &Fix, scan_seq: u64, updates: u64, on_prior: bool) {
        let mut p = lock(&self.published);
        // A reset or hint queued while this update ran keeps its status until the worker applies it.
        let command_pending = !lock(&self.inbox).commands.is_empty();
        if !command_pending {
            p.status = fix.status;
            p.on_prior = on_prior;
        }
        p.t_map_odom = fix.t_map_odom;
        p.anchor = None;
        p.fix_stamp_ns = fix.stamp_ns;
        p.covariance = covariance_to_wire(&fix.covariance);
        p.quality = quality_to_wire(fix);
        p.last_pose = fix.pose;
        p.last_stamp_ns = fix.stamp_ns;
        p.updates = updates;
        self.publish(
            &mut p,
            source_to_wire(fix.source),
            ErrorCode::Ok,
            fix.stamp_ns,
            scan_seq,
            fix.pose,
        );
    }

    /// The robot's entry of a status response.
    pub fn snapshot(&self) -> RobotStatus {
        let p = lock(&self.published);
        let c = &self.counters;
        RobotStatus {
            robot_id: self.id,
            status: status_to_wire(p.status) as u32,
            last_error: c.last_error.load(Ordering::Relaxed),
            updates: p.updates,
            scans_received: c.scans_received.load(Ordering::Relaxed),
            scans_dropped: c.scans_dropped.load(Ordering::Relaxed),
            scans_rejected: c.scans_rejected.load(Ordering::Relaxed),
            odometry_received: c.odometry_received.load(Ordering::Relaxed),
            odometry_rejected: c.odometry_rejected.load(Ordering::Relaxed),
            poses_published: c.poses_published.load(Ordering::Relaxed),
            last_fix_stamp_ns: p.fix_stamp_ns,
            pose: pose_to_wire(&p.last_pose),
            scans_processed: c.scans_processed.load(Ordering::Relaxed),
        }
    }
}
