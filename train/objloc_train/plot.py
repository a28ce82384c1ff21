"""Training curves (loss, validation inlier ratio) from a run's train.json.

    python -m objloc_train.plot --run runs/main --out curves.png
"""

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default="runs/main")
    ap.add_argument("--out", default="curves.png")
    args = ap.parse_args(argv)
    meta = json.load(open(f"{args.run}/train.json"))
    h = meta["history"]
    steps = [r["step"] for r in h]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    a.plot(steps, [r["loss"] for r in h], color="tab:blue")
    a.set(xlabel="optimiser step", ylabel="circle loss (training pairs)", title="loss")
    a.grid(alpha=0.3)
    b.plot(steps, [100 * r["val_inlier_ratio"] for r in h], label="inlier ratio of top-15", color="tab:green")
    b.plot(steps, [100 * r["val_pairs_3_true"] for r in h], label="pairs with >= 3 true in top-15", color="tab:orange")
    b.set(xlabel="optimiser step", ylabel="%", title="validation (held-out training-side pairs)", ylim=(0, 100))
    b.grid(alpha=0.3)
    b.legend(loc="lower right")
    fig.suptitle(f"objloc matcher: d={meta['config']['d']}, {meta['parameters']:,} parameters, "
                 f"{meta['train_minutes']:.0f} min on {meta['threads']} CPU threads")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(args.out)


if __name__ == "__main__":
    main()
