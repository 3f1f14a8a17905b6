"""The Python client against a running daemon (started by tests/service_python.rs, which sets MCL_DLF_DUMP to a
drive written by `mcl-dlf-replay --dump`): one robot localizes over IPC, and bad requests get their error codes."""

import os

import pytest

from mcl_dlf import proto
from mcl_dlf.client import Client, DaemonError
from mcl_dlf.replay import last_fix_error, replay

DUMP = os.environ.get("MCL_DLF_DUMP")
pytestmark = pytest.mark.skipif(not DUMP, reason="MCL_DLF_DUMP not set (run through cargo test --test service_python)")


def test_a_python_robot_reaches_tracking_within_3_m():
    client, poses, scans = replay(DUMP, "py1", rate=6.0)
    assert any(proto.SOURCE.get(p.source) == "odometry" for p in poses)
    # The fine stage's figures travel with every fix it ran for: non-zero where it was accepted.
    fine = [p for p in poses if proto.SOURCE.get(p.source) == "fine"]
    assert fine, "no fine fix"
    for p in fine:
        q = p.quality
        assert proto.FINE_RESULT[q.fine_result] == "accepted", proto.FINE_RESULT.get(q.fine_result)
        assert proto.FINE_METHOD[q.fine_method] == "icp", q.fine_method
        assert q.fitness > 0.0 and q.inliers > 0 and q.inlier_rmse_m > 0.0, (q.fitness, q.inliers, q.inlier_rmse_m)
        # The published covariance is the registration's: position σ well under a metre.
        assert 0.0 < p.covariance[0] < 1.0 and 0.0 < p.covariance[7] < 1.0, (p.covariance[0], p.covariance[7])
    coarse = [p for p in poses if proto.SOURCE.get(p.source) == "coarse"]
    assert all(proto.FINE_RESULT[p.quality.fine_result] != "accepted" for p in coarse)
    status, err = last_fix_error(poses, scans)
    assert status == "tracking", (status, err)
    assert err < 3.0, err
    st = client.status()
    assert st["status"] == "tracking" and st["updates"] > 5, st
    assert st["map_id"], st


def test_bad_requests_are_answered_with_their_code():
    c = Client.connect("py2")
    with pytest.raises(DaemonError) as e:
        c.status()
    assert e.value.code == "unknown_robot"
    c.register()
    with pytest.raises(DaemonError) as e:
        c.set_pose_hint(0.0, 0.0, 0.0, sigma_xy=-1.0)
    assert e.value.code == "invalid_argument"
    r = c.request(proto.REQUEST_STATUS + 40)
    assert proto.ERROR_CODES[r.error] == "unknown_request"
    c.unregister()
