#!/usr/bin/env bash
# The world changes between the mapping drive and a query weeks later
# (issue 30): the query drive's vehicles gone, re-parked, a row moved along
# by a bay or two, with honest and lying fixes — each localised as single
# scans and as the vehicle's 30 m local map (1 % odometry drift), through
# `objloc eval-map`. Prints the markdown table of the README and writes
# out/world-change.json. Usage: scripts/world-change.sh [DATASET] [BIN]
# (default: the bundled kitti00, target/release/objloc); WINDOW_M=L sets the
# window's length (default 30 m).
set -euo pipefail
cd "$(dirname "$0")/.."
ds=${1:-tests/fixtures/objects/kitti00}
bin=${2:-target/release/objloc}
window_m=${WINDOW_M:-30}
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
  "a fix 80 m off|--fix-error-m 80"
  "map without vehicles|--map-world-change vehicles_dropped=1"
)
for i in "${!scenarios[@]}"; do
  IFS='|' read -r name args <<<"${scenarios[$i]}"
  for mode in single window; do
    extra=""
    [ "$mode" = window ] && extra="--query-window-m $window_m --odometry-drift-pct 1"
    # shellcheck disable=SC2086
    "$bin" eval-map --dataset "$ds" --map-frames 628-1424 --query-frames 3578-4396 --seed 7 $args $extra \
      --json "out/world-change/$i-$mode.json" > /dev/null 2>&1
  done
done
python3 - "$window_m" "${scenarios[@]}" <<'PY'
import json, sys
window_m = sys.argv[1]
names = [s.split('|')[0] for s in sys.argv[2:]]
rows, out = [], []
print(f"| query drive's world | single scan: on-map @0.5 m · wrong · off-map wrong | {window_m} m window: on-map @0.5 m · wrong · off-map wrong | window objects · bytes |")
print("|---|---|---|---|")
for i, name in enumerate(names):
    s = json.load(open(f"out/world-change/{i}-single.json"))
    w = json.load(open(f"out/world-change/{i}-window.json"))
    cell = lambda j: f"{j['rr']['planar']['0.5m_5deg']:.1f} % ({round(j['rr']['planar']['0.5m_5deg'] * j['on_map'] / 100)}/{j['on_map']}) · {j['wrong_confident']} · {j['off_map_wrong']}"
    print(f"| {name} | {cell(s)} | {cell(w)} | {w['query_objects_median']:.0f} · {w['query_bytes_median']:.0f} B |")
    out.append({"scenario": name, "single": s, "window": w})
json.dump(out, open("out/world-change.json", "w"), indent=1)
wrong = sum(r[m]["wrong_confident"] + r[m]["off_map_wrong"] for r in out for m in ("window",))
print(f"\nwindows: {wrong} wrong answers over all scenarios")
PY
