#!/usr/bin/env bash
# Chaos run: ROBOTS robots replayed at once, in real time × RATE, while the daemon is SIGKILLed at random moments
# (every MIN_S..MAX_S seconds) and restarted, KILLS times; half-way one client is SIGKILLed mid-publish too and a
# new one takes its robot over. After every restart it reports: whether the state file left by the killed daemon
# is valid, how long the restart took (a stale shared-memory segment would stop it), which robots resumed from
# their saved pose, how far each robot that was tracked at the kill (`tracking` or `unconfirmed`, within 3 m of the
# ground truth) drove on the map (within 5 m of a mapping drive's pose) until it was tracking again (within 3 m),
# and whether any client hung (no fix for HANG_S seconds while the daemon served). A robot not tracked at the kill
# (still in global localization) is shown as such: crash recovery cannot owe it a track it did not have. One that
# drives off the map and is not back on it for 20 m before the next kill is "held" while its fixes stay within 3 m
# of the truth (nothing can confirm a track there), or "carried" when the restart neither moved its pose nor changed
# its drift (the first error after the restart within 1 m of the last before it, the error growing per metre no
# faster than over the 10 fixes before it, +0.01 m/m), though its dead reckoning took it past 3 m; anything else
# fails. ANALYSE_ONLY=1 WORK=DIR re-reads an earlier run's DIR/run. The pipeline is the shipped one (Scan Context coarse, DLF + ICP fine with WEIGHTS), on the
# demo's map and query drive: the map from the three winter drives (MAP_SESSIONS), the robots replaying QUERY (June,
# 88 % of it within 5 m of a mapping drive; a single mapping drive covers only a quarter of any other drive).
#
#   cargo build --release && scripts/chaos.sh              # 20 kills, 3 robots, the demo world (seed 1)
#
# Environment: DOCKED=1 MAP_SESSIONS=2025-01-15,2025-02-04,2025-02-19 QUERY=2025-06-15 KILLS=20 ROBOTS=3 RATE=2 MIN_S=12 MAX_S=22 HANG_S=30 WORLD=demo SPACING=2 SEED=1 WORK=DIR
# WEIGHTS=models/minkunext-tiny-sim.safetensors BIN=target/release/mcl-dlf REPLAY=target/release/mcl-dlf-replay. Writes WORK/chaos.md (the table) and
# WORK/chaos.json; the exit status is 0 when every restart holds: a valid state file, the daemon serving again,
# every robot tracking within 20 m of driving, no hung client.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/mcl-dlf}
REPLAY=${REPLAY:-target/release/mcl-dlf-replay}
MAP_SESSIONS=${MAP_SESSIONS:-2025-01-15,2025-02-04,2025-02-19}
QUERY=${QUERY:-2025-06-15}
KILLS=${KILLS:-20}
ROBOTS=${ROBOTS:-3}
RATE=${RATE:-2}
MIN_S=${MIN_S:-12}
MAX_S=${MAX_S:-22}
HANG_S=${HANG_S:-30}
WORLD=${WORLD:-demo}
SPACING=${SPACING:-2}
SEED=${SEED:-1}
# WEIGHTS= (empty) runs ICP as the fine stage instead (no network: what a debug build manages).
WEIGHTS=${WEIGHTS-models/minkunext-tiny-sim.safetensors}
weights_args=()
[ -n "$WEIGHTS" ] && weights_args=(--weights "$WEIGHTS")
WORK=${WORK:-$(mktemp -d)}
mkdir -p "$WORK"
[ -x "$BIN" ] && [ -x "$REPLAY" ] || { echo "build first: cargo build --release" >&2; exit 2; }
now_ms() { date +%s%3N; }

# The analysis of WORK/run (the table, WORK/chaos.md, WORK/chaos.json); its status is the run's. ANALYSE_ONLY=1
# runs it alone on an earlier run's WORK.
analyse() {
# Shared-memory files of this run still there once every process of it has ended: stale segments. Not iceoryx2's
# node-id counter (*.global_mgmt), which it keeps for every later node by design (one per shared-memory prefix:
# with MCL_DLF_IPC_ROOT naming a folder, this run may be the first to make its prefix's).
if [ "${ANALYSE_ONLY:-0}" = 1 ]; then
  # Counted when the run ended (files made since then are not the run's).
  stale=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["stale_shm_files_after"])' \
    "$WORK/chaos.json" 2>/dev/null || echo 0)
