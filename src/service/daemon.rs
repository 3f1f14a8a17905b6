//! The daemon's IPC thread, as wiring: one iceoryx2 node, a WaitSet waiting on the `mcl-dlf/wake` event (clients
//! notify it after each message) plus a slow housekeeping tick, the control server, the robot registry and the
//! compute pool.
//!
//! The parts live beside it: opening and draining the ports in [`super::ports`], the robots in
//! [`super::registry`], the control protocol in [`super::control`], the state file and what to resume from it in
//! [`super::state`], the control plane's handle in [`super::handle`]. Every wake-up applies a pending reload, then
//! drains the control server and every robot's subscribers without blocking; compute is handed to the robots'
//! workers on a rayon pool, and this thread never waits for it. It must not panic on any input.
//!
//! Signals are not handled here: the control plane ([`super::supervisor`]) owns them and talks to this thread
//! through a [`ControlHandle`], waking the WaitSet with a notification on the same wake-up event.

use super::config::{ConfigError, RobotConfig, ServiceConfig};
use super::control;
use super::fleet::decode::decode_request;
use super::fleet::link::{self, FleetLink, max_scan_bytes};
use super::fleet::ownership::{Action, Decision, Fleet};
use super::handle::{ControlHandle, RunExit};
use super::limits::{HeapTrim, ResidentMemory, ScanBudget};
use super::outputs::PoseOutputs;
use super::ports::{self, ControlPort, Inputs, Rejection, RejectionLog, RobotPorts, ScanLimits};
use super::registry::Registry;
use super::robot::{Command, Prior, Robot};
use super::run_queue::RunQueue;
use super::session::{Claim, Session, new_token};
use super::shared_map::SharedMap;
use super::state::{
    ResumeStep, SavedRobot, SavedState, StateSource, load_state, resume_plan, saved_robot,
    write_state,
};
use super::{ServiceError, Svc};
use crate::geometry::{Pose, pose_from_xy_yaw};
use crate::localizer::Status;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event;
use iceoryx2::waitset::WaitSetRunResult;
use mcl_dlf_proto::{
    ControlRequest, ControlResponse, ErrorCode, MAX_STATUS_ROBOTS, RobotId, pack_id_string,
};
use std::collections::BTreeMap;
use std::num::NonZeroU64;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How often the allocator's free pages are handed back to the system.
const HEAP_TRIM_EVERY: Duration = Duration::from_secs(60);
/// How often the fleet's orphans are looked at (when the daemon has zenoh).
const FLEET_TICK: Duration = Duration::from_millis(100);

mod fleet_ops;

/// The daemon's part in a fleet: its zenoh session and its view of who owns which robot.
struct FleetState {
    link: FleetLink,
    view: Fleet,
    /// When the robots' statuses last went out.
    statuses_at: Instant,
}

/// Everything the event loop mutates, apart from the control server.
struct State {
    config: ServiceConfig,
    map: SharedMap,
    node: Node<Svc>,
    pool: rayon::ThreadPool,
    /// The robots waiting for a worker round, served in turn.
    run_queue: Arc<RunQueue<Robot>>,
    /// The robots and their ports; the control handle shows the same robots.
    robots: Registry<RobotPorts>,
    rejections: RejectionLog,
    requests_served: u64,
    control: Arc<ControlHandle>,
    /// Entries of the state file robots were resumed from, kept until they have a fix of their own (a stop
    /// before that saves the old entry again instead of losing the prior).
    resumed: BTreeMap<RobotId, SavedRobot>,
    /// When the state file was last written while serving, and whether that write failed (logged once).
    checkpoint: (Instant, bool),
    /// The memory that waiting scans share (`ipc.max_queued_mib`).
    scan_budget: Arc<ScanBudget>,
    /// The resident-memory bound (`ipc.max_resident_mib`) and the last measurement against it.
    resident: ResidentMemory,
    /// The allocator's free pages handed back every minute.
    heap_trim: HeapTrim,
    /// The zenoh transport and the fleet, when `[zenoh] enabled`.
    fleet: Option<FleetState>,
}

