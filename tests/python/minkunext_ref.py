#!/usr/bin/env python3
"""Independent NumPy reference of MinkUNeXt's sparse layers, for the Rust parity test (tests/net_parity.rs).

Written from the specification in docs/minkunext.md sections 2-3 (MinkowskiEngine 0.5.x semantics), not from any
Rust code. Only NumPy is needed. All arithmetic is float64; outputs are written as float32.

Usage:
    python minkunext_ref.py FIXTURE_DIR OUT_DIR   # evaluates the slice, writes OUT_DIR/<name>.npy, coords_<name>.npy
    python minkunext_ref.py --self-test           # hand-worked cases only

The slice (names of docs/minkunext.md section 1.2, tiny widths):
    x = ones[N,1] -> conv0p1s1 (K5, ts1) -> bn0 -> ReLU                          = out_p1   (ts1)
      -> conv1p1s2 (K2, s2) -> bn1 -> ReLU -> block1.0 (no downsample)          = out_b1p2 (ts2)
      -> conv2p2s2 (K2, s2) -> bn2 -> ReLU -> block2.0 (with downsample)        = out_b2p4 (ts4)
      -> convtr6p4s2 (K2 transposed, onto the ts2 coordinates) -> bntr6 -> ReLU
      -> concat [that | out_b1p2]                                               = cat_p2   (ts2)

Conventions implemented here:
- A coordinate map is a set of unique integer coordinates (multiples of its tensor stride), kept in
  lexicographic (x, y, z) row order; no output depends on row order except through float summation order.
- Kernel offsets (HYPER_CUBE, dilation 1): index k decodes x fastest, then y, then z; odd K is centred
  ((i - K//2) * s), even K is anchored at the output ((i) * s), s being the input map's stride for convs and the
  output (finer) map's stride for transposed convs.
- Convolution is the gather form: out[u] = sum_k [u + off_k in C_in] in[u + off_k] @ W[k], W[k] = [Cin, Cout].
- Stride-2 convs: output coordinates floor(c / s_out) * s_out (toward -inf), s_out = 2 * s_in.
- Transposed K=2 convs write onto an existing finer map: for each coarse c and k, the fine p = c + s_fine * off_k,
  if present, receives in[c] @ W[k].
- BatchNorm (eval): (x - mean) / sqrt(var + 1e-5) * weight + bias. LayerNorm: per row, biased variance,
  eps 1e-6. GELU: exact, 0.5 x (1 + erf(x / sqrt 2)).
"""

import math
import sys
from pathlib import Path

import numpy as np

NAMES = ("out_p1", "out_b1p2", "out_b2p4", "cat_p2")
_erf = np.frompyfunc(math.erf, 1, 1)


# ---------------------------------------------------------------------------------------------------- maps


class CoordMap:
    """Unique integer coordinates at a tensor stride, sorted lexicographically, with vectorised lookup."""

    def __init__(self, coords, stride):
        coords = np.asarray(coords, dtype=np.int64).reshape(-1, 3)
        if coords.size and np.any(coords % stride != 0):
            raise ValueError(f"coordinates are not multiples of the tensor stride {stride}")
        self.coords = np.unique(coords, axis=0)  # lexicographic (x, y, z) order
        self.stride = int(stride)
        self._keys = _pack(self.coords)  # increasing, since the packing is monotone in lexicographic order

    def __len__(self):
        return len(self.coords)

    def lookup(self, query):
        """Row index of each query coordinate, or -1 where it is absent."""
        q = _pack(np.asarray(query, dtype=np.int64).reshape(-1, 3))
        pos = np.searchsorted(self._keys, q)
        pos_c = np.minimum(pos, len(self._keys) - 1)
        found = (pos < len(self._keys)) & (self._keys[pos_c] == q) if len(self._keys) else np.zeros(len(q), bool)
        return np.where(found, pos_c, -1)


_BIAS = 1 << 20


