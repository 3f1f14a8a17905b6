//! The mcl-dlf wire protocol: the `#[repr(C)]` messages the daemon and its clients exchange over iceoryx2 shared
//! memory, the service names they meet on, and the protocol version.
//!
//! Every message type derives [`ZeroCopySend`] with an explicit, versioned `type_name`, so a C, C++ or Python
//! peer that declares the same layout under the same name talks to the daemon (iceoryx2 matches services by name,
//! pattern and payload type name). The layouts are mirrored by `proto/include/mcl_dlf.h` and
//! `clients/python/mcl_dlf/proto.py`; `tests/proto_layout.rs` checks all three agree field by field.
//!
//! Conventions (REP-103/105): metres, radians, nanosecond stamps, quaternions (x, y, z, w), covariance row-major
//! 6×6 over (x, y, z, roll, pitch, yaw). Every enum travels as a plain `u32` so that any byte pattern is a valid
//! value and can be answered with [`ErrorCode`] rather than undefined behaviour.
//!
//! This crate depends on nothing of ours and must not: it holds data layouts and pure helpers only, no I/O.

use iceoryx2::prelude::ZeroCopySend;

pub mod fleet_keys;
mod frame;
mod ipc_root;
mod scan_codec;
pub use frame::{FrameError, Plain, from_bytes, split_message, to_bytes};
pub use ipc_root::{
    IPC_ROOT_ENV, IpcRootError, MAX_IPC_ROOT_LEN, ipc_config, normalized_root, shm_prefix,
};
pub use scan_codec::{
    CodecError, PointEncoding, SCAN_CODEC_HEADER_LEN, SCAN_CODEC_MAGIC, SCAN_CODEC_VERSION,
    decode_points, encode_points,
};

/// Version of this protocol; carried in every header and checked by the daemon.
pub const PROTOCOL_VERSION: u32 = 4;
/// Capacity of a [`RobotId`] in bytes (NUL-padded; at most `ROBOT_ID_LEN - 1` significant bytes).
pub const ROBOT_ID_LEN: usize = 32;
/// Capacity of the map id and weights id strings in a [`ControlResponse`].
pub const ID_STRING_LEN: usize = 64;
/// Robots listed in one status [`ControlResponse`].
pub const MAX_STATUS_ROBOTS: usize = 16;

/// Name of the control request-response service.
pub const CONTROL_SERVICE: &str = "mcl-dlf/control";
/// Name of the daemon's wake-up event service: every client notifies it after sending a scan, an odometry
/// message or a control request (iceoryx2 publish-subscribe has no built-in wake-up; the daemon's WaitSet waits on
/// this event).
pub const WAKE_EVENT_SERVICE: &str = "mcl-dlf/wake";
/// Event id a client sends on [`WAKE_EVENT_SERVICE`] after a control request.
pub const WAKE_CONTROL: usize = 1;
/// Event id a client sends on [`WAKE_EVENT_SERVICE`] after a scan.
pub const WAKE_SCAN: usize = 2;
/// Event id a client sends on [`WAKE_EVENT_SERVICE`] after an odometry message.
pub const WAKE_ODOMETRY: usize = 3;

/// One of a robot's three services.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Scans: `[LidarPoint]` slices with a [`ScanHeader`] user header (client → daemon).
    Scan,
    /// Odometry messages (client → daemon).
    Odom,
    /// Pose estimates (daemon → client).
    Pose,
}

impl Topic {
    /// The last path element of the service name.
    pub fn as_str(self) -> &'static str {
        match self {
            Topic::Scan => "scan",
            Topic::Odom => "odom",
            Topic::Pose => "pose",
        }
    }
}

/// Service name of a robot's topic: `mcl-dlf/robot/<id>/{scan,odom,pose}`.
pub fn robot_service_name(robot: &RobotId, topic: Topic) -> String {
    format!("mcl-dlf/robot/{}/{}", robot.as_str(), topic.as_str())
}

/// Why a robot id string is not acceptable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RobotIdError {
    /// The id is empty.
    Empty,
    /// The id is longer than `ROBOT_ID_LEN - 1` bytes.
    TooLong(usize),
    /// The id holds a byte outside `[A-Za-z0-9_-]` (at the given index).
    BadByte(usize),
    /// A NUL byte is followed by a non-NUL byte.
    NotNulPadded,
}

