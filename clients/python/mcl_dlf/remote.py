"""Client of an mcl-dlf fleet on another host, over zenoh (PyPI `eclipse-zenoh`, the same version as the Rust crate).

The same versioned messages as over iceoryx2 go out as their bytes (the ctypes structures of `proto`), on the
fleet's keys: `<prefix>/robot/<id>/{scan,odom,pose,status}` and the control queryable `<prefix>/control`. A scan is
its `ScanHeader`'s bytes, then the points as a scan-codec payload (`encode_points`: 24-byte header, then `f32`,
`f16` or 5-mm `quantized` points, optionally LZ4 blocks as `lz4.block.compress(store_size=True)` writes them).

Control requests are zenoh queries: the daemon that owns the robot answers, whichever it is at the time (after a
daemon dies, another takes its robots over and answers, with no change here). `RemoteClient` has the methods of
`client.Client`. This module only talks the protocol; it does no localization.
"""

import ctypes
import json
import struct
import time

import zenoh

from . import proto
from .common import Requests, _pose

SCAN_CODEC_MAGIC = b"MDLS"
SCAN_CODEC_VERSION = 1
ENCODINGS = {"f32": 0, "f16": 1, "quantized": 2}
# Slots of the pose subscriber: the oldest give way when the client reads too rarely.
POSE_SLOTS = 1024


def robot_key(prefix, robot, topic):
    """`<prefix>/robot/<id>/<topic>` (mcl_dlf_proto::fleet_keys::robot_key)."""
    return f"{prefix}/robot/{robot}/{topic}"


def control_key(prefix):
    """`<prefix>/control`."""
    return f"{prefix}/control"


def encode_points(points, encoding="quantized", lz4=True, step_m=0.005):
    """A scan-codec payload of `points` (float32 array (n, 4): x, y, z, intensity), as
    `mcl_dlf_proto::encode_points` writes it. `quantized` coarsens the step where a coordinate would not fit
    an i16 of `step_m` steps."""
    import numpy as np

    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points must have shape (n, 4), got {pts.shape}")
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {sorted(ENCODINGS)}, not {encoding!r}")
    step = 0.0
    if encoding == "f32":
        raw = pts.astype("<f4").tobytes()
    elif encoding == "f16":
        raw = pts.astype("<f2").tobytes()
    else:
        if not np.isfinite(pts[:, :3]).all():
            raise ValueError("quantized points must be finite")
        far = float(np.abs(pts[:, :3]).max()) if len(pts) else 0.0
        step = float(np.float32(max(step_m, far / (32767.0 - 1.0))))
        q = np.empty((len(pts), 4), dtype="<i2")
        # Half away from zero, as Rust's f32::round.
        v = pts[:, :3] / np.float32(step)
        q[:, :3] = (np.sign(v) * np.floor(np.abs(v) + 0.5)).astype("<i2")
        q[:, 3] = pts[:, 3].astype("<f2").view("<i2")
        raw = q.tobytes()
    if lz4:
        from lz4 import block

        body = block.compress(raw, store_size=True)
    else:
        body = raw
    header = SCAN_CODEC_MAGIC + struct.pack(
        "<HBBIfII", SCAN_CODEC_VERSION, ENCODINGS[encoding], int(lz4), len(pts), step, len(body), 0
    )
    return header + body


def _config(connect):
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client" if connect else "peer"))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(not connect))
    return config


def _struct_from(cls, payload):
    data = payload.to_bytes()
    if len(data) != ctypes.sizeof(cls):
        raise ValueError(f"{cls.__name__}: {len(data)} bytes, {ctypes.sizeof(cls)} expected")
    return cls.from_buffer_copy(data)


