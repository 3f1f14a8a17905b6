//! The daemon's IPC thread: one iceoryx2 node, a WaitSet waiting on the `mcl-dlf/wake` event (clients notify it
//! after each message) plus a slow housekeeping tick, the control request-response server, and per robot a scan
//! subscriber, an odometry subscriber and a pose publisher.
//!
//! Every wake-up drains the control server and every robot's subscribers without blocking; inputs are checked
//! ([`super::wire`]) and bad ones answered with their error code, logged once per robot and code. Compute is handed
//! to the robots' workers on a rayon pool; this thread never waits for it. It must not panic on any input.
//!
//! Signals are not handled here: the control plane ([`super::supervisor`]) owns them and talks to this thread
//! through a [`ControlHandle`] (stop and reload requests, a heartbeat for the watchdog), waking the WaitSet with a
//! notification on the same wake-up event. [`Daemon::save_state`] and [`Daemon::new`] write and read the state
//! file (saved poses) around a restart.

use super::config::{RobotConfig, ServiceConfig};
use super::control;
use super::metrics::Metrics;
use super::robot::{Command, Robot, RunQueue, ScanJob};
use super::shared_map::SharedMap;
use super::state::{STATE_VERSION, SavedRobot, SavedState, read_state, write_state};
use super::wire::{
    OdometryVerdict, StreamCursor, check_odometry, check_scan, pose_from_wire, scan_to_cloud,
};
use super::{ServiceError, Svc};
use crate::geometry::pose_from_xy_yaw;
use crate::localizer::{OdometryGate, Status};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use iceoryx2::waitset::WaitSetRunResult;
use mcl_dlf_proto::{
    CONTROL_SERVICE, ControlRequest, ControlResponse, ErrorCode, LidarPoint, MAX_STATUS_ROBOTS,
    Odometry, PoseEstimate, RobotId, ScanHeader, Topic, WAKE_EVENT_SERVICE, pack_id_string,
    robot_service_name,
};
use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Slots of a robot's scan subscriber: a second scan can arrive while the first is being checked.
const SCAN_BUFFER: usize = 2;
/// Slots of each pose subscriber (clients read poses at their own pace; older ones are overwritten).
const POSE_BUFFER: usize = 1024;
/// Most subscribers of one robot's poses.
const MAX_POSE_SUBSCRIBERS: usize = 8;

/// How the daemon's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunExit {
    /// SIGTERM.
    Terminated,
    /// SIGINT.
    Interrupted,
    /// A stop was requested through the [`ControlHandle`] for another reason.
    Stopped,
}

impl RunExit {
    fn code(self) -> u8 {
        match self {
            RunExit::Terminated => 1,
            RunExit::Interrupted => 2,
            RunExit::Stopped => 3,
        }
    }

    fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(RunExit::Terminated),
            2 => Some(RunExit::Interrupted),
            3 => Some(RunExit::Stopped),
            _ => None,
        }
    }
}

/// A new configuration and map, loaded by the control plane, for the IPC thread to apply.
#[derive(Debug)]
pub struct Reload {
    /// The configuration.
    pub config: ServiceConfig,
    /// The map and descriptor it names.
    pub map: SharedMap,
}

/// The IPC thread's side of the control plane: requests in (stop, reload), liveness and a status line out.
/// Shared between threads; every method is short and non-blocking.
pub struct ControlHandle {
    stop: AtomicU8,
    started: Instant,
    heartbeat_ms: AtomicU64,
    reload: Mutex<Option<Reload>>,
    summary: Mutex<String>,
    robots: Mutex<Vec<Arc<Robot>>>,
    metrics: Metrics,
    waker: Notifier<Svc>,
}

impl std::fmt::Debug for ControlHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlHandle")
            .field("stop", &self.stop.load(Ordering::Relaxed))
            .field("heartbeat_age", &self.heartbeat_age())
            .finish()
    }
}

impl ControlHandle {
    fn wake(&self) {
        if let Err(e) = self.waker.notify() {
            tracing::warn!("waking the IPC thread failed: {e:?}");
        }
    }

    /// Asks the IPC loop to return `exit` at its next wake-up (caused at once).
    pub fn request_stop(&self, exit: RunExit) {
        let _ = self
            .stop
            .compare_exchange(0, exit.code(), Ordering::AcqRel, Ordering::Acquire);
        self.wake();
    }

    /// The stop requested so far, if any.
    pub fn stop_requested(&self) -> Option<RunExit> {
        RunExit::from_code(self.stop.load(Ordering::Acquire))
    }