/// The daemon: construct with [`Daemon::new`], then [`Daemon::run`] on the thread that should be the IPC thread.
pub struct Daemon {
    state: State,
    control_port: ControlPort,
    listener: Listener<Svc>,
    _wake: event::PortFactory<Svc>,
}

impl Daemon {
    /// Creates the node (cleaning up resources of dead nodes first), the wake-up event, the control server, the
    /// compute pool and the configured robots, and resumes the robots of the state file.
    pub fn new(config: ServiceConfig, map: SharedMap) -> Result<Self, ServiceError> {
        let node = ports::open_node(&config.ipc)?;
        let wake = ports::open_wake(&node, &config.ipc)?;
        let control_port = ports::open_control(&node, &config.ipc)?;
        let fleet = open_fleet(&config, &wake.service)?;
        let pool = worker_pool(config.workers, config.worker_nice)?;
        let run_queue = Arc::new(RunQueue::new(pool.current_num_threads()));
        let robots = Registry::new(config.ipc.max_robots);
        let control = Arc::new(ControlHandle::new(wake.waker, robots.view()));
        let robots_cfg = config.robots.clone();
        let scan_budget = control.metrics().scan_budget();
        scan_budget.set_limit_mib(config.ipc.max_queued_mib);
        let mut resident = ResidentMemory::new(config.ipc.max_resident_mib);
        resident.measure();
        let mut state = State {
            config,
            map,
            node,
            pool,
            run_queue,
            robots,
            rejections: RejectionLog::default(),
            requests_served: 0,
            control,
            resumed: BTreeMap::new(),
            checkpoint: (Instant::now(), false),
            scan_budget,
            resident,
            heap_trim: HeapTrim::new(HEAP_TRIM_EVERY, Instant::now()),
            fleet,
        };
        for r in &robots_cfg {
            state.add_configured(r)?;
        }
        state.resume();
        state.refresh_summary();
        Ok(Self {
            state,
            control_port,
            listener: wake.listener,
            _wake: wake.service,
        })
    }

    /// The handle the control plane uses to stop, reload and watch the IPC loop.
    pub fn control(&self) -> Arc<ControlHandle> {
        self.state.control.clone()
    }

    /// Waits (up to `timeout`) until no robot's worker is queued or running, so the poses saved next include
    /// the updates in flight. Returns whether every worker finished.
    pub fn drain_workers(&self, timeout: Duration) -> bool {
        let t0 = Instant::now();
        loop {
            if self.state.robots.iter().all(|(_, p)| !p.robot.busy()) {
                return true;
            }
            if t0.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Each robot's last pose, as the state file keeps it.
    pub fn saved_state(&self) -> SavedState {
        self.state.saved_state()
    }

    /// Writes [`Daemon::saved_state`] atomically into the state folder; returns the file written.
    pub fn save_state(&self) -> Result<PathBuf, ServiceError> {
        write_state(&self.state.config.state_dir, &self.saved_state())
    }

    /// Ids of the robots being served.
    pub fn robot_ids(&self) -> Vec<String> {
        let ids = self.state.robots.ids();
        ids.iter().map(|r| r.as_str().to_string()).collect()
    }

    /// Runs the event loop until a stop is requested through the [`ControlHandle`].
    pub fn run(&mut self) -> Result<RunExit, ServiceError> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| ServiceError::ipc("creating the WaitSet", e))?;
        let wake_guard = waitset
            .attach_notification(&self.listener)
            .map_err(|e| ServiceError::ipc("attaching the wake-up listener", e))?;
        let tick = Duration::from_secs_f64(self.state.config.ipc.housekeeping_s);
        let tick_guard = waitset
            .attach_interval(tick)
            .map_err(|e| ServiceError::ipc("attaching the housekeeping tick", e))?;
        let fleet_guard = match self.state.fleet {
            Some(_) => Some(
                waitset
                    .attach_interval(FLEET_TICK)
                    .map_err(|e| ServiceError::ipc("attaching the fleet tick", e))?,
            ),
            None => None,
        };
        let (listener, port, state) = (&self.listener, &self.control_port, &mut self.state);
        // Messages sent before the loop started have already notified; drain them once.
        state.drain(port);
        tracing::info!(
            robots = state.robots.len(),
            map = state.map.map_id.as_str(),
            "serving"
        );
        loop {
            let result = waitset
                .wait_and_process(|id| {
                    state.control.beat();
                    if id.has_event_from(&wake_guard) {
                        if let Err(e) = listener.try_wait(|_| {}) {
                            tracing::warn!("reading wake-up events failed: {e:?}");
                        }
                    } else if id.has_event_from(&tick_guard) {
                        state.housekeeping();
                    } else if fleet_guard.as_ref().is_some_and(|g| id.has_event_from(g)) {
                        state.fleet_tick();
                    }
                    state.apply_reload();
                    state.drain(port);
                    if state.control.stop_requested().is_some() {
                        CallbackProgression::Stop
                    } else {
                        CallbackProgression::Continue
                    }
                })
                .map_err(|e| ServiceError::ipc("waiting on the WaitSet", e))?;
            if let Some(exit) = state.control.stop_requested() {
                return Ok(exit);
            }
            match result {
                // Signals belong to the control plane: an interrupted wait (EINTR) just waits again.
                WaitSetRunResult::TerminationRequest | WaitSetRunResult::Interrupt => continue,
                WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {
                    return Ok(RunExit::Stopped);
                }
            }
        }
    }
}

