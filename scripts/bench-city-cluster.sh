#!/usr/bin/env bash
# `objloc bench-city --cluster` on a nats-server of its own (scripts/setup-nats.sh
# installs it; JetStream in a temporary folder, on a free loopback port),
# stopped at the end. Arguments go to bench-city. Needs target/release/objloc
# and objloc-server (cargo build --release).
set -euo pipefail
cd "$(dirname "$0")/.."
nats_bin="${OBJLOC_NATS_SERVER:-$(./scripts/setup-nats.sh)}"
dir=$(mktemp -d)
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
"$nats_bin" -js -a 127.0.0.1 -p "$port" -sd "$dir/js" > "$dir/nats.log" 2>&1 &
nats_pid=$!
trap 'kill "$nats_pid" 2> /dev/null; wait "$nats_pid" 2> /dev/null; rm -rf "$dir"' EXIT
for _ in $(seq 100); do
  (exec 3<> "/dev/tcp/127.0.0.1/$port") 2> /dev/null && break
  sleep 0.1
done
target/release/objloc bench-city --cluster "nats://127.0.0.1:$port" "$@"
