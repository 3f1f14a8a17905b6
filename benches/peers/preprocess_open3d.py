"""Open3D peer of benches/preprocess.rs: the same preprocessing of the same KITTI scan, timed the same way.

Usage: preprocess_open3d.py SCAN.bin [--repeat N] [--threads N]
Prints one JSON object: Open3D version and, per step, the median wall time in ms and the output point count.

Runs inside target/peers-venv (PyPI open3d-cpu, pinned below); when Open3D is not importable it creates or reuses
that venv and re-executes itself there. The open3d-cpu wheel needs the system library libusb-1.0 (Debian package
libusb-1.0-0). The crop step has no Open3D call; it is done with NumPy, as an Open3D user would.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

PINS = ["open3d-cpu==0.20.0", "numpy==1.26.4"]
ROOT = Path(__file__).resolve().parents[2]
VENV = ROOT / "target" / "peers-venv"


def ensure_open3d() -> None:
    try:
        import open3d  # noqa: F401
        import numpy  # noqa: F401
        return
    except ImportError:
        pass
    python = VENV / "bin" / "python"
    if Path(sys.executable).resolve() == python.resolve() and os.environ.get("PEER_BOOTSTRAPPED"):
        raise SystemExit("open3d still not importable inside " + str(VENV))
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True, stdout=sys.stderr)
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", *PINS],
        check=True,
        stdout=sys.stderr,
    )
    os.environ["PEER_BOOTSTRAPPED"] = "1"
    os.execv(str(python), [str(python), *sys.argv])


def median_ms(fn, repeat):
    fn()  # warm-up
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2], out


def main() -> None:
    ensure_open3d()
    import numpy as np
    import open3d as o3d

    args = sys.argv[1:]
    scan = Path(args[0])
    repeat = int(args[args.index("--repeat") + 1]) if "--repeat" in args else 10
    pts = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    res = {"open3d": o3d.__version__, "points": int(pts.shape[0]), "steps": {}}

    def crop():
        r = np.linalg.norm(pts, axis=1)
        return pts[r < 50.0]

    ms, cropped = median_ms(crop, repeat)
    res["steps"]["crop_50m"] = {"ms": ms, "out": int(cropped.shape[0]), "tool": "numpy"}
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cropped))
    for v in (0.1, 0.5):
        ms, out = median_ms(lambda v=v: pcd.voxel_down_sample(v), repeat)
        res["steps"][f"voxel_{v}"] = {"ms": ms, "out": len(out.points), "tool": "voxel_down_sample"}
    o3d.utility.random.seed(0)
    ms, (plane, inliers) = median_ms(
        lambda: pcd.segment_plane(distance_threshold=0.1, ransac_n=3, num_iterations=1000), repeat
    )
    res["steps"]["ground_ransac"] = {
        "ms": ms,
        "out": int(cropped.shape[0] - len(inliers)),
        "inliers": len(inliers),
        "plane": [float(x) for x in plane],
        "tool": "segment_plane",
    }
    down = pcd.voxel_down_sample(0.1)

    def normals():
        d = o3d.geometry.PointCloud(down)
        d.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        return d

    ms, out = median_ms(normals, repeat)
    res["steps"]["normals_k20"] = {"ms": ms, "out": len(out.normals), "in": len(down.points), "tool": "estimate_normals"}
    print(json.dumps(res))


if __name__ == "__main__":
    main()
