#!/usr/bin/env bash
# The robustness suite (issue 19): one default config, no retuning, across simulated worlds of several seeds x the
# four sensors x scan spacing, plus mixed-sensor cases (a map from one sensor queried by another on the same
# world). Each case: simulate, `map build` (Scan Context, the fine stage calibrated on the map's own drives), and
# `eval` of every query drive with the fine method, in continuous operation (no re-initialisation: what a deployed
# robot does). The table scores the pose output at every update (fine where accepted, else coarse).
#
#   scripts/robustness.sh [OUT]            OUT defaults to out/robustness; the table goes to OUT/robustness.md
#
# Settings by environment: WORLD (tiny), SEEDS ("11 12"), SENSORS ("vlp16 hdl32e hdl64e os1-128"), SPACINGS ("1 2"),
# MIXED ("hdl64e:vlp16 os1-128:vlp16": map sensor:query sensor, at the first seed and spacing; the map's Scan
# Context keeps the points on the query sensor's beams that the map sensor covers, `map build --sc-beams`),
# FINE (icp), CALIBRATE (icp,fpfh+icp: the methods each map calibrates, FINE's and the default search method's),
# MAX_SCANS (all), BIN (target/release/mcl-dlf, built when missing). Existing worlds and maps under OUT are reused.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-out/robustness}
WORLD=${WORLD:-tiny}
SEEDS=${SEEDS:-11 12}
SENSORS=${SENSORS:-vlp16 hdl32e hdl64e os1-128}
SPACINGS=${SPACINGS:-1 2}
MIXED=${MIXED:-hdl64e:vlp16 os1-128:vlp16}
FINE=${FINE:-icp}
CALIBRATE=${CALIBRATE:-icp,fpfh+icp}
MAPPING=2025-01-15,2025-02-04,2025-02-19
BIN=${BIN:-target/release/mcl-dlf}
[[ -x $BIN ]] || cargo build --release --quiet
mkdir -p "$OUT/data" "$OUT/eval"
export RUST_LOG=${RUST_LOG:-warn}

world() { # seed sensor spacing -> data folder (simulated once)
    local d="$OUT/data/$WORLD-s$1-$2-d$3"
    [[ -d $d/ground_truth ]] || "$BIN" simulate --world "$WORLD" --seed "$1" --sensor "$2" --scan-spacing "$3" \
        --out "$d" --force >/dev/null
    echo "$d"
}

map_of() { # data folder [LOWER,UPPER,COUNT beam pattern] -> map file (built and calibrated once)
    local m="$1${SC_ORIGIN_HEIGHT:+.h$SC_ORIGIN_HEIGHT}.map.safetensors" crop=()
    if [[ -n ${2:-} ]]; then
        m="$1${SC_ORIGIN_HEIGHT:+.h$SC_ORIGIN_HEIGHT}.beams$2.map.safetensors"
        crop=("--sc-beams=$2")
    fi
    [[ -n ${SC_ORIGIN_HEIGHT:-} ]] && crop+=("--sc-origin-height=$SC_ORIGIN_HEIGHT")
    [[ -f $m ]] || "$BIN" map build --dataset "$1" --sessions "$MAPPING" --descriptor scancontext \
        --calibrate "$CALIBRATE" "${crop[@]}" --out "$m" >/dev/null
    echo "$m"
}

beams() { # sensor -> "lowest highest count" of its beams, degrees (src/sim/lidar.rs; evenly spaced but the HDL-64E)
    case $1 in
    vlp16) echo "-15 15 16" ;;
    hdl32e) echo "-30.67 10.67 32" ;;
    hdl64e) echo "-24.33 2 64" ;;
    os1-128) echo "-22.5 22.5 128" ;;
    *) echo "unknown sensor $1" >&2 && exit 2 ;;
    esac
}

common_beams() { # map sensor, query sensor -> LOWER,UPPER,COUNT: the query sensor's beams that the map sensor covers
    read -r ml mu _ <<<"$(beams "$1")"
    read -r ql qu qn <<<"$(beams "$2")"
    python3 -c "
step = ($qu - $ql) / ($qn - 1)
ks = [k for k in range($qn) if $ml - 0.25 <= $ql + k * step <= $mu + 0.25]
print(f'{$ql + ks[0] * step:g},{$ql + ks[-1] * step:g},{len(ks)}')"
}