impl core::fmt::Display for RobotIdError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            RobotIdError::Empty => write!(f, "robot id is empty"),
            RobotIdError::TooLong(n) => {
                write!(
                    f,
                    "robot id has {n} bytes, at most {} allowed",
                    ROBOT_ID_LEN - 1
                )
            }
            RobotIdError::BadByte(i) => {
                write!(f, "robot id byte {i} is not one of [A-Za-z0-9_-]")
            }
            RobotIdError::NotNulPadded => write!(f, "robot id is not NUL-padded"),
        }
    }
}

impl std::error::Error for RobotIdError {}

/// A robot id: 1 to 31 bytes of `[A-Za-z0-9_-]`, NUL-padded to [`ROBOT_ID_LEN`] bytes.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::RobotId::v1")]
pub struct RobotId {
    /// The NUL-padded bytes.
    pub bytes: [u8; ROBOT_ID_LEN],
}

impl RobotId {
    /// Checks and packs an id string.
    pub fn new(id: &str) -> Result<Self, RobotIdError> {
        let b = id.as_bytes();
        if b.is_empty() {
            return Err(RobotIdError::Empty);
        }
        if b.len() >= ROBOT_ID_LEN {
            return Err(RobotIdError::TooLong(b.len()));
        }
        if let Some(i) = b.iter().position(|c| !is_id_byte(*c)) {
            return Err(RobotIdError::BadByte(i));
        }
        let mut bytes = [0u8; ROBOT_ID_LEN];
        bytes[..b.len()].copy_from_slice(b);
        Ok(Self { bytes })
    }

    /// Checks bytes received from a peer (any bytes may arrive).
    pub fn validate(&self) -> Result<(), RobotIdError> {
        let len = self
            .bytes
            .iter()
            .position(|&c| c == 0)
            .unwrap_or(ROBOT_ID_LEN);
        if len == 0 {
            return Err(RobotIdError::Empty);
        }
        if len == ROBOT_ID_LEN {
            return Err(RobotIdError::TooLong(len));
        }
        if let Some(i) = self.bytes[..len].iter().position(|c| !is_id_byte(*c)) {
            return Err(RobotIdError::BadByte(i));
        }
        if self.bytes[len..].iter().any(|&c| c != 0) {
            return Err(RobotIdError::NotNulPadded);
        }
        Ok(())
    }

    /// The id as text; an invalid id gives the longest valid prefix (use [`RobotId::validate`] first).
    pub fn as_str(&self) -> &str {
        let len = self
            .bytes
            .iter()
            .position(|&c| c == 0 || !is_id_byte(c))
            .unwrap_or(ROBOT_ID_LEN);
        // Only ASCII bytes are in the prefix, so this cannot fail; fall back to "" defensively.
        core::str::from_utf8(&self.bytes[..len]).unwrap_or("")
    }
}

impl core::fmt::Debug for RobotId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "RobotId({:?})", self.as_str())
    }
}

fn is_id_byte(c: u8) -> bool {
    c.is_ascii_alphanumeric() || c == b'_' || c == b'-'
}

/// A 6-DoF pose on the wire: position (m) and unit quaternion (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::WirePose::v1")]
pub struct WirePose {
    /// x, y, z in metres.
    pub position: [f64; 3],
    /// Quaternion x, y, z, w.
    pub orientation: [f64; 4],
}

impl WirePose {
    /// The identity pose.
    pub const IDENTITY: WirePose = WirePose {
        position: [0.0; 3],
        orientation: [0.0, 0.0, 0.0, 1.0],
    };

    /// All seven numbers are finite and the quaternion has a usable norm (0.5 < |q| < 2; it is normalised on use).
    pub fn is_valid(&self) -> bool {
        let finite = self
            .position
            .iter()
            .chain(self.orientation.iter())
            .all(|v| v.is_finite());
        let n2: f64 = self.orientation.iter().map(|v| v * v).sum();
        finite && n2 > 0.25 && n2 < 4.0
    }
}

impl Default for WirePose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// One LiDAR point in the sensor frame (REP-103), metres; `intensity` as the driver reports it.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::LidarPoint::v1")]
pub struct LidarPoint {
    /// Forward, metres.
    pub x: f32,
    /// Left, metres.
    pub y: f32,
    /// Up, metres.
    pub z: f32,
    /// Return intensity.
    pub intensity: f32,
}

/// The header every client message starts with.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::Header::v2")]
pub struct Header {
    /// Must equal [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// Reserved, must be zero.
    pub reserved: u32,
    /// The robot that sends it (must match the service it is sent on).
    pub robot_id: RobotId,
    /// Strictly increasing per robot and service; a repeat is answered with [`ErrorCode::DuplicateSeq`].
    pub seq: u64,
    /// Acquisition time, nanoseconds; must not go backwards.
    pub stamp_ns: i64,
    /// The session token that registering the robot returned ([`ControlResponse::session_token`]); a message
    /// with another token is refused with [`ErrorCode::WrongSessionToken`].
    pub session_token: u64,
}

