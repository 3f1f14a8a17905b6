#!/usr/bin/env bash
# Soak run: ROBOTS robots replayed in a loop in real time (each drive starts again, with a reset to global
# localization, when it ends) for MINUTES minutes against one daemon, after a WARMUP_S warm-up that is not sampled
# (every robot's first pass, the map's pages first read). Every SAMPLE_S seconds it samples the daemon's resident
# memory (and its anonymous part), its iceoryx2 shared memory, its open file descriptors, and from its metrics
# endpoint the fixes per scan and the update latency p50 / p99 of that interval and of the trailing WINDOW
# samples (a p99 of one minute is the 3rd-slowest of ~300 updates: too few to compare). It holds when the
# anonymous resident memory and the p99, each over the trailing WINDOW samples (memory: their mean), grow less than
# 5 % from the second sample to the last. ANALYSE_ONLY=1 WORK=DIR re-reads an earlier run's DIR/soak.csv. To tell a
# daemon whose work grows from a busy machine it also records the daemon's CPU time per update, the machine's stolen
# time and the fine stage's cache misses.
#
#   cargo build --release && scripts/soak.sh                # 8 robots, 20 minutes, the tiny world
#
# Environment: ROBOTS=8 MINUTES=20 SAMPLE_S=60 WARMUP_S=120 WINDOW=5 WORK=DIR PORT=9478 ARENAS=2 (ipc.allocator_arenas)
# BIN=target/release/mcl-dlf REPLAY=target/release/mcl-dlf-replay. Writes WORK/soak.csv, WORK/soak.md (the table)
# and WORK/soak.svg (the plot); the exit status is 0 when it holds.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/release/mcl-dlf}
REPLAY=${REPLAY:-target/release/mcl-dlf-replay}
ROBOTS=${ROBOTS:-8}
MINUTES=${MINUTES:-20}
SAMPLE_S=${SAMPLE_S:-60}
WARMUP_S=${WARMUP_S:-120}
WINDOW=${WINDOW:-5}
PORT=${PORT:-9478}
ARENAS=${ARENAS:-2}
WORK=${WORK:-$(mktemp -d)}
mkdir -p "$WORK"
[ -x "$BIN" ] && [ -x "$REPLAY" ] || { echo "build first: cargo build --release" >&2; exit 2; }

# The report of WORK/soak.csv (WORK/soak.md, WORK/soak.svg); its status is the run's.
report() {
python3 - "$WORK" "$WINDOW" <<'PY'
import csv, math, os, sys
work, window = sys.argv[1], int(sys.argv[2])
rows = list(csv.DictReader(open(os.path.join(work, "soak.csv"))))
cols = [c for c in ["rss_mib", "anon_mib", "shm_mib", "fds", "p50_ms", "p99_ms", "p50_window_ms",
                    "p99_window_ms", "fixes_per_scan", "cpu_ms_per_update", "steal_pct",
                    "cache_miss_pct", "busy_pct", "major_faults", "probe_ms"] if rows and c in rows[0]]
vals = {c: [float(r[c]) for r in rows] for c in cols}
minutes = [float(r["minute"]) for r in rows]
# Memory over the same trailing window as the p99: the mean of each sample and the WINDOW - 1 before it (one
# sample of a sawtooth, as the allocator's, is no measure of growth).
if "anon_mib" in vals:
    a = vals["anon_mib"]
    vals["anon_window_mib"] = [sum(a[max(0, i - window + 1):i + 1]) / len(a[max(0, i - window + 1):i + 1])
                               for i in range(len(a))]
growth = lambda c: (vals[c][-1] / vals[c][1] - 1.0) if len(rows) > 2 and vals[c][1] > 0 else float("nan")
g_rss, g_anon, g_p99 = growth("rss_mib"), growth("anon_mib"), growth("p99_window_ms")
g_anon_w = growth("anon_window_mib")
holds = len(rows) > 2 and g_anon_w < 0.05 and g_p99 < 0.05
out = ["| minute | " + " | ".join(cols) + " |", "|" + "---:|" * (len(cols) + 1)]
out += ["| " + " | ".join([r["minute"]] + [r[c] for c in cols]) + " |" for r in rows]
out.append("")
out.append(f"From the second sample to the last, over the trailing {window} samples: anonymous resident memory "
           f"{g_anon_w:+.1%}, p99 latency {g_p99:+.1%}; at single samples: anonymous memory {g_anon:+.1%}, all "
           f"resident memory {g_rss:+.1%}: "
           f"{'holds' if holds else 'does NOT hold'} (bound: < +5 % each).")
open(os.path.join(work, "soak.md"), "w").write("\n".join(out) + "\n")
print("\n".join(out))

# The plot: one panel per figure over the minutes, as plain SVG (no plotting package needed).
W, H, PAD = 900, 150, 50
panels = [("resident memory (and its anonymous part), MiB", [c for c in ["rss_mib", "anon_mib"] if c in vals]),
          ("iceoryx2 shared memory, MiB", ["shm_mib"]),
          ("open file descriptors", ["fds"]),
          ("update latency p50 / p99 over the trailing samples, ms", ["p50_window_ms", "p99_window_ms"]),
          ("update latency p50 / p99 of each interval, ms", ["p50_ms", "p99_ms"]),
          ("fixes per scan", ["fixes_per_scan"]),
          ("daemon CPU ms per update, machine steal %", [c for c in ["cpu_ms_per_update", "steal_pct"] if c in vals]),
          ("fine-stage cache misses, % of lookups; machine busy %", [c for c in ["cache_miss_pct", "busy_pct"] if c in vals]),
          ("daemon major page faults per interval", [c for c in ["major_faults"] if c in vals]),
          ("machine speed probe (fixed computation), ms", [c for c in ["probe_ms"] if c in vals])]
colors = ["#1f77b4", "#d62728"]
svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H * len(panels) + 30}" '
       f'font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/>',
       f'<text x="{W / 2}" y="18" text-anchor="middle" font-size="14">Soak run: {os.path.basename(work)} '
       f'({len(rows)} samples)</text>']
