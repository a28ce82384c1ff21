#!/usr/bin/env bash
# Runs the cargo-fuzz targets (fuzz/) for SECONDS each (default 600), two at
# a time, seeded by the committed corpus (fuzz/corpus/<target>); new inputs
# go to fuzz/work/<target> (ignored by git) and crashes to
# fuzz/artifacts/<target>. Prints each target's executions and crashes.
#   scripts/fuzz.sh [SECONDS] [TARGET…]
#   scripts/fuzz.sh --merge          # fold fuzz/work into fuzz/corpus, minimised (libFuzzer -merge=1)
# cargo fuzz needs nightly flags; with the stable toolchain, RUSTC_BOOTSTRAP=1
# unlocks them, and `-s none` leaves out AddressSanitizer (safe Rust: our
# properties are panics, not memory errors). Installs cargo-fuzz when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
export RUSTC_BOOTSTRAP=1
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
targets_all="codec answer localize_request upload_request json_bodies olmap_import settings_toml dataset_readers"
if [ "${1:-}" = "--merge" ]; then
  for t in $targets_all; do
    [ -d "fuzz/work/$t" ] || continue
    (cd fuzz && cargo fuzz run -s none --release "$t" "corpus/$t" "work/$t" -- -merge=1 2>&1 | tail -1)
  done
  exit 0
fi
seconds=${1:-600}
shift || true
targets=${*:-$targets_all}
(cd fuzz && cargo fuzz build -s none --release)
mkdir -p fuzz/work fuzz/logs
run_one() {
  local t=$1
  mkdir -p "fuzz/work/$t"
  (cd fuzz && cargo fuzz run -s none --release "$t" "work/$t" "corpus/$t" -- \
    -max_total_time="$seconds" -rss_limit_mb=2048 -print_final_stats=1) > "fuzz/logs/$t.log" 2>&1 || true
  local execs crashes
  execs=$(grep -m1 'stat::number_of_executed_units' "fuzz/logs/$t.log" | awk '{print $2}')
  crashes=$(find "fuzz/artifacts/$t" -type f 2>/dev/null | wc -l)
  echo "$t: ${execs:-?} executions in ${seconds} s, ${crashes} crashes (log fuzz/logs/$t.log)"
}
set -- $targets
while [ $# -gt 0 ]; do
  run_one "$1" &
  if [ $# -gt 1 ]; then run_one "$2" & shift; fi
  shift
  wait
done
