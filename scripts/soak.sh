#!/usr/bin/env bash
# Soak (issue 14): a real objloc-server --demo under mixed load — gRPC and
# HTTP localisations, gRPC streams, uploads and tile deletes, tile reads —
# and hostile clients (kilometre-wide fixes anywhere, max-size sets, junk
# bodies, wrong tokens, request heads that never finish, idle connections)
# for M minutes. Prints requests, errors by kind, p50/p99 per operation, the
# server's RSS at start/end/peak and whether the map equals what was
# acknowledged; fails if not, or on any error.
#   scripts/soak.sh [--minutes M] [--json FILE]
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -q -p objloc-server -p objloc-cli
exec target/release/objloc soak "$@"
