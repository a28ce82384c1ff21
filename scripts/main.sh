#!/usr/bin/env bash
# objloc's main job: the whole system on loopback with real data.
#   1. `objloc demo`: the server in-process on its embedded sled store, the
#      bundled real KITTI 00 keyframes uploaded over gRPC and fused into a
#      landmark map on the server (bytes per km reported), 78 real second-drive
#      queries localised over gRPC (GPS fix = truth + 3 m noise, no heading),
#      each scored against the refined ground truth; map/estimate plot.
#   2. the bandwidth table (wire13 vs compact vs a raw scan),
#   3. registration recall on the bundled kitti07 / kitti00 pairs, with CDF plots,
#   4. the learned matcher (ONNX Runtime) beside the geometric one on the
#      fixtures' share of the test split (places the network never saw),
#   5. `eval-map`: a landmark map and a keyframe map of the first drive,
#      second-drive queries anywhere on it (and off it); then fixes 20 m off
#      that state 3 m, without and with the vehicle's roll and pitch,
#   6. a world that changes (issue 30): the query drive's vehicles gone,
#      re-parked, rows moved a bay or two, as single scans and as the
#      vehicle's 30 m local map (scripts/world-change.sh),
#   7. ROS 2 bags (issue 33): `objloc bag` writes the demo's queries as an
#      MCAP, `objloc replay` localises it against `objloc-server --demo`.
# Outputs (JSON, PNG) go to ./out/.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p objloc-cli -p objloc-server
ORT_DYLIB_PATH="$(./scripts/setup-ort.sh)"   # the onnxruntime wheel from PyPI (learned matcher)
export ORT_DYLIB_PATH
bin=target/release/objloc
fx=tests/fixtures
mkdir -p out

echo "## objloc demo (server + real map + real vehicle queries, loopback gRPC)"
$bin demo --json out/demo.json --plot out/demo.png

echo; echo "## Bandwidth (kitti07 frames)"
$bin bench-bandwidth --dataset $fx/objects/kitti07 --json out/bandwidth.json

for set in "kitti07 pairs.csv" "kitti00 pairs_near.csv" "kitti00 pairs_far.csv"; do
  read -r ds pairs <<<"$set"
  echo; echo "## Registration: $ds/$pairs (random yaw per query)"
  $bin eval --dataset $fx/objects/$ds --pairs "$pairs" --threads 2 \
    --json "out/eval_${ds}_${pairs%.csv}.json" --plot "out/eval_${ds}_${pairs%.csv}.png"
done
for set in "kitti07 pairs_test.csv" "kitti00 pairs_far_test.csv"; do
  read -r ds pairs <<<"$set"
  for m in "geometric svd" "learned ransac" "hybrid ransac"; do
    read -r matcher estimator <<<"$m"
    echo; echo "## Test split: $ds/$pairs, matcher $matcher ($estimator)"
    $bin eval --dataset $fx/objects/$ds --pairs "$pairs" --matcher "$matcher" --estimator "$estimator" --threads 2 \
      --json "out/eval_${ds}_${pairs%.csv}_${matcher}.json"
  done
done
for m in "landmarks" "keyframes --keyframe-spacing-m 2"; do
  echo; echo "## Map localisation: kitti00 first drive as a $m map, second-drive queries (GPS σ 3 m, no heading)"
  # shellcheck disable=SC2086
  $bin eval-map --dataset $fx/objects/kitti00 --map-frames 628-1424 --query-frames 3578-4396 --map $m \
    --json "out/eval_map_${m%% *}.json" --plot "out/eval_map_${m%% *}.png" --queries-out "out/eval_map_${m%% *}.csv"
done
echo; echo "## Fixes that lie: every fix 20 m off while stating 3 m (an urban canyon), then with the vehicle's roll/pitch"
$bin eval-map --dataset $fx/objects/kitti00 --map-frames 628-1424 --query-frames 3578-4396 --fix-error-m 20 \
  --json out/eval_map_fix_20m.json
$bin eval-map --dataset $fx/objects/kitti00 --map-frames 628-1424 --query-frames 3578-4396 --fix-error-m 20 \
  --attitude-sigma-deg 0.2 --json out/eval_map_fix_20m_attitude.json
echo; echo "## A world that changes: the query drive's cars gone, re-parked, rows moved; single scans and 30 m local maps"
./scripts/world-change.sh tests/fixtures/objects/kitti00 "$bin"
echo; echo "## ROS 2 bags: the demo's queries as an MCAP, replayed against objloc-server --demo (single scans, then 30 m windows)"
$bin bag --demo -o out/demo.mcap
srv_data=$(mktemp -d)
target/release/objloc-server --demo --map-kind landmarks --data "$srv_data" --grpc 127.0.0.1:50571 --http 127.0.0.1:8571 \
  > out/replay-server.log 2>&1 &
srv=$!
trap 'kill $srv 2>/dev/null || true; rm -rf "$srv_data"' EXIT
for _ in $(seq 100); do curl -sf http://127.0.0.1:8571/readyz > /dev/null && break; sleep 0.1; done
$bin replay --mcap out/demo.mcap --server http://127.0.0.1:50571 --out out/demo-answers.mcap --json out/replay.json
$bin replay --mcap out/demo.mcap --server http://127.0.0.1:50571 --out out/demo-answers-window.mcap --window-m 30 \
  --json out/replay-window.json
echo "(open out/demo-answers.mcap in Foxglove: the fixes, the answers and the objects on the map)"
echo; echo "results in out/ (JSON + PNG + MCAP)"
