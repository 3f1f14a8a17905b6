"""Reads an NCLT-layout session written by mcl-dlf with the PyPI package nclt-dataloader and compares it with the
expected values the Rust test wrote (tests/dataset_nclt_python.rs runs this).

Usage: test_nclt_dataloader.py <root>/<date> <expected.json>

Compared in the files' own (NED-style) frame, which is what nclt-dataloader's FrameID.BASE_LINK returns: point
coordinates (within 5 mm: the format quantises to 5 mm steps), intensity and laser id (exactly), and the ground-truth
pose at each scan stamp through FrameID.WORLD_NED (the expected poses have zero roll and pitch, where that package's
"XYZ" Euler convention and linear angle interpolation agree with the devkit's Rz·Ry·Rx and our slerp).
Prints one JSON line with the measured differences; exits 1 when a check fails.
"""

import json
import sys

import numpy as np
from nclt_dataloader import FrameID, PointCloudLoader


def main() -> int:
    session, expected_path = sys.argv[1], sys.argv[2]
    with open(expected_path) as f:
        expected = json.load(f)
    loader = PointCloudLoader(session, frame_id=FrameID.BASE_LINK)
    out = {"scans": len(loader), "max_point_error_m": 0.0, "max_pose_error": 0.0, "failures": []}
    if len(loader) != len(expected["scans"]):
        out["failures"].append(f"{len(loader)} scans, expected {len(expected['scans'])}")
    for i, exp in enumerate(expected["scans"]):
        if i >= len(loader):
            break
        stamp = int(loader.lidar_files[i].stem)
        if stamp != exp["utime"]:
            out["failures"].append(f"scan {i}: utime {stamp}, expected {exp['utime']}")
        loader.frame_id = FrameID.BASE_LINK
        cld, _ = loader[i]
        pts = np.asarray(exp["points"], dtype=np.float64)
        if cld.shape[0] != pts.shape[0]:
            out["failures"].append(f"scan {i}: {cld.shape[0]} points, expected {pts.shape[0]}")
            continue
        err = float(np.max(np.abs(cld[:, :3] - pts[:, :3])))
        out["max_point_error_m"] = max(out["max_point_error_m"], err)
        if err > 0.005:
            out["failures"].append(f"scan {i}: point error {err} m > 5 mm")
        if not np.array_equal(cld[:, 3:5], pts[:, 3:5]):
            out["failures"].append(f"scan {i}: intensity / laser id differ")
        loader.frame_id = FrameID.WORLD_NED
        _, pose = loader[i]
        perr = float(np.max(np.abs(pose - np.asarray(exp["pose_ned"]))))
        out["max_pose_error"] = max(out["max_pose_error"], perr)
        if perr > 1e-6:
            out["failures"].append(f"scan {i}: pose differs by {perr}")
    print(json.dumps(out))
    return 1 if out["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
