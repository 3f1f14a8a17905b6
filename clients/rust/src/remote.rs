//! The zenoh transport (feature `zenoh`): a robot on another host than the daemon's. The same versioned
//! messages go out as their `repr(C)` bytes (`mcl_dlf_proto::to_bytes`), the scans' points in the encoding the
//! client chooses (`mcl_dlf_proto::scan_codec`), on the fleet's keys (`mcl_dlf_proto::fleet_keys`). Control
//! requests are zenoh queries answered by the daemon that owns the robot, whichever it is at the time: after a
//! daemon of the fleet dies, another one takes the robot over and answers, with no change here.

use crate::ClientError;
use mcl_dlf_proto::fleet_keys::{RemoteTopic, control_key, robot_key};
use mcl_dlf_proto::{
    ControlRequest, ControlResponse, LidarPoint, Odometry, PointEncoding, PoseEstimate, RobotId,
    ScanHeader, encode_points, from_bytes, to_bytes,
};
use std::time::Duration;
use zenoh::Wait;
use zenoh::handlers::{FifoChannelHandler, RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, QueryTarget, Reply};
use zenoh::sample::Sample;

/// Slots of the pose subscriber (the oldest give way when the client reads too rarely).
const POSE_SLOTS: usize = 1024;

/// How a client reaches the fleet over zenoh, and how it sends its scans.
#[derive(Debug, Clone, PartialEq)]
pub struct ZenohOptions {
    /// Endpoints to connect to, e.g. `tcp/10.0.0.1:7447` (a zenoh router, or a daemon that listens).
    pub connect: Vec<String>,
    /// The fleet's key prefix (the daemons' `[zenoh] prefix`).
    pub prefix: String,
    /// How the points of a scan are written.
    pub encoding: PointEncoding,
    /// LZ4-compress the points.
    pub lz4: bool,
}

impl Default for ZenohOptions {
    fn default() -> Self {
        Self {
            connect: Vec::new(),
            prefix: "mcl-dlf".into(),
            encoding: PointEncoding::Quantized { step_m: 0.005 },
            lz4: true,
        }
    }
}