/// Opens the zenoh session of `[zenoh]`, when enabled, waking the IPC thread through the wake-up event.
fn open_fleet(
    config: &ServiceConfig,
    wake: &event::PortFactory<Svc>,
) -> Result<Option<FleetState>, ServiceError> {
    let z = &config.zenoh;
    if !z.enabled {
        return Ok(None);
    }
    let notifier = wake
        .notifier_builder()
        .create()
        .map_err(|e| ServiceError::ipc("wake-up notifier of the zenoh transport", e))?;
    let wake: link::Wake = Arc::new(move || {
        if let Err(e) = notifier.notify() {
            tracing::debug!("waking the IPC thread from zenoh failed: {e:?}");
        }
    });
    let link = FleetLink::open(z, wake)?;
    let settle = Duration::from_secs_f64(z.takeover_settle_s);
    let view = Fleet::new(link.me().clone(), settle, z.takeover);
    Ok(Some(FleetState {
        link,
        view,
        statuses_at: Instant::now(),
    }))
}

/// The compute pool: `workers` threads (0: one per core), each `nice` steps nicer than the IPC thread.
fn worker_pool(workers: usize, nice: i32) -> Result<rayon::ThreadPool, ServiceError> {
    let threads = if workers == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        workers
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("mcl-dlf-worker-{i}"))
        .start_handler(move |_| lower_thread_priority(nice))
        .build()
        .map_err(|e| ServiceError::Pool(e.to_string()))
}

/// Raises the calling thread's nice value by `delta` (Linux keeps a nice value per thread), so compute on the
/// workers never delays the IPC thread's odometry answers on a busy machine. A failure is logged and ignored.
fn lower_thread_priority(delta: i32) {
    if delta <= 0 {
        return;
    }
    // SAFETY: gettid has no preconditions; get/setpriority(PRIO_PROCESS, tid, ..) read and change only this
    // thread's nice value and report failure through their return value (getpriority's -1 is also a valid
    // nice value, so errno is not consulted: a wrong base only makes the new value less nice, never invalid).
    let rc = unsafe {
        let tid = libc::gettid() as libc::id_t;
        let current = libc::getpriority(libc::PRIO_PROCESS, tid);
        libc::setpriority(libc::PRIO_PROCESS, tid, (current + delta).min(19))
    };
    if rc != 0 {
        tracing::debug!("worker thread: setpriority({delta}) failed");
    }
}

/// The status line: robots by status, and the map.
fn summary_line(statuses: impl IntoIterator<Item = Status>, map_id: &str) -> String {
    let (mut total, mut counts) = (0, [0usize; 5]);
    for s in statuses {
        total += 1;
        counts[match s {
            Status::Initializing => 0,
            Status::Converging => 1,
            Status::Tracking => 2,
            Status::Lost => 3,
            Status::Unconfirmed => 4,
        }] += 1;
    }
    format!(
        "serving {total} robots ({} tracking, {} unconfirmed, {} converging, {} initializing, {} lost) on \
         {map_id}",
        counts[2], counts[4], counts[1], counts[0], counts[3],
    )
}

