"""Exports a trained matcher to ONNX (dynamic object counts, opset 17, one
file), checks it in ONNX Runtime against PyTorch, and writes the parity
fixture the Rust tests read (so they need no PyTorch).

    python -m objloc_train.export --run runs/main --out ../learned/model
"""

import argparse
import json
import os
import time

import numpy as np
import onnxruntime as ort
import torch

from .data import read_frame
from .model import Config, ObjectMatcher

INPUTS = ["xyz_a", "cls_a", "xyz_b", "cls_b"]
# Parity cases: frames of the project's own fixtures (tests/fixtures/objects),
# so the Rust test reads the same files. (name, dataset, query frame, map frame, rows kept)
PARITY = [("kitti07_revisit", "kitti07", 24, 1069, None), ("kitti00_far", "kitti00", 628, 638, None),
          ("tiny", "kitti07", 24, 1069, (2, 3))]


def load(run):
    meta = json.load(open(os.path.join(run, "train.json")))
    model = ObjectMatcher(Config(**meta["config"]))
    model.load_state_dict(torch.load(os.path.join(run, "model.pt"), map_location="cpu"))
    return model.eval(), meta


def session(path, threads=1):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/main")
    ap.add_argument("--out", default="../learned/model")
    ap.add_argument("--fixtures", default="../tests/fixtures/objects")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    model, meta = load(args.run)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "matcher.onnx")

    def frame(ds, f):
        return read_frame(os.path.join(args.fixtures, ds, "frames", f"{f:06d}.csv"))

    qx, qc = frame("kitti07", 24)
    mx, mc = frame("kitti07", 1069)
    example = tuple(torch.from_numpy(v) for v in (qx, qc, mx, mc))
    torch.onnx.export(model, example, path, input_names=INPUTS, output_names=["scores"], opset_version=17,
                      dynamo=False, dynamic_axes={"xyz_a": {0: "n"}, "cls_a": {0: "n"}, "xyz_b": {0: "m"},
                                                  "cls_b": {0: "m"}, "scores": {0: "n", 1: "m"}})
    sess = session(path)
    cases, worst = [], 0.0
    for name, ds, q, m, rows in PARITY:
        qx, qc = frame(ds, q)
        mx, mc = frame(ds, m)
        if rows:
            qx, qc, mx, mc = qx[: rows[0]], qc[: rows[0]], mx[: rows[1]], mc[: rows[1]]
        with torch.no_grad():
            ref = model(*(torch.from_numpy(v) for v in (qx, qc, mx, mc))).numpy()
        got = sess.run(None, dict(zip(INPUTS, (qx, qc, mx, mc))))[0]
        diff = float(np.abs(ref - got).max())
        worst = max(worst, diff)
        cases.append({"name": name, "dataset": ds, "query_frame": q, "map_frame": m,
                      "rows": list(rows) if rows else None, "shape": list(ref.shape),
                      "scores": [round(float(v), 9) for v in ref.flatten()], "onnxruntime_max_abs_diff": diff})
    if not worst <= 1e-4:
        raise SystemExit(f"ONNX Runtime differs from PyTorch by {worst} (> 1e-4)")

    # One-thread latency of a kitti07 pair (the size the speed target names).
    qx, qc = frame("kitti07", 24)
    mx, mc = frame("kitti07", 1069)
    feed = dict(zip(INPUTS, (qx, qc, mx, mc)))
    for _ in range(10):
        sess.run(None, feed)
    times = []
    for _ in range(100):
        t = time.perf_counter()
        sess.run(None, feed)
        times.append((time.perf_counter() - t) * 1e3)

    with open(os.path.join(args.out, "parity.json"), "w") as f:
        json.dump({"model": "matcher.onnx", "tolerance": 1e-4, "max_abs_diff_onnxruntime_python": worst,
                   "cases": cases}, f)
    meta = {k: v for k, v in meta.items() if k != "history"} | {
        "onnx_bytes": os.path.getsize(path), "onnx_opset": 17, "onnxruntime_python": ort.__version__,
        "parity_max_abs_diff": worst, "onnxruntime_ms_per_pair_1_thread_median": float(np.median(times)),
        "latency_objects": [len(qc), len(mc)], "final": meta["history"][-1] if meta.get("history") else None}
    with open(os.path.join(args.out, "matcher.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(f"{path}: {os.path.getsize(path) / 1e6:.2f} MB, parity {worst:.2e}, "
          f"ORT 1 thread median {np.median(times):.2f} ms for {len(qc)}x{len(mc)} objects")


if __name__ == "__main__":
    main()
