#!/usr/bin/env bash
# The test suite: unit, property and real-data tests, and the CLI end to end.
# Release profile: the tests cluster real 120k-point scans and share the
# build with `cargo bench`.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release --workspace --locked "$@"
