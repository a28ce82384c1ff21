#!/usr/bin/env bash
# Installs ONNX Runtime's shared library for the learned matcher: the
# `onnxruntime` wheel from PyPI (it ships capi/libonnxruntime.so.*), unpacked
# with pip into .ort/pkgs (no virtualenv, no dependencies: only the library is
# used, by objloc-learned through ort's load-dynamic). Idempotent.
# Prints the library path (export it as ORT_DYLIB_PATH to use it elsewhere).
set -euo pipefail
cd "$(dirname "$0")/.."
ORT_VERSION=1.32.0
target=.ort/pkgs
find_lib() { ls "$target"/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | sort | tail -n 1; }
if [ ! -f "$target/onnxruntime-$ORT_VERSION.dist-info/METADATA" ] || [ -z "$(find_lib)" ]; then
  rm -rf "$target"
  PIP_ROOT_USER_ACTION=ignore python3 -m pip install --quiet --disable-pip-version-check --no-deps --target "$target" "onnxruntime==$ORT_VERSION" >&2
fi
lib=$(find_lib)
[ -n "$lib" ] || { echo "onnxruntime $ORT_VERSION installed no libonnxruntime.so under $target" >&2; exit 1; }
echo "$PWD/$lib"