queries() { # data folder -> its drives that are not mapping drives, comma separated
    find "$1" -mindepth 1 -maxdepth 1 -type d -name '20*' -printf '%f\n' | sort |
        grep -vxF -e 2025-01-15 -e 2025-02-04 -e 2025-02-19 | paste -sd, -
}

run_case() { # name map data
    local e="$OUT/eval/$1"
    local args=()
    [[ -n ${MAX_SCANS:-} ]] && args+=(--max-scans "$MAX_SCANS")
    "$BIN" eval --map "$2" --dataset "$3" --sessions "$(queries "$3")" --fine "$FINE" --reinit-every 0 \
        --out "$e" "${args[@]}" >/dev/null
    echo "$1" >>"$OUT/cases.txt"
}

: >"$OUT/cases.txt"
for seed in $SEEDS; do
    for sensor in $SENSORS; do
        for spacing in $SPACINGS; do
            echo "case seed $seed, $sensor, ${spacing} m" >&2
            d=$(world "$seed" "$sensor" "$spacing")
            run_case "s$seed-$sensor-d$spacing" "$(map_of "$d")" "$d"
        done
    done
done
set -- $SEEDS
seed=$1
set -- $SPACINGS
spacing=$1
for pair in $MIXED; do
    ms=${pair%%:*} qs=${pair##*:}
    echo "mixed case seed $seed, map $ms, queries $qs, ${spacing} m" >&2
    m=$(map_of "$(world "$seed" "$ms" "$spacing")" "$(common_beams "$ms" "$qs")")
    run_case "s$seed-$ms-map-$qs-queries-d$spacing" "$m" "$(world "$seed" "$qs" "$spacing")"
done

python3 - "$OUT" "$FINE" <<'EOF'
import csv, statistics, sys, pathlib
out, method = pathlib.Path(sys.argv[1]), sys.argv[2]
slug = method.replace("+", "_")
def stats(v):
    return (statistics.median(v), statistics.fmean(v)) if v else (float("nan"), float("nan"))
rows = ["| case | updates (on the map) | coarse median / mean m | coarse on the map, mean m | fine accepted, on the map | "
        "output median m | output on the map, mean m | false accepts (> 1 m) | *accepted only: median m* | meets the bounds |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---|"]
for case in (out / "cases.txt").read_text().split():
    with open(out / "eval" / case / "results.csv") as f:
        r = list(csv.DictReader(f))
    on = [x for x in r if float(x["truth_to_map_m"]) <= 5.0]
    acc = [x for x in r if x[f"{slug}_accepted"] == "1"]
    acc_on = [x for x in on if x[f"{slug}_accepted"] == "1"]
    err = lambda xs, k: [float(x[k]) for x in xs]
    c_med, c_mean = stats(err(r, "coarse_error_m"))
    _, c_on = stats(err(on, "coarse_error_m"))
    o_med, _ = stats(err(r, f"{slug}_error_m"))
    _, o_on = stats(err(on, f"{slug}_error_m"))
    a_med, _ = stats(err(acc, f"{slug}_error_m"))
    share = len(acc_on) / len(on) if on else float("nan")
    false = sum(1 for x in acc if float(x[f"{slug}_error_m"]) > 1.0)
    fshare = false / len(acc) if acc else 0.0
    ok = share >= 0.8 and o_med <= 0.05 and o_on <= 1.0 and fshare <= 0.01
    rows.append(f"| {case} | {len(r)} ({len(on)}) | {c_med:.2f} / {c_mean:.2f} | {c_on:.2f} | {share:.0%} | {o_med:.3f} | "
                f"{o_on:.2f} | {false} of {len(acc)} ({fshare:.1%}) | *{a_med:.3f}* | {'yes' if ok else 'no'} |")
table = "\n".join(rows) + "\n"
(out / "robustness.md").write_text(table)
print(table)
EOF
