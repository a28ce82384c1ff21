#!/usr/bin/env bash
# The Python package (python/, issue 33) as a vehicle team installs it:
# `pip install ./python` into a virtual environment of its own (maturin
# builds the Rust module from the core and the client), then its pytest
# suite against real objloc servers on loopback (the release binaries).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -p objloc-cli -p objloc-server
venv=.venv-python
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/pip" install --quiet --upgrade pip
# Its own target folder (under the ignored target/): the extension's profile
# and features differ from the workspace's, and a rerun rebuilds nothing.
CARGO_TARGET_DIR="$PWD/target/python" "$venv/bin/pip" install --quiet "./python[test]"
# From the repository root, so `import objloc` is the installed package, not python/objloc's sources.
OBJLOC_BIN_DIR="$PWD/target/release" "$venv/bin/python" -m pytest -q python/tests "$@"
