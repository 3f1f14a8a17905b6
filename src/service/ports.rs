//! The daemon's iceoryx2 ports: opening them (node, wake-up event, control server, a robot's three services) and
//! draining them without blocking. Each drained input is checked ([`super::wire`]) and handed to its robot, or
//! answered with its error code and logged once per robot and code ([`RejectionLog`]).
//!
//! This module moves messages between ports and robots; it must not localize, decide control requests (that is
//! [`super::control::handle`]) or block.

use super::config::IpcConfig;
use super::control;
use super::fleet::decode::{decode_odometry, decode_scan};
use super::fleet::link::{Arrived, RemoteInputs, StatusPublisher};
use super::limits::{ScanBudget, queued_bytes};
use super::registry::Entry;
use super::robot::{Robot, ScanJob};
use super::session::Session;
use super::wire::{OdometryVerdict, StreamCursor, check_odometry, check_scan, scan_to_cloud};
use super::{ServiceError, Svc};
use crate::localizer::{OdometryGate, OdometryLimits};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use mcl_dlf_proto::{
    CONTROL_SERVICE, ControlRequest, ControlResponse, ErrorCode, LidarPoint, Odometry,
    PoseEstimate, RobotId, ScanHeader, Topic, WAKE_EVENT_SERVICE, robot_service_name,
};
use std::collections::HashSet;
use std::sync::Arc;
use std::time::Instant;

/// Slots of a robot's scan subscriber: a second scan can arrive while the first is being checked.
const SCAN_BUFFER: usize = 2;
/// Slots of each pose subscriber (clients read poses at their own pace; older ones are overwritten).
const POSE_BUFFER: usize = 1024;
/// Most subscribers of one robot's poses.
const MAX_POSE_SUBSCRIBERS: usize = 8;

type ScanSubscriber = Subscriber<Svc, [LidarPoint], ScanHeader>;
type ScanSample = iceoryx2::sample::Sample<Svc, [LidarPoint], ScanHeader>;
type OdomSubscriber = Subscriber<Svc, Odometry, ()>;
type ControlServer = Server<Svc, ControlRequest, (), ControlResponse, ()>;

fn service_name(name: &str) -> Result<ServiceName, ServiceError> {
    ServiceName::new(name).map_err(|e| ServiceError::ipc(format!("service name {name:?}"), e))
}

/// Creates the daemon's node in the resource folder that `[ipc] root_path` names (else `MCL_DLF_IPC_ROOT`, else
/// iceoryx2's own config), cleaning up the resources of dead nodes first.
pub(crate) fn open_node(ipc: &IpcConfig) -> Result<Node<Svc>, ServiceError> {
    let node_name =
        NodeName::new("mcl-dlf-daemon").map_err(|e| ServiceError::ipc("node name", e))?;
    let (root, key) = match &ipc.root_path {
        Some(root) => (Some(root.clone()), "ipc.root_path"),
        None => (
            std::env::var(mcl_dlf_proto::IPC_ROOT_ENV).ok(),
            mcl_dlf_proto::IPC_ROOT_ENV,
        ),
    };
    let (env, config) = super::ipc_env::IpcConfig::resolve(root.as_deref(), key)?;
    let node = NodeBuilder::new()
        .config(&config)
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| match super::ipc_env::root_problem(&env.root) {
            Some(p) => ServiceError::IpcRoot(p),
            None => ServiceError::ipc(
                format!("creating the node (resources under {})", env.root.display()),
                e,
            ),
        })?;
    tracing::info!("{env}");
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups > 0 || cleaned.failed_cleanups > 0 {
        tracing::info!(
            "removed stale iceoryx2 resources of {} dead processes ({} could not be removed)",
            cleaned.cleanups,
            cleaned.failed_cleanups
        );
    }
    Ok(node)
}

/// The wake-up event: clients notify it after each message, the control plane to hand over a request.
pub(crate) struct WakePorts {
    /// The service, kept open.
    pub(crate) service: event::PortFactory<Svc>,
    /// The IPC thread's listener.
    pub(crate) listener: Listener<Svc>,
    /// The control plane's notifier.
    pub(crate) waker: Notifier<Svc>,
}