impl Header {
    /// A header of the current protocol version (with no session token: set `session_token` before sending).
    pub fn new(robot_id: RobotId, seq: u64, stamp_ns: i64) -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            reserved: 0,
            robot_id,
            seq,
            stamp_ns,
            session_token: 0,
        }
    }

    /// The same header carrying `token`.
    pub fn with_token(self, token: u64) -> Self {
        Self {
            session_token: token,
            ..self
        }
    }
}

/// The user header of a scan sample (the payload is the `[LidarPoint]` slice).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::ScanHeader::v2")]
pub struct ScanHeader {
    /// Common header; `stamp_ns` is the scan's acquisition time.
    pub header: Header,
    /// Pose of the sensor in `base_link`.
    pub sensor_pose: WirePose,
}

impl Default for ScanHeader {
    fn default() -> Self {
        Self {
            header: Header::new(
                RobotId {
                    bytes: [0; ROBOT_ID_LEN],
                },
                0,
                0,
            ),
            sensor_pose: WirePose::IDENTITY,
        }
    }
}

/// [`Odometry::flags`] bit: `twist` holds a value.
pub const ODOM_HAS_TWIST: u32 = 1;
/// [`Odometry::flags`] bit: `covariance` holds a value.
pub const ODOM_HAS_COVARIANCE: u32 = 2;

/// An odometry message: `T_odom_base` at `header.stamp_ns` (nav_msgs/Odometry without frame names).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::Odometry::v2")]
pub struct Odometry {
    /// Common header.
    pub header: Header,
    /// [`ODOM_HAS_TWIST`] | [`ODOM_HAS_COVARIANCE`]; other bits must be zero.
    pub flags: u32,
    /// Reserved, must be zero.
    pub reserved: u32,
    /// Pose of `base_link` in `odom`.
    pub pose: WirePose,
    /// Body twist (vx, vy, vz, wx, wy, wz), m/s and rad/s, when flagged.
    pub twist: [f64; 6],
    /// Pose covariance, row-major 6×6 over (x, y, z, roll, pitch, yaw), when flagged.
    pub covariance: [f64; 36],
}

impl Odometry {
    /// An odometry message without twist or covariance.
    pub fn new(header: Header, pose: WirePose) -> Self {
        Self {
            header,
            flags: 0,
            reserved: 0,
            pose,
            twist: [0.0; 6],
            covariance: [0.0; 36],
        }
    }
}

/// Localization status of a robot, as carried in `u32` fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum WireStatus {
    /// No update has run yet (or after a reset).
    Initializing = 1,
    /// Updates run, the estimate has not converged.
    Converging = 2,
    /// Converged and tracked.
    Tracking = 3,
    /// A tracked estimate diverged; global re-initialisation follows.
    Lost = 4,
    /// Tracked, but the map does not confirm the estimate at this update (no accepted registration, no
    /// place-recognition match near it): off the map, or a scene changed beyond recognition. The pose is
    /// carried by odometry and the particles; `Lost` follows if this lasts.
    Unconfirmed = 5,
}

impl WireStatus {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            1 => Self::Initializing,
            2 => Self::Converging,
            3 => Self::Tracking,
            4 => Self::Lost,
            5 => Self::Unconfirmed,
            _ => return None,
        })
    }

    /// Lower-case name (`initializing`, ...).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Initializing => "initializing",
            Self::Converging => "converging",
            Self::Tracking => "tracking",
            Self::Lost => "lost",
            Self::Unconfirmed => "unconfirmed",
        }
    }
}

/// What a [`PoseEstimate`] is based on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum PoseSource {
    /// An odometry message composed with the latest map → odom correction.
    Odometry = 1,
    /// A coarse (particle filter) fix.
    Coarse = 2,
    /// A fix refined by scan registration.
    Fine = 3,
    /// The answer to a rejected input: `error` says why, the pose is the latest fused pose.
    Rejection = 4,
    /// A scan between two updates registered against the local map around the tracked pose (scan tracking).
    Tracked = 5,
}

impl PoseSource {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            1 => Self::Odometry,
            2 => Self::Coarse,
            3 => Self::Fine,
            4 => Self::Rejection,
            5 => Self::Tracked,
            _ => return None,
        })
    }
}

