//! The daemon's IPC thread: one iceoryx2 node, a WaitSet waiting on the `mcl-dlf/wake` event (clients notify it
//! after each message) plus a slow housekeeping tick, the control request-response server, and per robot a scan
//! subscriber, an odometry subscriber and a pose publisher.
//!
//! Every wake-up drains the control server and every robot's subscribers without blocking; inputs are checked
//! ([`super::wire`]) and bad ones answered with their error code, logged once per robot and code. Compute is handed
//! to the robots' workers on a rayon pool; this thread never waits for it. It must not panic on any input.

use super::config::{RobotConfig, ServiceConfig};
use super::robot::{Command, Robot, ScanJob};
use super::shared_map::SharedMap;
use super::wire::{StreamCursor, check_odometry, check_scan, pose_from_wire, scan_to_cloud};
use super::{ServiceError, Svc};
use crate::geometry::pose_from_xy_yaw;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use iceoryx2::waitset::WaitSetRunResult;
use mcl_dlf_proto::{
    CONTROL_SERVICE, ControlRequest, ControlResponse, ErrorCode, LidarPoint, MAX_STATUS_ROBOTS,
    Odometry, PROTOCOL_VERSION, PoseEstimate, RequestKind, RobotId, ScanHeader, Topic,
    WAKE_EVENT_SERVICE, pack_id_string, robot_service_name,
};
use std::collections::{BTreeMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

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
    /// The stop flag was set.
    Stopped,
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
    odom_cursor: StreamCursor,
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
    server: ControlServer,
    robots: BTreeMap<RobotId, RobotPorts>,
    warned: HashSet<(RobotId, u32)>,
    requests_served: u64,
    inputs_rejected: u64,
    stop: Arc<AtomicBool>,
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
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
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
            .open_or_create()
            .map_err(|e| ServiceError::ipc(WAKE_EVENT_SERVICE, e))?;
        let listener = wake
            .listener_builder()
            .create()
            .map_err(|e| ServiceError::ipc("wake-up listener", e))?;
        let control = node
            .service_builder(&service_name(CONTROL_SERVICE)?)
            .request_response::<ControlRequest, ControlResponse>()
            .max_clients(config.ipc.max_clients)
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
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("mcl-dlf-worker-{i}"))
            .build()
            .map_err(|e| ServiceError::Pool(e.to_string()))?;
        let robots_cfg: Vec<RobotConfig> = config.robots.clone();
        let mut state = State {
            config,
            map,
            node,
            pool,
            server,
            robots: BTreeMap::new(),
            warned: HashSet::new(),
            requests_served: 0,
            inputs_rejected: 0,
            stop: Arc::new(AtomicBool::new(false)),
        };
        for r in robots_cfg {
            let id = RobotId::new(&r.id).map_err(|e| ServiceError::Config {
                path: "robots".into(),
                reason: format!("{:?}: {e}", r.id),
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
        Ok(Self {
            state,
            listener,
            _wake: wake,
            _control: control,
        })
    }

    /// A flag that makes [`Daemon::run`] return [`RunExit::Stopped`] at its next wake-up (tick at the latest).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.state.stop.clone()
    }

    /// Ids of the robots being served.
    pub fn robot_ids(&self) -> Vec<String> {
        self.state
            .robots
            .keys()
            .map(|r| r.as_str().to_string())
            .collect()
    }

    /// Runs the event loop until SIGTERM, SIGINT or the stop flag.
    pub fn run(&mut self) -> Result<RunExit, ServiceError> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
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
        let result = waitset
            .wait_and_process(|id| {
                if id.has_event_from(&wake_guard) {
                    if let Err(e) = listener.try_wait(|_| {}) {
                        tracing::warn!("reading wake-up events failed: {e:?}");
                    }
                    state.drain();
                } else if id.has_event_from(&tick_guard) {
                    state.housekeeping();
                    state.drain();
                }
                if state.stop.load(Ordering::Relaxed) {
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            })
            .map_err(|e| ServiceError::ipc("waiting on the WaitSet", e))?;
        Ok(match result {
            WaitSetRunResult::TerminationRequest => RunExit::Terminated,
            WaitSetRunResult::Interrupt => RunExit::Interrupted,
            WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => RunExit::Stopped,
        })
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
        let robot = Arc::new(Robot::new(id, &self.map, self.config.localizer, publisher));
        tracing::info!(robot = id.as_str(), "robot registered");
        self.robots.insert(
            id,
            RobotPorts {
                robot,
                scan,
                odom,
                scan_cursor: StreamCursor::default(),
                odom_cursor: StreamCursor::default(),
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
                    match check_odometry(&msg, &id, &ports.odom_cursor) {
                        Ok(pose) => {
                            ports
                                .odom_cursor
                                .advance(msg.header.seq, msg.header.stamp_ns);
                            schedule |=
                                robot.on_odometry(msg.header.stamp_ns, msg.header.seq, pose);
                        }
                        Err(code) => {
                            robot.reject(code, false, msg.header.stamp_ns, msg.header.seq);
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
            let response = self.handle_request(&request);
            self.requests_served += 1;
            if let Err(e) = active.send_copy(response) {
                tracing::warn!("answering a control request failed: {e:?}");
            }
        }
    }

    /// Answers one control request. Any byte pattern is a valid `ControlRequest`; each field is checked.
    fn handle_request(&mut self, req: &ControlRequest) -> ControlResponse {
        let answer = |code| ControlResponse::answering(req.kind, req.request_id, code);
        if req.protocol_version != PROTOCOL_VERSION {
            self.note_control_error(ErrorCode::ProtocolVersionMismatch);
            return answer(ErrorCode::ProtocolVersionMismatch);
        }
        let Some(kind) = RequestKind::from_u32(req.kind) else {
            self.note_control_error(ErrorCode::UnknownRequest);
            return answer(ErrorCode::UnknownRequest);
        };
        let all_zero = req.robot_id.bytes.iter().all(|&b| b == 0);
        if kind == RequestKind::Status && all_zero {
            return self.status_response(req, None);
        }
        if req.robot_id.validate().is_err() {
            self.note_control_error(ErrorCode::InvalidRobotId);
            return answer(ErrorCode::InvalidRobotId);
        }
        let id = req.robot_id;
        let code = match kind {
            RequestKind::Register => {
                if self.robots.contains_key(&id) {
                    ErrorCode::RobotExists
                } else if self.robots.len() >= self.config.ipc.max_robots {
                    ErrorCode::TooManyRobots
                } else {
                    match self.register(id) {
                        Ok(()) => ErrorCode::Ok,
                        Err(e) => {
                            tracing::error!(robot = id.as_str(), "registering failed: {e}");
                            ErrorCode::Internal
                        }
                    }
                }
            }
            RequestKind::Unregister => match self.robots.remove(&id) {
                Some(_) => {
                    tracing::info!(robot = id.as_str(), "robot unregistered");
                    ErrorCode::Ok
                }
                None => ErrorCode::UnknownRobot,
            },
            RequestKind::ResetGlobal => match self.robots.get(&id) {
                Some(p) => {
                    p.robot.command(Command::ResetGlobal);
                    p.robot.schedule(&self.pool);
                    tracing::info!(robot = id.as_str(), "reset to global localization");
                    ErrorCode::Ok
                }
                None => ErrorCode::UnknownRobot,
            },
            RequestKind::SetPoseHint => match (self.robots.get(&id), pose_from_wire(&req.pose)) {
                (None, _) => ErrorCode::UnknownRobot,
                (Some(_), None) => ErrorCode::InvalidPose,
                (Some(_), Some(_))
                    if !(req.sigma_xy.is_finite()
                        && req.sigma_xy > 0.0
                        && req.sigma_yaw.is_finite()
                        && req.sigma_yaw > 0.0) =>
                {
                    ErrorCode::InvalidArgument
                }
                (Some(p), Some(pose)) => {
                    p.robot.command(Command::Hint {
                        pose,
                        sigma_xy: req.sigma_xy,
                        sigma_yaw: req.sigma_yaw,
                    });
                    p.robot.schedule(&self.pool);
                    tracing::info!(robot = id.as_str(), "initial-pose hint set");
                    ErrorCode::Ok
                }
            },
            RequestKind::Status => {
                if self.robots.contains_key(&id) {
                    return self.status_response(req, Some(id));
                }
                self.note_control_error(ErrorCode::UnknownRobot);
                return answer(ErrorCode::UnknownRobot);
            }
        };
        if code != ErrorCode::Ok {
            self.note_control_error(code);
        }
        let mut r = self.status_response(req, Some(id));
        r.error = code as u32;
        if !self.robots.contains_key(&id) {
            r.robot_count = 0;
        }
        r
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

    fn housekeeping(&mut self) {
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
