#!/usr/bin/env python3
"""Fixes per scan and errors on and off the map, for replays of a simulated drive (scripts/bench-capacity.sh).

    scripts/onmap.py WORLD QUERY MAPPING RESULTS.csv...

WORLD is a simulated dataset (its ground_truth/ and QUERY/velodyne_sync/), MAPPING the comma-separated drives the
map was built from, each RESULTS.csv a replay's one row per fix. A scan is on the map when its ground-truth position
lies within 5 m of a mapping drive's (the tracker's OFF_MAP_M). Counted from each robot's first `tracking` fix to
its last fix: the fixes per scan on and off the map, and the position error of those fixes by status. Prints a
Markdown table. Standard library only.
"""
import bisect
import csv
import math
import os
import sys

OFF_MAP_M = 5.0


def ground_truth(world, drive):
    """(stamps, xy) of a drive's ground truth, in stamp order."""
    rows = []
    with open(os.path.join(world, "ground_truth", f"groundtruth_{drive}.csv")) as f:
        for line in f:
            parts = line.split(",")
            if len(parts) >= 3:
                rows.append((int(parts[0]), float(parts[1]), float(parts[2])))
    rows.sort()
    return [r[0] for r in rows], [(r[1], r[2]) for r in rows]


def mapping_grid(world, drives):
    """Mapping positions every ~0.5 m, hashed into OFF_MAP_M cells."""
    grid = {}
    for d in drives:
        _, xy = ground_truth(world, d)
        for x, y in xy[::50]:
            grid.setdefault((math.floor(x / OFF_MAP_M), math.floor(y / OFF_MAP_M)), []).append((x, y))
    return grid


def on_map(grid, x, y):
    cx, cy = math.floor(x / OFF_MAP_M), math.floor(y / OFF_MAP_M)
    for i in (cx - 1, cx, cx + 1):
        for j in (cy - 1, cy, cy + 1):
            for px, py in grid.get((i, j), ()):
                if (px - x) ** 2 + (py - y) ** 2 <= OFF_MAP_M**2:
                    return True
    return False


def quantile(v, q):
    if not v:
        return float("nan")
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))]


def main(argv):
    if len(argv) < 5:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    world, query, mapping, results = argv[1], argv[2], argv[3].split(","), argv[4:]
    grid = mapping_grid(world, mapping)
    stamps, xy = ground_truth(world, query)
    scans = sorted(
        int(f[:-4]) for f in os.listdir(os.path.join(world, query, "velodyne_sync")) if f.endswith(".bin")
    )
    onmap = []
    for s in scans:
        k = min(bisect.bisect_left(stamps, s), len(stamps) - 1)
        onmap.append(on_map(grid, *xy[k]))
    print("| robot | scans from first tracking | fixes/scan | on the map: scans | fixes/scan | error median, tracking | off the map: scans | fixes/scan | error median | p90 | max | off-map fixes unconfirmed |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for path in results:
        with open(path) as f:
            rows = list(csv.DictReader(f))
        by = {int(r["scan_index"]): r for r in rows}
        tracking = sorted(i for i, r in by.items() if r["status"] == "tracking")
        name = os.path.basename(os.path.dirname(path)) or path
        if not tracking:
            print(f"| {name} | 0 | - | - | - | - | - | - | - | - | - | - |")
            continue
        span = range(tracking[0], max(by) + 1)
        on = [i for i in span if i < len(onmap) and onmap[i]]
        off = [i for i in span if i < len(onmap) and not onmap[i]]
        on_err = [float(by[i]["error_m"]) for i in on if i in by and by[i]["status"] == "tracking"]
        off_fix = [by[i] for i in off if i in by]
        off_err = [float(r["error_m"]) for r in off_fix]
        unconf = sum(r["status"] == "unconfirmed" for r in off_fix)

        def share(sel):
            return f"{sum(i in by for i in sel) / len(sel):.3f}" if sel else "-"

        print(
            f"| {name} | {len(span)} | {share(span)} | {len(on)} | {share(on)} | {quantile(on_err, 0.5):.3f} m "
            f"| {len(off)} | {share(off)} | {quantile(off_err, 0.5):.3f} m | {quantile(off_err, 0.9):.3f} m "
            f"| {max(off_err) if off_err else float('nan'):.2f} m | {unconf} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