/// Error codes of the protocol (in `u32` fields: [`PoseEstimate::error`], [`ControlResponse::error`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ErrorCode {
    /// No error.
    Ok = 0,
    /// `protocol_version` differs from [`PROTOCOL_VERSION`].
    ProtocolVersionMismatch = 1,
    /// The robot is not registered.
    UnknownRobot = 2,
    /// The robot id bytes are not a valid id.
    InvalidRobotId = 3,
    /// The control request kind is unknown.
    UnknownRequest = 4,
    /// Register: the robot is already registered.
    RobotExists = 5,
    /// Register: the daemon serves its maximum number of robots.
    TooManyRobots = 6,
    /// A scan without points.
    EmptyScan = 7,
    /// A scan with more points than the daemon's `max_points`.
    TooManyPoints = 8,
    /// A scan holding a NaN or infinite coordinate (or one beyond 100 km, which the sensor transform would turn
    /// infinite).
    NonFinitePoint = 9,
    /// A pose (odometry, sensor pose or hint) with non-finite values or a degenerate quaternion (or a sensor
    /// mounted more than 100 m from `base_link`).
    InvalidPose = 10,
    /// The stamp is before the previous message's stamp on the same service.
    TimestampBackwards = 11,
    /// The seq is not greater than the previous message's seq on the same service.
    DuplicateSeq = 12,
    /// Odometry moved implausibly fast; the increment was not applied.
    OdometryJump = 13,
    /// The header's robot id differs from the robot whose service carried it.
    RobotMismatch = 14,
    /// Reserved fields or unknown flag bits are set.
    MalformedMessage = 15,
    /// A numeric argument is out of range (e.g. a negative sigma).
    InvalidArgument = 16,
    /// The daemon failed internally (its log says why).
    Internal = 17,
    /// A message or control request for a robot carried a session token that is not the robot's current one.
    WrongSessionToken = 18,
    /// Register: the robot is registered and another client's session holds it (its lease has not run out).
    SessionHeld = 19,
    /// A scan was dropped unprocessed: the robot's scan queue (`ipc.scan_queue_depth`) was full when a newer scan
    /// arrived, so the oldest waiting scan gave way (the answer carries the dropped scan's seq and stamp).
    ScanDropped = 20,
    /// The daemon's memory bound is reached: a scan that would push the queued scans past `ipc.max_queued_mib`,
    /// or a register while the resident memory is over `ipc.max_resident_mib`.
    MemoryLimit = 21,
}

impl ErrorCode {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        use ErrorCode::*;
        const ALL: [ErrorCode; 22] = [
            Ok,
            ProtocolVersionMismatch,
            UnknownRobot,
            InvalidRobotId,
            UnknownRequest,
            RobotExists,
            TooManyRobots,
            EmptyScan,
            TooManyPoints,
            NonFinitePoint,
            InvalidPose,
            TimestampBackwards,
            DuplicateSeq,
            OdometryJump,
            RobotMismatch,
            MalformedMessage,
            InvalidArgument,
            Internal,
            WrongSessionToken,
            SessionHeld,
            ScanDropped,
            MemoryLimit,
        ];
        ALL.get(v as usize).copied()
    }

    /// Snake-case name for logs and reports.
    pub fn as_str(self) -> &'static str {
        use ErrorCode::*;
        match self {
            Ok => "ok",
            ProtocolVersionMismatch => "protocol_version_mismatch",
            UnknownRobot => "unknown_robot",
            InvalidRobotId => "invalid_robot_id",
            UnknownRequest => "unknown_request",
            RobotExists => "robot_exists",
            TooManyRobots => "too_many_robots",
            EmptyScan => "empty_scan",
            TooManyPoints => "too_many_points",
            NonFinitePoint => "non_finite_point",
            InvalidPose => "invalid_pose",
            TimestampBackwards => "timestamp_backwards",
            DuplicateSeq => "duplicate_seq",
            OdometryJump => "odometry_jump",
            RobotMismatch => "robot_mismatch",
            MalformedMessage => "malformed_message",
            InvalidArgument => "invalid_argument",
            Internal => "internal",
            WrongSessionToken => "wrong_session_token",
            SessionHeld => "session_held",
            ScanDropped => "scan_dropped",
            MemoryLimit => "memory_limit",
        }
    }
}