    /// Hands a reloaded configuration and map to the IPC thread (a later one replaces one not yet applied).
    pub fn request_reload(&self, reload: Reload) {
        *self.reload.lock().unwrap_or_else(|e| e.into_inner()) = Some(reload);
        self.wake();
    }

    /// Time since the IPC loop last ran (it runs at least every housekeeping tick while alive).
    pub fn heartbeat_age(&self) -> Duration {
        let now = self.started.elapsed().as_millis() as u64;
        Duration::from_millis(now.saturating_sub(self.heartbeat_ms.load(Ordering::Relaxed)))
    }

    fn beat(&self) {
        self.heartbeat_ms
            .store(self.started.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// A one-line summary of the robots (for systemd's STATUS), refreshed every housekeeping tick.
    pub fn summary(&self) -> String {
        self.summary
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The live metrics (update-latency histograms).
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The robots being served (for the metrics endpoint).
    pub fn robots(&self) -> Vec<Arc<Robot>> {
        self.robots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
}

type ScanSubscriber = Subscriber<Svc, [LidarPoint], ScanHeader>;
type OdomSubscriber = Subscriber<Svc, Odometry, ()>;
type ControlServer = Server<Svc, ControlRequest, (), ControlResponse, ()>;

/// One robot's ports, owned by the IPC thread.
struct RobotPorts {
    robot: Arc<Robot>,
    scan: ScanSubscriber,
    odom: OdomSubscriber,
    scan_cursor: StreamCursor,
    /// The odometry gate of the IPC side: the localizer's rules, applied before anything is fused or published.
    odom_gate: OdometryGate,
    _services: RobotServices,
}

/// A robot's three services, kept open as long as the robot is registered.
struct RobotServices {
    _scan: publish_subscribe::PortFactory<Svc, [LidarPoint], ScanHeader>,
    _odom: publish_subscribe::PortFactory<Svc, Odometry, ()>,
    _pose: publish_subscribe::PortFactory<Svc, PoseEstimate, ()>,
}

/// Everything the event loop mutates.
struct State {
    config: ServiceConfig,
    map: SharedMap,
    node: Node<Svc>,
    pool: rayon::ThreadPool,
    /// The robots waiting for a worker round, served in turn.
    run_queue: Arc<RunQueue>,
    server: ControlServer,
    robots: BTreeMap<RobotId, RobotPorts>,
    warned: HashSet<(RobotId, u32)>,
    requests_served: u64,
    inputs_rejected: u64,
    control: Arc<ControlHandle>,
    /// Entries of the state file robots were resumed from, kept until they have a fix of their own (a stop
    /// before that saves the old entry again instead of losing the prior).
    resumed: BTreeMap<RobotId, SavedRobot>,
}

/// The daemon: construct with [`Daemon::new`], then [`Daemon::run`] on the thread that should be the IPC thread.
pub struct Daemon {
    state: State,
    listener: Listener<Svc>,
    _wake: event::PortFactory<Svc>,
    _control: request_response::PortFactory<Svc, ControlRequest, (), ControlResponse, ()>,
}

fn service_name(name: &str) -> Result<ServiceName, ServiceError> {
    ServiceName::new(name).map_err(|e| ServiceError::ipc(format!("service name {name:?}"), e))
}

impl Daemon {
    /// Creates the node (cleaning up resources of dead nodes first), the wake-up event, the control server, the
    /// compute pool and the configured robots.
    pub fn new(config: ServiceConfig, map: SharedMap) -> Result<Self, ServiceError> {
        let node_name =
            NodeName::new("mcl-dlf-daemon").map_err(|e| ServiceError::ipc("node name", e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| ServiceError::ipc("creating the node", e))?;
        let cleaned = node.try_cleanup_dead_nodes();
        if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
            tracing::info!(
                "removed stale iceoryx2 resources of {} dead processes ({} could not be removed)",
                cleaned.cleanups,
                cleaned.failed_cleanups
            );
        }
        let wake = node
            .service_builder(&service_name(WAKE_EVENT_SERVICE)?)
            .event()
            .max_notifiers(config.ipc.max_clients)
            .max_listeners(2)
            // Every client process opens this service from its own node (iceoryx2's default allows 20 nodes,
            // which capped the daemon at 19 robots' clients).
            .max_nodes(config.ipc.max_clients + 1)
            .open_or_create()
            .map_err(|e| ServiceError::ipc(WAKE_EVENT_SERVICE, e))?;
        let listener = wake
            .listener_builder()
            .create()
            .map_err(|e| ServiceError::ipc("wake-up listener", e))?;
        let waker = wake
            .notifier_builder()
            .create()
            .map_err(|e| ServiceError::ipc("wake-up notifier of the control plane", e))?;
        let control = node
            .service_builder(&service_name(CONTROL_SERVICE)?)
            .request_response::<ControlRequest, ControlResponse>()
            .max_clients(config.ipc.max_clients)
            .max_nodes(config.ipc.max_clients + 1)
            .max_servers(1)
            .max_active_requests_per_client(4)
            .open_or_create()
            .map_err(|e| ServiceError::ipc(CONTROL_SERVICE, e))?;
        let server = control
            .server_builder()
            .create()
            .map_err(|e| ServiceError::ipc("control server (is another daemon running?)", e))?;
        let threads = if config.workers == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            config.workers
        };
        let nice = config.worker_nice;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("mcl-dlf-worker-{i}"))
            .start_handler(move |_| lower_thread_priority(nice))
            .build()
            .map_err(|e| ServiceError::Pool(e.to_string()))?;
        let robots_cfg: Vec<RobotConfig> = config.robots.clone();
        let mut state = State {
            config,
            map,
            node,
            pool,
            run_queue: Arc::new(RunQueue::default()),
            server,
            robots: BTreeMap::new(),
            warned: HashSet::new(),
            requests_served: 0,
            inputs_rejected: 0,
            control: Arc::new(ControlHandle {
                stop: AtomicU8::new(0),
                started: Instant::now(),
                heartbeat_ms: AtomicU64::new(0),
                reload: Mutex::new(None),
                summary: Mutex::new(String::new()),
                robots: Mutex::new(Vec::new()),
                metrics: Metrics::default(),
                waker,
            }),
            resumed: BTreeMap::new(),
        };
        for r in robots_cfg {
            let id = RobotId::new(&r.id).map_err(|e| ServiceError::Config {
                path: "robots".into(),
                source: super::config::ConfigError::Invalid {
                    key: format!("robots.id {:?}", r.id),
                    reason: e.to_string(),
                },
            })?;
            state.register(id)?;
            if let Some([x, y, yaw]) = r.initial_pose
                && let Some(ports) = state.robots.get(&id)
            {
                ports.robot.command(Command::Hint {
                    pose: pose_from_xy_yaw(x, y, yaw),
                    sigma_xy: r.sigma_xy,
                    sigma_yaw: r.sigma_yaw,
                });
                ports.robot.schedule(&state.pool);
            }
        }
        state.resume();
        state.refresh_summary();
        Ok(Self {
            state,
            listener,
            _wake: wake,
            _control: control,
        })
    }

    /// The handle the control plane uses to stop, reload and watch the IPC loop.
    pub fn control(&self) -> Arc<ControlHandle> {
        self.state.control.clone()
    }

    /// Id of the map being served.
    pub fn map_id(&self) -> &str {
        &self.state.map.map_id
    }

    /// Waits (up to `timeout`) until no robot's worker is queued or running, so the poses saved next include
    /// the updates in flight. Returns whether every worker finished.
    pub fn drain_workers(&self, timeout: Duration) -> bool {
        let t0 = Instant::now();
        loop {
            if self.state.robots.values().all(|p| !p.robot.busy()) {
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
        let robots = self
            .state
            .robots
            .iter()
            .map(|(id, p)| {
                let (pose, stamp_ns, status, updates) = p.robot.last_state();
                if updates == 0
                    && let Some(old) = self.state.resumed.get(id)
                {
                    return old.clone();
                }
                let w = pose_to_wire_arr(&pose);
                SavedRobot {
                    id: id.as_str().to_string(),
                    status: super::wire::status_to_wire(status).as_str().to_string(),
                    pose: w,
                    stamp_ns,
                    updates,
                }
            })
            .collect();
        SavedState {
            version: STATE_VERSION,
            map_id: self.state.map.map_id.clone(),
            weights_id: self.state.map.weights_id.clone(),
            saved_unix_ns: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)),
            robots,
        }
    }

    /// Writes [`Daemon::saved_state`] atomically into the state folder; returns the file written.
    pub fn save_state(&self) -> Result<PathBuf, ServiceError> {
        write_state(&self.state.config.state_dir, &self.saved_state())
    }

    /// Ids of the robots being served.
    pub fn robot_ids(&self) -> Vec<String> {
        self.state
            .robots
            .keys()
            .map(|r| r.as_str().to_string())
            .collect()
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
        let listener = &self.listener;
        let state = &mut self.state;
        // Messages sent before the loop started have already notified; drain them once.
        state.drain();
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
                        state.apply_reload();
                        state.drain();
                    } else if id.has_event_from(&tick_guard) {
                        state.housekeeping();
                        state.apply_reload();
                        state.drain();
                    }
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

/// A pose as the state file's `[x, y, z, qx, qy, qz, qw]`.
fn pose_to_wire_arr(p: &crate::geometry::Pose) -> [f64; 7] {
    let w = super::wire::pose_to_wire(p);
    [
        w.position[0],
        w.position[1],
        w.position[2],
        w.orientation[0],
        w.orientation[1],
        w.orientation[2],
        w.orientation[3],
    ]
}

/// The daemon's robots as the control protocol sees them (`control::handle` decides, this carries it out).
impl control::Registry for State {
    fn contains(&self, id: &RobotId) -> bool {
        self.robots.contains_key(id)
    }

    fn count(&self) -> usize {
        self.robots.len()
    }

    fn max_robots(&self) -> usize {
        self.config.ipc.max_robots
    }

    fn register(&mut self, id: RobotId) -> Result<(), String> {
        State::register(self, id).map_err(|e| e.to_string())
    }

    fn unregister(&mut self, id: &RobotId) -> bool {
        if self.robots.remove(id).is_none() {
            return false;
        }
        self.control
            .robots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .retain(|r| r.id() != id);
        self.control.metrics.remove(id.as_str());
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
        self.status_response(req, only)
    }

    fn note_error(&mut self, code: ErrorCode) {
        self.note_control_error(code);
    }
}

impl State {
    /// Creates a robot's services and ports.
    fn register(&mut self, id: RobotId) -> Result<(), ServiceError> {
        let ipc = &self.config.ipc;
        let name = |t| service_name(&robot_service_name(&id, t));
        let scan_service = self
            .node
            .service_builder(&name(Topic::Scan)?)
            .publish_subscribe::<[LidarPoint]>()
            .user_header::<ScanHeader>()
            .subscriber_max_buffer_size(SCAN_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .max_publishers(4)
            .max_subscribers(2)
            .open_or_create()
            .map_err(|e| ServiceError::ipc(robot_service_name(&id, Topic::Scan), e))?;
        let odom_service = self
            .node
            .service_builder(&name(Topic::Odom)?)
            .publish_subscribe::<Odometry>()
            .subscriber_max_buffer_size(ipc.odometry_buffer)
            .history_size(0)
            .max_publishers(4)
            .max_subscribers(2)
            .open_or_create()
            .map_err(|e| ServiceError::ipc(robot_service_name(&id, Topic::Odom), e))?;
        let pose_service = self
            .node
            .service_builder(&name(Topic::Pose)?)
            .publish_subscribe::<PoseEstimate>()
            .subscriber_max_buffer_size(POSE_BUFFER)
            .history_size(1)
            .max_publishers(1)
            .max_subscribers(MAX_POSE_SUBSCRIBERS)
            .open_or_create()
            .map_err(|e| ServiceError::ipc(robot_service_name(&id, Topic::Pose), e))?;
        let scan = scan_service
            .subscriber_builder()
            .buffer_size(SCAN_BUFFER)
            .create()
            .map_err(|e| ServiceError::ipc("scan subscriber", e))?;
        let odom = odom_service
            .subscriber_builder()
            .buffer_size(ipc.odometry_buffer)
            .create()
            .map_err(|e| ServiceError::ipc("odometry subscriber", e))?;
        let publisher = pose_service
            .publisher_builder()
            .create()
            .map_err(|e| ServiceError::ipc("pose publisher", e))?;
        let robot = Arc::new(Robot::new(
            id,
            &self.map,
            self.config.localizer,
            publisher,
            self.control.metrics.update_latency(id.as_str()),
            self.run_queue.clone(),
        ));
        tracing::info!(robot = id.as_str(), "robot registered");
        self.control
            .robots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(robot.clone());
        self.robots.insert(
            id,
            RobotPorts {
                robot,
                scan,
                odom,
                scan_cursor: StreamCursor::default(),
                odom_gate: OdometryGate::new(self.config.localizer.odometry_limits()),
                _services: RobotServices {
                    _scan: scan_service,
                    _odom: odom_service,
                    _pose: pose_service,
                },
            },
        );
        Ok(())
    }

    /// Logs a rejected input: a warning the first time per robot and code, debug afterwards.
    fn note_rejection(&mut self, robot: RobotId, code: ErrorCode, what: &str) {
        self.inputs_rejected += 1;
        if self.warned.insert((robot, code as u32)) {
            tracing::warn!(
                robot = robot.as_str(),
                "{what} rejected: {} (further ones logged at debug level)",
                code.as_str()
            );
        } else {
            tracing::debug!(robot = robot.as_str(), "{what} rejected: {}", code.as_str());
        }
    }

    /// Handles everything pending, without blocking.
    fn drain(&mut self) {
        self.drain_control();
        let ids: Vec<RobotId> = self.robots.keys().copied().collect();
        for id in ids {
            self.drain_robot(id);
        }
    }

    fn drain_robot(&mut self, id: RobotId) {
        let max_points = self.config.ipc.max_points;
        let mut rejections = Vec::new();
        let Some(ports) = self.robots.get_mut(&id) else {
            return;
        };
        let robot = ports.robot.clone();
        let mut schedule = false;
        loop {
            match ports.odom.receive() {
                Ok(Some(sample)) => {
                    let msg = *sample.payload();
                    drop(sample);
                    let (stamp, seq) = (msg.header.stamp_ns, msg.header.seq);
                    match check_odometry(&msg, &id, &mut ports.odom_gate) {
                        OdometryVerdict::Accept(pose) => {
                            schedule |= robot.on_odometry(stamp, seq, pose);
                        }
                        OdometryVerdict::Reject { code, rebase } => {
                            robot.reject(code, false, stamp, seq);
                            if let Some(pose) = rebase {
                                robot.rebase_odometry(stamp, seq, pose);
                            }
                            rejections.push((code, "odometry"));
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(robot = id.as_str(), "receiving odometry failed: {e:?}");
                    break;
                }
            }
        }
        loop {
            match ports.scan.receive() {
                Ok(Some(sample)) => {
                    let header = *sample.user_header();
                    let checked = check_scan(
                        &header,
                        sample.payload(),
                        &id,
                        &ports.scan_cursor,
                        max_points,
                    );
                    match checked {
                        Ok(sensor) => {
                            ports
                                .scan_cursor
                                .advance(header.header.seq, header.header.stamp_ns);
                            let cloud = scan_to_cloud(sample.payload(), &sensor);
                            drop(sample);
                            robot.on_scan(ScanJob {
                                cloud,
                                stamp_ns: header.header.stamp_ns,
                                seq: header.header.seq,
                            });
                            schedule = true;
                        }
                        Err(code) => {
                            drop(sample);
                            robot.reject(code, true, header.header.stamp_ns, header.header.seq);
                            rejections.push((code, "scan"));
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(robot = id.as_str(), "receiving a scan failed: {e:?}");
                    break;
                }
            }
        }
        if schedule {
            robot.schedule(&self.pool);
        }
        for (code, what) in rejections {
            self.note_rejection(id, code, what);
        }
    }

    fn drain_control(&mut self) {
        loop {
            let active = match self.server.receive() {
                Ok(Some(a)) => a,
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!("receiving a control request failed: {e:?}");
                    break;
                }
            };
            let request = *active.payload();
            let response = control::handle(self, &request);
            self.requests_served += 1;
            if let Err(e) = active.send_copy(response) {
                tracing::warn!("answering a control request failed: {e:?}");
            }
        }
    }

    fn note_control_error(&mut self, code: ErrorCode) {
        self.inputs_rejected += 1;
        let key = (
            RobotId {
                bytes: [0; mcl_dlf_proto::ROBOT_ID_LEN],
            },
            1000 + code as u32,
        );
        if self.warned.insert(key) {
            tracing::warn!(
                "control request rejected: {} (further ones logged at debug level)",
                code.as_str()
            );
        } else {
            tracing::debug!("control request rejected: {}", code.as_str());
        }
    }

    fn status_response(&self, req: &ControlRequest, only: Option<RobotId>) -> ControlResponse {
        let mut r = ControlResponse::answering(req.kind, req.request_id, ErrorCode::Ok);
        r.robots_total = self.robots.len() as u64;
        r.requests_served = self.requests_served;
        r.inputs_rejected = self.inputs_rejected;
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

    /// Registers the robots of the state file and starts those that were tracking on this same map from their
    /// saved pose. A missing, unreadable or foreign state file is logged and otherwise ignored.
    fn resume(&mut self) {
        if !self.config.resume.enabled {
            return;
        }
        let saved = match read_state(&self.config.state_dir) {
            Ok(Some(s)) => s,
            Ok(None) => return,
            Err(e) => {
                tracing::warn!("not resuming robots: {e}");
                return;
            }
        };
        if saved.map_id != self.map.map_id {
            tracing::warn!(
                "not resuming robots: the state file is for map {}, serving {}",
                saved.map_id,
                self.map.map_id
            );
            return;
        }
        let (sx, syaw) = (self.config.resume.sigma_xy, self.config.resume.sigma_yaw);
        for r in saved.robots {
            let Ok(id) = RobotId::new(&r.id) else {
                tracing::warn!("state file: invalid robot id {:?} skipped", r.id);
                continue;
            };
            if !self.robots.contains_key(&id) {
                if self.robots.len() >= self.config.ipc.max_robots {
                    tracing::warn!(
                        robot = r.id.as_str(),
                        "state file: too many robots, not resumed"
                    );
                    continue;
                }
                if let Err(e) = self.register(id) {
                    tracing::warn!(robot = r.id.as_str(), "state file: registering failed: {e}");
                    continue;
                }
            }
            let [x, y, z, qx, qy, qz, qw] = r.pose;
            let wire = mcl_dlf_proto::WirePose {
                position: [x, y, z],
                orientation: [qx, qy, qz, qw],
            };
            match (
                r.status.as_str(),
                pose_from_wire(&wire),
                self.robots.get(&id),
            ) {
                ("tracking", Some(pose), Some(ports)) => {
                    ports.robot.resume(pose, sx, syaw);
                    self.resumed.insert(id, r.clone());
                    ports.robot.schedule(&self.pool);
                    tracing::info!(
                        robot = r.id.as_str(),
                        "resumed from the saved pose ({x:.1}, {y:.1}); converging until confirmed"
                    );
                }
                _ => tracing::info!(
                    robot = r.id.as_str(),
                    "re-registered; saved status {} gives no prior",
                    r.status
                ),
            }
        }
    }

    /// Applies a configuration and map handed over by the control plane. The same map keeps every robot's
    /// filter; another map restarts them in global localization on it. Robots stay registered either way, and
    /// robots new in the configuration are added. Port sizes of existing robots keep their old values.
    fn apply_reload(&mut self) {
        let Some(reload) = self
            .control
            .reload
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
        else {
            return;
        };
        let same_map = reload.map.map_id == self.map.map_id;
        if !same_map {
            // A fresh localizer with the new settings: the IPC side's gate starts afresh with the same limits.
            // (With the same map the robots keep their localizers, and their gates keep the old limits.)
            let limits = reload.config.localizer.odometry_limits();
            for ports in self.robots.values_mut() {
                ports
                    .robot
                    .replace_map(&reload.map, reload.config.localizer);
                ports.odom_gate = OdometryGate::new(limits);
                ports.robot.schedule(&self.pool);
            }
        }
        let old_id = std::mem::take(&mut self.map.map_id);
        self.map = reload.map;
        self.config = reload.config;
        for r in self.config.robots.clone() {
            if let Ok(id) = RobotId::new(&r.id)
                && !self.robots.contains_key(&id)
                && self.robots.len() < self.config.ipc.max_robots
                && let Err(e) = self.register(id)
            {
                tracing::warn!(
                    robot = r.id.as_str(),
                    "registering after reload failed: {e}"
                );
            }
        }
        if same_map {
            tracing::info!(
                map = self.map.map_id.as_str(),
                "reloaded; same map, robots keep their state"
            );
        } else {
            tracing::info!(
                map = self.map.map_id.as_str(),
                previous = old_id.as_str(),
                "reloaded with another map; robots restart global localization"
            );
        }
        self.refresh_summary();
    }

    fn refresh_summary(&self) {
        let mut counts = [0usize; 4];
        for p in self.robots.values() {
            let i = match p.robot.status() {
                Status::Initializing => 0,
                Status::Converging => 1,
                Status::Tracking => 2,
                Status::Lost => 3,
            };
            counts[i] += 1;
        }
        let line = format!(
            "serving {} robots ({} tracking, {} converging, {} initializing, {} lost) on {}",
            self.robots.len(),
            counts[2],
            counts[1],
            counts[0],
            counts[3],
            self.map.map_id
        );
        *self
            .control
            .summary
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = line;
    }

    fn housekeeping(&mut self) {
        self.refresh_summary();
        for ports in self.robots.values() {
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