x_max = max(minutes) if minutes else 1
for k, (title, series) in enumerate(panels):
    top = 30 + k * H
    ys = [v for c in series for v in vals[c] if math.isfinite(v)] or [0.0]
    lo, hi = 0.0, max(ys) * 1.1 or 1.0
    sx = lambda m: PAD + (W - 2 * PAD) * (m / x_max if x_max else 0)
    sy = lambda v: top + H - 25 - (H - 45) * (v - lo) / (hi - lo)
    svg.append(f'<text x="{PAD}" y="{top + 12}">{title}</text>')
    svg.append(f'<line x1="{PAD}" y1="{sy(lo)}" x2="{W - PAD}" y2="{sy(lo)}" stroke="#888"/>')
    svg.append(f'<line x1="{PAD}" y1="{sy(lo)}" x2="{PAD}" y2="{sy(hi)}" stroke="#888"/>')
    svg.append(f'<text x="{PAD - 5}" y="{sy(hi) + 4}" text-anchor="end">{hi:.3g}</text>')
    svg.append(f'<text x="{PAD - 5}" y="{sy(lo) + 4}" text-anchor="end">0</text>')
    svg.append(f'<text x="{W - PAD}" y="{sy(lo) + 15}" text-anchor="end">minute {x_max:.0f}</text>')
    for j, c in enumerate(series):
        pts = " ".join(f"{sx(m):.1f},{sy(v):.1f}" for m, v in zip(minutes, vals[c]) if math.isfinite(v))
        svg.append(f'<polyline fill="none" stroke="{colors[j]}" stroke-width="2" points="{pts}"/>')
        svg.append(f'<text x="{W - PAD - 80 * (len(series) - j)}" y="{top + 12}" fill="{colors[j]}">{c}</text>')
svg.append("</svg>")
open(os.path.join(work, "soak.svg"), "w").write("\n".join(svg) + "\n")
sys.exit(0 if holds else 1)
PY
}
[ "${ANALYSE_ONLY:-0}" = 1 ] && { report; exit $?; }

if [ ! -f "$WORK/world/.complete" ]; then
  "$BIN" simulate --world tiny --seed 1 --drives 2 --scan-spacing 1 --force --out "$WORK/world" >/dev/null
  touch "$WORK/world/.complete"
fi
[ -f "$WORK/map.safetensors" ] ||
  "$BIN" map build --dataset "$WORK/world" --sessions 2025-01-15 --descriptor scancontext \
    --out "$WORK/map.safetensors" >/dev/null 2>&1
cat >"$WORK/daemon.toml" <<TOML
[ipc]
max_robots = $((ROBOTS + 1))
session_lease_s = 2.0
allocator_arenas = $ARENAS
[metrics]
listen = "127.0.0.1:$PORT"
TOML
rm -rf "$WORK/state" "$WORK/run"
mkdir -p "$WORK/run"
"$BIN" serve --config "$WORK/daemon.toml" --map "$WORK/map.safetensors" --state-dir "$WORK/state" \
  2>"$WORK/run/daemon.log" &
daemon=$!
for _ in $(seq 600); do grep -q "serving robots" "$WORK/run/daemon.log" && break; sleep 0.1; done
end=$(($(date +%s) + WARMUP_S + MINUTES * 60))