/// Quality figures of an estimate.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::Quality::v2")]
pub struct WireQuality {
    /// Spread of the dominant particle cluster, metres.
    pub particle_spread_m: f64,
    /// Spread of all particles, metres.
    pub global_spread_m: f64,
    /// Share of the particle weight in the dominant cluster.
    pub cluster_weight: f64,
    /// Effective sample size after the last update.
    pub n_eff: f64,
    /// Registration fitness of the fix's fine stage (share of source points with a correspondence), also when
    /// the fine result was rejected; 0 when no fine stage ran (`fine_result` is then `NotRun`).
    pub fitness: f64,
    /// Registration inlier RMSE of the fine stage, metres; 0 when no fine stage ran.
    pub inlier_rmse_m: f64,
    /// Inliers of the fine stage's last step; 0 when no fine stage ran.
    pub inliers: u32,
    /// Index of the map node nearest to the estimate.
    pub nearest_node: u32,
    /// The registration that produced the fine figures: a [`WireFineMethod`] value.
    pub fine_method: u32,
    /// Whether the fine pose replaced the coarse one: a [`WireFineResult`] value.
    pub fine_result: u32,
}

/// The registration variant behind a fix's fine figures, as carried in [`WireQuality::fine_method`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum WireFineMethod {
    /// No fine stage ran for this fix.
    None = 0,
    /// Point-to-plane ICP from the coarse guess.
    Icp = 1,
    /// FPFH features, matching and RANSAC.
    Fpfh = 2,
    /// `Fpfh`, then ICP.
    FpfhIcp = 3,
    /// Deep local features, matching and RANSAC.
    Dlf = 4,
    /// `Dlf`, then ICP.
    DlfIcp = 5,
}

impl WireFineMethod {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            0 => Self::None,
            1 => Self::Icp,
            2 => Self::Fpfh,
            3 => Self::FpfhIcp,
            4 => Self::Dlf,
            5 => Self::DlfIcp,
            _ => return None,
        })
    }

    /// The config / CLI name (`none`, `icp`, `fpfh`, `fpfh+icp`, `dlf`, `dlf+icp`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Icp => "icp",
            Self::Fpfh => "fpfh",
            Self::FpfhIcp => "fpfh+icp",
            Self::Dlf => "dlf",
            Self::DlfIcp => "dlf+icp",
        }
    }
}

/// What became of a fix's fine registration, as carried in [`WireQuality::fine_result`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum WireFineResult {
    /// No fine stage ran; the fine figures are 0.
    NotRun = 0,
    /// Accepted: the pose is the fine pose and the covariance the registration's.
    Accepted = 1,
    /// Ran and was rejected (low fitness, too few inliers, too far from the coarse pose, failed): the pose is
    /// the coarse one; the figures say how far it got.
    Rejected = 2,
}

impl WireFineResult {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            0 => Self::NotRun,
            1 => Self::Accepted,
            2 => Self::Rejected,
            _ => return None,
        })
    }
}

/// A pose estimate of one robot, published on `mcl-dlf/robot/<id>/pose`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::PoseEstimate::v2")]
pub struct PoseEstimate {
    /// Equals [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// A [`WireStatus`] value.
    pub status: u32,
    /// A [`PoseSource`] value.
    pub source: u32,
    /// An [`ErrorCode`] value: non-zero when this answers a rejected input.
    pub error: u32,
    /// The robot.
    pub robot_id: RobotId,
    /// Counter of estimates published for this robot.
    pub seq: u64,
    /// The seq of the input this answers (odometry or scan; 0 if none).
    pub input_seq: u64,
    /// Stamp the pose is valid at (the odometry or scan stamp), nanoseconds.
    pub stamp_ns: i64,
    /// Stamp of the scan whose fix the map → odom correction comes from (0 before the first fix).
    pub fix_stamp_ns: i64,
    /// Pose of `base_link` in `map`.
    pub pose: WirePose,
    /// Row-major 6×6 over (x, y, z, roll, pitch, yaw).
    pub covariance: [f64; 36],
    /// Quality figures of the latest fix.
    pub quality: WireQuality,
}

/// Control request kinds (the `kind` field of [`ControlRequest`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum RequestKind {
    /// Register a robot: creates its services (idempotent opening on the client side).
    Register = 1,
    /// Unregister a robot: its services close.
    Unregister = 2,
    /// Reset a robot to global localization (kidnapped robot).
    ResetGlobal = 3,
    /// Give a robot an initial-pose hint (`pose`, `sigma_xy`, `sigma_yaw`).
    SetPoseHint = 4,
    /// Report status (all robots when `robot_id` is empty, else that robot).
    Status = 5,
}

impl RequestKind {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            1 => Self::Register,
            2 => Self::Unregister,
            3 => Self::ResetGlobal,
            4 => Self::SetPoseHint,
            5 => Self::Status,
            _ => return None,
        })
    }
}