/// The daemon's robots as the control protocol sees them (`control::handle` decides, this carries it out).
impl control::Registry for State {
    fn contains(&self, id: &RobotId) -> bool {
        self.robots.contains(id)
    }

    fn count(&self) -> usize {
        self.robots.len()
    }

    fn max_robots(&self) -> usize {
        self.robots.max_robots()
    }

    fn memory_exhausted(&self) -> bool {
        self.resident.over()
    }

    fn register(&mut self, id: RobotId) -> Result<NonZeroU64, String> {
        let token = new_token();
        let session = Session::held(token, Instant::now());
        State::register(self, id, session, false).map_err(|e| e.to_string())?;
        Ok(token)
    }

    fn claim(&mut self, id: &RobotId, token: u64) -> Claim {
        let lease = Duration::from_secs_f64(self.config.ipc.session_lease_s);
        let limits = self.config.localizer.odometry_limits();
        let Some(p) = self.robots.get_mut(id) else {
            return Claim::Held;
        };
        let claim = p.session.claim(token, Instant::now(), lease, new_token);
        if let Claim::Granted(_) = claim {
            // A new client: its seq and stamps start afresh, on both sides of the robot's odometry gate.
            let last = p.robot.last_state();
            p.restart_streams(limits);
            p.robot.command(Command::NewOdometryStream);
            if matches!(last.status, Status::Tracking | Status::Unconfirmed) {
                // Its odometry does not continue the last client's: the robot may have moved between the two
                // streams (a turn turns the whole track), so its last pose is a prior to verify, as after a
                // longer stop, not a track to go on with.
                p.robot.command(Command::Hint {
                    pose: last.pose,
                    sigma_xy: self.config.resume.sigma_xy,
                    sigma_yaw: self.config.resume.sigma_yaw,
                });
            }
            p.robot.schedule(&self.pool);
        }
        claim
    }

    fn admits(&mut self, id: &RobotId, token: u64) -> bool {
        let Some(p) = self.robots.get_mut(id) else {
            return false;
        };
        let ok = p.session.check(token, Instant::now());
        if !ok {
            p.robot.note_wrong_session_token();
        }
        ok
    }

    fn unregister(&mut self, id: &RobotId) -> bool {
        if self.robots.remove(id).is_none() {
            return false;
        }
        self.control.metrics().remove(id.as_str());
        tracing::info!(robot = id.as_str(), "robot unregistered");
        true
    }

    fn command(&mut self, id: &RobotId, cmd: Command) -> bool {
        let Some(p) = self.robots.get(id) else {
            return false;
        };
        p.robot.command(cmd);
        p.robot.schedule(&self.pool);
        true
    }

    fn status(&self, req: &ControlRequest, only: Option<RobotId>) -> ControlResponse {
        let mut r = ControlResponse::answering(req.kind, req.request_id, ErrorCode::Ok);
        r.robots_total = self.robots.len() as u64;
        r.requests_served = self.requests_served;
        r.inputs_rejected = self.rejections.rejected();
        r.map_id = pack_id_string(&self.map.map_id);
        r.weights_id = pack_id_string(&self.map.weights_id);
        let entries = self
            .robots
            .iter()
            .filter(|(id, _)| only.is_none_or(|o| o == **id))
            .take(MAX_STATUS_ROBOTS);
        let mut n = 0;
        for (slot, (_, ports)) in r.robots.iter_mut().zip(entries) {
            *slot = ports.robot.snapshot();
            n += 1;
        }
        r.robot_count = n;
        r
    }

    fn note_error(&mut self, code: ErrorCode) {
        self.rejections.control(code);
    }

    fn note_served(&mut self) {
        self.requests_served += 1;
    }
}