/// Opens the wake-up event with a listener (the IPC thread) and a notifier (the control plane).
pub(crate) fn open_wake(node: &Node<Svc>, ipc: &IpcConfig) -> Result<WakePorts, ServiceError> {
    let service = node
        .service_builder(&service_name(WAKE_EVENT_SERVICE)?)
        .event()
        .max_notifiers(ipc.max_clients)
        .max_listeners(2)
        // Every client process opens this service from its own node (iceoryx2's default allows 20 nodes,
        // which capped the daemon at 19 robots' clients).
        .max_nodes(ipc.max_clients + 1)
        .open_or_create()
        .map_err(|e| ServiceError::ipc(WAKE_EVENT_SERVICE, e))?;
    let listener = service
        .listener_builder()
        .create()
        .map_err(|e| ServiceError::ipc("wake-up listener", e))?;
    let waker = service
        .notifier_builder()
        .create()
        .map_err(|e| ServiceError::ipc("wake-up notifier of the control plane", e))?;
    Ok(WakePorts {
        service,
        listener,
        waker,
    })
}

/// The control service and its one server.
pub(crate) struct ControlPort {
    _service: request_response::PortFactory<Svc, ControlRequest, (), ControlResponse, ()>,
    server: ControlServer,
}

/// Opens the control service; fails when another daemon serves it.
pub(crate) fn open_control(node: &Node<Svc>, ipc: &IpcConfig) -> Result<ControlPort, ServiceError> {
    let service = node
        .service_builder(&service_name(CONTROL_SERVICE)?)
        .request_response::<ControlRequest, ControlResponse>()
        .max_clients(ipc.max_clients)
        .max_nodes(ipc.max_clients + 1)
        .max_servers(1)
        .max_active_requests_per_client(4)
        .open_or_create()
        .map_err(|e| ServiceError::ipc(CONTROL_SERVICE, e))?;
    let server = service
        .server_builder()
        .create()
        .map_err(|e| ServiceError::ipc("control server (is another daemon running?)", e))?;
    Ok(ControlPort {
        _service: service,
        server,
    })
}

impl ControlPort {
    /// Answers every pending control request against `reg`, without blocking.
    pub(crate) fn drain(&self, reg: &mut impl control::Registry) {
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
            let response = control::handle(reg, &request);
            reg.note_served();
            if let Err(e) = active.send_copy(response) {
                tracing::warn!("answering a control request failed: {e:?}");
            }
        }
    }
}

/// A robot's input side, just opened: its subscribers and its three services (kept open while it is registered).
pub(crate) struct RobotInputs {
    scan: ScanSubscriber,
    odom: OdomSubscriber,
    _scan_service: publish_subscribe::PortFactory<Svc, [LidarPoint], ScanHeader>,
    _odom_service: publish_subscribe::PortFactory<Svc, Odometry, ()>,
    _pose_service: publish_subscribe::PortFactory<Svc, PoseEstimate, ()>,
}

/// Where a robot's inputs come from: its iceoryx2 subscribers on this host, or its zenoh mailboxes.
pub(crate) enum Inputs {
    /// A robot on this host.
    Local(RobotInputs),
    /// A robot on another host, owned by this daemon.
    Remote(RemoteInputs),
}

impl Inputs {
    /// Whether the robot is a remote one.
    pub(crate) fn is_remote(&self) -> bool {
        matches!(self, Inputs::Remote(_))
    }
}

/// A scan as taken from its port: shared memory borrowed from iceoryx2, or the points decoded from zenoh.
enum ScanIn {
    Shared(ScanSample),
    Copied(ScanHeader, Vec<LidarPoint>),
}

impl ScanIn {
    fn header(&self) -> ScanHeader {
        match self {
            ScanIn::Shared(s) => *s.user_header(),
            ScanIn::Copied(h, _) => *h,
        }
    }

