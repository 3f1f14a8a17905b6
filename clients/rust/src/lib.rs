//! Client of the mcl-dlf localization daemon over iceoryx2 shared memory.
//!
//! ```no_run
//! use mcl_dlf_client::Client;
//! use mcl_dlf_proto::{LidarPoint, WirePose};
//! # fn main() -> Result<(), mcl_dlf_client::ClientError> {
//! let mut client = Client::connect("r1")?;
//! client.register()?; // creates the robot's services in the daemon and keeps its session token
//! client.publish_odometry(1_000_000_000, &WirePose::IDENTITY)?;
//! // Points are written straight into the loaned shared-memory sample:
//! client.publish_scan(1_000_000_000, 2, &WirePose::IDENTITY, |i| LidarPoint {
//!     x: i as f32, y: 0.0, z: 0.0, intensity: 1.0,
//! })?;
//! for pose in client.receive_poses()? {
//!     println!("{:?}", pose.pose.position);
//! }
//! # Ok(()) }
//! ```
//!
//! Every message is followed by a notification on the daemon's wake-up event (`mcl-dlf/wake`), which is what the
//! daemon's WaitSet waits on. This crate knows the protocol only (`mcl-dlf-proto`); it must not depend on the
//! daemon's internals. The `replay` feature adds the `mcl-dlf-replay` binary.

use iceoryx2::port::client::Client as RrClient;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use mcl_dlf_proto::{
    CONTROL_SERVICE, ControlRequest, ControlResponse, ErrorCode, Header, IPC_ROOT_ENV,
    IpcRootError, LidarPoint, Odometry, PoseEstimate, RequestKind, RobotId, RobotIdError,
    RobotStatus, ScanHeader, Topic, WAKE_CONTROL, WAKE_EVENT_SERVICE, WAKE_ODOMETRY, WAKE_SCAN,
    WirePose, robot_service_name,
};
use std::time::{Duration, Instant};
use thiserror::Error;

/// The iceoryx2 service flavour of the client (single-threaded ports).
pub type ClientService = ipc::Service;

/// Initial slice capacity of the scan publisher, points (it grows by powers of two when a scan is larger).
const INITIAL_SCAN_CAPACITY: usize = 131_072;

