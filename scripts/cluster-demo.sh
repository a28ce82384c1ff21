#!/usr/bin/env bash
# A three-node objloc cluster on loopback (issue 13): nats-server -js and
# three objloc-server --cluster nodes; the demo map uploaded to node 1 (its
# replication lag to the others measured), the demo queries localised on
# every node, node 3 killed -9 while a second drive streams in and
# restarted, every node's map compared id by id, then a load test over the
# nodes. Prints a summary; --json FILE writes it. Other flags: objloc
# cluster-demo --help. Installs nats-server (scripts/setup-nats.sh) and
# builds what it runs.
set -euo pipefail
cd "$(dirname "$0")/.."
OBJLOC_NATS_SERVER="$(./scripts/setup-nats.sh)"
export OBJLOC_NATS_SERVER
cargo build --release --locked -q -p objloc-server -p objloc-cli
exec target/release/objloc cluster-demo "$@"
