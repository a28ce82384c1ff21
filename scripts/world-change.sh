#!/usr/bin/env bash
# The world changes between the mapping drive and a query weeks later
# (issue 30): the query drive's vehicles gone, re-parked, a row moved along
# by a bay or two, with honest and lying fixes — each localised as single
# scans and as the vehicle's 30 m local map (1 % odometry drift), through
# `objloc eval-map`. Prints the markdown table of the README and writes
# out/world-change.json. Usage: scripts/world-change.sh [DATASET] [BIN]
# (default: the bundled kitti00, target/release/objloc); WINDOW_M=L sets the
# window's length (default 30 m). SEEDS="7 1 2" and REVERSE=1 also run other
# draws of the fixes and changes, and the other way round (map of the second
# drive, queries of the first): the table is the first seed's, forward; a
# line per seed and direction counts the wrong answers of every scenario.
# HEADING_SIGMA_DEG=S gives every fix the vehicle's heading + N(0, S)°, as a
# moving vehicle's GNSS course over ground (`--fix-heading-sigma-deg`).
set -euo pipefail
cd "$(dirname "$0")/.."
ds=${1:-tests/fixtures/objects/kitti00}
bin=${2:-target/release/objloc}
window_m=${WINDOW_M:-30}
read -r -a seeds <<<"${SEEDS:-7}"
heading=()
[ -n "${HEADING_SIGMA_DEG:-}" ] && heading=(--fix-heading-sigma-deg "$HEADING_SIGMA_DEG")
directions=(forward)
[ "${REVERSE:-0}" = 1 ] && directions+=(reverse)
rm -rf out/world-change
mkdir -p out/world-change
scenarios=(
  "as recorded|"
  "half of the vehicles gone|--world-change vehicles_dropped=0.5"
  "half re-parked 4–12 m away|--world-change vehicles_moved=0.5"
  "every vehicle gone|--world-change vehicles_dropped=1"
  "every vehicle re-parked|--world-change vehicles_moved=1"
  "half re-parked + a fix 20 m off|--world-change vehicles_moved=0.5 --fix-error-m 20"
  "half of each row moved one or two bays|--world-change row_shift=0.5"
  "every row moved one or two bays|--world-change row_shift=1"
  "every row moved + a fix 20 m off|--world-change row_shift=1 --fix-error-m 20"
  "a fix 20 m off|--fix-error-m 20"
  "a fix 40 m off|--fix-error-m 40"
  "a fix 80 m off|--fix-error-m 80"
  "map without vehicles|--map-world-change vehicles_dropped=1"
)
for seed in "${seeds[@]}"; do
  for direction in "${directions[@]}"; do
    frames="--map-frames 628-1424 --query-frames 3578-4396"
    [ "$direction" = reverse ] && frames="--map-frames 3578-4396 --query-frames 628-1424"
    for i in "${!scenarios[@]}"; do
      IFS='|' read -r name args <<<"${scenarios[$i]}"
      for mode in single window; do
        extra=""
        [ "$mode" = window ] && extra="--query-window-m $window_m --odometry-drift-pct 1"
        # shellcheck disable=SC2086
        "$bin" eval-map --dataset "$ds" $frames --seed "$seed" $args $extra "${heading[@]}" \
          --json "out/world-change/$seed-$direction-$i-$mode.json" > /dev/null 2>&1
      done
    done
  done
done
python3 - "$window_m" "${seeds[*]}" "${directions[*]}" "${scenarios[@]}" <<'PY'
import json, sys
window_m = sys.argv[1]
seeds, directions = sys.argv[2].split(), sys.argv[3].split()
names = [s.split('|')[0] for s in sys.argv[4:]]
load = lambda seed, direction, i, mode: json.load(open(f"out/world-change/{seed}-{direction}-{i}-{mode}.json"))
out = []
print(f"| query drive's world | single scan: on-map @0.5 m · wrong · off-map wrong | {window_m} m window: on-map @0.5 m · wrong · off-map wrong | window objects · bytes |")
print("|---|---|---|---|")
for i, name in enumerate(names):
    s, w = (load(seeds[0], "forward", i, mode) for mode in ("single", "window"))
    cell = lambda j: f"{j['rr']['planar']['0.5m_5deg']:.1f} % ({round(j['rr']['planar']['0.5m_5deg'] * j['on_map'] / 100)}/{j['on_map']}) · {j['wrong_confident']} · {j['off_map_wrong']}"
    print(f"| {name} | {cell(s)} | {cell(w)} | {w['query_objects_median']:.0f} · {w['query_bytes_median']:.0f} B |")
    out.append({"scenario": name, "single": s, "window": w})
json.dump(out, open("out/world-change.json", "w"), indent=1)
print()
# Every seed and direction: the wrong answers (on and off the map) per mode,
# and which scenarios gave them.
for seed in seeds:
    for direction in directions:
        counts = {}
        for mode in ("single", "window"):
            per = [(name, (j := load(seed, direction, i, mode))["wrong_confident"] + j["off_map_wrong"]) for i, name in enumerate(names)]
            counts[mode] = (sum(n for _, n in per), [f"{name}: {n}" for name, n in per if n])
        print(f"seed {seed}, {direction}: wrong single {counts['single'][0]}, windows {counts['window'][0]}"
              + "".join(f"; {m} — " + ", ".join(c[1]) for m, c in counts.items() if c[1]))
PY
