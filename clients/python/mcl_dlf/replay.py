"""Streams a drive written by `mcl-dlf-replay --dump` into the daemon as one robot and collects its poses.

This module reads the dump and paces it; the protocol is the client's (`client.Client` over iceoryx2 by default,
or any client with its methods, such as `remote.RemoteClient`).
"""

import csv
import math
import os
import time

import numpy as np

from . import proto
from .common import _pose


def load_dump(folder):
    """(events, scans): events are (stamp_ns, kind, payload) in time order, odometry before a scan of the same
    stamp; scans maps stamp_ns to (index, gt_x, gt_y, gt_yaw)."""
    events, scans = [], {}
    with open(os.path.join(folder, "odometry.csv")) as f:
        for row in csv.DictReader(f):
            v = [float(row[k]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")]
            events.append((int(row["stamp_ns"]), 0, v))
    with open(os.path.join(folder, "scans.csv")) as f:
        for row in csv.DictReader(f):
            stamp, index = int(row["stamp_ns"]), int(row["index"])
            events.append((stamp, 1, index))
            scans[stamp] = (index, float(row["gt_x"]), float(row["gt_y"]), float(row["gt_yaw"]))
    events.sort(key=lambda e: (e[0], e[1]))
    return events, scans


def replay(folder, robot, rate=4.0, settle_s=2.0, client=None):
    """Streams the dump at `rate` × real time; returns (client, poses, scans) with every PoseEstimate received.
    `client`: a connected client of either transport (`client.Client`, `remote.RemoteClient`); None: `Client`
    over iceoryx2."""
    events, scans = load_dump(folder)
    if client is None:
        from .client import Client

        client = Client.connect(robot)
    c = client
    c.register()
    poses = []
    t0_wall, t0 = time.monotonic(), events[0][0]
    for stamp, kind, payload in events:
        due = (stamp - t0) * 1e-9 / rate
        wait = due - (time.monotonic() - t0_wall)
        if wait > 0:
            time.sleep(wait)
        if kind == 0:
            c.publish_odometry(stamp, _pose(*payload))
        else:
            pts = np.fromfile(os.path.join(folder, "scans", f"{payload}.f32"), dtype="<f4").reshape(-1, 4)
            c.publish_scan(stamp, pts)
        poses.extend(c.receive_poses())
    end = time.monotonic() + settle_s
    while time.monotonic() < end:
        time.sleep(0.02)
        poses.extend(c.receive_poses())
    return c, poses, scans


def last_fix_error(poses, scans):
    """(status, planar error in metres) of the last coarse or fine fix that matches a dumped scan."""
    fixes = [p for p in poses if proto.SOURCE.get(p.source) in ("coarse", "fine") and p.stamp_ns in scans]
    if not fixes:
        return None, None
    p = fixes[-1]
    _, gx, gy, _ = scans[p.stamp_ns]
    return proto.STATUS.get(p.status), math.hypot(p.pose.position[0] - gx, p.pose.position[1] - gy)