# One robot's loop: the drive again and again, each pass a new client process from a reset to global
# localization; it takes the robot over once the last pass's session lease (2 s here) has run out.
# The robots' phases are spread over the whole drive: robot i's first pass starts at scan (i - 1) * N / ROBOTS,
# every later pass at the drive's start. Robots in step (all at the same stretch of the drive at once) make the
# load come in waves of the drive's content, which no growth figure can tell from a leak.
SCANS=$(find "$WORK/world/2025-02-04/velodyne_sync" -maxdepth 1 -type f | wc -l)
robot_loop() {
  local i=$1 pass=0 first
  while [ "$(date +%s)" -lt "$end" ]; do
    first=$([ "$pass" -eq 0 ] && echo $(((i - 1) * SCANS / ROBOTS)) || echo 0)
    # The last pass is cut after the last sample (it would otherwise drive on for up to a whole drive); the
    # last sample comes up to SAMPLE_S after the end.
    timeout "$((end - $(date +%s) + SAMPLE_S + 15))s" "$REPLAY" --dataset "$WORK/world" --session 2025-02-04 --robot "soak$i" --rate 1 \
      --start-scan "$first" --reset --wait-daemon-s 30 --json --settle-s 1 \
      --out "$WORK/run/soak$i-$pass" >"$WORK/run/soak$i-$pass.json" 2>>"$WORK/run/soak$i.err" || true
    pass=$((pass + 1))
  done
}
pids=()
for i in $(seq 1 "$ROBOTS"); do robot_loop "$i" & pids+=($!); done

echo "minute,rss_mib,anon_mib,shm_mib,fds,p50_ms,p99_ms,p50_window_ms,p99_window_ms,fixes_per_scan,updates,scans,cpu_ms_per_update,steal_pct,cache_miss_pct,busy_pct,major_faults,probe_ms" \
  >"$WORK/soak.csv"
sleep "$WARMUP_S"
# Metrics snapshots: metrics.0 at the end of the warm-up, metrics.K at sample K.
curl -s "http://127.0.0.1:$PORT/metrics" >"$WORK/run/metrics.0" || true
# The daemon's CPU time (user + system ticks) and the machine's stolen time (a virtual machine's host running
# others): per-update CPU that grows is the daemon's work growing; latency that grows while they stay flat is
# waiting (the machine, other processes).
# The machine's busy time (all but idle and I/O wait) and the daemon's major page faults (pages read from disk,
# the map file's among them) tell a daemon that waits on the disk or a lock (busy low) from one short of CPU.
cpu_ticks() { awk '{print $14 + $15}' "/proc/$daemon/stat"; }
steal_ticks() { awk '/^cpu / {print $9, $2 + $3 + $4 + $5 + $6 + $7 + $8 + $9, $5 + $6}' /proc/stat; }
majflt() { awk '{print $12}' "/proc/$daemon/stat"; }
# A fixed single-threaded computation timed at every sample: the machine's own speed. The same work per update
# taking more CPU time while this probe slows too is the host (other guests on a shared machine, its clock), not
# the daemon.
probe_ms() {
  python3 -c 'import time
t = time.perf_counter()
s = 0
for i in range(1_000_000):
    s += i * i
print(f"{(time.perf_counter() - t) * 1000:.0f}")'
}
cpu_prev=$(cpu_ticks)
steal_prev=$(steal_ticks)
majflt_prev=$(majflt)
t0=$(date +%s)
k=0
while [ "$(date +%s)" -lt "$end" ]; do
  sleep "$SAMPLE_S"
  k=$((k + 1))
  curl -s "http://127.0.0.1:$PORT/metrics" >"$WORK/run/metrics.$k" || true
  rss=$(awk '/VmRSS/ {print $2}' "/proc/$daemon/status")
  # Anonymous memory (heap, stacks): resident memory without the memory-mapped map file's pages, which are
  # bounded by the file's size and come and go with the page cache.
  anon=$(awk '/RssAnon/ {print $2}' "/proc/$daemon/status")
  fds=$(find "/proc/$daemon/fd" -mindepth 1 -maxdepth 1 | wc -l)
  shm=$(find /dev/shm -maxdepth 1 -name 'iox2_*' -printf '%s\n' 2>/dev/null | awk '{s += $1} END {print s + 0}')
  cpu_now=$(cpu_ticks)
  steal_now=$(steal_ticks)
  cpu_ms=$(((cpu_now - cpu_prev) * 1000 / $(getconf CLK_TCK)))
  steal=$(echo "$steal_prev $steal_now" | awk '{d = $5 - $2; printf "%.1f", (d > 0 ? 100 * ($4 - $1) / d : 0)}')
  busy=$(echo "$steal_prev $steal_now" | awk '{d = $5 - $2; printf "%.1f", (d > 0 ? 100 * (d - ($6 - $3)) / d : 0)}')
  majflt_now=$(majflt)
  faults=$((majflt_now - majflt_prev))
  probe=$(probe_ms)
  cpu_prev=$cpu_now
  steal_prev=$steal_now
  majflt_prev=$majflt_now
  python3 - "$WORK/run" "$k" "$WINDOW" "$(awk -v s=$(($(date +%s) - t0)) 'BEGIN { printf "%.1f", s / 60 }')" "$rss" "$shm" "$fds" "$anon" "$cpu_ms" "$steal" "$busy" "$faults" "$probe" \
    >>"$WORK/soak.csv" <<'PY'
