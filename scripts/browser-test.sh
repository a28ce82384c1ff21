#!/usr/bin/env bash
# The operator console in a real browser: Debian's Chromium driven by
# playwright-core (npm; it downloads no browser), against a live
# `objloc-server --demo` on loopback with an operator token. Installs
# Chromium (apt) and the npm package when missing. The screenshot it takes
# is the CI artefact: out/browser/console.png.
# Needs target/release/objloc-server and objloc (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
chromium_bin=${CHROMIUM:-/usr/bin/chromium}
if [ ! -x "$chromium_bin" ]; then
  echo "installing chromium (Debian)…"
  sudo_=""; [ "$(id -u)" -ne 0 ] && sudo_="sudo"
  $sudo_ apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo_ apt-get install -y -qq chromium >/dev/null
fi
if [ ! -d tests/browser/node_modules/playwright-core ]; then
  (cd tests/browser && npm ci --no-audit --no-fund --silent)
fi
for b in objloc-server objloc; do
  [ -x "target/release/$b" ] || { echo "build first: cargo build --release (target/release/$b missing)" >&2; exit 1; }
done
work=$(mktemp -d)
mkdir -p out/browser
token=browser-test-token-$$
# shellcheck source=scripts/demo-server.sh
. scripts/demo-server.sh
trap 'stop_demo_server; rm -rf "$work"' EXIT
target/release/objloc map demo -o "$work/demo-map.jsonl" --queries "$work/demo-queries.jsonl" > /dev/null
start_demo_server "$work" "$token"
BASE_URL="http://127.0.0.1:$http_port" TOKEN="$token" CHROMIUM="$chromium_bin" \
  MAP_FILE="$work/demo-map.jsonl" QUERIES_FILE="$work/demo-queries.jsonl" SCREENSHOT="$PWD/out/browser/console.png" \
  node tests/browser/console.test.mjs || { echo "--- server log" >&2; tail -50 "$work/server.log" >&2; exit 1; }
# A city-sized map (issue 25): the store objloc bench-city fills (~5 300 tiles
# of landmarks), served by a second objloc-server; the console loads only what
# is in view as the test zooms and pans.
target/release/objloc bench-city --km 800 --steps 800 --queries 10 --data "$work/city" > /dev/null
city_http=$(free_port); city_grpc=$(free_port)
target/release/objloc-server --data "$work/city" --grpc "127.0.0.1:$city_grpc" --http "127.0.0.1:$city_http" \
  > "$work/city.log" 2>&1 &
city_pid=$!
trap 'kill "$city_pid" 2>/dev/null; stop_demo_server; rm -rf "$work"' EXIT
for _ in $(seq 300); do curl -sf "http://127.0.0.1:$city_http/readyz" > /dev/null 2>&1 && break; sleep 0.1; done
BASE_URL="http://127.0.0.1:$city_http" CHROMIUM="$chromium_bin" SCREENSHOT="$PWD/out/browser/city.png" \
  node tests/browser/viewport.test.mjs || { echo "--- city server log" >&2; tail -50 "$work/city.log" >&2; exit 1; }
