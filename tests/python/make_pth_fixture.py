#!/usr/bin/env python3
"""Writes the PyTorch checkpoint fixtures of tests/fixtures/ (run once; the outputs are committed).

Needs torch (any recent PyPI wheel; CPU is enough) and numpy. torch is deliberately NOT in
tests/python/requirements.txt: CI never runs this script, it only reads the files it wrote. Run it in a
throwaway venv:

    python3 -m venv /tmp/torchvenv && /tmp/torchvenv/bin/pip install torch numpy
    /tmp/torchvenv/bin/python tests/python/make_pth_fixture.py tests/fixtures

Outputs (all seeded, so re-running gives the same tensor values):
- minkunext_tiny_official.pth: the full state_dict of MinkUNeXt in the `tiny` width configuration
  (INIT_DIM 8, PLANES (8,16,32,64,48,48,32,32), 128-d output, block inner width 4*P), with the official
  MinkowskiEngine key names, saved with torch.save from a real nn.Module's state_dict() (so it carries the
  `_metadata` attribute and int64 `num_batches_tracked` buffers exactly as a training script's file does).
- minkunext_tiny_keys.txt: one line `key [d0,d1,...]` per state_dict entry (171 lines, state_dict order;
  `[]` for 0-d tensors).
- minkunext_tiny_checksums.txt: `key sum abs_sum first_element` per entry (float64), so readers can check values.
- minkunext_tiny_nested.pth: {"model_state_dict": <a few of those tensors>, "epoch": 3}.
  Its stem is 21 characters on purpose: torch names the archive's root folder after the file stem, and with 21
  characters the zip64 trailer torch writes is exactly as long as the first central-directory entry, which makes
  the zip crate 9.x (used by candle_core::pickle) mis-locate the central directory. src/net/pth.rs indexes the
  archive itself; this file keeps that path tested.
- minkunext_tiny_legacy.pth: the same small dict saved with _use_new_zipfile_serialization=False.
- pth_misc.pth: {"state_dict": {"module.<name>": ...}} with a DataParallel prefix, an f64, an f16 and a
  transposed (Fortran-ordered) tensor, for the reader's conversion paths.
- pth_no_tensors.pth ({"epoch": 3, "optimizer": {...}}) and pth_list.pth (a list at the top level): error cases.

The module tree is built here from docs/minkunext.md sections 1.2-1.4 (MinkowskiEngine is not imported):
conv kernels are parameters named `kernel` with shape [K^3, Cin, Cout], or [Cin, Cout] for 1x1 stride-1
convs; MinkowskiBatchNorm wraps a BatchNorm1d as `.bn`; the block's LayerNorm holds `weight`/`bias`.
"""

import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch import nn

INIT_DIM = 8
PLANES = (8, 16, 32, 64, 48, 48, 32, 32)
OUT_DIM = 128
SEED = 20260513


class Conv(nn.Module):
    """A MinkowskiConvolution's parameters: `kernel` (and `bias` [1, Cout] when asked)."""

    def __init__(self, cin, cout, kernel_size, stride=1, bias=False):
        super().__init__()
        volume = kernel_size ** 3
        shape = (cin, cout) if volume == 1 and stride == 1 else (volume, cin, cout)
        self.kernel = nn.Parameter(torch.zeros(shape))
        if bias:
            self.bias = nn.Parameter(torch.zeros(1, cout))


class BatchNorm(nn.Module):
    """MinkowskiBatchNorm: a BatchNorm1d stored as `.bn`."""

    def __init__(self, c):
        super().__init__()
        self.bn = nn.BatchNorm1d(c)


class LayerNorm(nn.Module):
    """The blocks' channels-last LayerNorm: `weight` and `bias` of length C."""

    def __init__(self, c):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(c))
        self.bias = nn.Parameter(torch.zeros(c))


class Block(nn.Module):
    """ConvNextBlockF / MinkNeXtBlock, in its registration order (conv, norm, pwconv1, norm1, pwconv2, norm2,
    downsample)."""

    def __init__(self, cin, planes):
        super().__init__()
        self.conv = Conv(cin, planes, 1)
        self.norm = LayerNorm(planes)
        self.pwconv1 = Conv(planes, 4 * planes, 3)
        self.norm1 = LayerNorm(4 * planes)
        self.pwconv2 = Conv(4 * planes, planes, 3)
        self.norm2 = LayerNorm(planes)
        if cin != planes:
            self.downsample = nn.Sequential(Conv(cin, planes, 1), BatchNorm(planes))


class GeM(nn.Module):
    def __init__(self):
        super().__init__()
        self.p = nn.Parameter(torch.ones(1) * 3)


