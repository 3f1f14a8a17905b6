"""ctypes mirror of the mcl-dlf wire protocol (Rust crate `mcl-dlf-proto`, proto/src/lib.rs).

Every structure matches the Rust #[repr(C)] type byte for byte; tests/proto_layout.rs runs `layout_lines()` and
compares each size and field offset with the Rust side. Register the types with the iceoryx2 Python bindings
under the names in TYPE_NAMES. Enumerations travel as uint32. This module only describes data; it does no I/O.
"""

import ctypes

PROTOCOL_VERSION = 4
ROBOT_ID_LEN = 32
ID_STRING_LEN = 64
MAX_STATUS_ROBOTS = 16

CONTROL_SERVICE = "mcl-dlf/control"
WAKE_EVENT_SERVICE = "mcl-dlf/wake"
WAKE_CONTROL = 1
WAKE_SCAN = 2
WAKE_ODOMETRY = 3

ODOM_HAS_TWIST = 1
ODOM_HAS_COVARIANCE = 2

STATUS = {1: "initializing", 2: "converging", 3: "tracking", 4: "lost", 5: "unconfirmed"}
SOURCE = {1: "odometry", 2: "coarse", 3: "fine", 4: "rejection", 5: "tracked"}
FINE_METHOD = {0: "none", 1: "icp", 2: "fpfh", 3: "fpfh+icp", 4: "dlf", 5: "dlf+icp"}
FINE_RESULT = {0: "not_run", 1: "accepted", 2: "rejected"}
ERROR_CODES = [
    "ok", "protocol_version_mismatch", "unknown_robot", "invalid_robot_id", "unknown_request",
    "robot_exists", "too_many_robots", "empty_scan", "too_many_points", "non_finite_point",
    "invalid_pose", "timestamp_backwards", "duplicate_seq", "odometry_jump", "robot_mismatch",
    "malformed_message", "invalid_argument", "internal", "wrong_session_token", "session_held",
    "scan_dropped", "memory_limit",
]
REQUEST_REGISTER, REQUEST_UNREGISTER, REQUEST_RESET_GLOBAL, REQUEST_SET_POSE_HINT, REQUEST_STATUS = 1, 2, 3, 4, 5


# The environment variable naming the daemon's iceoryx2 resource folder (its `[ipc] root_path`); unset or empty,
# iceoryx2's own config decides. Mirrors `mcl_dlf_proto::ipc_root`.
IPC_ROOT_ENV = "MCL_DLF_IPC_ROOT"
MAX_IPC_ROOT_LEN = 160


def normalized_root(root: str) -> str:
    """The folder as iceoryx2 stores it: normalised, one trailing `/` (ValueError when it cannot be used)."""
    if not root.startswith("/"):
        raise ValueError(f"the iceoryx2 resource folder {root!r} is not an absolute path")
    parts = []
    for part in root.split("/"):
        if part in ("", "."):
            continue
        if part == "..":
            if parts:
                parts.pop()
        else:
            parts.append(part)
    s = ("/" + "/".join(parts) + "/").replace("//", "/")
    if len(s) > MAX_IPC_ROOT_LEN:
        raise ValueError(f"the iceoryx2 resource folder has {len(s)} bytes, at most {MAX_IPC_ROOT_LEN} allowed")
    if not all(c.isascii() and (c.isalnum() or c in "._-/") for c in s):
        raise ValueError(f"iceoryx2 does not accept {root!r} as a folder (letters, digits and . _ - / only)")
    return s


def shm_prefix(normalized: str) -> str:
    """The shared-memory prefix of a normalised folder: `iox2_` and its 32-bit FNV-1a hash in hex."""
    h = 0x811C9DC5
    for b in normalized.encode():
        h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return f"iox2_{h:08x}_"


def robot_service_name(robot_id: str, topic: str) -> str:
    """`mcl-dlf/robot/<id>/{scan,odom,pose}`."""
    if topic not in ("scan", "odom", "pose"):
        raise ValueError(f"unknown topic {topic!r}")
    return f"mcl-dlf/robot/{robot_id}/{topic}"


class RobotId(ctypes.Structure):
    _fields_ = [("bytes", ctypes.c_uint8 * ROBOT_ID_LEN)]

    @classmethod
    def of(cls, text: str) -> "RobotId":
        raw = text.encode("ascii")
        if not 0 < len(raw) < ROBOT_ID_LEN:
            raise ValueError(f"robot id must have 1..{ROBOT_ID_LEN - 1} bytes")
        out = cls()
        ctypes.memmove(out.bytes, raw, len(raw))
        return out


class WirePose(ctypes.Structure):
    _fields_ = [("position", ctypes.c_double * 3), ("orientation", ctypes.c_double * 4)]


