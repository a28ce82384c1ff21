#!/usr/bin/env bash
# Installs ONNX Runtime's shared library for the learned matcher: the
# `onnxruntime` wheel from PyPI (it ships capi/libonnxruntime.so.*) in a
# virtualenv at .ort/venv, where objloc-learned looks for it. Idempotent.
# Prints the library path (export it as ORT_DYLIB_PATH to use it elsewhere).
set -euo pipefail
cd "$(dirname "$0")/.."
ORT_VERSION=1.32.0
if ! .ort/venv/bin/python -c "import onnxruntime as o; assert o.__version__ == '$ORT_VERSION'" 2>/dev/null; then
  python3 -m venv .ort/venv
  .ort/venv/bin/pip install --quiet --disable-pip-version-check "onnxruntime==$ORT_VERSION"
fi
.ort/venv/bin/python -c "import onnxruntime, glob, os; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi', 'libonnxruntime.so.*')))[-1])"