else
  stale=$(find /dev/shm -maxdepth 1 -name 'iox2_*' ! -name '*.global_mgmt' -newer "$WORK/run/.start" 2>/dev/null | wc -l)
fi

python3 - "$WORK/run" "$HANG_S" "$WORK" "$stale" "$MAP_SESSIONS" <<'PY'
import glob, json, math, os, re, sys
run, hang_s, work, stale = sys.argv[1], float(sys.argv[2]), sys.argv[3], int(sys.argv[4])
# Where the map is: the mapping drives' ground truth (every 10th pose, in the map frame: y is the file's negated),
# hashed in 5-m cells. A robot farther than 5 m from all of it is off the map (the localizer's OFF_MAP_M), where
# nothing can confirm a track: only the metres driven on the map count toward the 20.
OFF_MAP_M = 5.0
cells = {}
for session in sys.argv[5].split(","):
    for i, l in enumerate(open(os.path.join(work, "world", "ground_truth", f"groundtruth_{session}.csv"))):
        f = l.split(",")
        if i % 10 == 0 and len(f) > 2:
            x, y = float(f[1]), -float(f[2])
            cells.setdefault((math.floor(x / OFF_MAP_M), math.floor(y / OFF_MAP_M)), []).append((x, y))

def on_map(p):
    cx, cy = math.floor(p[0] / OFF_MAP_M), math.floor(p[1] / OFF_MAP_M)
    return any(math.dist(p, q) <= OFF_MAP_M for dx in (-1, 0, 1) for dy in (-1, 0, 1)
               for q in cells.get((cx + dx, cy + dy), []))