impl State {
    /// Each robot's last pose, as the state file keeps it.
    fn saved_state(&self) -> SavedState {
        // A remote robot's state lives in the fleet (its owner's status samples), not in one daemon's file: a
        // daemon that restarts must not take it back from the daemon that took it over.
        let robots = self
            .robots
            .iter()
            .filter(|(_, p)| !p.is_remote())
            .map(|(id, p)| {
                let token = p.session.token();
                saved_robot(id, p.robot.last_state(), self.resumed.get(id), token)
            })
            .collect();
        SavedState::now(&self.map.map_id, &self.map.weights_id, robots)
    }

    /// Writes the state file when `resume.checkpoint_s` has passed since the last write. A failed write (a full
    /// disk) leaves the previous file as it was; it is logged once, and once more when writing works again.
    fn checkpoint(&mut self) {
        let every = self.config.resume.checkpoint_s;
        let (last, failing) = self.checkpoint;
        if every <= 0.0 || last.elapsed().as_secs_f64() < every {
            return;
        }
        let result = write_state(&self.config.state_dir, &self.saved_state());
        let fails = result.is_err();
        match (result, failing) {
            (Ok(_), true) => tracing::info!("state checkpoints written again"),
            (Err(e), false) => {
                tracing::error!("state checkpoint failed, the previous state file is kept: {e}")
            }
            _ => {}
        }
        self.checkpoint = (Instant::now(), fails);
    }

    /// Creates a robot's services, ports and worker for the holder of `session`, and adds it to the registry:
    /// on this host's iceoryx2, or (`remote`) on zenoh, owned by this daemon.
    fn register(
        &mut self,
        id: RobotId,
        session: Session,
        remote: bool,
    ) -> Result<(), ServiceError> {
        if self.robots.contains(&id) || self.robots.is_full() {
            return Err(ServiceError::Registry {
                robot: id.as_str().to_string(),
                reason: "registered already, or the registry is full".into(),
            });
        }
        let ipc = &self.config.ipc;
        let (inputs, local) = match (&self.fleet, remote) {
            (Some(f), true) => {
                let max_bytes = max_scan_bytes(ipc.max_points);
                let inputs = f.link.remote_inputs(&id, max_bytes, ipc.odometry_buffer)?;
                (Inputs::Remote(inputs), None)
            }
            (None, true) => {
                return Err(ServiceError::Unsupported(
                    "a remote robot without [zenoh] enabled".into(),
                ));
            }
            (_, false) => {
                let (inputs, publisher) = ports::open_robot(&self.node, &id, ipc)?;
                (Inputs::Local(inputs), Some(publisher))
            }
        };
        let (remote_pose, status) = match &self.fleet {
            Some(f) => {
                let out = f.link.outputs(&id)?;
                (Some(out.pose), Some(out.status))
            }
            None => (None, None),
        };
        let robot = Arc::new(Robot::new(
            id,
            &self.map,
            self.config.localizer,
            PoseOutputs::new(local, remote_pose),
            self.control.metrics().update_latency(id.as_str()),
            self.run_queue.clone(),
        ));
        let limits = self.config.localizer.odometry_limits();
        let ports = RobotPorts::new(robot, session, inputs, status, limits);
        let added = self.robots.add(id, ports);
        added.map_err(|e| ServiceError::Registry {
            robot: id.as_str().to_string(),
            reason: e.to_string(),
        })?;
        let over = if remote { "zenoh" } else { "iceoryx2" };
        tracing::info!(robot = id.as_str(), "robot registered (over {over})");
        Ok(())
    }

    /// Registers a robot of the config file, and gives it its initial pose when the config has one.
    fn add_configured(&mut self, r: &RobotConfig) -> Result<(), ServiceError> {
        let id = RobotId::new(&r.id).map_err(|e| ServiceError::Config {
            path: "robots".into(),
            source: ConfigError::Invalid {
                key: format!("robots.id {:?}", r.id),
                reason: e.to_string(),
            },
        })?;
        // Nobody holds its session yet: the first client to register it does.
        self.register(id, Session::Open, false)?;
        if let Some([x, y, yaw]) = r.initial_pose
            && let Some(ports) = self.robots.get(&id)
        {
            ports.robot.command(Command::Hint {
                pose: pose_from_xy_yaw(x, y, yaw),
                sigma_xy: r.sigma_xy,
                sigma_yaw: r.sigma_yaw,
            });
            ports.robot.schedule(&self.pool);
        }
        Ok(())
    }