/// What can go wrong on the client side.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The robot id is not valid.
    #[error("robot id: {0}")]
    RobotId(#[from] RobotIdError),
    /// The daemon is not running (its control or wake-up service does not exist).
    #[error("the mcl-dlf daemon is not reachable: {0}")]
    DaemonUnreachable(String),
    /// The robot's services do not exist: the robot is not registered.
    #[error("robot {0} is not registered with the daemon")]
    NotRegistered(String),
    /// The daemon answered a control request with an error.
    #[error("the daemon refused {kind:?}: {}", code.map_or("unknown error code", |c| c.as_str()))]
    Refused {
        /// The request kind.
        kind: RequestKind,
        /// The error code (None if the daemon sent an unknown one).
        code: Option<ErrorCode>,
    },
    /// No answer to a control request in time.
    #[error("no answer from the daemon within {0:?}")]
    Timeout(Duration),
    /// The daemon's resource folder (the argument of [`Client::connect_at`], or `MCL_DLF_IPC_ROOT`) is not
    /// usable.
    #[error("iceoryx2 resource folder: {0}")]
    IpcRoot(#[from] IpcRootError),
    /// An iceoryx2 call failed.
    #[error("iceoryx2: {what}: {reason}")]
    Ipc {
        /// What was being done.
        what: String,
        /// The iceoryx2 error.
        reason: String,
    },
}

fn ipc_err(what: impl Into<String>, e: impl std::fmt::Debug) -> ClientError {
    ClientError::Ipc {
        what: what.into(),
        reason: format!("{e:?}"),
    }
}

fn service_name(name: &str) -> Result<ServiceName, ClientError> {
    ServiceName::new(name).map_err(|e| ipc_err(format!("service name {name:?}"), e))
}

struct RobotPorts {
    scan: Publisher<ClientService, [LidarPoint], ScanHeader>,
    odom: Publisher<ClientService, Odometry, ()>,
    pose: Subscriber<ClientService, PoseEstimate, ()>,
}

/// A connection to the daemon for one robot.
pub struct Client {
    node: Node<ClientService>,
    robot: RobotId,
    control: RrClient<ClientService, ControlRequest, (), ControlResponse, ()>,
    wake: Notifier<ClientService>,
    ports: Option<RobotPorts>,
    scan_seq: u64,
    odom_seq: u64,
    request_id: u64,
    /// The session token the last successful register returned (0 before): every message and request carries it.
    session_token: u64,
    /// When a pose estimate last arrived, and when [`Client::keep_registered`] last registered (or connected).
    last_pose_at: Instant,
    last_register_at: Instant,
    /// How long control requests wait for their answer.
    pub timeout: Duration,
}

impl Client {
    /// Connects to the running daemon as `robot` (checks the id; does not register it). The daemon's
    /// resource folder (its `[ipc] root_path`) is taken from the `MCL_DLF_IPC_ROOT` environment variable;
    /// unset, iceoryx2's own config decides, as it does for the daemon.
    pub fn connect(robot: &str) -> Result<Self, ClientError> {
        let root = std::env::var(IPC_ROOT_ENV).ok();
        Self::connect_at(robot, root.as_deref())
    }

    /// Connects to the daemon whose `[ipc] root_path` is `root` (`None`: iceoryx2's own config).
    pub fn connect_at(robot: &str, root: Option<&str>) -> Result<Self, ClientError> {
        let robot = RobotId::new(robot)?;
        let config = mcl_dlf_proto::ipc_config(Config::global_config(), root)?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ClientService>()
            .map_err(|e| ipc_err("creating the node", e))?;
        let wake = node
            .service_builder(&service_name(WAKE_EVENT_SERVICE)?)
            .event()
            .open()
            .map_err(|e| {
                ClientError::DaemonUnreachable(format!(
                    "{WAKE_EVENT_SERVICE} (iceoryx2 resources under {}): {e:?}",
                    config.global.root_path()
                ))
            })?;
        let wake = wake
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err("wake-up notifier", e))?;
        let control = node
            .service_builder(&service_name(CONTROL_SERVICE)?)
            .request_response::<ControlRequest, ControlResponse>()
            .open()
            .map_err(|e| {
                ClientError::DaemonUnreachable(format!(
                    "{CONTROL_SERVICE} (iceoryx2 resources under {}): {e:?}",
                    config.global.root_path()
                ))
            })?;
        let control = control
            .client_builder()
            .create()
            .map_err(|e| ipc_err("control client", e))?;
        Ok(Self {
            node,
            robot,
            control,
            wake,
            ports: None,
            scan_seq: 0,
            odom_seq: 0,
            request_id: 0,
            session_token: 0,
            last_pose_at: Instant::now(),
            last_register_at: Instant::now(),
            timeout: Duration::from_secs(5),
        })
    }

    /// The robot this client speaks for.
    pub fn robot(&self) -> &RobotId {
        &self.robot
    }

    fn notify(&self, id: usize) -> Result<(), ClientError> {
        self.wake
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .map_err(|e| ipc_err("notifying the daemon", e))
    }

    /// The session token of this client's registration (0 before [`Client::register`] succeeded).
    pub fn session_token(&self) -> u64 {
        self.session_token
    }

    /// Sends a control request with the next request id and this client's session token, and waits for its
    /// answer (whatever its error code).
    pub fn request(&mut self, mut req: ControlRequest) -> Result<ControlResponse, ClientError> {
        self.request_id += 1;
        req.request_id = self.request_id;
        req.session_token = self.session_token;
        self.request_raw(req)
    }

    /// Sends a control request exactly as given (any bytes) and waits for its answer.
    pub fn request_raw(&mut self, req: ControlRequest) -> Result<ControlResponse, ClientError> {
        let pending = self
            .control
            .send_copy(req)
            .map_err(|e| ipc_err("sending a control request", e))?;
        self.notify(WAKE_CONTROL)?;
        let t0 = Instant::now();
        loop {
            match pending.receive() {
                Ok(Some(r)) => return Ok(*r.payload()),
                Ok(None) => {}
                Err(e) => return Err(ipc_err("receiving a control response", e)),
            }
            if t0.elapsed() > self.timeout {
                return Err(ClientError::Timeout(self.timeout));
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }

    fn checked(
        &mut self,
        req: ControlRequest,
        ok_also: &[ErrorCode],
    ) -> Result<ControlResponse, ClientError> {
        let kind = RequestKind::from_u32(req.kind).unwrap_or(RequestKind::Status);
        let r = self.request(req)?;
        let code = ErrorCode::from_u32(r.error);
        match code {
            Some(ErrorCode::Ok) => Ok(r),
            Some(c) if ok_also.contains(&c) => Ok(r),
            _ => Err(ClientError::Refused { kind, code }),
        }
    }

    /// Registers the robot with the daemon and opens its services. The response's session token is kept and
    /// stamped on every later message and request. Registering again with this client's token resumes the same
    /// session (`RobotExists` is fine then, e.g. after a daemon restart); a robot whose session another live
    /// client holds is refused with [`ErrorCode::SessionHeld`].
    pub fn register(&mut self) -> Result<ControlResponse, ClientError> {
        let r = self.checked(
            ControlRequest::new(RequestKind::Register, self.robot, 0),
            &[ErrorCode::RobotExists],
        )?;
        if r.session_token == 0 {
            return Err(ClientError::Refused {
                kind: RequestKind::Register,
                code: Some(ErrorCode::SessionHeld),
            });
        }
        self.session_token = r.session_token;
        self.open_ports()?;
        Ok(r)
    }

    /// For a client that streams: when no pose estimate has arrived for `silence` (every accepted odometry
    /// message gets one), registers again, at most once per `silence`, and returns whether it did. This is how a
    /// client comes back by itself after the daemon restarted: with this client's token the robot's session
    /// goes on (`RobotExists`), and a daemon that lost the robot (it registered after the last state checkpoint)
    /// registers it afresh. A daemon still down (no answer within `silence`, at most [`Client::timeout`]) is not
    /// an error: it is tried again later. Another live client holding the robot is
    /// ([`ErrorCode::SessionHeld`]).
    pub fn keep_registered(&mut self, silence: Duration) -> Result<bool, ClientError> {
        let now = Instant::now();
        if now.duration_since(self.last_pose_at) < silence
            || now.duration_since(self.last_register_at) < silence
        {
            return Ok(false);
        }
        self.last_register_at = now;
        let timeout = self.timeout;
        self.timeout = silence.min(timeout);
        let result = self.register();
        self.timeout = timeout;
        match result {
            Ok(_) => Ok(true),
            Err(ClientError::Timeout(_) | ClientError::Ipc { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Unregisters the robot; its services close.
    pub fn unregister(&mut self) -> Result<ControlResponse, ClientError> {
        self.ports = None;
        self.checked(
            ControlRequest::new(RequestKind::Unregister, self.robot, 0),
            &[],
        )
    }

    /// Resets the robot to global localization.
    pub fn reset_global(&mut self) -> Result<ControlResponse, ClientError> {
        self.checked(
            ControlRequest::new(RequestKind::ResetGlobal, self.robot, 0),
            &[],
        )
    }

    /// Gives the robot an initial-pose hint in the map.
    pub fn set_pose_hint(
        &mut self,
        pose: &WirePose,
        sigma_xy: f64,
        sigma_yaw: f64,
    ) -> Result<ControlResponse, ClientError> {
        let mut req = ControlRequest::new(RequestKind::SetPoseHint, self.robot, 0);
        req.pose = *pose;
        req.sigma_xy = sigma_xy;
        req.sigma_yaw = sigma_yaw;
        self.checked(req, &[])
    }

    /// Status of this robot (and the daemon's map id, weights id and counters).
    pub fn status(&mut self) -> Result<ControlResponse, ClientError> {
        self.checked(ControlRequest::new(RequestKind::Status, self.robot, 0), &[])
    }

    /// This robot's entry of a status response.
    pub fn robot_status(&mut self) -> Result<RobotStatus, ClientError> {
        let r = self.status()?;
        let me = self.robot;
        r.robot_entries()
            .iter()
            .find(|e| e.robot_id == me)
            .copied()
            .ok_or(ClientError::Refused {
                kind: RequestKind::Status,
                code: Some(ErrorCode::UnknownRobot),
            })
    }

    /// Status of every robot.
    pub fn status_all(&mut self) -> Result<ControlResponse, ClientError> {
        let none = RobotId {
            bytes: [0; mcl_dlf_proto::ROBOT_ID_LEN],
        };
        self.checked(ControlRequest::new(RequestKind::Status, none, 0), &[])
    }

    /// Opens the robot's services (done by [`Client::register`]; call it directly for a robot configured in the
    /// daemon).
    pub fn open_ports(&mut self) -> Result<(), ClientError> {
        if self.ports.is_some() {
            return Ok(());
        }
        let not_registered = |_| ClientError::NotRegistered(self.robot.as_str().to_string());
        let scan = self
            .node
            .service_builder(&service_name(&robot_service_name(
                &self.robot,
                Topic::Scan,
            ))?)
            .publish_subscribe::<[LidarPoint]>()
            .user_header::<ScanHeader>()
            .open()
            .map_err(|e| not_registered(format!("{e:?}")))?;
        let odom = self
            .node
            .service_builder(&service_name(&robot_service_name(
                &self.robot,
                Topic::Odom,
            ))?)
            .publish_subscribe::<Odometry>()
            .open()
            .map_err(|e| not_registered(format!("{e:?}")))?;
        let pose = self
            .node
            .service_builder(&service_name(&robot_service_name(
                &self.robot,
                Topic::Pose,
            ))?)
            .publish_subscribe::<PoseEstimate>()
            .open()
            .map_err(|e| not_registered(format!("{e:?}")))?;
        let ports = RobotPorts {
            scan: scan
                .publisher_builder()
                .initial_max_slice_len(INITIAL_SCAN_CAPACITY)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
                .map_err(|e| ipc_err("scan publisher", e))?,
            odom: odom
                .publisher_builder()
                .create()
                .map_err(|e| ipc_err("odometry publisher", e))?,
            pose: pose
                .subscriber_builder()
                .create()
                .map_err(|e| ipc_err("pose subscriber", e))?,
        };
        self.ports = Some(ports);
        Ok(())
    }

    fn ports(&self) -> Result<&RobotPorts, ClientError> {
        self.ports
            .as_ref()
            .ok_or_else(|| ClientError::NotRegistered(self.robot.as_str().to_string()))
    }

    /// Publishes a scan of `n` points taken at `stamp_ns`; `fill(i)` writes point `i` straight into the loaned
    /// shared-memory sample (no intermediate buffer). Returns the scan's seq.
    pub fn publish_scan(
        &mut self,
        stamp_ns: i64,
        n: usize,
        sensor_pose: &WirePose,
        fill: impl FnMut(usize) -> LidarPoint,
    ) -> Result<u64, ClientError> {
        self.scan_seq += 1;
        let header = ScanHeader {
            header: Header::new(self.robot, self.scan_seq, stamp_ns).with_token(self.session_token),
            sensor_pose: *sensor_pose,
        };
        self.publish_scan_with_header(header, n, fill)?;
        Ok(self.scan_seq)
    }

    /// Publishes a scan with a header exactly as given (tests send malformed ones this way).
    pub fn publish_scan_with_header(
        &mut self,
        header: ScanHeader,
        n: usize,
        fill: impl FnMut(usize) -> LidarPoint,
    ) -> Result<(), ClientError> {
        let ports = self.ports()?;
        let mut sample = ports
            .scan
            .loan_slice_uninit(n)
            .map_err(|e| ipc_err(format!("loaning a scan of {n} points"), e))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_fn(fill);
        sample.send().map_err(|e| ipc_err("sending a scan", e))?;
        self.notify(WAKE_SCAN)
    }

    /// Publishes `T_odom_base` at `stamp_ns`; returns the message's seq.
    pub fn publish_odometry(&mut self, stamp_ns: i64, pose: &WirePose) -> Result<u64, ClientError> {
        self.odom_seq += 1;
        let header =
            Header::new(self.robot, self.odom_seq, stamp_ns).with_token(self.session_token);
        let msg = Odometry::new(header, *pose);
        self.publish_odometry_msg(&msg)?;
        Ok(self.odom_seq)
    }

    /// Publishes an odometry message exactly as given (with twist or covariance, or malformed for tests).
    pub fn publish_odometry_msg(&mut self, msg: &Odometry) -> Result<(), ClientError> {
        let ports = self.ports()?;
        ports
            .odom
            .send_copy(*msg)
            .map_err(|e| ipc_err("sending odometry", e))?;
        self.notify(WAKE_ODOMETRY)
    }

    /// Every pose estimate received since the last call, oldest first.
    pub fn receive_poses(&mut self) -> Result<Vec<PoseEstimate>, ClientError> {
        let ports = self.ports()?;
        let mut out = Vec::new();
        loop {
            match ports.pose.receive() {
                Ok(Some(s)) => out.push(*s.payload()),
                Ok(None) => break,
                Err(e) => return Err(ipc_err("receiving poses", e)),
            }
        }
        if !out.is_empty() {
            self.last_pose_at = Instant::now();
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_robot_id_is_refused_before_any_ipc() {
        assert!(matches!(
            Client::connect("no/slashes"),
            Err(ClientError::RobotId(RobotIdError::BadByte(2)))
        ));
        assert!(matches!(
            Client::connect(""),
            Err(ClientError::RobotId(RobotIdError::Empty))
        ));
    }
}