def on_map_metres(pts):
    """The length of the path through `pts` driven on the map (each segment judged at its midpoint)."""
    return sum(math.dist(a, b) for a, b in zip(pts, pts[1:])
               if on_map(((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)))

def path_metres(fx):
    """The length of the ground-truth path through the fixes `fx`."""
    pts = [f[3] for f in fx if f[3]]
    return sum(math.dist(a, b) for a, b in zip(pts, pts[1:]))

def drift(fx):
    """How the error grew per metre driven over the fixes `fx` (None over less than 10 m)."""
    fx = [f for f in fx if f[2] is not None and f[3]]
    metres = path_metres(fx)
    return (fx[-1][2] - fx[0][2]) / metres if len(fx) > 1 and metres >= 10.0 else None

def carried(before, after):
    """The track went on across the restart as it was: the first error after it within 1 m of the last before,
    and the error growing per metre no faster after it than over the 10 fixes before it (+0.01 m/m). A text
    saying so, or None."""
    if not after or after[0][2] is None or before[-1][2] is None:
        return None
    was, now = drift(before[-10:]), drift(after)
    if abs(after[0][2] - before[-1][2]) > 1.0 or was is None or now is None or now > max(was, 0.0) + 0.01:
        return None
    return (f"error {before[-1][2]:.1f} -> {after[-1][2]:.1f} m, {now * 100:.1f} cm per metre after the restart, "
            f"{was * 100:.1f} before")

events = [json.loads(l) for l in open(os.path.join(run, "events.jsonl"))]
fixes = {}  # robot -> [(unix_ms, status, error_m, gt, drive_done)]
for path in sorted(glob.glob(os.path.join(run, "*.progress"))):
    robot = os.path.basename(path).split("-")[0]
    for l in open(path):
        if l.startswith("{") and '"unix_ms"' in l:
            d = json.loads(l)
            fixes.setdefault(robot, []).append(
                (d["unix_ms"], d["status"], d["error_m"], d["gt"], d["scan"] >= d["scans"]))
for v in fixes.values():
    v.sort(key=lambda f: f[0])
starts = {e["n"]: e for e in events if e["event"] == "start"}
rows, ok_all = [], True
for k in (e for e in events if e["event"] == "kill"):
    n, t_kill = k["n"], k["unix_ms"]
    start = starts.get(n, {"serving": False, "unix_ms": t_kill, "t0_ms": t_kill})
    t_up = start["unix_ms"]
    t_next = starts.get(n + 1, {}).get("t0_ms", float("inf"))
    log = open(os.path.join(run, f"daemon-{n}.log")).read()
    resumed = sorted(set(re.findall(r'resumed from the saved pose.*robot="([^"]+)"', log)))
    dists, hung = {}, []
    for robot, fx in sorted(fixes.items()):
        before = [f for f in fx if f[0] < t_kill and f[3]]
        after = [f for f in fx if t_up <= f[0] < t_next]
        if not before or (not after and fx[-1][4] and fx[-1][0] < t_kill):
            dists[robot] = None  # not started yet, or its drive had ended
            continue
        # Tracked at the kill: `tracking`, or `unconfirmed` (a track without support at its last update, as
        # off the map), within 3 m of the ground truth.
        if not (before[-1][1] in ("tracking", "unconfirmed") and before[-1][2] is not None
                and before[-1][2] <= 3.0):
            dists[robot] = "not tracking at the kill"
            continue
        back = next((f for f in after if f[1] == "tracking" and f[2] is not None and f[2] <= 3.0 and f[3]), None)
        if back is None:
            # Not confirmed before the next kill, which came before the robot had driven 20 m on the map (the
            # rest off it, dead-reckoned): held when every fix stayed within 3 m of the truth; carried when the
            # restart neither moved its pose nor changed its drift, though the drift took it past 3 m.
            pts = [before[-1][3]] + [f[3] for f in after if f[3]]
            metres = on_map_metres(pts)
            held = after and all(f[2] is not None and f[2] <= 3.0 for f in after) and metres <= 20.0
            if held:
                dists[robot] = f"held off the map ({metres:.1f} m on it)"
            elif metres <= 20.0 and (c := carried(before, after)):
                dists[robot] = f"carried off the map ({metres:.1f} m on it; {c})"
            else:
                dists[robot] = math.inf
        else:
            pts = [before[-1][3]] + [f[3] for f in after if f[0] <= back[0] and f[3]]
            dists[robot] = on_map_metres(pts)
        # Hung: no answer at all for HANG_S seconds of the daemon serving (or for a whole shorter window).
        first = after[0][0] if after else min(t_next, max(f[0] for f in fx) + hang_s * 1000)
        if not after or (first - t_up) / 1000 > hang_s:
            hung.append(robot)
    finite = [d for d in dists.values() if isinstance(d, float)]
    row_ok = bool(k["state_valid"] and start["serving"] and all(d <= 20.0 for d in finite) and not hung)
    ok_all &= row_ok
    rows.append({
        "restart": n, "state_valid": k["state_valid"], "serving": start["serving"],
        "restart_s": (t_up - start["t0_ms"]) / 1000, "resumed_from_saved_pose": resumed,
        "metres_to_tracking": {r: (d if not isinstance(d, float) or math.isfinite(d) else "never")
                               for r, d in dists.items()},
        "hung_clients": hung, "ok": row_ok,
    })
killed = [e for e in events if e["event"] == "client_killed"]
cleanup = sum(len(re.findall(r"removed (?:stale iceoryx2 )?resources of \d+ dead", open(p).read()))
              for p in glob.glob(os.path.join(run, "daemon-*.log")))
took_over = sum("session granted to a new client" in open(p).read()
                for p in glob.glob(os.path.join(run, "daemon-*.log")))
summary = {"restarts": len(rows), "restarts_ok": sum(r["ok"] for r in rows), "client_killed": killed,
           "dead_client_cleanups_logged": cleanup, "sessions_taken_over": took_over,
           "stale_shm_files_after": stale, "rows": rows, "ok": ok_all and len(rows) > 0 and stale == 0}
fmt = lambda d: "–" if d is None else (d if isinstance(d, str) else f"{d:.1f}")
out = ["| restart | state file | serving again (s) | resumed from saved pose | metres on the map to tracking | hung clients |",
       "|---:|---|---:|---|---|---:|"]
for r in rows:
    m = ", ".join(f"{k} {fmt(v)}" for k, v in r["metres_to_tracking"].items())
    out.append(f"| {r['restart']} | {'valid' if r['state_valid'] else 'INVALID'} | "
               f"{r['restart_s']:.1f}{'' if r['serving'] else ' FAILED'} | "
               f"{', '.join(r['resumed_from_saved_pose']) or '–'} | {m} | {len(r['hung_clients'])} |")
tracked = [d for r in rows for d in r["metres_to_tracking"].values() if not isinstance(d, str) and d is not None]
lost = sum(d == "not tracking at the kill" for r in rows for d in r["metres_to_tracking"].values())
held = sum(isinstance(d, str) and d.startswith(("held", "carried")) for r in rows
           for d in r["metres_to_tracking"].values())
summary["tracking_at_kill"] = len(tracked) + held + sum(
    d == "never" for r in rows for d in r["metres_to_tracking"].values())
summary["held_off_the_map"] = held
summary["not_tracking_at_kill"] = lost
summary["max_metres_to_tracking"] = max(tracked) if tracked else None
out.append("")
out.append(f"Robots tracked at a kill (tracking or unconfirmed, within 3 m): {summary['tracking_at_kill']}; "
           f"back to tracking within {summary['max_metres_to_tracking'] or 0:.1f} m driven on the map at most; "
           f"held or carried off the map until the next kill: {held}; not tracking at a kill "
           f"(global localization not finished): {lost}.")
out.append(f"{summary['restarts_ok']} of {summary['restarts']} restarts hold every bound; {len(killed)} client "
           f"SIGKILLed mid-publish, sessions taken over by a new client: {took_over}; dead-process cleanups "
           f"logged: {cleanup}; iceoryx2 shared-memory files of the run left after it: {stale}.")
json.dump(summary, open(os.path.join(work, "chaos.json"), "w"), indent=1)
open(os.path.join(work, "chaos.md"), "w").write("\n".join(out) + "\n")
print("\n".join(out))
sys.exit(0 if summary["ok"] else 1)
PY
}
[ "${ANALYSE_ONLY:-0}" = 1 ] && { analyse; exit $?; }

