//! Client of the mcl-dlf localization daemon: over iceoryx2 shared memory on the daemon's host, or over zenoh
//! from another host (feature `zenoh`), behind the same API.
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
//! Over iceoryx2, every message is followed by a notification on the daemon's wake-up event (`mcl-dlf/wake`),
//! which is what the daemon's WaitSet waits on. Over zenoh ([`Client::connect_zenoh`]), the messages are their
//! bytes on the fleet's keys and control requests are queries. This crate knows the protocol only
//! (`mcl-dlf-proto`); it must not depend on the daemon's internals.

mod ipc;
#[cfg(feature = "zenoh")]
mod remote;

pub use ipc::ClientService;
#[cfg(feature = "zenoh")]
pub use remote::ZenohOptions;

use mcl_dlf_proto::{
    CodecError, ControlRequest, ControlResponse, ErrorCode, Header, IPC_ROOT_ENV, IpcRootError,
    LidarPoint, Odometry, PoseEstimate, RequestKind, RobotId, RobotIdError, RobotStatus,
    ScanHeader, WirePose,
};
use std::time::{Duration, Instant};
use thiserror::Error;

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
    /// A zenoh call failed.
    #[error("zenoh: {what}: {reason}")]
    Zenoh {
        /// What was being done.
        what: String,
        /// zenoh's error.
        reason: String,
    },
    /// A scan's points could not be encoded for the network.
    #[error("encoding a scan: {0}")]
    Encode(#[from] CodecError),
    /// This build of the client has no zenoh transport.
    #[error("this client was built without the zenoh feature")]
    NoZenoh,
}

/// A transport's open ports of `robot`, or [`ClientError::NotRegistered`].
fn opened<'p, P>(ports: &'p Option<P>, robot: &RobotId) -> Result<&'p P, ClientError> {
    ports
        .as_ref()
        .ok_or_else(|| ClientError::NotRegistered(robot.as_str().to_string()))
}

/// How the client reaches the daemon.
enum Transport {
    Ipc(Box<ipc::IpcTransport>),
    #[cfg(feature = "zenoh")]
    Zenoh(Box<remote::ZenohTransport>),
}

/// Calls the same method on whichever transport the client has.
macro_rules! on_transport {
    ($t:expr, $x:ident => $body:expr) => {
        match $t {
            Transport::Ipc($x) => $body,
            #[cfg(feature = "zenoh")]
            Transport::Zenoh($x) => $body,
        }
    };
}

/// A connection to the daemon for one robot.
pub struct Client {
    transport: Transport,
    robot: RobotId,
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
        Ok(Self::with(
            Transport::Ipc(Box::new(ipc::IpcTransport::connect(root)?)),
            robot,
        ))
    }

    /// Connects to the fleet over zenoh as `robot` (checks the id; does not register it): the daemon that owns
    /// the robot answers, whichever it is.
    #[cfg(feature = "zenoh")]
    pub fn connect_zenoh(robot: &str, options: &ZenohOptions) -> Result<Self, ClientError> {
        let robot = RobotId::new(robot)?;
        Ok(Self::with(
            Transport::Zenoh(Box::new(remote::ZenohTransport::connect(options)?)),
            robot,
        ))
    }

    fn with(transport: Transport, robot: RobotId) -> Self {
        Self {
            transport,
            robot,
            scan_seq: 0,
            odom_seq: 0,
            request_id: 0,
            session_token: 0,
            last_pose_at: Instant::now(),
            last_register_at: Instant::now(),
            timeout: Duration::from_secs(5),
        }
    }

    /// Whether this client speaks to the daemon over zenoh.
    pub fn is_remote(&self) -> bool {
        !matches!(self.transport, Transport::Ipc(_))
    }

    /// The robot this client speaks for.
    pub fn robot(&self) -> &RobotId {
        &self.robot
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
        let timeout = self.timeout;
        on_transport!(&self.transport, t => t.request(req, timeout))
    }

    /// Over zenoh: sends `bytes` as a control request exactly as given (a truncated one, one of another
    /// version) and returns the first answer's bytes.
    #[cfg(feature = "zenoh")]
    pub fn request_bytes(&mut self, bytes: Vec<u8>) -> Result<Vec<u8>, ClientError> {
        match &self.transport {
            Transport::Zenoh(t) => t.request_bytes(bytes, self.timeout),
            Transport::Ipc(_) => Err(ClientError::NoZenoh),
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
        on_transport!(&mut self.transport, t => t.close_ports());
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
        let robot = self.robot;
        on_transport!(&mut self.transport, t => t.open_ports(&robot))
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

    /// Publishes a scan with a header exactly as given (tests send malformed ones this way). Over iceoryx2 the
    /// points are written straight into the loaned shared-memory sample; over zenoh they are encoded as the
    /// [`ZenohOptions`] say.
    pub fn publish_scan_with_header(
        &mut self,
        header: ScanHeader,
        n: usize,
        fill: impl FnMut(usize) -> LidarPoint,
    ) -> Result<(), ClientError> {
        let robot = self.robot;
        on_transport!(&self.transport, t => t.publish_scan(&robot, header, n, fill))
    }

    /// Over zenoh: publishes `bytes` on the robot's scan key exactly as given (a cut-off or garbled scan).
    #[cfg(feature = "zenoh")]
    pub fn publish_scan_bytes(&mut self, bytes: Vec<u8>) -> Result<(), ClientError> {
        match &self.transport {
            Transport::Zenoh(t) => t.publish_scan_bytes(&self.robot, bytes),
            Transport::Ipc(_) => Err(ClientError::NoZenoh),
        }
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
        let robot = self.robot;
        on_transport!(&self.transport, t => t.publish_odometry(&robot, msg))
    }

    /// Every pose estimate received since the last call, oldest first.
    pub fn receive_poses(&mut self) -> Result<Vec<PoseEstimate>, ClientError> {
        let mut out = Vec::new();
        let robot = self.robot;
        on_transport!(&self.transport, t => t.receive_poses(&robot, &mut out))?;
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