def _pack(c):
    """Injective, lexicographic-order-preserving packing of int coordinates with |c| < 2^20 into int64."""
    if c.size and (np.abs(c).max() >= _BIAS):
        raise ValueError("coordinate magnitude too large for the reference's packing")
    c = c + _BIAS
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def kernel_offsets(k_size, stride):
    """[K^3, 3] offsets in MinkowskiEngine order (x fastest), scaled by `stride`."""
    out = []
    for k in range(k_size ** 3):
        idx, rest = [], k
        for _ in range(3):
            idx.append(rest % k_size)
            rest //= k_size
        if k_size % 2 == 1:
            out.append([(i - k_size // 2) * stride for i in idx])
        else:
            out.append([i * stride for i in idx])
    return np.array(out, dtype=np.int64)


def strided_map(fine, factor=2):
    """The coarser map of a stride-`factor` conv: floor to multiples of factor * fine.stride (toward -inf)."""
    s_out = fine.stride * factor
    return CoordMap(np.floor_divide(fine.coords, s_out) * s_out, s_out)


# ---------------------------------------------------------------------------------------------------- convs


def conv(x, in_map, out_map, w, k_size):
    """Sparse convolution (gather form), offsets scaled by the input map's stride.

    x: [len(in_map), Cin]; w: [K^3, Cin, Cout] (or [Cin, Cout] when K = 1). Returns [len(out_map), Cout].
    """
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == 2:
        w = w[None]
    offs = kernel_offsets(k_size, in_map.stride)
    assert w.shape[0] == len(offs) and w.shape[1] == x.shape[1], (w.shape, x.shape)
    out = np.zeros((len(out_map), w.shape[2]))
    for k, off in enumerate(offs):
        rows = in_map.lookup(out_map.coords + off)
        hit = rows >= 0
        if hit.any():
            out[hit] += x[rows[hit]] @ w[k]
    return out


def conv_transpose(x, coarse, fine, w):
    """K=2 stride-2 transposed conv from `coarse` onto the existing `fine` map (offsets scaled by fine.stride)."""
    w = np.asarray(w, dtype=np.float64)
    assert coarse.stride == 2 * fine.stride
    offs = kernel_offsets(2, fine.stride)
    out = np.zeros((len(fine), w.shape[2]))
    for k, off in enumerate(offs):
        rows = fine.lookup(coarse.coords + off)
        hit = rows >= 0
        # each fine voxel has exactly one parent, so the rows of one k are distinct
        out[rows[hit]] += x[hit] @ w[k]
    return out


def linear(x, w):
    """1x1 conv: x @ W with W [Cin, Cout]."""
    return x @ np.asarray(w, dtype=np.float64)


# ---------------------------------------------------------------------------------------------------- element-wise


def batch_norm(x, p, prefix):
    mean, var = p[prefix + ".running_mean"], p[prefix + ".running_var"]
    return (x - mean) / np.sqrt(var + 1e-5) * p[prefix + ".weight"] + p[prefix + ".bias"]


def layer_norm(x, p, prefix):
    mu = x.mean(axis=1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-6) * p[prefix + ".weight"] + p[prefix + ".bias"]


def gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)).astype(np.float64))


def relu(x):
    return np.maximum(x, 0.0)


def block(x, cmap, p, prefix):
    """MinkNeXt block: 1x1 conv, LN, GELU, 3^3 conv (P->4P), LN, GELU, 3^3 conv (4P->P), LN, + residual, GELU."""
    out = gelu(layer_norm(linear(x, p[prefix + ".conv.kernel"]), p, prefix + ".norm"))
    out = gelu(layer_norm(conv(out, cmap, cmap, p[prefix + ".pwconv1.kernel"], 3), p, prefix + ".norm1"))
    out = layer_norm(conv(out, cmap, cmap, p[prefix + ".pwconv2.kernel"], 3), p, prefix + ".norm2")
    if prefix + ".downsample.0.kernel" in p:
        residual = batch_norm(linear(x, p[prefix + ".downsample.0.kernel"]), p, prefix + ".downsample.1.bn")
    else:
        residual = x
    return gelu(out + residual)


# ---------------------------------------------------------------------------------------------------- the slice


def evaluate_slice(coords, p):
    """The fixture's slice; returns {name: (map, features)} for NAMES."""
    c1 = CoordMap(coords, 1)
    if len(c1) != len(coords):
        raise ValueError("coords.npy must hold unique coordinates")
    x = np.ones((len(c1), 1))
    out_p1 = relu(batch_norm(conv(x, c1, c1, p["conv0p1s1.kernel"], 5), p, "bn0.bn"))

    c2 = strided_map(c1)
    a2 = relu(batch_norm(conv(out_p1, c1, c2, p["conv1p1s2.kernel"], 2), p, "bn1.bn"))
    out_b1p2 = block(a2, c2, p, "block1.0")

    c4 = strided_map(c2)
    a4 = relu(batch_norm(conv(out_b1p2, c2, c4, p["conv2p2s2.kernel"], 2), p, "bn2.bn"))
    out_b2p4 = block(a4, c4, p, "block2.0")

    u2 = relu(batch_norm(conv_transpose(out_b2p4, c4, c2, p["convtr6p4s2.kernel"]), p, "bntr6.bn"))
    cat_p2 = np.concatenate([u2, out_b1p2], axis=1)
    return {"out_p1": (c1, out_p1), "out_b1p2": (c2, out_b1p2), "out_b2p4": (c4, out_b2p4), "cat_p2": (c2, cat_p2)}


def load_fixture(fixture_dir):
    fixture_dir = Path(fixture_dir)
    coords = np.load(fixture_dir / "coords.npy")
    if coords.ndim != 2 or coords.shape[1] != 3:
        raise ValueError(f"{fixture_dir / 'coords.npy'}: expected [N, 3], got {coords.shape}")
    params = {f.name[:-4]: np.load(f).astype(np.float64) for f in fixture_dir.glob("*.npy") if f.name != "coords.npy"}
    return coords, params


def write_outputs(results, out_dir):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, (cmap, feats) in results.items():
        order = np.lexsort((cmap.coords[:, 2], cmap.coords[:, 1], cmap.coords[:, 0]))
        np.save(out_dir / f"coords_{name}.npy", cmap.coords[order].astype(np.int32))
        np.save(out_dir / f"{name}.npy", feats[order].astype(np.float32))


