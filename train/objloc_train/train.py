"""Trains the object matcher on the training side of the place-disjoint split.

    python -m objloc_train.train --shared ../../shared/data --out runs/main

Fixed seeds; one pair a step (sets differ in size), gradients accumulated
over `--accumulate` pairs; validation on held-out pairs of the *training*
side (every 10th), never on the test split.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np
import torch

from .data import Data, sample, transform
from .loss import circle_loss, gt_masks, TAU_M
from .model import Config, ObjectMatcher

TRAIN_KEYS = [("kitti00", "pairs", "train"), ("kitti00", "pairs_near", "train"), ("kitti00", "pairs_far", "train"),
              ("kitti07", "pairs", "train")]
TOP_K = 15


def hold_out(data):
    """Moves every 10th training pair of each list to validation."""
    val = []
    for key in TRAIN_KEYS:
        pairs = data.pairs[key]
        val += [(key[0],) + p for i, p in enumerate(pairs) if i % 10 == 0]
        data.pairs[key] = [p for i, p in enumerate(pairs) if i % 10 != 0]
    return val


def tensors(xyz, cls):
    return torch.from_numpy(np.ascontiguousarray(xyz, dtype=np.float32)), torch.from_numpy(cls.astype(np.int64))


@torch.no_grad()
def validate(model, data, val):
    """Mean inlier ratio of the top-15 same-class scores, and the share of
    pairs with at least 3 true correspondences among them."""
    model.eval()
    ratios, ok = [], 0
    for ds, s, q, t in val:
        sx, sc = data.frames[(ds, s)]
        qx, qc = data.frames[(ds, q)]
        scores = model(*tensors(qx, qc), *tensors(sx, sc))
        same = torch.from_numpy(qc[:, None] == sc[None, :])
        scores = scores.masked_fill(~same, -1.0)
        k = min(TOP_K, scores.numel())
        top = torch.topk(scores.flatten(), k).indices
        i, j = top // scores.shape[1], top % scores.shape[1]
        qin = transform(t, qx)
        d = np.linalg.norm(qin[i.numpy()] - sx[j.numpy()], axis=1)
        good = (d < TAU_M) & (qc[i.numpy()] == sc[j.numpy()])
        ratios.append(good.mean())
        ok += good.sum() >= 3
    model.train()
    return float(np.mean(ratios)), ok / len(val)


def git_commit():
    try:
        return subprocess.check_output(["git", "rev-parse", "HEAD"], text=True).strip()
    except Exception:  # noqa: BLE001 - informative only
        return "unknown"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default="../../shared/data", help="the shared data folder")
    ap.add_argument("--out", default="runs/main")
    ap.add_argument("--steps", type=int, default=5000, help="optimiser steps")
    ap.add_argument("--accumulate", type=int, default=4, help="pairs per optimiser step")
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--val-stride", type=int, default=2, help="validate on every n-th held-out pair")
    ap.add_argument("--d", type=int, default=128, help="model width")
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    os.makedirs(args.out, exist_ok=True)

    data = Data(args.shared)
    val = hold_out(data)[:: args.val_stride]
    frame_keys = data.train_frames()
    counts = {f"{k[0]}/{k[1]}": len(data.pairs[k]) for k in TRAIN_KEYS}
    print(f"training pairs {counts}, validation {len(val)}, self-pair frames {len(frame_keys)}", flush=True)

    cfg = Config(d=args.d)
    model = ObjectMatcher(cfg)
    params = sum(p.numel() for p in model.parameters())
    print(f"model: {params} parameters, {cfg.as_dict()}", flush=True)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=1e-6)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(s, args.steps) / args.steps)))

    history = []
    started = time.time()
    window = []
    for step in range(1, args.steps + 1):
        opt.zero_grad()
        for _ in range(args.accumulate):
            sx, sc, qx, qc, t = sample(data, rng, TRAIN_KEYS, frame_keys)
            if len(qc) < 2 or len(sc) < 2:
                continue
            qt, qct = tensors(qx, qc)
            st, sct = tensors(sx, sc)
            pos, neg, rho = gt_masks(torch.from_numpy(transform(t, qx)), qct, st, sct)
            fq, fs = model.features(qt, qct, st, sct)
            loss = circle_loss(fq, fs, pos, neg, rho)
            if loss is None:
                continue
            (loss / args.accumulate).backward()
            window.append(loss.item())
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        if step % args.eval_every == 0 or step == args.steps:
            ratio, ok = validate(model, data, val)
            row = {"step": step, "loss": float(np.mean(window)) if window else None, "val_inlier_ratio": ratio,
                   "val_pairs_3_true": ok, "minutes": (time.time() - started) / 60, "lr": sched.get_last_lr()[0]}
            window = []
            history.append(row)
            print(json.dumps(row), flush=True)
            torch.save(model.state_dict(), os.path.join(args.out, "model.pt"))

    meta = {"config": cfg.as_dict(), "parameters": params, "steps": args.steps, "accumulate": args.accumulate,
            "lr": args.lr, "seed": args.seed, "threads": args.threads, "train_pairs": counts,
            "validation_pairs": len(val), "train_minutes": (time.time() - started) / 60, "commit": git_commit(),
            "torch": torch.__version__, "python": sys.version.split()[0], "history": history}
    with open(os.path.join(args.out, "train.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(f"done in {meta['train_minutes']:.1f} min -> {args.out}", flush=True)


if __name__ == "__main__":
    main()