if [ ! -f "$WORK/world/.complete" ]; then
  "$BIN" simulate --world "$WORLD" --seed "$SEED" --drives 5 --scan-spacing "$SPACING" --force \
    --out "$WORK/world" >/dev/null
  touch "$WORK/world/.complete"
fi
# The map is calibrated for the fine stage the daemon runs (its acceptance thresholds).
calibrate=(--calibrate icp)
[ -n "$WEIGHTS" ] && calibrate=(--local-weights "$WEIGHTS" --calibrate dlf+icp)
[ -f "$WORK/map.safetensors" ] ||
  "$BIN" map build --dataset "$WORK/world" --sessions "$MAP_SESSIONS" --descriptor scancontext "${calibrate[@]}" \
    --out "$WORK/map.safetensors" >/dev/null 2>&1
cat >"$WORK/daemon.toml" <<TOML
[ipc]
housekeeping_s = 0.5
session_lease_s = 3.0
[resume]
checkpoint_s = 1.0
[localizer.fine]
method = "$([ -n "$WEIGHTS" ] && echo dlf+icp || echo icp)"
TOML
rm -rf "$WORK/state" "$WORK/run"
mkdir -p "$WORK/run"
EVENTS="$WORK/run/events.jsonl"
: >"$EVENTS"
touch "$WORK/run/.start"

