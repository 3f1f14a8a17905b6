"""Peers of benches/register.rs, on the same clouds and correspondences, timed the same way (median of N after one
warm-up, 2 threads).

Usage: register_peers.py MANIFEST.json   (written by `cargo bench --bench register`, next to the exported clouds)
Prints one JSON object: versions, and per case the peer's median time (ms) and error against the ground truth.

- Open3D `registration_icp` point-to-plane (normals: KDTreeSearchParamHybrid with the manifest's radius / max_nn,
  estimated before timing), threshold and iteration limit from the manifest, relative fitness / RMSE 1e-6.
- small_gicp `align(..., registration_type="PLANE_ICP")` on the same downsampled clouds: `PointCloud` from the
  points as they are, its `KdTree` and `estimate_normals` (20 neighbours) built before timing. (Not
  `preprocess_points`: it voxel-downsamples whatever resolution it is given, and with a negative one it left about
  a fifth of the points, at 1 m spacing.)
- KISS-ICP: two-frame odometry (target frame, then source frame); it takes no initial guess (constant-velocity
  model, identity for the second frame).
- Open3D `registration_ransac_based_on_correspondence` on our exported correspondences, with its defaults
  (point-to-point, ransac_n 3, no checkers, 100,000 iterations, confidence 0.999), one run per seed.

Runs inside target/register-peers-venv (pins below); when the packages are not importable it creates or reuses that
venv and re-executes itself there. The open3d-cpu wheel needs the system library libusb-1.0.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

PINS = ["open3d-cpu==0.20.0", "numpy==1.26.4", "small-gicp==1.0.1", "kiss-icp==1.3.0"]
ROOT = Path(__file__).resolve().parents[2]
VENV = ROOT / "target" / "register-peers-venv"
THREADS = 2


def ensure_packages() -> None:
    try:
        import numpy  # noqa: F401
        import open3d  # noqa: F401
        import small_gicp  # noqa: F401
        import kiss_icp  # noqa: F401

        return
    except ImportError:
        pass
    python = VENV / "bin" / "python"
    if os.environ.get("PEER_BOOTSTRAPPED"):
        raise SystemExit("peer packages still not importable inside " + str(VENV))
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True, stdout=sys.stderr)
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", *PINS],
        check=True,
        stdout=sys.stderr,
    )
    os.environ["PEER_BOOTSTRAPPED"] = "1"
    os.execv(str(python), [str(python), *sys.argv])


def median_ms(fn, repeat, setup=None):
    arg = setup() if setup else None
    fn(arg) if setup else fn()
    times = []
    out = None
    for _ in range(repeat):
        arg = setup() if setup else None
        t0 = time.perf_counter()
        out = fn(arg) if setup else fn()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return times[len(times) // 2], out


def main() -> None:
    ensure_packages()
    import numpy as np
    import open3d as o3d
    import small_gicp

    manifest_path = Path(sys.argv[1])
    work = manifest_path.parent
    manifest = json.loads(manifest_path.read_text())
    repeat = int(manifest["repeat"])
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)

    def load(name):
        return np.fromfile(work / name, dtype="<f4").reshape(-1, 3).astype(np.float64)

    def error(est, truth):
        e = np.linalg.inv(est) @ truth
        ang = np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)))
        return [float(np.linalg.norm(e[:3, 3])), float(ang)]

    versions = {"open3d": o3d.__version__, "small_gicp": getattr(small_gicp, "__version__", "1.0.1")}
    results = []
    for case in manifest["cases"]:
        truth = np.array(case["truth"]).reshape(4, 4)
        if case["kind"] == "icp":
            src = load(case["slug"] + "_src.xyz")
            tgt = load(case["slug"] + "_tgt.xyz")
            init = np.array(case["init"]).reshape(4, 4)
            ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
            pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
            pt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=case["normal_radius"], max_nn=case["normal_nn"]))
            crit = o3d.pipelines.registration.ICPConvergenceCriteria(1e-6, 1e-6, case["max_iterations"])
            est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
            ms, r = median_ms(
                lambda: o3d.pipelines.registration.registration_icp(ps, pt, case["threshold"], init, est, crit), repeat
            )
            row = {"kind": "icp", "pair": case["pair"], "open3d": {"ms": ms, "err": error(r.transformation, truth)}}
            sg_t = small_gicp.PointCloud(tgt)
            sg_tree = small_gicp.KdTree(sg_t, num_threads=THREADS)
            small_gicp.estimate_normals(sg_t, sg_tree, num_neighbors=case["normal_nn"], num_threads=THREADS)
            sg_s = small_gicp.PointCloud(src)
            if sg_t.size() != len(tgt) or sg_s.size() != len(src):
                raise SystemExit("small_gicp changed the clouds' sizes")
            ms, r = median_ms(
                lambda: small_gicp.align(
                    sg_t, sg_s, sg_tree, init_T_target_source=init, registration_type="PLANE_ICP",
                    max_correspondence_distance=case["threshold"], max_iterations=case["max_iterations"], num_threads=THREADS,
                ),
                repeat,
            )
            row["small_gicp"] = {"ms": ms, "err": error(r.T_target_source, truth), "iterations": int(r.iterations)}
            try:
                from kiss_icp.config import KISSConfig
                from kiss_icp.kiss_icp import KissICP

                def setup():
                    cfg = KISSConfig()
                    cfg.data.deskew = False
                    cfg.data.max_range = 100.0
                    cfg.data.min_range = 0.0
                    cfg.mapping.voxel_size = 1.0
                    k = KissICP(cfg)
                    k.register_frame(tgt, np.zeros(len(tgt)))
                    return k

                def run(k):
                    k.register_frame(src, np.zeros(len(src)))
                    return k.last_pose

                ms, pose = median_ms(run, repeat, setup)
                row["kiss_icp"] = {"ms": ms, "err": error(np.asarray(pose), truth)}
            except Exception as e:  # a peer's API mismatch must not hide the others
                row["kiss_icp"] = {"error": repr(e)}
            results.append(row)
        else:
            cs = load(case["tag"] + "_csrc.xyz")
            ct = load(case["tag"] + "_ctgt.xyz")
            ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cs))
            pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ct))
            idx = np.stack([np.arange(len(cs)), np.arange(len(cs))], axis=1).astype(np.int32)
            corr = o3d.utility.Vector2iVector(idx)
            ok = 0
            times = []
            for seed in range(int(case["runs"])):
                o3d.utility.random.seed(seed)
                t0 = time.perf_counter()
                r = o3d.pipelines.registration.registration_ransac_based_on_correspondence(ps, pt, corr, case["threshold"])
                times.append((time.perf_counter() - t0) * 1e3)
                et, er = error(r.transformation, truth)
                ok += int(et < 0.2 and er < 2.0)
            times.sort()
            results.append({"kind": "ransac", "pair": case["pair"], "case": case["case"], "success": ok,
                            "ms": times[len(times) // 2]})
    print(json.dumps({"versions": versions, "results": results}))


if __name__ == "__main__":
    main()