    fn points(&self) -> &[LidarPoint] {
        match self {
            ScanIn::Shared(s) => s.payload(),
            ScanIn::Copied(_, p) => p,
        }
    }
}

/// Opens a robot's scan, odometry and pose services; returns its inputs and its pose publisher.
pub(crate) fn open_robot(
    node: &Node<Svc>,
    id: &RobotId,
    ipc: &IpcConfig,
) -> Result<(RobotInputs, Publisher<Svc, PoseEstimate, ()>), ServiceError> {
    let name = |t| service_name(&robot_service_name(id, t));
    let failed = |t| move |e| ServiceError::ipc(robot_service_name(id, t), e);
    let scan_service = node
        .service_builder(&name(Topic::Scan)?)
        .publish_subscribe::<[LidarPoint]>()
        .user_header::<ScanHeader>()
        .subscriber_max_buffer_size(SCAN_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .history_size(0)
        .max_publishers(4)
        .max_subscribers(2)
        .open_or_create()
        .map_err(failed(Topic::Scan))?;
    let odom_service = node
        .service_builder(&name(Topic::Odom)?)
        .publish_subscribe::<Odometry>()
        .subscriber_max_buffer_size(ipc.odometry_buffer)
        .history_size(0)
        .max_publishers(4)
        .max_subscribers(2)
        .open_or_create()
        .map_err(failed(Topic::Odom))?;
    let pose_service = node
        .service_builder(&name(Topic::Pose)?)
        .publish_subscribe::<PoseEstimate>()
        .subscriber_max_buffer_size(POSE_BUFFER)
        .history_size(1)
        .max_publishers(1)
        .max_subscribers(MAX_POSE_SUBSCRIBERS)
        .open_or_create()
        .map_err(failed(Topic::Pose))?;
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
    let inputs = RobotInputs {
        scan,
        odom,
        _scan_service: scan_service,
        _odom_service: odom_service,
        _pose_service: pose_service,
    };
    Ok((inputs, publisher))
}

/// A rejected input, for the log: its code and what it was.
pub(crate) type Rejection = (ErrorCode, &'static str);

/// The bounds the IPC thread applies to every robot's scans (`[ipc]`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ScanLimits<'a> {
    /// Most points of one scan (`too_many_points` beyond).
    pub(crate) max_points: usize,
    /// Most scans waiting for one robot's worker (the oldest is dropped, `scan_dropped`).
    pub(crate) queue_depth: usize,
    /// The memory all waiting scans share (`memory_limit` when a scan does not fit).
    pub(crate) budget: &'a Arc<ScanBudget>,
}

/// One robot's ports, owned by the IPC thread: the registry's entry.
pub(crate) struct RobotPorts {
    /// The robot they feed.
    pub(crate) robot: Arc<Robot>,
    /// Who may speak for the robot: every input must carry this session's token.
    pub(crate) session: Session,
    inputs: Inputs,
    /// Its status on zenoh, when the daemon has zenoh.
    pub(crate) status: Option<StatusPublisher>,
    scan_cursor: StreamCursor,
    /// The odometry gate of the IPC side: the localizer's rules, applied before anything is fused or published.
    odom_gate: OdometryGate,
}

impl Entry for RobotPorts {
    type Shared = Arc<Robot>;
    fn shared(&self) -> Arc<Robot> {
        self.robot.clone()
    }
}

impl RobotPorts {
    /// The ports of `robot` for the holder of `session`, with a fresh scan cursor and an odometry gate of
    /// `limits`.
    pub(crate) fn new(
        robot: Arc<Robot>,
        session: Session,
        inputs: Inputs,
        status: Option<StatusPublisher>,
        limits: OdometryLimits,
    ) -> Self {
        Self {
            robot,
            session,
            inputs,
            status,
            scan_cursor: StreamCursor::default(),
            odom_gate: OdometryGate::new(limits),
        }
    }

    /// Whether the robot is on another host (its inputs come over zenoh).
    pub(crate) fn is_remote(&self) -> bool {
        self.inputs.is_remote()
    }

    /// The next odometry message, or the error code of one that could not be read; `None` when none waits.
    fn next_odometry(&mut self) -> Option<Result<Odometry, ErrorCode>> {
        match &mut self.inputs {
            Inputs::Local(i) => match i.odom.receive() {
                Ok(Some(sample)) => Some(Ok(*sample.payload())),
                Ok(None) => None,
                Err(e) => {
                    let id = self.robot.id().as_str();
                    tracing::warn!(robot = id, "receiving odometry failed: {e:?}");
                    None
                }
            },
            Inputs::Remote(r) => match r.odometry.pop()? {
                Arrived::Bytes(b) => Some(decode_odometry(&b)),
                Arrived::Oversized => Some(Err(ErrorCode::MalformedMessage)),
            },
        }
    }

    /// The next scan, or the error code of one that could not be read; `None` when none waits.
    fn next_scan(&mut self, max_points: usize) -> Option<Result<ScanIn, ErrorCode>> {
        match &mut self.inputs {
            Inputs::Local(i) => match i.scan.receive() {
                Ok(Some(s)) => Some(Ok(ScanIn::Shared(s))),
                Ok(None) => None,
                Err(e) => {
                    let id = self.robot.id().as_str();
                    tracing::warn!(robot = id, "receiving a scan failed: {e:?}");
                    None
                }
            },
            Inputs::Remote(r) => match r.scans.pop()? {
                Arrived::Bytes(b) => {
                    Some(decode_scan(&b, max_points).map(|(h, p)| ScanIn::Copied(h, p)))
                }
                Arrived::Oversized => Some(Err(ErrorCode::TooManyPoints)),
            },
        }
    }

    /// Starts the odometry gate afresh with `limits` (the robot got a fresh localizer).
    pub(crate) fn reset_gate(&mut self, limits: OdometryLimits) {
        self.odom_gate = OdometryGate::new(limits);
    }

    /// A new client holds the robot: its scans and odometry are new streams, whose seq and stamps start afresh.
    pub(crate) fn restart_streams(&mut self, limits: OdometryLimits) {
        self.scan_cursor = StreamCursor::default();
        self.reset_gate(limits);
    }

    /// Hands every pending odometry message, then every pending scan, to the robot; appends what was rejected.
    /// Returns whether the robot's worker has something new to do.
    pub(crate) fn drain(&mut self, limits: ScanLimits<'_>, rejected: &mut Vec<Rejection>) -> bool {
        let now = Instant::now();
        let odometry = self.drain_odometry(now, rejected);
        let scans = self.drain_scans(now, limits, rejected);
        odometry || scans
    }

    fn drain_odometry(&mut self, now: Instant, rejected: &mut Vec<Rejection>) -> bool {
        let id = *self.robot.id();
        let mut work = false;
        while let Some(next) = self.next_odometry() {
            let msg = match next {
                Ok(msg) => msg,
                Err(code) => {
                    self.robot.reject(code, false, 0, 0);
                    rejected.push((code, "odometry"));
                    continue;
                }
            };
            let (stamp, seq) = (msg.header.stamp_ns, msg.header.seq);
            let verdict = check_odometry(&msg, &id, &self.session, &mut self.odom_gate);
            self.session.check(msg.header.session_token, now);
            match verdict {
                OdometryVerdict::Accept(pose) => work |= self.robot.on_odometry(stamp, seq, pose),
                OdometryVerdict::Reject { code, rebase } => {
                    self.robot.reject(code, false, stamp, seq);
                    if let Some(pose) = rebase {
                        self.robot.rebase_odometry(stamp, seq, pose);
                    }
                    rejected.push((code, "odometry"));
                }
            }
        }
        work
    }

    fn drain_scans(
        &mut self,
        now: Instant,
        limits: ScanLimits<'_>,
        rejected: &mut Vec<Rejection>,
    ) -> bool {
        let id = *self.robot.id();
        let mut work = false;
        while let Some(next) = self.next_scan(limits.max_points) {
            let scan = match next {
                Ok(scan) => scan,
                Err(code) => {
                    self.robot.reject(code, true, 0, 0);
                    rejected.push((code, "scan"));
                    continue;
                }
            };
            let header = scan.header();
            let (seq, stamp_ns) = (header.header.seq, header.header.stamp_ns);
            let checked = check_scan(
                &header,
                scan.points(),
                &id,
                &self.session,
                &self.scan_cursor,
                limits.max_points,
            );
            self.session.check(header.header.session_token, now);
            let memory = checked.and_then(|sensor| {
                // Accounted before the points are copied, so that the bound holds for the copy too.
                let bytes = queued_bytes(scan.points().len());
                let memory = limits.budget.try_reserve(bytes);
                memory.map(|m| (sensor, m)).ok_or(ErrorCode::MemoryLimit)
            });
            match memory {
                Ok((sensor, memory)) => {
                    self.scan_cursor.advance(seq, stamp_ns);
                    let cloud = scan_to_cloud(scan.points(), &sensor);
                    drop(scan);
                    let job = ScanJob::new(cloud, stamp_ns, seq, memory);
                    let dropped = self.robot.on_scan(job, limits.queue_depth);
                    rejected.extend((0..dropped).map(|_| (ErrorCode::ScanDropped, "scan")));
                    work = true;
                }
                Err(code) => {
                    drop(scan);
                    self.robot.reject(code, true, stamp_ns, seq);
                    rejected.push((code, "scan"));
                }
            }
        }
        work
    }
}

/// Where a rejected input came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Origin {
    Robot(RobotId),
    Control,
}

