#!/usr/bin/env python3
"""Writes tests/fixtures/parity_slice/ (run once; the output is committed). NumPy only, seeded.

    python tests/python/make_parity_fixture.py tests/fixtures/parity_slice

- coords.npy: int32 [N, 3] unique voxel coordinates at tensor stride 1, from a surface-like scene (a tilted ground
  patch, two walls, a pole) that straddles the origin, so strided floors of negative and of odd/even coordinates
  all occur.
- <state_dict key>.npy (float32): the weights of the slice evaluated by minkunext_ref.py, official MinkUNeXt key
  names, `tiny` widths (INIT_DIM 8, PLANES[0] 8, PLANES[1] 16), Kaiming-like scales, BN running_var > 0.

Optional cross-check of the reference itself (needs torch, which is not in requirements.txt; run it in the
throwaway venv of make_pth_fixture.py):

    python tests/python/make_parity_fixture.py --torch-check tests/fixtures/parity_slice

evaluates every sparse layer of the slice a second way, as dense torch conv3d / conv_transpose3d on a voxel grid
(dilation = tensor stride, stride-2 convs as dense stride-2s convs on a grid aligned to 8), and fails unless both
agree to 1e-9. Dense cross-correlation on a zero-filled grid, sampled at occupied voxels, is exactly the sparse
gather convolution, so this checks offset order, strided floors and the transposed mapping independently.

It then runs the reference on the fixture and prints the voxel counts per level and the smallest per-row spread
seen before each LayerNorm (a near-constant row would make the parity test ill-conditioned; exactly
constant rows, from voxels whose ReLU output is all zero, are harmless: LayerNorm maps them to its bias).
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import minkunext_ref as ref  # noqa: E402

SEED = 4242


def scene(rng):
    """Points in voxel units (1 voxel = 1 unit) on a few surfaces, quantised with floor."""
    pts = []
    # Tilted ground patch, x in [-17, 16), y in [-15, 14).
    g = rng.uniform([-17, -15], [16, 14], size=(6000, 2))
    pts.append(np.c_[g, -3.2 + 0.07 * g[:, 0] + 0.04 * g[:, 1] + rng.normal(0, 0.15, len(g))])
    # Wall along y at x ~ 11.
    w = rng.uniform([-15, -3], [14, 8], size=(2500, 2))
    pts.append(np.c_[11.3 + rng.normal(0, 0.2, len(w)), w[:, 0], w[:, 1]])
    # Wall along x at y ~ -13.
    w = rng.uniform([-17, -3], [5, 5], size=(1800, 2))
    pts.append(np.c_[w[:, 0], -12.6 + rng.normal(0, 0.2, len(w)), w[:, 1]])
    # Pole at (-5.5, 6.5), radius 1.2, z in [-3, 10).
    a = rng.uniform(0, 2 * np.pi, 1500)
    z = rng.uniform(-3, 10, 1500)
    pts.append(np.c_[-5.5 + 1.2 * np.cos(a), 6.5 + 1.2 * np.sin(a), z])
    coords = np.floor(np.concatenate(pts)).astype(np.int64)
    return np.unique(coords, axis=0).astype(np.int32)


def weights(rng):
    shapes = {
        "conv0p1s1.kernel": (125, 1, 8),
        "conv1p1s2.kernel": (8, 8, 8),
        "block1.0.conv.kernel": (8, 8),
        "block1.0.pwconv1.kernel": (27, 8, 32),
        "block1.0.pwconv2.kernel": (27, 32, 8),
        "conv2p2s2.kernel": (8, 8, 8),
        "block2.0.conv.kernel": (8, 16),
        "block2.0.pwconv1.kernel": (27, 16, 64),
        "block2.0.pwconv2.kernel": (27, 64, 16),
        "block2.0.downsample.0.kernel": (8, 16),
        "convtr6p4s2.kernel": (8, 16, 8),
    }
    norms = {"bn": ["bn0.bn", "bn1.bn", "bn2.bn", "block2.0.downsample.1.bn", "bntr6.bn"],
             "ln": ["block1.0.norm", "block1.0.norm1", "block1.0.norm2",
                    "block2.0.norm", "block2.0.norm1", "block2.0.norm2"]}
    widths = {"bn0.bn": 8, "bn1.bn": 8, "bn2.bn": 8, "block2.0.downsample.1.bn": 16, "bntr6.bn": 8,
              "block1.0.norm": 8, "block1.0.norm1": 32, "block1.0.norm2": 8,
              "block2.0.norm": 16, "block2.0.norm1": 64, "block2.0.norm2": 16}
    p = {}
    for key, shape in shapes.items():
        fan_in = shape[1] if key.startswith("convtr") else (shape[0] * shape[1] if len(shape) == 3 else shape[0])
        p[key] = rng.normal(0.0, np.sqrt(2.0 / fan_in), shape)
    for prefix in norms["bn"]:
        c = widths[prefix]
        p[prefix + ".weight"] = rng.uniform(0.7, 1.3, c)
        p[prefix + ".bias"] = rng.normal(0.0, 0.2, c)
        p[prefix + ".running_mean"] = rng.normal(0.0, 0.2, c)
        p[prefix + ".running_var"] = rng.uniform(0.5, 1.5, c)
    for prefix in norms["ln"]:
        c = widths[prefix]
        p[prefix + ".weight"] = 1.0 + rng.normal(0.0, 0.1, c)
        p[prefix + ".bias"] = rng.normal(0.0, 0.1, c)
    return {k: v.astype(np.float32) for k, v in p.items()}


def torch_dense_check(fixture_dir):
    """Compares the reference's sparse layers with dense torch convolutions (see the module docstring)."""
    import torch
    import torch.nn.functional as F

    torch.set_default_dtype(torch.float64)
    coords, p = ref.load_fixture(fixture_dir)
    res = ref.evaluate_slice(coords, p)
    c1, c2, c4 = res["out_p1"][0], res["out_b1p2"][0], res["out_b2p4"][0]
    lo = np.floor_divide(coords.min(0), 8) * 8 - 8  # grid origin, a multiple of 8 so parents align
    size = tuple(int(v) for v in coords.max(0) - lo + 9)

    def grid(cmap, feats, step=1):
        shape = tuple(n // step + 1 for n in size)
        g = torch.zeros(1, feats.shape[1], *shape)
        i = (cmap.coords - lo) // step
        g[0, :, i[:, 0], i[:, 1], i[:, 2]] = torch.from_numpy(np.asarray(feats, np.float64)).T
        return g

    def sample(g, cmap, step=1):
        i = (cmap.coords - lo) // step
        return g[0, :, i[:, 0], i[:, 1], i[:, 2]].T.numpy()

    def dense_kernel(w, k):  # ME [k^3, Cin, Cout], index = ix + k iy + k^2 iz -> torch [Cout, Cin, x, y, z]
        w = torch.from_numpy(np.asarray(w, np.float64)).reshape(k, k, k, w.shape[1], w.shape[2])
        return w.permute(4, 3, 2, 1, 0).contiguous()

    checks = []
    x = np.ones((len(c1), 1))
    checks.append(("conv0p1s1 (K5, ts1)", sample(F.conv3d(grid(c1, x), dense_kernel(p["conv0p1s1.kernel"], 5),
                                                          padding=2), c1),
                   ref.conv(x, c1, c1, p["conv0p1s1.kernel"], 5)))
    out_p1 = res["out_p1"][1]
    checks.append(("conv1p1s2 (K2, ts1->2)", sample(F.conv3d(grid(c1, out_p1), dense_kernel(p["conv1p1s2.kernel"], 2),
                                                             stride=2), c2, 2),
                   ref.conv(out_p1, c1, c2, p["conv1p1s2.kernel"], 2)))
    h = np.random.default_rng(0).normal(size=(len(c2), 8))
    checks.append(("pwconv1 (K3, ts2)", sample(F.conv3d(grid(c2, h), dense_kernel(p["block1.0.pwconv1.kernel"], 3),
                                                        padding=2, dilation=2), c2),
                   ref.conv(h, c2, c2, p["block1.0.pwconv1.kernel"], 3)))
    b1 = res["out_b1p2"][1]
    checks.append(("conv2p2s2 (K2, ts2->4)", sample(F.conv3d(grid(c2, b1), dense_kernel(p["conv2p2s2.kernel"], 2),
                                                             stride=4, dilation=2), c4, 4),
                   ref.conv(b1, c2, c4, p["conv2p2s2.kernel"], 2)))
    h4 = np.random.default_rng(1).normal(size=(len(c4), 16))
    checks.append(("pwconv1 (K3, ts4)", sample(F.conv3d(grid(c4, h4), dense_kernel(p["block2.0.pwconv1.kernel"], 3),
                                                        padding=4, dilation=4), c4),
                   ref.conv(h4, c4, c4, p["block2.0.pwconv1.kernel"], 3)))
    b2 = res["out_b2p4"][1]
    wt = torch.from_numpy(p["convtr6p4s2.kernel"]).reshape(2, 2, 2, 16, 8).permute(3, 4, 2, 1, 0).contiguous()
    checks.append(("convtr6p4s2 (K2T, ts4->2)", sample(F.conv_transpose3d(grid(c4, b2, 4), wt, stride=2), c2, 2),
                   ref.conv_transpose(b2, c4, c2, p["convtr6p4s2.kernel"])))
    worst = 0.0
    for name, dense, sparse in checks:
        diff = float(np.abs(dense - sparse).max() / max(np.abs(dense).max(), 1e-30))
        worst = max(worst, diff)
        print(f"  torch dense vs reference, {name}: max relative difference {diff:.1e}")
    if worst > 1e-9:
        raise SystemExit("the NumPy reference disagrees with dense torch convolutions")
    print("torch dense check passed")


def main(argv):
    if len(argv) == 3 and argv[1] == "--torch-check":
        torch_dense_check(argv[2])
        return 0
    out = Path(argv[1] if len(argv) > 1 else "tests/fixtures/parity_slice")
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    coords = scene(rng)
    p = weights(rng)
    np.save(out / "coords.npy", coords)
    for key, value in p.items():
        np.save(out / f"{key}.npy", value)

    # Report what the reference sees on the committed (float32) files.
    coords, params = ref.load_fixture(out)
    spreads = {}
    original = ref.layer_norm

    def recording_layer_norm(x, prm, prefix):
        std = x.std(axis=1)
        spreads[prefix] = (float(std[std > 0].min()), int(np.sum(std == 0)))
        return original(x, prm, prefix)

    ref.layer_norm = recording_layer_norm
    results = ref.evaluate_slice(coords, params)
    ref.layer_norm = original
    print(f"wrote {out}: N = {len(coords)} voxels, coordinate range {coords.min(0)} .. {coords.max(0)}")
    for name in ref.NAMES:
        cmap, feats = results[name]
        print(f"  {name}: {len(cmap)} voxels (ts {cmap.stride}), {feats.shape[1]} ch, "
              f"|x| mean {np.abs(feats).mean():.3f} max {np.abs(feats).max():.3f}, "
              f"zero fraction {np.mean(feats == 0):.2f}")
    for prefix, (s, zero_rows) in spreads.items():
        print(f"  before {prefix}: smallest non-zero row std {s:.3e}, {zero_rows} all-zero row(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