class LidarPoint(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float), ("intensity", ctypes.c_float)]


class Header(ctypes.Structure):
    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("robot_id", RobotId),
        ("seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_int64),
        ("session_token", ctypes.c_uint64),
    ]


class ScanHeader(ctypes.Structure):
    _fields_ = [("header", Header), ("sensor_pose", WirePose)]


class Odometry(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("flags", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("pose", WirePose),
        ("twist", ctypes.c_double * 6),
        ("covariance", ctypes.c_double * 36),
    ]


class WireQuality(ctypes.Structure):
    _fields_ = [
        ("particle_spread_m", ctypes.c_double),
        ("global_spread_m", ctypes.c_double),
        ("cluster_weight", ctypes.c_double),
        ("n_eff", ctypes.c_double),
        ("fitness", ctypes.c_double),
        ("inlier_rmse_m", ctypes.c_double),
        ("inliers", ctypes.c_uint32),
        ("nearest_node", ctypes.c_uint32),
        ("fine_method", ctypes.c_uint32),
        ("fine_result", ctypes.c_uint32),
    ]


class PoseEstimate(ctypes.Structure):
    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("source", ctypes.c_uint32),
        ("error", ctypes.c_uint32),
        ("robot_id", RobotId),
        ("seq", ctypes.c_uint64),
        ("input_seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_int64),
        ("fix_stamp_ns", ctypes.c_int64),
        ("pose", WirePose),
        ("covariance", ctypes.c_double * 36),
        ("quality", WireQuality),
    ]


class ControlRequest(ctypes.Structure):
    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("robot_id", RobotId),
        ("request_id", ctypes.c_uint64),
        ("pose", WirePose),
        ("sigma_xy", ctypes.c_double),
        ("sigma_yaw", ctypes.c_double),
        ("session_token", ctypes.c_uint64),
    ]


class RobotStatus(ctypes.Structure):
    _fields_ = [
        ("robot_id", RobotId),
        ("status", ctypes.c_uint32),
        ("last_error", ctypes.c_uint32),
        ("updates", ctypes.c_uint64),
        ("scans_received", ctypes.c_uint64),
        ("scans_dropped", ctypes.c_uint64),
        ("scans_rejected", ctypes.c_uint64),
        ("odometry_received", ctypes.c_uint64),
        ("odometry_rejected", ctypes.c_uint64),
        ("poses_published", ctypes.c_uint64),
        ("last_fix_stamp_ns", ctypes.c_int64),
        ("pose", WirePose),
        ("scans_processed", ctypes.c_uint64),
    ]


class ControlResponse(ctypes.Structure):
    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("error", ctypes.c_uint32),
        ("robot_count", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("robots_total", ctypes.c_uint64),
        ("requests_served", ctypes.c_uint64),
        ("inputs_rejected", ctypes.c_uint64),
        ("session_token", ctypes.c_uint64),
        ("map_id", ctypes.c_uint8 * ID_STRING_LEN),
        ("weights_id", ctypes.c_uint8 * ID_STRING_LEN),
        ("robots", RobotStatus * MAX_STATUS_ROBOTS),
    ]


TYPE_NAMES = {
    "LidarPoint": "mcl_dlf::LidarPoint::v1",
    "ScanHeader": "mcl_dlf::ScanHeader::v2",
    "Odometry": "mcl_dlf::Odometry::v2",
    "PoseEstimate": "mcl_dlf::PoseEstimate::v2",
    "ControlRequest": "mcl_dlf::ControlRequest::v2",
    "ControlResponse": "mcl_dlf::ControlResponse::v3",
}

def _attach_type_names():
    """Gives each message type the `type_name()` classmethod the iceoryx2 Python bindings read, so services opened
    from Python carry the same versioned type names as the Rust side (otherwise opening fails on a type mismatch)."""
    for cls_name, type_name in TYPE_NAMES.items():
        cls = globals()[cls_name]
        cls.type_name = classmethod(lambda cls, n=type_name: n)


_attach_type_names()

ALL_TYPES = [RobotId, WirePose, LidarPoint, Header, ScanHeader, Odometry, WireQuality, PoseEstimate,
             ControlRequest, RobotStatus, ControlResponse]


def layout_lines():
    """`type <name> <size> <align>` and `field <type> <field> <offset>` lines, the format the layout test compares."""
    out = []
    for t in ALL_TYPES:
        out.append(f"type {t.__name__} {ctypes.sizeof(t)} {ctypes.alignment(t)}")
        for name, _ in t._fields_:
            out.append(f"field {t.__name__} {name} {getattr(t, name).offset}")
    return out


if __name__ == "__main__":
    print("\n".join(layout_lines()))