/// The count of rejected inputs, and which (origin, code) pairs were logged already: a warning the first time,
/// debug level afterwards, so that a client sending garbage at 100 Hz does not flood the log.
#[derive(Debug, Default)]
pub(crate) struct RejectionLog {
    warned: HashSet<(Origin, u32)>,
    rejected: u64,
}

impl RejectionLog {
    /// Inputs rejected so far (robots' and control requests).
    pub(crate) fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Counts a rejection; true when it is the first of its origin and code.
    fn note(&mut self, origin: Origin, code: ErrorCode) -> bool {
        self.rejected += 1;
        self.warned.insert((origin, code as u32))
    }

    /// Counts and logs a robot's rejected input (`what`: odometry or scan).
    pub(crate) fn robot(&mut self, robot: RobotId, code: ErrorCode, what: &str) {
        if self.note(Origin::Robot(robot), code) {
            tracing::warn!(
                robot = robot.as_str(),
                "{what} rejected: {} (further ones logged at debug level)",
                code.as_str()
            );
        } else {
            tracing::debug!(robot = robot.as_str(), "{what} rejected: {}", code.as_str());
        }
    }

    /// Counts and logs a refused control request.
    pub(crate) fn control(&mut self, code: ErrorCode) {
        if self.note(Origin::Control, code) {
            tracing::warn!(
                "control request rejected: {} (further ones logged at debug level)",
                code.as_str()
            );
        } else {
            tracing::debug!("control request rejected: {}", code.as_str());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_origin_and_code_is_warned_once_and_every_rejection_counted() {
        let mut log = RejectionLog::default();
        let (a, b) = (RobotId::new("a").unwrap(), RobotId::new("b").unwrap());
        assert!(log.note(Origin::Robot(a), ErrorCode::TimestampBackwards));
        assert!(!log.note(Origin::Robot(a), ErrorCode::TimestampBackwards));
        assert!(log.note(Origin::Robot(b), ErrorCode::TimestampBackwards));
        assert!(log.note(Origin::Robot(a), ErrorCode::InvalidPose));
        // A control request with the same code is another origin.
        assert!(log.note(Origin::Control, ErrorCode::InvalidPose));
        assert!(!log.note(Origin::Control, ErrorCode::InvalidPose));
        log.robot(a, ErrorCode::TimestampBackwards, "scan");
        log.control(ErrorCode::UnknownRobot);
        assert_eq!(log.rejected(), 8);
    }
}