class RemoteClient(Requests):
    """One robot's connection to the fleet over zenoh."""

    def __init__(self, robot, session, prefix, encoding, lz4):
        super().__init__(robot)
        self._session = session
        self._prefix = prefix
        self.encoding = encoding
        self.lz4 = lz4

    @classmethod
    def connect(cls, robot, connect, prefix="mcl-dlf", encoding="quantized", lz4=True):
        """Opens a zenoh session to `connect` (a list of endpoints such as `tcp/10.0.0.1:7447`: a zenoh router,
        or a daemon that listens) as `robot` (checks the id; does not register)."""
        proto.RobotId.of(robot)
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {sorted(ENCODINGS)}, not {encoding!r}")
        return cls(robot, zenoh.open(_config(connect)), prefix, encoding, lz4)

    def close(self):
        """Closes the zenoh session."""
        self._session.close()

    def _query(self, data):
        """Sends `data` to the fleet's control queryable: the daemon that owns the robot (or is to take it) answers;
        the replies until the timeout."""
        return self._session.get(
            control_key(self._prefix),
            payload=bytes(data),
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self.timeout_s,
        )

    def request_bytes(self, data):
        """Sends `data` as a control query exactly as given; the first answer's bytes (TimeoutError if none)."""
        for reply in self._query(data):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        raise TimeoutError(f"no daemon answered in {self.timeout_s} s")

    def request(self, kind, pose=None, sigma_xy=0.0, sigma_yaw=0.0, robot_id=None):
        """Sends a control request and returns the `ControlResponse` to it (whatever its error code)."""
        req = self._control_request(kind, pose, sigma_xy, sigma_yaw, robot_id)
        for reply in self._query(bytes(req)):
            if reply.ok is None:
                continue
            try:
                r = _struct_from(proto.ControlResponse, reply.ok.payload)
            except ValueError:
                continue
            if r.request_id == req.request_id:
                return r
        raise TimeoutError(f"no daemon answered in {self.timeout_s} s")

    def open_ports(self):
        """Declares the robot's scan and odometry publishers and its pose subscriber (done by `register`)."""
        if self._scan is not None:
            return
        key = lambda topic: robot_key(self._prefix, self.robot, topic)  # noqa: E731
        block = zenoh.CongestionControl.BLOCK
        self._scan = self._session.declare_publisher(key("scan"), congestion_control=block)
        self._odom = self._session.declare_publisher(key("odom"), congestion_control=block)
        self._pose = self._session.declare_subscriber(key("pose"), zenoh.handlers.RingChannel(POSE_SLOTS))

    def publish_scan_bytes(self, data):
        """Publishes `data` exactly as given on the robot's scan key (a test sends malformed scans this way)."""
        self._scan.put(bytes(data))

    def scan_bytes(self, stamp_ns, points, sensor_pose=None, seq=None):
        """A scan message's bytes: its `ScanHeader`, then the points in this client's encoding."""
        hdr = proto.ScanHeader()
        hdr.header = self._header(self._scan_seq if seq is None else seq, stamp_ns)
        hdr.sensor_pose = sensor_pose if sensor_pose is not None else _pose()
        return bytes(hdr) + encode_points(points, self.encoding, self.lz4)

    def publish_scan(self, stamp_ns, points, sensor_pose=None):
        """Publishes a scan (`points`: float32 array (n, 4), x, y, z, intensity, in the sensor frame); returns
        its seq."""
        self._scan_seq += 1
        self._scan.put(self.scan_bytes(stamp_ns, points, sensor_pose))
        return self._scan_seq

    def publish_odometry(self, stamp_ns, pose):
        """Publishes `T_odom_base` (a `WirePose`) at `stamp_ns`; returns the message's seq."""
        self._odom_seq += 1
        msg = proto.Odometry()
        msg.header = self._header(self._odom_seq, stamp_ns)
        msg.pose = pose
        self._odom.put(bytes(msg))
        return self._odom_seq

    def receive_poses(self):
        """Every `PoseEstimate` received since the last call, oldest first."""
        out = []
        while True:
            s = self._pose.try_recv()
            if s is None:
                return out
            try:
                out.append(_struct_from(proto.PoseEstimate, s.payload))
            except ValueError:
                continue


def wait_for_daemon(client, within_s=30.0):
    """Asks for the fleet's status until a daemon answers (a router that has no daemon yet answers nothing)."""
    t0 = time.monotonic()
    none = proto.RobotId()
    while True:
        try:
            return client.request(proto.REQUEST_STATUS, robot_id=none)
        except TimeoutError:
            if time.monotonic() - t0 > within_s:
                raise
