"""The Python client over zenoh (`mcl_dlf.remote`, PyPI eclipse-zenoh) against a running daemon with `[zenoh]`
(started by tests/service_python.rs, which sets MCL_DLF_DUMP to a dumped drive and MCL_DLF_ZENOH to the daemon's
endpoint): a robot localizes with quantized, LZ4-compressed scans, and bad input gets the codes iceoryx2 gives."""

import os

import numpy as np
import pytest

from mcl_dlf import proto
from mcl_dlf.client import DaemonError, pose_from_xy_yaw
from mcl_dlf.remote import RemoteClient, encode_points, wait_for_daemon
from mcl_dlf.replay import last_fix_error, replay

DUMP = os.environ.get("MCL_DLF_DUMP")
ENDPOINT = os.environ.get("MCL_DLF_ZENOH")
PREFIX = "py-fleet"
pytestmark = pytest.mark.skipif(
    not (DUMP and ENDPOINT), reason="MCL_DLF_DUMP / MCL_DLF_ZENOH not set (run through cargo test --test service_python)"
)


def connect(robot, **kw):
    c = RemoteClient.connect(robot, [ENDPOINT], prefix=PREFIX, **kw)
    wait_for_daemon(c)
    return c


def test_a_python_robot_over_zenoh_reaches_tracking_within_3_m():
    client = connect("pyz1", encoding="quantized", lz4=True)
    client, poses, scans = replay(DUMP, "pyz1", rate=6.0, client=client)
    fine = [p for p in poses if proto.SOURCE.get(p.source) == "fine"]
    assert fine, "no fine fix"
    status, err = last_fix_error(poses, scans)
    assert status == "tracking", (status, err)
    assert err < 3.0, err
    st = client.status()
    assert st["status"] == "tracking" and st["updates"] > 5, st
    client.unregister()


def rejection(client, code, within_s=10.0):
    import time

    t0 = time.monotonic()
    while time.monotonic() - t0 < within_s:
        for p in client.receive_poses():
            if proto.SOURCE.get(p.source) == "rejection" and proto.ERROR_CODES[p.error] == code:
                return
        time.sleep(0.005)
    raise AssertionError(f"no rejection with {code}")


def test_bad_input_over_zenoh_gets_its_code():
    c = connect("pyz2", encoding="f32", lz4=False)
    with pytest.raises(DaemonError) as e:
        c.status()
    assert e.value.code == "unknown_robot"
    req = proto.ControlRequest()
    req.protocol_version = proto.PROTOCOL_VERSION + 1
    req.kind = proto.REQUEST_STATUS
    req.robot_id = proto.RobotId.of("pyz2")
    r = proto.ControlResponse.from_buffer_copy(c.request_bytes(bytes(req)))
    assert proto.ERROR_CODES[r.error] == "protocol_version_mismatch"
    req.protocol_version = proto.PROTOCOL_VERSION
    r = proto.ControlResponse.from_buffer_copy(c.request_bytes(bytes(req)[:20]))
    assert proto.ERROR_CODES[r.error] == "malformed_message"

    c.register()
    c.publish_odometry(1_000_000_000, pose_from_xy_yaw(0.0, 0.0, 0.0))
    a = np.linspace(0.0, 5.0, 500, dtype=np.float32)
    pts = np.stack([10 * np.cos(a), 10 * np.sin(a), np.full_like(a, 0.5), np.ones_like(a)], axis=1)
    whole = c.scan_bytes(1_000_000_000, pts, seq=1)
    c.publish_scan_bytes(whole[: len(whole) - 100])
    rejection(c, "malformed_message")
    bad = bytearray(c.scan_bytes(1_000_000_000, pts, seq=2))
    bad[0:4] = (proto.PROTOCOL_VERSION + 1).to_bytes(4, "little")
    c.publish_scan_bytes(bytes(bad))
    rejection(c, "protocol_version_mismatch")
    # NaN points cannot be quantized; as f32 they reach the daemon, which names them.
    pts[7, 2] = np.nan
    c.publish_scan_bytes(c.scan_bytes(1_000_000_001, pts, seq=3))
    rejection(c, "non_finite_point")
    with pytest.raises(ValueError):
        encode_points(pts, "quantized")
    c.unregister()
