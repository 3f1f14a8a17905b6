#!/usr/bin/env bash
# The fleet over zenoh, measured between network namespaces joined by veth pairs to a bridge (as
# tests/fleet_netns.rs builds them): a router host (10.77.0.1, `mcl-dlf router`), daemon hosts A (.2) and B (.3),
# and a robot host (.4) whose clients reach the daemons through the router only. Needs root.
#
#   cargo build --release && sudo scripts/bench-fleet.sh
#
# 1. Latency, in lock-step (`mcl-dlf-replay --rate max`), for a robot on the robot host over zenoh in each payload
#    encoding, beside the same drive over iceoryx2 on A's own host (before and after): scan published → its fix
#    received (the transport and the update), and odometry published → its pose received (the daemon answers
#    odometry at once on its IPC thread: the transport's round trip).
# 2. Capacity: robots streamed at 10 Hz (scans 0.125 m apart at ~1.25 m/s, scan tracking on, fixes at scan
#    rate) through one daemon limited to one core (`taskset -c 0`), then through two daemons on one core each
#    (-c 0, -c 1), for each count in ONE_COUNTS and TWO_COUNTS. A count is held when every robot gets
#    ≥ 0.95 fixes per scan once tracking and all end `tracking`. The replay clients are not pinned: they share
#    the two cores with the daemons in both cases (so the single daemon also has the second core's leftovers
#    for its clients, which favours the baseline).
#
# WORK=DIR keeps the world and the reports; ONE_COUNTS / TWO_COUNTS (space-separated) pick the counts; SCANS is
# the scans per robot (default 240: 30 m); LAT_SCANS the lock-step scans per latency run (default 100); LATENCY=0
# skips part 1.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=$PWD/target/release/mcl-dlf
REPLAY=$PWD/target/release/mcl-dlf-replay
[ -x "$BIN" ] && [ -x "$REPLAY" ] || { echo "build first: cargo build --release" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "network namespaces need root" >&2; exit 2; }
WORK=${WORK:-$(mktemp -d)}
WORK=$(mkdir -p "$WORK" && cd "$WORK" && pwd)
ONE_COUNTS=${ONE_COUNTS:-"2 3 4"}
TWO_COUNTS=${TWO_COUNTS:-"4 6 8"}
SCANS=${SCANS:-240}
LAT_SCANS=${LAT_SCANS:-100}
LATENCY=${LATENCY:-1}
ROUTER=tcp/10.77.0.1:7447
PREFIX=bench-fleet
P=bf$$
P=${P:0:8}

cleanup() {
  pkill -P $$ 2>/dev/null || true
  for h in rt a b h br; do ip netns del "$P$h" 2>/dev/null || true; done
}
trap cleanup EXIT

ip netns add "${P}br"
ip -n "${P}br" link add br0 type bridge
ip -n "${P}br" link set br0 up
octet=1
for h in rt a b h; do
  ip netns add "$P$h"
  ip link add "$P${h}0" type veth peer name "$P${h}1"
  ip link set "$P${h}0" netns "$P$h"
  ip link set "$P${h}1" netns "${P}br"
  ip -n "$P$h" link set "$P${h}0" name eth0
  ip -n "$P$h" addr add "10.77.0.$octet/24" dev eth0
  ip -n "$P$h" link set eth0 up
  ip -n "$P$h" link set lo up
  ip -n "${P}br" link set "$P${h}1" master br0
  ip -n "${P}br" link set "$P${h}1" up
  octet=$((octet + 1))
done
# in_ns HOST CMD...: runs CMD in HOST's namespace in place of the calling (sub)shell; call it as `( in_ns ... )`
# (so that `$!` of `( in_ns ... ) &` is the program itself, and a signal to it reaches the program).
in_ns() { local h=$1; shift; exec ip netns exec "$P$h" "$@"; }

if [ ! -f "$WORK/world/.complete" ]; then
  "$BIN" simulate --world tiny --seed 1 --drives 2 --scan-spacing 0.125 --force --out "$WORK/world" >/dev/null
  touch "$WORK/world/.complete"
fi
[ -f "$WORK/map.safetensors" ] ||
  "$BIN" map build --dataset "$WORK/world" --sessions 2025-01-15 --descriptor scancontext --spacing 1 \
    --out "$WORK/map.safetensors" >/dev/null 2>&1

