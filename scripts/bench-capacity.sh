#!/usr/bin/env bash
# How many robots one daemon sustains on this machine: N robots streamed at once in real time (1.05–1.4 m/s,
# one scan per metre, so one localization update per metre each), the shipped pipeline (Scan Context coarse,
# deep-local-feature RANSAC + ICP fine with models/minkunext-tiny-sim.safetensors), for each N given.
# A count is sustained when every robot gets an update for (nearly) every scan, none is dropped by the
# latest-wins hand-off, and all end `tracking`.
#
#   cargo build --release && scripts/bench-capacity.sh 1 4 8 12 16
#   TRACKING=1 SPACING=0.125 scripts/bench-capacity.sh 1 4 8    # scan tracking on, scans at 10 Hz
#
# Prints a Markdown table, then scripts/onmap.py's table of each robot of the last count on and off the map;
# WORK=DIR keeps the world and the reports there. TRACKING=1 turns on [localizer.scan_tracking] (a fix for every
# scan once tracking); SPACING is the metres between scans (1: one per metre, 0.125: 10 Hz at 1.25 m/s); SCANS
# defaults to 60 m of driving; QUEUE is [ipc] scan_queue_depth (1: the default, latest wins).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=target/release/mcl-dlf
REPLAY=target/release/mcl-dlf-replay
SPACING=${SPACING:-1}
TRACKING=${TRACKING:-0}
QUEUE=${QUEUE:-1}
# The world and its drives: WORLD=demo MAPPING=2025-01-15,2025-02-04,2025-02-19 QUERY=2025-04-29 DRIVES=4 runs the
# demo's campus (its first query drive) instead of the tiny world.
WORLD=${WORLD:-tiny}
MAPPING=${MAPPING:-2025-01-15}
QUERY=${QUERY:-2025-02-04}
DRIVES=${DRIVES:-2}
# Metres between the robots' starting points along the drive (0: all from its start).
OFFSET_M=${OFFSET_M:-7}
SCANS=${SCANS:-$(python3 -c "print(round(60 / $SPACING))")}
WEIGHTS=${WEIGHTS:-models/minkunext-tiny-sim.safetensors}
PORT=${PORT:-9477}
COUNTS=("$@")
[ ${#COUNTS[@]} -gt 0 ] || COUNTS=(1 4 8 12 16)
WORK=${WORK:-$(mktemp -d)}
mkdir -p "$WORK"
[ -x "$BIN" ] && [ -x "$REPLAY" ] || { echo "build first: cargo build --release" >&2; exit 2; }

if [ ! -f "$WORK/world/.complete" ] || [ "$(cat "$WORK/world/.complete")" != "$WORLD $SPACING $DRIVES" ]; then
  "$BIN" simulate --world "$WORLD" --seed 1 --drives "$DRIVES" --scan-spacing "$SPACING" --force --out "$WORK/world" >/dev/null
  echo "$WORLD $SPACING $DRIVES" >"$WORK/world/.complete"
  rm -f "$WORK/map.safetensors"
fi
[ -f "$WORK/map.safetensors" ] ||
  "$BIN" map build --dataset "$WORK/world" --sessions "$MAPPING" --descriptor scancontext \
    --out "$WORK/map.safetensors" >/dev/null 2>&1
MAX=0; for n in "${COUNTS[@]}"; do [ "$n" -gt "$MAX" ] && MAX=$n; done
cat >"$WORK/daemon.toml" <<TOML
[ipc]
max_robots = $((MAX + 1))
scan_queue_depth = $QUEUE
[metrics]
listen = "127.0.0.1:$PORT"
[localizer.fine]
method = "dlf+icp"
[localizer.scan_tracking]
enabled = $([ "$TRACKING" = 1 ] && echo true || echo false)
TOML

echo "| robots | scans sent | fixes | fixes/scan | fixes/scan once tracking | scans dropped | of them while tracking | update mean ms | update p99 ms | tracking at end | median error tracking | median yaw error tracking | load avg |"
echo "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
for n in "${COUNTS[@]}"; do
  rm -rf "$WORK/state" "$WORK/run-$n"
  mkdir -p "$WORK/run-$n"
  "$BIN" serve --config "$WORK/daemon.toml" --map "$WORK/map.safetensors" --weights "$WEIGHTS" \
    --state-dir "$WORK/state" 2>"$WORK/run-$n/daemon.log" &
  daemon=$!
  for _ in $(seq 600); do grep -q serving "$WORK/run-$n/daemon.log" && break; sleep 0.1; done
  pids=()
  for i in $(seq 1 "$n"); do
    # Staggered starts along the drive so the robots do not all ask for the same node at once.
    "$REPLAY" --dataset "$WORK/world" --session "$QUERY" --robot "cap$i" --rate 1 \
      --start-scan $(python3 -c "print(round(($i * $OFFSET_M) % 40 / $SPACING))") --max-scans "$SCANS" --json --out "$WORK/run-$n/cap$i" \
      >"$WORK/run-$n/cap$i.json" 2>"$WORK/run-$n/cap$i.log" &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || true; done
  load=$(cut -d' ' -f1 /proc/loadavg)
  curl -s "http://127.0.0.1:$PORT/metrics" >"$WORK/run-$n/metrics.txt" || true
  kill -TERM "$daemon"; wait "$daemon" || true
  python3 - "$WORK/run-$n" "$n" "$load" <<'PY'
import json, re, sys, pathlib
run, n, load = pathlib.Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
import csv
sent = fixes = tracking = dropped_tracking = 0
after_scans = after_fixes = 0
errors = []
yaw_errors = []
for i in range(1, n + 1):
    try:
        s = json.loads((run / f"cap{i}.json").read_text())
    except Exception:
        continue
    sent += s["scans_sent"]; fixes += s["fixes"]; tracking += s["final_status"] == "tracking"
    dropped_tracking += s.get("drop_notices_tracking", 0)
    if s.get("median_error_tracking_m") is not None:
        errors.append(s["median_error_tracking_m"])
    # Fixes per scan from the robot's first tracking fix on (results.csv: one row per fix, by scan index).
    try:
        rows = list(csv.DictReader(open(run / f"cap{i}" / "results.csv")))
    except Exception:
        rows = []
    yaw_errors += [abs(float(r["error_yaw_deg"])) for r in rows if r["status"] == "tracking"]
    first = next((int(r["scan_index"]) for r in rows if r["status"] == "tracking"), None)
    if first is not None:
        last = int(rows[-1]["scan_index"])
        after_scans += last - first + 1
        after_fixes += len({int(r["scan_index"]) for r in rows if int(r["scan_index"]) >= first})
m = (run / "metrics.txt").read_text() if (run / "metrics.txt").exists() else ""
def total(name):
    return sum(float(v) for v in re.findall(rf'^mcl_dlf_{name}{{[^}}]*}} ([0-9.e+-]+)', m, re.M))
dropped = total("scans_dropped_total")
lat_sum, lat_n = total("update_latency_seconds_sum"), total("update_latency_seconds_count")
mean_ms = 1000 * lat_sum / lat_n if lat_n else float("nan")
# p99 from the latency histogram's buckets (upper bound of the bucket that holds the 99th percentile).
buckets = {}
for le, v in re.findall(r'^mcl_dlf_update_latency_seconds_bucket{[^}]*le="([^"]+)"[^}]*} ([0-9.e+-]+)', m, re.M):
    buckets[le] = buckets.get(le, 0.0) + float(v)
p99 = float("nan")
for le, c in sorted(((float(k), v) for k, v in buckets.items() if k != "+Inf")):
    if lat_n and c >= 0.99 * lat_n:
        p99 = 1000 * le
        break
ratio = fixes / sent if sent else float("nan")
after = after_fixes / after_scans if after_scans else float("nan")
err = sorted(errors)[len(errors) // 2] if errors else float("nan")
yaw = sorted(yaw_errors)[len(yaw_errors) // 2] if yaw_errors else float("nan")
print(f"| {n} | {sent} | {fixes} | {ratio:.2f} | {after:.2f} | {int(dropped)} | {dropped_tracking} | {mean_ms:.0f} | {p99:.0f} | {tracking}/{n} | {err:.3f} m | {yaw:.3f}° | {load} |")
PY
done

# On and off the map, scan by scan from the ground truth (within 5 m of a mapping drive's pose), for every robot of
# the last count: the fixes per scan from its first tracking fix, and the errors.
last=${COUNTS[${#COUNTS[@]}-1]}
echo
python3 scripts/onmap.py "$WORK/world" "$QUERY" "$MAPPING" "$WORK/run-$last"/cap*/results.csv || true
