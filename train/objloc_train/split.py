"""Writes the test side of the place-disjoint split, the training side, and
the validation pairs held out of training, as pair files that `objloc eval
--pairs` reads (train/split/*_{test,train,val}.csv; rules in data.py). The
training side is where the geometric matcher's decision rule and
uncertainty model are chosen (issue 12); the test side is only measured.

    python -m objloc_train.split --shared ../../shared/data --out split --fixtures ../tests/fixtures/objects

With --fixtures, also writes `<fixtures>/<dataset>/<name>_test.csv`: the test
pairs whose two frames the project's own fixtures hold (what the README's main
command and the tests evaluate without the shared data).
"""

import argparse
import os

from .data import k00_sides, pair_side


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default="../../shared/data")
    ap.add_argument("--out", default="split")
    ap.add_argument("--fixtures", help="also write the test pairs the fixtures can serve")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    sides = k00_sides(os.path.join(args.shared, "kitti", "poses", "00.txt"))
    for ds, name in [("kitti00", "pairs"), ("kitti00", "pairs_near"), ("kitti00", "pairs_far"), ("kitti07", "pairs")]:
        with open(os.path.join(args.shared, "objects", ds, name + ".csv")) as f:
            header, *lines = f.read().splitlines()
        kept = {"train": [], "test": []}
        for line in lines:
            s, q = map(int, line.split(",")[:2])
            side = pair_side(ds, s, q, sides)
            if side:
                kept[side].append(line)
        # Validation = every 10th training pair (train.hold_out): for choosing
        # settings without looking at the test side.
        with open(os.path.join(args.out, f"{ds}_{name}_val.csv"), "w") as f:
            f.write("\n".join([header] + kept["train"][::10]) + "\n")
        with open(os.path.join(args.out, f"{ds}_{name}_train.csv"), "w") as f:
            f.write("\n".join([header] + kept["train"]) + "\n")
        path = os.path.join(args.out, f"{ds}_{name}_test.csv")
        with open(path, "w") as f:
            f.write("\n".join([header] + kept["test"]) + "\n")
        if args.fixtures:
            frames = os.path.join(args.fixtures, ds, "frames")
            have = {int(f[:6]) for f in os.listdir(frames)}
            served = [l for l in kept["test"] if all(int(v) in have for v in l.split(",")[:2])]
            fpath = os.path.join(args.fixtures, ds, f"{name}_test.csv")
            with open(fpath, "w") as f:
                f.write("\n".join([header] + served) + "\n")
            print(f"{fpath}: {len(served)} of them in the fixtures")
        print(f"{path}: {len(kept['test'])} test pairs ({len(kept['train'])} train, "
              f"{len(lines) - len(kept['test']) - len(kept['train'])} straddle the buffer)")


if __name__ == "__main__":
    main()