/// A control request (request-response service [`CONTROL_SERVICE`]).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::ControlRequest::v2")]
pub struct ControlRequest {
    /// Must equal [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// A [`RequestKind`] value.
    pub kind: u32,
    /// The robot (all-zero for a daemon-wide status request).
    pub robot_id: RobotId,
    /// Chosen by the client, echoed in the response.
    pub request_id: u64,
    /// SetPoseHint: the pose of `base_link` in `map`.
    pub pose: WirePose,
    /// SetPoseHint: position standard deviation, metres (> 0).
    pub sigma_xy: f64,
    /// SetPoseHint: yaw standard deviation, radians (> 0).
    pub sigma_yaw: f64,
    /// The robot's session token: required by Unregister, ResetGlobal and SetPoseHint; a Register that carries
    /// the current one resumes that session (0: none).
    pub session_token: u64,
}

impl ControlRequest {
    /// A request of the current protocol version with an identity pose and zero sigmas.
    pub fn new(kind: RequestKind, robot_id: RobotId, request_id: u64) -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            kind: kind as u32,
            robot_id,
            request_id,
            pose: WirePose::IDENTITY,
            sigma_xy: 0.0,
            sigma_yaw: 0.0,
            session_token: 0,
        }
    }
}

/// Per-robot figures in a status response.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::RobotStatus::v2")]
pub struct RobotStatus {
    /// The robot.
    pub robot_id: RobotId,
    /// A [`WireStatus`] value.
    pub status: u32,
    /// The [`ErrorCode`] of the latest rejected input (0 if none).
    pub last_error: u32,
    /// Localizer updates run.
    pub updates: u64,
    /// Scans received (accepted or not).
    pub scans_received: u64,
    /// Scans replaced by a newer one before the worker took them (latest wins).
    pub scans_dropped: u64,
    /// Scans rejected as bad input.
    pub scans_rejected: u64,
    /// Odometry messages received.
    pub odometry_received: u64,
    /// Odometry messages rejected as bad input.
    pub odometry_rejected: u64,
    /// Pose estimates published.
    pub poses_published: u64,
    /// Stamp of the latest fix (0 if none).
    pub last_fix_stamp_ns: i64,
    /// Latest fused pose in `map`.
    pub pose: WirePose,
    /// Scans the worker has taken up (updated, or skipped as not due or unusable); with `scans_dropped` and
    /// `scans_rejected` it accounts for every scan received, so a client can pace itself to the daemon.
    pub scans_processed: u64,
}

/// A control response: the outcome of one [`ControlRequest`], with daemon status.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("mcl_dlf::ControlResponse::v3")]
pub struct ControlResponse {
    /// Equals [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// The request's kind, echoed.
    pub kind: u32,
    /// An [`ErrorCode`] value.
    pub error: u32,
    /// Valid entries in `robots`.
    pub robot_count: u32,
    /// The request's id, echoed.
    pub request_id: u64,
    /// Robots registered in total (may exceed `robot_count`).
    pub robots_total: u64,
    /// Control requests answered since start.
    pub requests_served: u64,
    /// Inputs rejected since start, all robots.
    pub inputs_rejected: u64,
    /// Register: the session token of the robot, for every later message and request (0 when the register was
    /// refused, and in every other response).
    pub session_token: u64,
    /// NUL-padded id of the loaded map.
    pub map_id: [u8; ID_STRING_LEN],
    /// NUL-padded id of the loaded weights / descriptor.
    pub weights_id: [u8; ID_STRING_LEN],
    /// Per-robot figures.
    pub robots: [RobotStatus; MAX_STATUS_ROBOTS],
}

impl ControlResponse {
    /// An empty response echoing a request.
    pub fn answering(request_kind: u32, request_id: u64, error: ErrorCode) -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            kind: request_kind,
            error: error as u32,
            robot_count: 0,
            request_id,
            robots_total: 0,
            requests_served: 0,
            inputs_rejected: 0,
            session_token: 0,
            map_id: [0; ID_STRING_LEN],
            weights_id: [0; ID_STRING_LEN],
            robots: [RobotStatus::EMPTY; MAX_STATUS_ROBOTS],
        }
    }

    /// The map id as text.
    pub fn map_id_str(&self) -> String {
        id_string(&self.map_id)
    }

    /// The weights id as text.
    pub fn weights_id_str(&self) -> String {
        id_string(&self.weights_id)
    }

    /// The valid robot entries.
    pub fn robot_entries(&self) -> &[RobotStatus] {
        &self.robots[..(self.robot_count as usize).min(MAX_STATUS_ROBOTS)]
    }
}

