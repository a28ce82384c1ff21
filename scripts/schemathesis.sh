#!/usr/bin/env bash
# The HTTP API against its own OpenAPI document: schemathesis (PyPI, pinned,
# in .venv-schemathesis) runs every check on every route of a live
# `objloc-server --demo` on loopback, with a write token. Exits non-zero on
# any failure. Usage: scripts/schemathesis.sh [MAX_EXAMPLES] (default 100).
# Needs target/release/objloc-server (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
SCHEMATHESIS_VERSION=4.32.5
examples=${1:-100}
venv=.venv-schemathesis
if [ ! -x "$venv/bin/st" ] || ! "$venv/bin/st" --version 2>/dev/null | grep -q "$SCHEMATHESIS_VERSION"; then
  rm -rf "$venv"
  python3 -m venv "$venv"
  PIP_ROOT_USER_ACTION=ignore "$venv/bin/pip" install --quiet --disable-pip-version-check "schemathesis==$SCHEMATHESIS_VERSION"
fi
[ -x target/release/objloc-server ] || { echo "build the server first: cargo build --release -p objloc-server" >&2; exit 1; }
data=$(mktemp -d)
token=schemathesis-token-$$
# shellcheck source=scripts/demo-server.sh
. scripts/demo-server.sh
trap 'stop_demo_server; rm -rf "$data"' EXIT
# The contract run sends thousands of requests without a token on purpose
# (the ignored_auth check); the failed-authentication limit (tested on its
# own in server/src/service/auth.rs) would turn them into 429s, so it is off here.
echo "auth_failures_per_s = 0.0" > "$data/settings.toml"
start_demo_server "$data" "$token" --config "$data/settings.toml"
# One worker: with two, hypothesis' threads parse source at once and CPython
# 3.11's AST builder shares its depth counter between them (cpython#106905):
# a rare "SystemError: AST constructor recursion depth mismatch" failed a CI run.
"$venv/bin/st" --config-file scripts/schemathesis.toml run "http://127.0.0.1:$http_port/openapi.json" \
  --checks all --max-examples "$examples" --workers 1 --seed "${SCHEMATHESIS_SEED:-1}" \
  -H "Authorization: Bearer $token" --no-color