# ---------------------------------------------------------------------------------------------------- self-test


def self_test():
    # Offset order (docs/minkunext.md section 2.2).
    assert kernel_offsets(2, 1).tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                                             [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]]
    o3 = kernel_offsets(3, 2)
    assert o3[0].tolist() == [-2, -2, -2] and o3[13].tolist() == [0, 0, 0] and o3[5].tolist() == [2, 0, -2]
    o5 = kernel_offsets(5, 1)
    assert o5[1].tolist() == [-1, -2, -2] and o5[5].tolist() == [-2, -1, -2] and o5[25].tolist() == [-2, -2, -1]
    assert o5[62].tolist() == [0, 0, 0] and o5[124].tolist() == [2, 2, 2]

    # Hand-worked 3-voxel K3 conv, 1 -> 1 channel, W[k] = k + 1, inputs 1, 2, 3:
    # u=(0,0,0): self k13 (1*14) + (1,0,0) k14 (2*15) + (0,1,0) k16 (3*17) = 95
    # u=(1,0,0): self k13 (2*14) + (0,0,0) off (-1,0,0) k12 (1*13) + (0,1,0) off (-1,1,0) k15 (3*16) = 89
    # u=(0,1,0): self k13 (3*14) + (0,0,0) off (0,-1,0) k10 (1*11) + (1,0,0) off (1,-1,0) k11 (2*12) = 77
    m = CoordMap([[0, 0, 0], [1, 0, 0], [0, 1, 0]], 1)  # sorted: (0,0,0), (0,1,0), (1,0,0)
    x = np.array([[1.0], [3.0], [2.0]])
    w = (np.arange(27, dtype=np.float64) + 1).reshape(27, 1, 1)
    got = conv(x, m, m, w, 3)[:, 0].tolist()
    assert got == [95.0, 77.0, 89.0], got

    # Strided map floors toward -inf.
    fine = CoordMap([[-1, 0, 0], [-2, 0, 0], [1, 0, 0], [-3, 5, -5], [2, -1, 3]], 1)
    coarse = strided_map(fine)
    assert coarse.coords.tolist() == [[-4, 4, -6], [-2, 0, 0], [0, 0, 0], [2, -2, 2]], coarse.coords.tolist()
    # K2 s2 conv: each child c feeds its parent through W[k(c)], k = sum_a ((c_a - o_a)/s_in) 2^a.
    xf = np.arange(1, 6, dtype=np.float64)[:, None]  # rows of `fine` in sorted order
    wk = (10.0 ** np.arange(8)).reshape(8, 1, 1)
    out = conv(xf, fine, coarse, wk, 2)[:, 0]
    # sorted fine rows: (-3,5,-5)=1, (-2,0,0)=2, (-1,0,0)=3, (1,0,0)=4, (2,-1,3)=5
    # (-3,5,-5) -> parent (-4,4,-6), octant (1,1,1) k7; (-2,0,0) k0 and (-1,0,0) k1 -> (-2,0,0);
    # (1,0,0) -> (0,0,0) k1; (2,-1,3) -> (2,-2,2), octant (0,1,1) k6.
    assert out.tolist() == [1e7, 2 + 30.0, 40.0, 5e6], out.tolist()
    # Transposed K2 onto the fine map: fine p gets in[parent(p)] @ W[k(p)], and only existing fine voxels.
    back = conv_transpose(np.array([[1.0], [2.0], [3.0], [4.0]]), coarse, fine, wk)[:, 0]
    assert back.tolist() == [1e7, 2.0, 20.0, 30.0, 4e6], back.tolist()

    # Norms and GELU.
    p = {"n.weight": np.ones(2), "n.bias": np.zeros(2), "b.running_mean": np.array([1.0, 0.0]),
         "b.running_var": np.array([3.0, 1.0]) - 1e-5, "b.weight": np.array([2.0, 1.0]), "b.bias": np.array([0.0, 1.0])}
    ln = layer_norm(np.array([[1.0, 3.0]]), p, "n")
    assert np.allclose(ln, [[-1.0 / math.sqrt(1 + 1e-6), 1.0 / math.sqrt(1 + 1e-6)]])
    assert np.allclose(batch_norm(np.array([[4.0, 2.0]]), p, "b"), [[2.0 * 3.0 / math.sqrt(3.0), 3.0]])
    assert abs(gelu(np.array([1.0]))[0] - 0.8413447460685429) < 1e-15
    return True


def main(argv):
    if argv[1:] == ["--self-test"]:
        self_test()
        print("self-test passed")
        return 0
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    self_test()
    coords, params = load_fixture(argv[1])
    results = evaluate_slice(coords, params)
    write_outputs(results, argv[2])
    for name in NAMES:
        cmap, feats = results[name]
        print(f"{name}: {len(cmap)} voxels at tensor stride {cmap.stride}, {feats.shape[1]} channels")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