( in_ns rt "$BIN" router --listen "$ROUTER" ) 2>"$WORK/router.log" &
for _ in $(seq 100); do grep -q listening "$WORK/router.log" && break; sleep 0.1; done

# daemon HOST CORE: starts `serve` in HOST's namespace on CORE, with its own iceoryx2 folder; sets DAEMON_PID.
daemon() {
  local host=$1 core=$2 dir="$WORK/$1"
  rm -rf "$dir/state"; mkdir -p "$dir/ipc"
  cat >"$dir/daemon.toml" <<TOML
workers = 1
[ipc]
max_robots = 64
[localizer.scan_tracking]
enabled = true
[zenoh]
enabled = true
mode = "client"
connect = ["$ROUTER"]
prefix = "$PREFIX"
TOML
  ( MCL_DLF_IPC_ROOT="$dir/ipc" in_ns "$host" taskset -c "$core" "$BIN" serve --config "$dir/daemon.toml" \
    --map "$WORK/map.safetensors" --state-dir "$dir/state" ) 2>"$dir/daemon.log" &
  DAEMON_PID=$!
  for _ in $(seq 600); do grep -q serving "$dir/daemon.log" && break; sleep 0.1; done
}

if [ "$LATENCY" = 1 ]; then
echo "## Scan → fix latency, lock-step, $LAT_SCANS scans (tiny world, Scan Context + ICP, scan tracking on)"
echo
echo "| transport | path | encoding | scan → fix median ms | mean ms | max ms | fixes | odometry → pose round trip median ms | max ms |"
echo "|---|---|---|---:|---:|---:|---:|---:|---:|"
daemon a 0
lat() {
  python3 - "$1" "$2" "$3" "$4" <<'PY'
import json, sys
t, path, enc, f = sys.argv[1:]
s = json.load(open(f))
l = s["fix_latency_ms"] or {}
o = s.get("odometry_rtt_ms") or {}
nan = float("nan")
print(f"| {t} | {path} | {enc} | {l.get('median', nan):.2f} | {l.get('mean', nan):.2f} | {l.get('max', nan):.2f} | {s['fixes']} "
      f"| {o.get('median', nan):.3f} | {o.get('max', nan):.3f} |")
PY
}
common=(--dataset "$WORK/world" --session 2025-02-04 --rate max --odometry-per-scan --max-scans "$LAT_SCANS"
  --settle-s 1 --json --wait-daemon-s 30)
# A first drive, not reported, fills the fine stage's cache of prepared node targets (every run after it finds
# the same nodes prepared); iceoryx2 is measured first and again last.
( MCL_DLF_IPC_ROOT="$WORK/a/ipc" in_ns a "$REPLAY" "${common[@]}" --robot warm-up --out "$WORK/lat-warm" ) \
  >/dev/null 2>"$WORK/lat-warm.log"
ipc_latency() {
  ( MCL_DLF_IPC_ROOT="$WORK/a/ipc" in_ns a "$REPLAY" "${common[@]}" --robot "lat-ipc$1" --out "$WORK/lat-ipc$1" ) \
    >"$WORK/lat-ipc$1.json" 2>"$WORK/lat-ipc$1.log"
  lat iceoryx2 "one host" "shared memory" "$WORK/lat-ipc$1.json"
}
ipc_latency 1
for enc in f32 f16 quantized quantized+lz4; do
  flags=(--encoding "${enc%+lz4}")
  [ "$enc" = "${enc%+lz4}" ] && flags+=(--no-lz4)
  ( in_ns h "$REPLAY" "${common[@]}" --robot "lat-${enc//+/-}" --transport zenoh --connect "$ROUTER" \
    --prefix "$PREFIX" "${flags[@]}" --out "$WORK/lat-$enc" ) >"$WORK/lat-$enc.json" 2>"$WORK/lat-$enc.log"
  lat zenoh "robot host → router → A (veth)" "$enc" "$WORK/lat-$enc.json"
done
ipc_latency 2
kill -TERM "$DAEMON_PID" 2>/dev/null || true; wait "$DAEMON_PID" || true
fi