    /// Handles everything pending, without blocking: control requests first, then every robot's inputs.
    fn drain(&mut self, port: &ControlPort) {
        port.drain(self);
        self.drain_fleet();
        let limits = ScanLimits {
            max_points: self.config.ipc.max_points,
            queue_depth: self.config.ipc.scan_queue_depth,
            budget: &self.scan_budget,
        };
        let mut rejected: Vec<Rejection> = Vec::new();
        for (id, ports) in self.robots.iter_mut() {
            if ports.drain(limits, &mut rejected) {
                ports.robot.schedule(&self.pool);
            }
            for (code, what) in rejected.drain(..) {
                self.rejections.robot(*id, code, what);
            }
        }
    }

    /// Registers the robots of the state file and starts those that were tracking on this same map from their
    /// saved pose. A damaged state file is moved aside and the previous one used (`state::load_state`); a
    /// missing, unreadable or foreign one is logged and otherwise ignored: the daemon starts without it.
    fn resume(&mut self) {
        if !self.config.resume.enabled {
            return;
        }
        let saved = match load_state(&self.config.state_dir) {
            Ok(Some((s, StateSource::Current))) => s,
            Ok(Some((s, StateSource::Previous { refused, kept_as }))) => {
                let kept = kept_as.map_or_else(
                    || "left in place".into(),
                    |p| format!("kept as {}", p.display()),
                );
                match refused {
                    Some(why) => tracing::error!(
                        "state file refused ({why}; {kept}): resuming from the previous one"
                    ),
                    None => tracing::warn!(
                        "no state file, resuming from the previous one (a write was cut off)"
                    ),
                }
                s
            }
            Ok(None) => return,
            Err(e) => {
                tracing::warn!("not resuming robots: {e}");
                return;
            }
        };
        match resume_plan(saved, &self.map.map_id) {
            Ok(steps) => steps.into_iter().for_each(|s| self.resume_robot(s)),
            Err(e) => tracing::warn!("not resuming robots: {e}"),
        }
    }