daemon=0
# Starts daemon number $1 and waits until it serves; records how long that took (or that it failed).
start_daemon() {
  local log="$WORK/run/daemon-$1.log" t0 up=false
  t0=$(now_ms)
  "$BIN" serve --config "$WORK/daemon.toml" --map "$WORK/map.safetensors" "${weights_args[@]}" \
    --state-dir "$WORK/state" 2>"$log" &
  daemon=$!
  for _ in $(seq 600); do
    if grep -q "serving robots" "$log"; then up=true; break; fi
    kill -0 "$daemon" 2>/dev/null || break
    sleep 0.1
  done
  echo "{\"event\":\"start\",\"n\":$1,\"t0_ms\":$t0,\"unix_ms\":$(now_ms),\"serving\":$up}" >>"$EVENTS"
}

replay() { # robot, start scan
  "$REPLAY" --dataset "$WORK/world" --session "$QUERY" --robot "$1" --rate "$RATE" --start-scan "$2" \
    --progress --reconnect-s 2 --wait-daemon-s 30 --json --settle-s 2 "${hint_args[@]}" --out "$WORK/run/$1-$2" \
    >"$WORK/run/$1-$2.progress" 2>"$WORK/run/$1-$2.err" &
  echo "{\"event\":\"client\",\"robot\":\"$1\",\"start_scan\":$2,\"pid\":$!,\"unix_ms\":$(now_ms)}" >>"$EVENTS"
  clients+=($!)
}

start_daemon 0
if ! grep -q "serving robots" "$WORK/run/daemon-0.log"; then
  echo "the daemon did not start (another one running?):" >&2
  cat "$WORK/run/daemon-0.log" >&2
  exit 2
fi
clients=()
# Robots start from a known pose (a dock: the ground truth of their first scan) unless DOCKED=0, so that a kill
# finds them tracking; global localization from nothing is another matter (docs/RESULTS.md).
hint_args=()
[ "${DOCKED:-1}" = 1 ] && hint_args=(--hint-ground-truth)
for i in $(seq 1 "$ROBOTS"); do replay "c$i" $(((i - 1) * 12)); done
# The client that takes a robot over mid-drive gets no dock pose: the daemon's estimate carries on.
hint_args=()
victim_pid=${clients[$((ROBOTS - 1))]}

pause() { sleep "$(python3 -c "import random; print(random.uniform($1, $2))")"; }
victim_file="$WORK/run/c$ROBOTS-$(((ROBOTS - 1) * 12)).progress"
for k in $(seq 1 "$KILLS"); do
  if [ "$k" -eq $(((KILLS + 1) / 2)) ]; then
    # Half-way, between two daemon kills: a client SIGKILLed mid-publish, and a new process that takes its
    # robot over (after the session lease) where it was.
    pause "$((MIN_S / 2))" "$((MAX_S / 2))"
    at=$(python3 - "$victim_file" <<'PY'
import json, sys
lines = [json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")]
print(lines[-1]["scan"] if lines else 0)
PY
)
    kill -9 "$victim_pid" 2>/dev/null || true
    echo "{\"event\":\"client_killed\",\"robot\":\"c$ROBOTS\",\"at_scan\":$at,\"unix_ms\":$(now_ms)}" >>"$EVENTS"
    replay "c$ROBOTS" $(((ROBOTS - 1) * 12 + at))
    pause "$((MIN_S / 2))" "$((MAX_S / 2))"
  else
    pause "$MIN_S" "$MAX_S"
  fi
  kill -9 "$daemon" 2>/dev/null || true
  wait "$daemon" 2>/dev/null || true
  valid=$(python3 - "$WORK/state/robots.json" <<'PY'
import json, sys
try:
    s = json.load(open(sys.argv[1]))
    ok = s["version"] == 1 and isinstance(s["robots"], list) and all(
        len(r["pose"]) == 7 and r["id"] for r in s["robots"])
    print("true" if ok else "false")
except Exception:
    print("false")
PY
)
  echo "{\"event\":\"kill\",\"n\":$k,\"unix_ms\":$(now_ms),\"state_valid\":$valid}" >>"$EVENTS"
  start_daemon "$k"
done
sleep "$MAX_S"
for p in "${clients[@]}"; do kill "$p" 2>/dev/null || true; done
for p in "${clients[@]}"; do wait "$p" 2>/dev/null || true; done
kill -TERM "$daemon" 2>/dev/null || true
wait "$daemon" 2>/dev/null || true
analyse