impl RobotStatus {
    /// An all-zero entry.
    pub const EMPTY: RobotStatus = RobotStatus {
        robot_id: RobotId {
            bytes: [0; ROBOT_ID_LEN],
        },
        status: 0,
        last_error: 0,
        updates: 0,
        scans_received: 0,
        scans_dropped: 0,
        scans_rejected: 0,
        odometry_received: 0,
        odometry_rejected: 0,
        poses_published: 0,
        last_fix_stamp_ns: 0,
        pose: WirePose::IDENTITY,
        scans_processed: 0,
    };
}

/// Packs text into a NUL-padded id field, cutting it at a character boundary to fit (the last byte stays NUL).
pub fn pack_id_string(text: &str) -> [u8; ID_STRING_LEN] {
    let mut out = [0u8; ID_STRING_LEN];
    let mut end = text.len().min(ID_STRING_LEN - 1);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

fn id_string(bytes: &[u8]) -> String {
    let len = bytes.iter().position(|&c| c == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..len]).into_owned()
}

/// Layout of one wire type: its name, size, alignment and `(field, offset)` list, for the cross-language checks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeLayout {
    /// The Rust (and C, and Python) type name.
    pub name: &'static str,
    /// `size_of`.
    pub size: usize,
    /// `align_of`.
    pub align: usize,
    /// Top-level fields in declaration order with their byte offsets.
    pub fields: Vec<(&'static str, usize)>,
    /// The size of each field of `fields`, in the same order.
    pub field_sizes: Vec<usize>,
}

/// The size of the field that `_field` projects to (the layout macro's way to size a field without a value).
fn field_size<T, F>(_field: fn(&T) -> &F) -> usize {
    core::mem::size_of::<F>()
}

macro_rules! layout {
    ($t:ident { $($f:ident),* $(,)? }) => {
        TypeLayout {
            name: stringify!($t),
            size: core::mem::size_of::<$t>(),
            align: core::mem::align_of::<$t>(),
            fields: vec![$((stringify!($f), core::mem::offset_of!($t, $f))),*],
            field_sizes: vec![$(field_size(|t: &$t| &t.$f)),*],
        }
    };
}

/// The layouts of every wire type (computed with `size_of` / `offset_of!`).
pub fn layouts() -> Vec<TypeLayout> {
    vec![
        layout!(RobotId { bytes }),
        layout!(WirePose {
            position,
            orientation
        }),
        layout!(LidarPoint { x, y, z, intensity }),
        layout!(Header {
            protocol_version,
            reserved,
            robot_id,
            seq,
            stamp_ns,
            session_token
        }),
        layout!(ScanHeader {
            header,
            sensor_pose
        }),
        layout!(Odometry {
            header,
            flags,
            reserved,
            pose,
            twist,
            covariance
        }),
        layout!(WireQuality {
            particle_spread_m,
            global_spread_m,
            cluster_weight,
            n_eff,
            fitness,
            inlier_rmse_m,
            inliers,
            nearest_node,
            fine_method,
            fine_result
        }),
        layout!(PoseEstimate {
            protocol_version,
            status,
            source,
            error,
            robot_id,
            seq,
            input_seq,
            stamp_ns,
            fix_stamp_ns,
            pose,
            covariance,
            quality
        }),
        layout!(ControlRequest {
            protocol_version,
            kind,
            robot_id,
            request_id,
            pose,
            sigma_xy,
            sigma_yaw,
            session_token
        }),
        layout!(RobotStatus {
            robot_id,
            status,
            last_error,
            updates,
            scans_received,
            scans_dropped,
            scans_rejected,
            odometry_received,
            odometry_rejected,
            poses_published,
            last_fix_stamp_ns,
            pose,
            scans_processed
        }),
        layout!(ControlResponse {
            protocol_version,
            kind,
            error,
            robot_count,
            request_id,
            robots_total,
            requests_served,
            inputs_rejected,
            session_token,
            map_id,
            weights_id,
            robots
        }),
    ]
}

