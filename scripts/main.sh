#!/usr/bin/env bash
# objloc's main job until the map server lands (issue: the server): build,
# then on the bundled real KITTI fixtures
#   1. the bandwidth table (wire13 vs compact vs a raw scan),
#   2. registration recall on the kitti07 revisits and the kitti00 2–10 m and
#      10–20 m pairs, with error-CDF plots,
#   3. one raw-scan reverse revisit end to end (extract → register).
# Outputs (JSON, PNG) go to ./out/.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p objloc-client
bin=target/release/objloc
fx=tests/fixtures
mkdir -p out

echo "## Bandwidth (kitti07 frames)"
$bin bench-bandwidth --dataset $fx/objects/kitti07 --json out/bandwidth.json

for set in "kitti07 pairs.csv" "kitti00 pairs_near.csv" "kitti00 pairs_far.csv"; do
  read -r ds pairs <<<"$set"
  echo; echo "## Registration: $ds/$pairs (random yaw per query)"
  $bin eval --dataset $fx/objects/$ds --pairs "$pairs" --threads 2 \
    --json "out/eval_${ds}_${pairs%.csv}.json" --plot "out/eval_${ds}_${pairs%.csv}.png"
done

echo; echo "## Raw scans end to end: kitti08 720 ↔ 1500 (reverse revisit, ~148° apart)"
$bin register-scans --src $fx/scans/kitti08/000720.bin.zst --que $fx/scans/kitti08/001500.bin.zst \
  --gt $fx/scans/kitti08/T_720_1500_icp_refined.txt --yaw-deg 45
echo; echo "results in out/ (JSON + PNG)"
