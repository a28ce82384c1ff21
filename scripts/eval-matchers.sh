#!/usr/bin/env bash
# Geometric vs learned vs hybrid on the test side of the place-disjoint split
# (train/README.md), SVD and RANSAC, clean and degraded: one table.
#   ./scripts/eval-matchers.sh [SHARED_DATA_DIR]   (default ../shared/data)
# Without the shared data it falls back to the fixtures' share of the test
# split (tests/fixtures/objects/*/pairs*_test.csv). JSON per run in out/matchers/.
set -euo pipefail
cd "$(dirname "$0")/.."
shared=${1:-../shared/data}
cargo build --release --locked -p objloc-cli
ORT_DYLIB_PATH="$(./scripts/setup-ort.sh)"
export ORT_DYLIB_PATH
bin=target/release/objloc
out=out/matchers
mkdir -p "$out"
degrade="dropout=0.3,jitter_m=0.1,spurious=0.2,class_flip=0.05"
if [ -d "$shared/objects" ]; then
  root=$shared/objects
  runs=("kitti07 $PWD/train/split/kitti07_pairs_test.csv" "kitti00 $PWD/train/split/kitti00_pairs_test.csv"
        "kitti00 $PWD/train/split/kitti00_pairs_near_test.csv" "kitti00 $PWD/train/split/kitti00_pairs_far_test.csv")
else
  root=tests/fixtures/objects
  echo "($shared/objects not found: using the fixtures' share of the test split)"
  runs=("kitti07 pairs_test.csv" "kitti00 pairs_test.csv" "kitti00 pairs_near_test.csv" "kitti00 pairs_far_test.csv")
fi
printf "| pairs | degrade | matcher | estimator | 3-D RR 0.3/1 · 0.5/5 · 2/5 | planar RR 0.3/1 · 0.5/5 · 2/5 | wrong | ms/pair median |\n|---|---|---|---|---|---|---|---|\n" > "$out/table.md"
for run in "${runs[@]}"; do
  read -r ds pairs <<<"$run"
  name=$(basename "$pairs" .csv)
  for deg in "" "$degrade"; do
    # Degradation is measured on the revisit sets (as the paper does), not on the near/far ones.
    if [ -n "$deg" ] && [[ "$name" == *near* || "$name" == *far* ]]; then continue; fi
    for m in geometric learned hybrid; do
      for e in svd ransac; do
        tag="${ds}_${name}_${m}_${e}${deg:+_degraded}"
        $bin eval --dataset "$root/$ds" --pairs "$pairs" --classes all --matcher $m --estimator $e \
          --threads 2 ${deg:+--degrade "$deg"} --json "$out/$tag.json" > "$out/$tag.txt" 2>&1
        python3 - "$out/$tag.json" "$ds/$name" "${deg:+degraded}" >> "$out/table.md" <<'PY'
import json, sys
v = json.load(open(sys.argv[1]))
r3, rp = v["rr"]["3d"], v["rr"]["planar"]
k = ["0.3m_1deg", "0.5m_5deg", "2m_5deg"]
print(f"| {sys.argv[2]} ({v['pairs']}) | {sys.argv[3] or 'clean'} | {v['matcher']} | {v['estimator']} | "
      + " · ".join(f"{r3[x]:.1f}" for x in k) + " | " + " · ".join(f"{rp[x]:.1f}" for x in k)
      + f" | {v['wrong_confident']} | {v['ms_per_pair_median']:.2f} |")
PY
      done
    done
  done
done
cat "$out/table.md"