/// The iceoryx2 type names of the message types, which a peer in another language must declare identically.
pub fn type_names() -> Vec<(&'static str, &'static str)> {
    // SAFETY: `type_name` only returns the literal given to the derive.
    unsafe {
        vec![
            ("LidarPoint", LidarPoint::type_name()),
            ("ScanHeader", ScanHeader::type_name()),
            ("Odometry", Odometry::type_name()),
            ("PoseEstimate", PoseEstimate::type_name()),
            ("ControlRequest", ControlRequest::type_name()),
            ("ControlResponse", ControlResponse::type_name()),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_ids_are_checked() {
        assert_eq!(RobotId::new("r1").unwrap().as_str(), "r1");
        assert_eq!(RobotId::new(""), Err(RobotIdError::Empty));
        assert_eq!(RobotId::new("a/b"), Err(RobotIdError::BadByte(1)));
        assert!(matches!(
            RobotId::new(&"x".repeat(32)),
            Err(RobotIdError::TooLong(32))
        ));
        let mut garbage = RobotId::new("ok").unwrap();
        garbage.bytes[5] = b'z';
        assert_eq!(garbage.validate(), Err(RobotIdError::NotNulPadded));
        garbage.bytes = [0xff; ROBOT_ID_LEN];
        assert_eq!(garbage.validate(), Err(RobotIdError::TooLong(ROBOT_ID_LEN)));
        garbage.bytes[3] = 0;
        assert_eq!(garbage.validate(), Err(RobotIdError::BadByte(0)));
        assert_eq!(garbage.as_str(), "");
    }

    #[test]
    fn service_names_follow_the_design() {
        let r = RobotId::new("robot_7").unwrap();
        assert_eq!(
            robot_service_name(&r, Topic::Scan),
            "mcl-dlf/robot/robot_7/scan"
        );
        assert_eq!(
            robot_service_name(&r, Topic::Odom),
            "mcl-dlf/robot/robot_7/odom"
        );
        assert_eq!(
            robot_service_name(&r, Topic::Pose),
            "mcl-dlf/robot/robot_7/pose"
        );
    }

    #[test]
    fn enums_round_trip_and_reject_unknown_values() {
        for v in 0..22 {
            assert_eq!(ErrorCode::from_u32(v).map(|e| e as u32), Some(v));
        }
        assert_eq!(ErrorCode::from_u32(22), None);
        assert_eq!(
            ErrorCode::from_u32(21).map(ErrorCode::as_str),
            Some("memory_limit")
        );
        assert_eq!(
            ErrorCode::from_u32(19).map(ErrorCode::as_str),
            Some("session_held")
        );
        assert_eq!(WireStatus::from_u32(0), None);
        assert_eq!(WireStatus::from_u32(3), Some(WireStatus::Tracking));
        assert_eq!(RequestKind::from_u32(0xdead_beef), None);
        assert_eq!(PoseSource::from_u32(4), Some(PoseSource::Rejection));
        for v in 0..6 {
            assert_eq!(WireFineMethod::from_u32(v).map(|m| m as u32), Some(v));
        }
        assert_eq!(WireFineMethod::from_u32(6), None);
        assert_eq!(WireFineResult::from_u32(2), Some(WireFineResult::Rejected));
        assert_eq!(WireFineResult::from_u32(3), None);
    }

    #[test]
    fn layouts_have_no_hidden_padding() {
        // Every field is 4- or 8-byte aligned by construction; check the fixed sizes the C header states.
        let by_name = |n: &str| layouts().into_iter().find(|l| l.name == n).unwrap();
        assert_eq!(by_name("LidarPoint").size, 16);
        assert_eq!(by_name("Header").size, 64);
        assert_eq!(by_name("WirePose").size, 56);
        assert_eq!(by_name("ScanHeader").size, 120);
        assert_eq!(by_name("Odometry").size, 64 + 8 + 56 + 48 + 288);
        assert_eq!(by_name("WireQuality").size, 64);
        assert_eq!(by_name("PoseEstimate").size, 16 + 32 + 32 + 56 + 288 + 64);
        for l in layouts() {
            let last = l.fields.last().unwrap().1;
            assert!(last < l.size, "{}", l.name);
            assert_eq!(l.size % l.align, 0);
        }
    }

    #[test]
    fn pose_validity_and_id_strings() {
        assert!(WirePose::IDENTITY.is_valid());
        let mut p = WirePose::IDENTITY;
        p.position[1] = f64::NAN;
        assert!(!p.is_valid());
        p = WirePose::IDENTITY;
        p.orientation = [0.0; 4];
        assert!(!p.is_valid());
        let id = pack_id_string(&"é".repeat(40));
        assert_eq!(id[ID_STRING_LEN - 1], 0);
        assert!(String::from_utf8(id.iter().copied().take_while(|&c| c != 0).collect()).is_ok());
        let mut r = ControlResponse::answering(5, 9, ErrorCode::Ok);
        r.map_id = pack_id_string("map-1");
        assert_eq!(r.map_id_str(), "map-1");
        assert!(r.robot_entries().is_empty());
    }
}