import json, os, re, sys
run, k, window, minute, rss_kib, shm_b, fds, anon_kib, cpu_ms, steal, busy, faults, probe = sys.argv[1:14]
k, window = int(k), int(window)

def read(path):
    """Per robot: its update-latency buckets, its update count, its scans received."""
    buckets, updates, scans = {}, {}, {}
    for line in open(path):
        m = re.match(r'mcl_dlf_update_latency_seconds_bucket\{le="([^"]+)",robot="([^"]+)"\} (\S+)', line)
        n = re.match(r'mcl_dlf_update_latency_seconds_bucket\{robot="([^"]+)",le="([^"]+)"\} (\S+)', line)
        if m or n:
            le, robot, v = (m.group(1), m.group(2), m.group(3)) if m else (n.group(2), n.group(1), n.group(3))
            buckets.setdefault(robot, {})["inf" if le == "+Inf" else le] = float(v)
        elif line.startswith("mcl_dlf_update_latency_seconds_count"):
            updates[line.split()[0]] = float(line.split()[-1])
        elif line.startswith("mcl_dlf_scans_received_total"):
            scans[line.split()[0]] = float(line.split()[-1])
    return buckets, updates, scans

def delta(now, then):
    # A robot that registered again within the interval restarted its counters from 0 (its count fell): its
    # counts now are all new. Its updates before the re-registration in this interval are not counted.
    return {key: (v - then[key] if v >= then.get(key, 0.0) else v) if key in then else v
            for key, v in now.items()}

b1, u1, s1 = read(os.path.join(run, f"metrics.{k}"))
b0, u0, s0 = read(os.path.join(run, f"metrics.{k - 1}"))
this = {}
for robot, bs in b1.items():
    then = b0.get(robot, {})
    restarted = bs.get("inf", 0.0) < then.get("inf", 0.0)
    for le, v in bs.items():
        this[le] = this.get(le, 0.0) + (v if restarted else v - then.get(le, 0.0))
json.dump(this, open(os.path.join(run, f"interval.{k}.json"), "w"))
# The trailing window: this interval and the WINDOW - 1 before it.
win = {}
for j in range(max(1, k - window + 1), k + 1):
    for le, v in json.load(open(os.path.join(run, f"interval.{j}.json"))).items():
        win[le] = win.get(le, 0.0) + v
du, ds = sum(delta(u1, u0).values()), sum(delta(s1, s0).values())

def cache(path):
    """The fine stage's cache hits and misses so far (0, 0 without a fine stage)."""
    hm = {"hits": 0.0, "misses": 0.0}
    for line in open(path):
        for key in hm:
            if line.startswith(f"mcl_dlf_fine_cache_{key}_total "):
                hm[key] = float(line.split()[-1])
    return hm

c1, c0 = cache(os.path.join(run, f"metrics.{k}")), cache(os.path.join(run, f"metrics.{k - 1}"))
lookups = (c1["hits"] - c0["hits"]) + (c1["misses"] - c0["misses"])
miss_pct = 100 * (c1["misses"] - c0["misses"]) / lookups if lookups > 0 else float("nan")

def quantile(counts, q):
    buckets = {float("inf") if le == "inf" else float(le): c for le, c in counts.items()}
    total = buckets.get(float("inf"), 0.0)
    if total <= 0:
        return float("nan")
    prev_le, prev_c = 0.0, 0.0
    for le in sorted(buckets):
        c = buckets[le]
        if c >= q * total:
            if le == float("inf"):
                return prev_le * 1000
            frac = (q * total - prev_c) / max(c - prev_c, 1e-12)
            return (prev_le + frac * (le - prev_le)) * 1000
        prev_le, prev_c = le, c
    return float("nan")

minute_b, window_b = this, win
fps = du / ds if ds > 0 else float("nan")
print(f"{minute},{int(rss_kib) / 1024:.1f},{int(anon_kib) / 1024:.1f},{int(shm_b) / 2**20:.1f},{fds},"
      f"{quantile(minute_b, 0.5):.1f},{quantile(minute_b, 0.99):.1f},"
      f"{quantile(window_b, 0.5):.1f},{quantile(window_b, 0.99):.1f},{fps:.2f},{du:.0f},{ds:.0f},"
      f"{float(cpu_ms) / du if du > 0 else float('nan'):.1f},{steal},{miss_pct:.1f},{busy},{faults},{probe}")
PY
done
for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
kill -TERM "$daemon" 2>/dev/null || true
wait "$daemon" 2>/dev/null || true

report