    /// Carries out one step of the resume plan: registers the robot if needed, and starts it from its prior.
    fn resume_robot(&mut self, step: ResumeStep) {
        let name = step.entry.id.as_str();
        // The saved token still works, until the first register claims the robot.
        let saved = step.entry.session_token.and_then(NonZeroU64::new);
        let session = saved.map_or(Session::Open, |token| Session::Restored { token });
        if let Some(ports) = self.robots.get_mut(&step.id) {
            if ports.session == Session::Open {
                ports.session = session;
            }
        } else {
            if self.robots.is_full() {
                tracing::warn!(robot = name, "state file: too many robots, not resumed");
                return;
            }
            if let Err(e) = self.register(step.id, session, false) {
                tracing::warn!(robot = name, "state file: registering failed: {e}");
                return;
            }
        }
        let (Some(pose), Some(ports)) = (step.prior, self.robots.get(&step.id)) else {
            tracing::info!(
                robot = name,
                "re-registered; saved status {} gives no prior",
                step.entry.status
            );
            return;
        };
        let r = &self.config.resume;
        let now_unix_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX));
        let track = step.resumes_track(now_unix_ns, r.track_within_s);
        let prior = if track {
            // The odometry stamps of the save and of the client's next message are at most the save's age
            // apart in wall time; twice that allows a replay faster than real time.
            Prior::Track {
                max_gap_s: 2.0 * r.track_within_s,
            }
        } else {
            Prior::Hint {
                sigma_xy: r.sigma_xy,
                sigma_yaw: r.sigma_yaw,
            }
        };
        let stamp = step.entry.stamp_ns;
        ports.robot.resume(pose, stamp, step.t_map_odom, prior);
        ports.robot.schedule(&self.pool);
        let (x, y) = (pose.translation.x, pose.translation.y);
        let then = if track {
            "tracking, unconfirmed until an update supports it"
        } else {
            "converging until confirmed"
        };
        tracing::info!(
            robot = name,
            "resumed from the saved pose ({x:.1}, {y:.1}); {then}"
        );
        self.resumed.insert(step.id, step.entry);
    }

    /// Applies a configuration and map handed over by the control plane. The same map keeps every robot's
    /// filter; another map restarts them in global localization on it. Robots stay registered either way, and
    /// robots new in the configuration are added. Port sizes of existing robots keep their old values.
    fn apply_reload(&mut self) {
        let Some(reload) = self.control.take_reload() else {
            return;
        };
        let same_map = reload.map.map_id == self.map.map_id;
        if !same_map {
            // A fresh localizer with the new settings: the IPC side's gate starts afresh with the same limits.
            // (With the same map the robots keep their localizers, and their gates keep the old limits.)
            let limits = reload.config.localizer.odometry_limits();
            for (_, ports) in self.robots.iter_mut() {
                ports
                    .robot
                    .replace_map(&reload.map, reload.config.localizer);
                ports.reset_gate(limits);
                ports.robot.schedule(&self.pool);
            }
        }
        for (key, old, new) in [
            ("workers", self.config.workers, reload.config.workers),
            (
                "ipc.allocator_arenas",
                self.config.ipc.allocator_arenas,
                reload.config.ipc.allocator_arenas,
            ),
        ] {
            if old != new {
                tracing::warn!(
                    "{key} {old} -> {new} takes effect at the next start, not on reload"
                );
            }
        }
        if self.config.ipc.root_path != reload.config.ipc.root_path {
            tracing::warn!(
                "ipc.root_path {:?} -> {:?} takes effect at the next start, not on reload",
                self.config.ipc.root_path,
                reload.config.ipc.root_path
            );
        }
        let old_id = std::mem::take(&mut self.map.map_id);
        self.map = reload.map;
        self.config = reload.config;
        self.robots.set_max_robots(self.config.ipc.max_robots);
        self.scan_budget
            .set_limit_mib(self.config.ipc.max_queued_mib);
        self.resident = ResidentMemory::new(self.config.ipc.max_resident_mib);
        self.resident.measure();
        for r in self.config.robots.clone() {
            if let Ok(id) = RobotId::new(&r.id)
                && !self.robots.contains(&id)
                && !self.robots.is_full()
                && let Err(e) = self.register(id, Session::Open, false)
            {
                tracing::warn!(
                    robot = r.id.as_str(),
                    "registering after reload failed: {e}"
                );
            }
        }
        let map = self.map.map_id.as_str();
        if same_map {
            tracing::info!(map, "reloaded; same map, robots keep their state");
        } else {
            tracing::info!(
                map,
                previous = old_id.as_str(),
                "reloaded with another map; robots restart global localization"
            );
        }
        self.refresh_summary();
    }

    fn refresh_summary(&self) {
        let statuses = self.robots.iter().map(|(_, p)| p.robot.status());
        let line = summary_line(statuses, &self.map.map_id);
        self.control.set_summary(line);
    }

    /// The slow tick: refresh the status line, give robots with pending input a turn, clean up after dead
    /// client processes.
    fn housekeeping(&mut self) {
        self.refresh_summary();
        self.heap_trim.tick(Instant::now());
        self.resident.measure();
        let fine_cache = self.map.fine.as_ref().map(|f| f.cache_stats());
        self.control.metrics().set_fine_cache(fine_cache);
        self.checkpoint();
        for (_, ports) in self.robots.iter() {
            if ports.robot.has_pending() {
                ports.robot.schedule(&self.pool);
            }
        }
        let cleaned = self.node.try_cleanup_dead_nodes();
        if cleaned.cleanups > 0 {
            tracing::info!(
                "removed resources of {} dead client processes",
                cleaned.cleanups
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_status_line_counts_robots_by_status() {
        let line = summary_line(
            [
                Status::Tracking,
                Status::Tracking,
                Status::Lost,
                Status::Initializing,
                Status::Unconfirmed,
            ],
            "map:x",
        );
        assert_eq!(
            line,
            "serving 5 robots (2 tracking, 1 unconfirmed, 0 converging, 1 initializing, 1 lost) on map:x"
        );
        assert_eq!(
            summary_line([], "m"),
            "serving 0 robots (0 tracking, 0 unconfirmed, 0 converging, 0 initializing, 0 lost) on m"
        );
    }
}
