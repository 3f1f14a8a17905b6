"""What both transports' clients share (`client.Client` over iceoryx2, `remote.RemoteClient` over zenoh): the
daemon's refusals, planar poses, and the control requests and message headers built the same way. No I/O here
and no transport library: a robot that only uses zenoh needs no iceoryx2 bindings."""

import math

from . import proto


class DaemonError(RuntimeError):
    """The daemon refused a request; `code` is the error name (proto.ERROR_CODES)."""

    def __init__(self, what, code):
        super().__init__(f"{what}: {code}")
        self.code = code


def error_name(code):
    """The name of a wire error code."""
    return proto.ERROR_CODES[code] if 0 <= code < len(proto.ERROR_CODES) else f"error {code}"


def _pose(x=0.0, y=0.0, z=0.0, qx=0.0, qy=0.0, qz=0.0, qw=1.0):
    p = proto.WirePose()
    p.position[:] = [x, y, z]
    p.orientation[:] = [qx, qy, qz, qw]
    return p


def pose_from_xy_yaw(x, y, yaw):
    """A planar pose as a `WirePose` (quaternion about z)."""
    return _pose(x, y, 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class Requests:
    """The messages of a robot's client, whichever transport its `request` and publishers use: the control
    requests, and the headers its messages carry."""

    def __init__(self, robot):
        self.robot = robot
        self._id = proto.RobotId.of(robot)
        self._scan = self._odom = self._pose = None
        self._scan_seq = self._odom_seq = self._request_id = 0
        # The session token `register` got: every later message and request carries it.
        self.session_token = 0
        self.timeout_s = 5.0

    def _control_request(self, kind, pose=None, sigma_xy=0.0, sigma_yaw=0.0, robot_id=None):
        """The next `ControlRequest` (its own request id, this client's session token)."""
        self._request_id += 1
        req = proto.ControlRequest()
        req.protocol_version = proto.PROTOCOL_VERSION
        req.kind = kind
        req.robot_id = self._id if robot_id is None else robot_id
        req.request_id = self._request_id
        req.pose = pose if pose is not None else _pose()
        req.sigma_xy, req.sigma_yaw = sigma_xy, sigma_yaw
        req.session_token = self.session_token
        return req

    def _header(self, seq, stamp_ns):
        h = proto.Header()
        h.protocol_version = proto.PROTOCOL_VERSION
        h.robot_id = self._id
        h.seq = seq
        h.stamp_ns = stamp_ns
        h.session_token = self.session_token
        return h

    def _checked(self, what, kind, ok_also=(), **kw):
        r = self.request(kind, **kw)
        name = error_name(r.error)
        if name != "ok" and name not in ok_also:
            raise DaemonError(what, name)
        return r

    def register(self):
        """Registers the robot and opens its services. Registering again with the token of this client's session
        is fine (`robot_exists`); a robot whose session another live client holds raises `session_held`."""
        r = self._checked("register", proto.REQUEST_REGISTER, ok_also=("robot_exists",))
        if r.session_token == 0:
            raise DaemonError("register", "session_held")
        self.session_token = r.session_token
        self.open_ports()
        return r

    def unregister(self):
        """Unregisters the robot."""
        return self._checked("unregister", proto.REQUEST_UNREGISTER)

    def reset_global(self):
        """Back to global localization (a kidnapped robot)."""
        return self._checked("reset", proto.REQUEST_RESET_GLOBAL)

    def set_pose_hint(self, x, y, yaw, sigma_xy=3.0, sigma_yaw=0.5):
        """An initial-pose hint in the map frame."""
        return self._checked(
            "pose hint",
            proto.REQUEST_SET_POSE_HINT,
            pose=pose_from_xy_yaw(x, y, yaw),
            sigma_xy=sigma_xy,
            sigma_yaw=sigma_yaw,
        )

    def status(self):
        """This robot's status: a dict with status, updates and counters."""
        r = self._checked("status", proto.REQUEST_STATUS)
        e = r.robots[0]
        return {
            "status": proto.STATUS.get(e.status, "?"),
            "updates": e.updates,
            "scans_received": e.scans_received,
            "scans_dropped": e.scans_dropped,
            "poses_published": e.poses_published,
            "map_id": bytes(r.map_id).rstrip(b"\0").decode(),
            "weights_id": bytes(r.weights_id).rstrip(b"\0").decode(),
        }