# capacity DAEMONS N: N robots at 10 Hz from the robot host over zenoh; prints a table row.
capacity() {
  local daemons=$1 n=$2 run="$WORK/cap-$1-$2" pids=() dpids=()
  rm -rf "$run"; mkdir -p "$run"
  daemon a 0; dpids+=("$DAEMON_PID")
  [ "$daemons" = 2 ] && { daemon b 1; dpids+=("$DAEMON_PID"); }
  ( in_ns rt "$BIN" watch --connect "$ROUTER" --prefix "$PREFIX" --json --for-s 600 ) >"$run/watch.jsonl" 2>/dev/null &
  local watch=$!
  for i in $(seq 1 "$n"); do
    ( in_ns h "$REPLAY" --dataset "$WORK/world" --session 2025-02-04 --robot "cap$i" --rate 1 \
      --start-scan $(((i * 56) % 320)) --max-scans "$SCANS" --json --wait-daemon-s 30 \
      --transport zenoh --connect "$ROUTER" --prefix "$PREFIX" --out "$run/cap$i" ) \
      >"$run/cap$i.json" 2>"$run/cap$i.log" &
    pids+=($!)
    sleep 0.2
  done
  for p in "${pids[@]}"; do wait "$p" || true; done
  local load; load=$(cut -d' ' -f1 /proc/loadavg)
  kill "$watch" 2>/dev/null || true
  for d in "${dpids[@]}"; do kill -TERM "$d" 2>/dev/null || true; wait "$d" || true; done
  python3 - "$run" "$daemons" "$n" "$load" <<'PY'
import csv, json, pathlib, sys
from collections import Counter
run, daemons, n, load = pathlib.Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), sys.argv[4]
ratios, tracking, sent, fixes = [], 0, 0, 0
for i in range(1, n + 1):
    try:
        s = json.loads((run / f"cap{i}.json").read_text())
        rows = list(csv.DictReader(open(run / f"cap{i}" / "results.csv")))
    except Exception:
        ratios.append(0.0)
        continue
    sent += s["scans_sent"]; fixes += s["fixes"]; tracking += s["final_status"] == "tracking"
    first = next((int(r["scan_index"]) for r in rows if r["status"] == "tracking"), None)
    if first is None:
        ratios.append(0.0)
        continue
    last = int(rows[-1]["scan_index"])
    got = len({int(r["scan_index"]) for r in rows if int(r["scan_index"]) >= first})
    ratios.append(got / (last - first + 1))
owners = {}
for line in open(run / "watch.jsonl"):
    try:
        v = json.loads(line)
    except ValueError:
        continue
    owners[v["robot"]] = v["daemon"][:8]
split = "/".join(str(c) for _, c in sorted(Counter(owners.values()).items()))
json.dump({"daemons": int(daemons), "robots": n, "ratios": ratios, "tracking": tracking, "split": split,
           "fixes_per_scan": fixes / max(sent, 1), "load": load}, open(run / "ratios.json", "w"))
PY
}

echo
echo "## Robots at 10 Hz: one daemon on one core, two daemons on one core each"
echo
for n in $ONE_COUNTS; do capacity 1 "$n"; done
for n in $TWO_COUNTS; do capacity 2 "$n"; done
# Robot capN starts at the same scan in every run, and its fixes per scan once tracking depend on its stretch of
# the drive too (scan tracking disarms where the map does not support it, and the update falls back to one per
# metre): each robot is compared with the best it reached in any run of this bench (its uncontended figure, from
# the runs with the fewest robots per core). A count is held when every robot keeps >= 0.95 of that and all end
# tracking.
python3 - "$WORK" <<'PY'
import json, pathlib, sys
runs = sorted((json.loads(p.read_text()) for p in pathlib.Path(sys.argv[1]).glob("cap-*/ratios.json")),
              key=lambda r: (r["daemons"], r["robots"]))
best = {}
for r in runs:
    for i, v in enumerate(r["ratios"]):
        best[i] = max(best.get(i, 0.0), v)
print("| daemons | robots | split | fixes/scan | fixes/scan once tracking (mean) | worst robot, of its best | tracking at end | held | load avg |")
print("|---:|---:|---|---:|---:|---:|---:|---|---:|")
for r in runs:
    rel = [v / best[i] if best[i] > 0 else 0.0 for i, v in enumerate(r["ratios"])]
    held = "yes" if min(rel) >= 0.95 and r["tracking"] == r["robots"] else "no"
    n = r["robots"]
    print(f"| {r['daemons']} | {n} | {r['split']} | {r['fixes_per_scan']:.2f} | {sum(r['ratios']) / n:.3f} | "
          f"{min(rel):.3f} | {r['tracking']}/{n} | {held} | {r['load']} |")
PY
