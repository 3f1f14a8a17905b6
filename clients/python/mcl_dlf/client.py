"""IPC client of the mcl-dlf daemon on the iceoryx2 Python bindings (PyPI `iceoryx2`, same version as the Rust crate).

`Client.connect(robot)` opens the daemon's wake-up event and control service; `register()` registers the robot and
opens its scan / odometry / pose services. Scans are written straight into loaned shared memory (one memmove of a
contiguous float32 array of shape (n, 4): x, y, z, intensity). Every message is followed by a notification on the
`mcl-dlf/wake` event, as the daemon waits on it. This module only talks the protocol; it does no localization.
"""

import ctypes
import os
import time

import iceoryx2 as iox2

from . import proto
from .common import DaemonError, Requests, _pose, error_name, pose_from_xy_yaw  # noqa: F401


def ipc_config(root=None):
    """iceoryx2's global config with the daemon's resource folder and its shared-memory prefix set, as
    `mcl_dlf_proto::ipc_config` does (`root` None: from `MCL_DLF_IPC_ROOT`; unset or empty: unchanged)."""
    if root is None:
        root = os.environ.get(proto.IPC_ROOT_ENV, "")
    config = iox2.config.global_config()
    if root:
        normalized = proto.normalized_root(root)
        config.global_cfg.root_path = iox2.Path.new(normalized)
        config.global_cfg.prefix = iox2.FileName.new(proto.shm_prefix(normalized))
    return config


class Client(Requests):
    """One robot's connection to the daemon."""

    def __init__(self, robot, node, notifier, control):
        super().__init__(robot)
        self._node = node
        self._notifier = notifier
        self._control = control

    @classmethod
    def connect(cls, robot, root=None):
        """Connects as `robot` (checks the id; does not register). Raises if the daemon is not running.

        `root` is the daemon's iceoryx2 resource folder (its `[ipc] root_path`); None takes it from the
        `MCL_DLF_IPC_ROOT` environment variable, and without that iceoryx2's own config decides, as for the daemon.
        """
        proto.RobotId.of(robot)
        node = (
            iox2.NodeBuilder.new()
            .config(ipc_config(root))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        wake = node.service_builder(iox2.ServiceName.new(proto.WAKE_EVENT_SERVICE)).event().open()
        notifier = wake.notifier_builder().create()
        control = (
            node.service_builder(iox2.ServiceName.new(proto.CONTROL_SERVICE))
            .request_response(proto.ControlRequest, proto.ControlResponse)
            .open()
        )
        return cls(robot, node, notifier, control.client_builder().create())

    def _notify(self, event):
        self._notifier.notify_with_custom_event_id(iox2.EventId.new(event))

    def request(self, kind, pose=None, sigma_xy=0.0, sigma_yaw=0.0, robot_id=None):
        """Sends a control request and waits for the `ControlResponse` (whatever its error code)."""
        req = self._control_request(kind, pose, sigma_xy, sigma_yaw, robot_id)
        pending = self._control.send_copy(req)
        self._notify(proto.WAKE_CONTROL)
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.timeout_s:
            r = pending.receive()
            if r is not None:
                out = proto.ControlResponse()
                ctypes.memmove(ctypes.byref(out), r.payload(), ctypes.sizeof(out))
                return out
            time.sleep(0.0005)
        raise TimeoutError(f"no answer from the daemon in {self.timeout_s} s")

    def open_ports(self):
        """Opens the robot's scan, odometry and pose services (done by `register`)."""
        if self._scan is not None:
            return
        name = lambda topic: iox2.ServiceName.new(proto.robot_service_name(self.robot, topic))  # noqa: E731
        scan = (
            self._node.service_builder(name("scan"))
            .publish_subscribe(iox2.Slice[proto.LidarPoint])
            .user_header(proto.ScanHeader)
            .open()
        )
        odom = self._node.service_builder(name("odom")).publish_subscribe(proto.Odometry).open()
        pose = self._node.service_builder(name("pose")).publish_subscribe(proto.PoseEstimate).open()
        self._scan = (
            scan.publisher_builder()
            .initial_max_slice_len(1 << 17)
            .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
            .create()
        )
        self._odom = odom.publisher_builder().create()
        self._pose = pose.subscriber_builder().create()

    def publish_scan(self, stamp_ns, points, sensor_pose=None):
        """Publishes a scan: `points` is a C-contiguous float32 array of shape (n, 4) (x, y, z, intensity) in the
        sensor frame, copied once into loaned shared memory. Returns the scan's seq."""
        import numpy as np

        pts = np.ascontiguousarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise ValueError(f"points must have shape (n, 4), got {pts.shape}")
        self._scan_seq += 1
        sample = self._scan.loan_slice_uninit(len(pts))
        hdr = sample.user_header().contents
        hdr.header = self._header(self._scan_seq, stamp_ns)
        hdr.sensor_pose = sensor_pose if sensor_pose is not None else _pose()
        if len(pts):
            ctypes.memmove(sample.payload().as_ptr(), pts.ctypes.data, pts.nbytes)
        sample.assume_init().send()
        self._notify(proto.WAKE_SCAN)
        return self._scan_seq

    def publish_odometry(self, stamp_ns, pose):
        """Publishes `T_odom_base` (a `WirePose`) at `stamp_ns`; returns the message's seq."""
        self._odom_seq += 1
        msg = proto.Odometry()
        msg.header = self._header(self._odom_seq, stamp_ns)
        msg.pose = pose
        self._odom.send_copy(msg)
        self._notify(proto.WAKE_ODOMETRY)
        return self._odom_seq

    def receive_poses(self):
        """Every `PoseEstimate` received since the last call, oldest first (copies)."""
        out = []
        while True:
            s = self._pose.receive()
            if s is None:
                return out
            e = proto.PoseEstimate()
            ctypes.memmove(ctypes.byref(e), s.payload(), ctypes.sizeof(e))
            out.append(e)
