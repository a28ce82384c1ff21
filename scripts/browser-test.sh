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
