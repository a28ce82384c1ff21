#!/usr/bin/env bash
# The test suite: unit, property and real-data tests, and the CLI end to end.
# Release profile: the tests cluster real 120k-point scans and share the
# build with `cargo bench`.
set -euo pipefail
cd "$(dirname "$0")/.."
# The learned matcher's tests run the real ONNX Runtime: its library comes
# from the onnxruntime wheel on PyPI (no PyTorch needed).
ORT_DYLIB_PATH="$(./scripts/setup-ort.sh)"
export ORT_DYLIB_PATH
cargo test --release --workspace --locked "$@"