fn zenoh_err(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> ClientError {
    let what = what.into();
    move |e| ClientError::Zenoh {
        what,
        reason: e.to_string(),
    }
}

struct RobotPorts {
    scan: Publisher<'static>,
    odom: Publisher<'static>,
    pose: Subscriber<RingChannelHandler<Sample>>,
}

/// The zenoh session in client mode, and the robot's publishers and pose subscriber once opened.
pub(crate) struct ZenohTransport {
    session: zenoh::Session,
    options: ZenohOptions,
    ports: Option<RobotPorts>,
}

impl ZenohTransport {
    /// Opens a client session to `options.connect`.
    pub(crate) fn connect(options: &ZenohOptions) -> Result<Self, ClientError> {
        let mut config = zenoh::Config::default();
        let endpoints = format!(
            "[{}]",
            options
                .connect
                .iter()
                .map(|e| format!("{e:?}"))
                .collect::<Vec<_>>()
                .join(",")
        );
        let mode = if options.connect.is_empty() {
            "peer"
        } else {
            "client"
        };
        for (key, value) in [
            ("mode", format!("\"{mode}\"")),
            ("connect/endpoints", endpoints),
            (
                "scouting/multicast/enabled",
                options.connect.is_empty().to_string(),
            ),
        ] {
            config
                .insert_json5(key, &value)
                .map_err(zenoh_err(format!("config {key} = {value}")))?;
        }
        let session = zenoh::open(config).wait().map_err(|e| {
            ClientError::DaemonUnreachable(format!("zenoh {:?}: {e}", options.connect))
        })?;
        Ok(Self {
            session,
            options: options.clone(),
            ports: None,
        })
    }

    /// Sends `bytes` to the fleet's control queryable: every daemon receives the query, the one that owns the
    /// robot (or is to take it) answers, and the replies arrive until `timeout`.
    fn query(
        &self,
        bytes: Vec<u8>,
        timeout: Duration,
    ) -> Result<FifoChannelHandler<Reply>, ClientError> {
        self.session
            .get(control_key(&self.options.prefix))
            .payload(bytes)
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .wait()
            .map_err(zenoh_err("sending a control query"))
    }

    /// Sends `req` to the fleet's control queryable and returns the first answer to it within `timeout`.
    pub(crate) fn request(
        &self,
        req: ControlRequest,
        timeout: Duration,
    ) -> Result<ControlResponse, ClientError> {
        let replies = self.query(to_bytes(&req).to_vec(), timeout)?;
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else {
                continue;
            };
            let Ok(response) = from_bytes::<ControlResponse>(&sample.payload().to_bytes()) else {
                continue;
            };
            if response.request_id == req.request_id {
                return Ok(response);
            }
        }
        Err(ClientError::Timeout(timeout))
    }

    /// Declares the robot's publishers and its pose subscriber.
    pub(crate) fn open_ports(&mut self, robot: &RobotId) -> Result<(), ClientError> {
        if self.ports.is_some() {
            return Ok(());
        }
        let key = |t| robot_key(&self.options.prefix, robot, t);
        let publisher = |t| {
            self.session
                .declare_publisher(key(t))
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(zenoh_err(key(t)))
        };
        let (scan, odom) = (publisher(RemoteTopic::Scan)?, publisher(RemoteTopic::Odom)?);
        let pose = self
            .session
            .declare_subscriber(key(RemoteTopic::Pose))
            .with(RingChannel::new(POSE_SLOTS))
            .wait()
            .map_err(zenoh_err(key(RemoteTopic::Pose)))?;
        self.ports = Some(RobotPorts { scan, odom, pose });
        Ok(())
    }

    /// Undeclares them.
    pub(crate) fn close_ports(&mut self) {
        self.ports = None;
    }

    fn ports(&self, robot: &RobotId) -> Result<&RobotPorts, ClientError> {
        crate::opened(&self.ports, robot)
    }

    /// Encodes a scan of `n` points (the header's bytes, then the points) and publishes it.
    pub(crate) fn publish_scan(
        &self,
        robot: &RobotId,
        header: ScanHeader,
        n: usize,
        fill: impl FnMut(usize) -> LidarPoint,
    ) -> Result<(), ClientError> {
        let ports = self.ports(robot)?;
        let points: Vec<LidarPoint> = (0..n).map(fill).collect();
        let body = encode_points(&points, self.options.encoding, self.options.lz4)?;
        let mut bytes = Vec::with_capacity(size_of::<ScanHeader>() + body.len());
        bytes.extend_from_slice(to_bytes(&header));
        bytes.extend_from_slice(&body);
        ports
            .scan
            .put(bytes)
            .wait()
            .map_err(zenoh_err("publishing a scan"))
    }

    /// Publishes bytes exactly as given on the robot's scan key (tests send malformed ones this way).
    pub(crate) fn publish_scan_bytes(
        &self,
        robot: &RobotId,
        bytes: Vec<u8>,
    ) -> Result<(), ClientError> {
        self.ports(robot)?
            .scan
            .put(bytes)
            .wait()
            .map_err(zenoh_err("publishing a scan"))
    }

    /// Publishes an odometry message.
    pub(crate) fn publish_odometry(
        &self,
        robot: &RobotId,
        msg: &Odometry,
    ) -> Result<(), ClientError> {
        self.ports(robot)?
            .odom
            .put(to_bytes(msg).to_vec())
            .wait()
            .map_err(zenoh_err("publishing odometry"))
    }

    /// Appends every pose estimate received to `out` (a sample that is not one is skipped).
    pub(crate) fn receive_poses(
        &self,
        robot: &RobotId,
        out: &mut Vec<PoseEstimate>,
    ) -> Result<(), ClientError> {
        let ports = self.ports(robot)?;
        while let Ok(Some(sample)) = ports.pose.handler().try_recv() {
            if let Ok(p) = from_bytes::<PoseEstimate>(&sample.payload().to_bytes()) {
                out.push(p);
            }
        }
        Ok(())
    }

    /// Sends a control request's bytes exactly as given (tests send malformed ones) and returns the raw first
    /// answer's bytes.
    pub(crate) fn request_bytes(
        &self,
        bytes: Vec<u8>,
        timeout: Duration,
    ) -> Result<Vec<u8>, ClientError> {
        let replies = self.query(bytes, timeout)?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                return Ok(sample.payload().to_bytes().into_owned());
            }
        }
        Err(ClientError::Timeout(timeout))
    }
}