class MinkUNeXtParams(nn.Module):
    """Every parameterised module of MinkUNeXt in the order the reference registers them."""

    def __init__(self, init_dim, planes, out_dim):
        super().__init__()
        p = planes
        self.conv0p1s1 = Conv(1, init_dim, 5)
        self.bn0 = BatchNorm(init_dim)
        self.conv1p1s2 = Conv(init_dim, init_dim, 2, stride=2)
        self.bn1 = BatchNorm(init_dim)
        self.block1 = nn.Sequential(Block(init_dim, p[0]))
        self.conv2p2s2 = Conv(p[0], p[0], 2, stride=2)
        self.bn2 = BatchNorm(p[0])
        self.block2 = nn.Sequential(Block(p[0], p[1]))
        self.conv3p4s2 = Conv(p[1], p[1], 2, stride=2)
        self.bn3 = BatchNorm(p[1])
        self.block3 = nn.Sequential(Block(p[1], p[2]))
        self.conv4p8s2 = Conv(p[2], p[2], 2, stride=2)
        self.bn4 = BatchNorm(p[2])
        self.block4 = nn.Sequential(Block(p[2], p[3]))
        self.convtr4p16s2 = Conv(p[3], p[4], 2, stride=2)
        self.bntr4 = BatchNorm(p[4])
        self.block5 = nn.Sequential(Block(p[4] + p[2], p[4]))
        self.convtr5p8s2 = Conv(p[4], p[5], 2, stride=2)
        self.bntr5 = BatchNorm(p[5])
        self.block6 = nn.Sequential(Block(p[5] + p[1], p[5]))
        self.convtr6p4s2 = Conv(p[5], p[6], 2, stride=2)
        self.bntr6 = BatchNorm(p[6])
        self.block7 = nn.Sequential(Block(p[6] + p[0], p[6]))
        # Built but unused in the reference forward pass; present in every checkpoint.
        self.convtr7p2s2 = Conv(p[6], p[7], 2, stride=2)
        self.bntr7 = BatchNorm(p[7])
        self.block8 = nn.Sequential(Block(p[7] + init_dim, p[7]))
        self.final = Conv(p[6], out_dim, 1, bias=True)
        self.GeM_pool = GeM()


def fill(model, rng):
    """Seeded values: Kaiming-like kernels, BN with positive running_var, LN near identity, GeM p = 3."""
    sd = model.state_dict()
    values = OrderedDict()
    for key, t in sd.items():
        shape = tuple(t.shape)
        if key.endswith(".kernel"):
            fan_in = shape[0] * shape[1] if len(shape) == 3 else shape[0]
            if ".convtr" in "." + key:
                fan_in = shape[1]  # a transposed K=2 conv gives each output exactly one term
            v = rng.normal(0.0, np.sqrt(2.0 / fan_in), shape)
        elif key == "final.bias":
            v = rng.normal(0.0, 0.01, shape)
        elif key == "GeM_pool.p":
            v = np.full(shape, 3.0)
        elif key.endswith(".num_batches_tracked"):
            values[key] = torch.tensor(int(rng.integers(100, 10000)), dtype=torch.int64)
            continue
        elif key.endswith(".running_var"):
            v = rng.uniform(0.5, 1.5, shape)
        elif key.endswith(".running_mean"):
            v = rng.normal(0.0, 0.1, shape)
        elif key.endswith(".weight"):
            v = 1.0 + rng.normal(0.0, 0.1, shape)
        elif key.endswith(".bias"):
            v = rng.normal(0.0, 0.1, shape)
        else:
            raise SystemExit(f"no filling rule for {key}")
        values[key] = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
    model.load_state_dict(values, strict=True)
    return model.state_dict()


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures")
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    model = MinkUNeXtParams(INIT_DIM, PLANES, OUT_DIM)
    sd = fill(model, rng)
    assert len(sd) == 171, len(sd)
    n_params = sum(p.numel() for p in model.parameters())
    torch.save(sd, out / "minkunext_tiny_official.pth")
    with open(out / "minkunext_tiny_keys.txt", "w") as f:
        for key, t in sd.items():
            f.write(f"{key} [{','.join(str(d) for d in t.shape)}]\n")
    with open(out / "minkunext_tiny_checksums.txt", "w") as f:
        for key, t in sd.items():
            v = t.double()
            f.write(f"{key} {v.sum().item():.9e} {v.abs().sum().item():.9e} {v.flatten()[0].item():.9e}\n")

    few = OrderedDict((k, sd[k].clone()) for k in
                      ["conv0p1s1.kernel", "bn0.bn.weight", "bn0.bn.running_var", "bn0.bn.num_batches_tracked",
                       "final.bias", "GeM_pool.p"])
    torch.save({"model_state_dict": few, "epoch": 3}, out / "minkunext_tiny_nested.pth")
    torch.save({"model_state_dict": few, "epoch": 3}, out / "minkunext_tiny_legacy.pth",
               _use_new_zipfile_serialization=False)

    misc = OrderedDict()
    misc["module.a_f64"] = torch.arange(6, dtype=torch.float64).reshape(2, 3) / 4
    misc["module.b_f16"] = torch.tensor([0.5, -1.25, 2.0], dtype=torch.float16)
    misc["module.c_transposed"] = torch.arange(6, dtype=torch.float32).reshape(2, 3).t()
    misc["module.d_count"] = torch.tensor(7, dtype=torch.int64)
    torch.save({"state_dict": misc, "epoch": 1}, out / "pth_misc.pth")
    torch.save({"epoch": 3, "optimizer": {"lr": 1e-3}}, out / "pth_no_tensors.pth")
    torch.save([torch.zeros(2), 3], out / "pth_list.pth")
    print(f"wrote {len(sd)} entries ({n_params} parameters) and the small fixtures to {out}")


if __name__ == "__main__":
    main()
