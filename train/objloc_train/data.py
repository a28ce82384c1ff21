"""Object sets, pairs, the place-disjoint split and the augmentation model.

Frames are the shared data's `frames/NNNNNN.csv` (x,y,z,class_idx,semantickitti_id,class_name);
pairs are `src_frame,que_frame,dist_xz_m,T_gt_que_to_src,...` with T mapping
query LiDAR points into the source LiDAR frame.
"""

import csv
import math
import os

import numpy as np

# SemanticKITTI canonical id -> training id (learning_map minus one), label set v1.
TRAIN_ID = {10: 0, 11: 1, 15: 2, 18: 3, 20: 4, 30: 5, 31: 6, 32: 7, 40: 8, 44: 9, 48: 10, 49: 11, 50: 12,
            51: 13, 70: 14, 71: 15, 72: 16, 80: 17, 81: 18}


def read_frame(path):
    xyz, cls = [], []
    with open(path) as f:
        for row in csv.reader(f):
            if not row or row[0] == "x":
                continue
            xyz.append([float(row[0]), float(row[1]), float(row[2])])
            cls.append(TRAIN_ID[int(row[4])])
    return np.asarray(xyz, dtype=np.float32).reshape(-1, 3), np.asarray(cls, dtype=np.int64)


def read_pairs(path):
    out = []
    with open(path) as f:
        next(f)
        for line in f:
            fields = line.strip().split(",")
            t = np.asarray([float(v) for v in fields[3].split()], dtype=np.float64).reshape(4, 4)
            out.append((int(fields[0]), int(fields[1]), t))
    return out


# ---------------------------------------------------------------- the split
# kitti00: regions of the cam0 trajectory (poses/00.txt, x and z of cam0 in
# frame 0's cam0 frame). TEST = the north-west block, x < -110 m and z > 320 m;
# frames within BUFFER_M of it belong to neither side; the rest is TRAIN.
# A pair is used only when both of its frames lie on the same side.
K00_TEST_X_M, K00_TEST_Z_M, K00_BUFFER_M = -110.0, 320.0, 50.0
# kitti07: TRAIN = pairs inside 641-745 (one place, car almost stopped);
# TEST = the revisit 0-31 <-> 1052-1079, about 166 m away.
K07_TRAIN_FRAMES = range(641, 746)


def k00_side(x, z):
    if x < K00_TEST_X_M and z > K00_TEST_Z_M:
        return "test"
    dx, dz = max(0.0, x - K00_TEST_X_M), max(0.0, K00_TEST_Z_M - z)
    return "buffer" if math.hypot(dx, dz) < K00_BUFFER_M else "train"


def k00_sides(poses_path):
    p = np.loadtxt(poses_path)
    return [k00_side(r[3], r[11]) for r in p]


def pair_side(dataset, src, que, sides=None):
    """'train', 'test' or None (the pair straddles the split)."""
    if dataset == "kitti07":
        inside = src in K07_TRAIN_FRAMES, que in K07_TRAIN_FRAMES
        return "train" if all(inside) else "test" if not any(inside) else None
    a, b = sides[src], sides[que]
    return a if a == b and a != "buffer" else None


def split_pairs(dataset, pairs, sides=None):
    """{'train': [...], 'test': [...]} for kitti00 (sides from poses) or kitti07."""
    out = {"train": [], "test": []}
    for s, q, t in pairs:
        side = pair_side(dataset, s, q, sides)
        if side:
            out[side].append((s, q, t))
    return out


class Data:
    """All frames and split pairs of the shared data."""

    def __init__(self, shared):
        self.frames = {}
        self.pairs = {}
        sides = k00_sides(os.path.join(shared, "kitti", "poses", "00.txt"))
        for ds, files in [("kitti00", ["pairs", "pairs_near", "pairs_far"]), ("kitti07", ["pairs"])]:
            root = os.path.join(shared, "objects", ds)
            for name in files:
                split = split_pairs(ds, read_pairs(os.path.join(root, name + ".csv")), sides)
                for part, ps in split.items():
                    self.pairs[(ds, name, part)] = ps
                    for s, q, _ in ps:
                        for f in (s, q):
                            if (ds, f) not in self.frames:
                                self.frames[(ds, f)] = read_frame(os.path.join(root, "frames", f"{f:06d}.csv"))

    def train_frames(self):
        keys = set()
        for (ds, _, part), ps in self.pairs.items():
            if part == "train":
                for s, q, _ in ps:
                    keys.add((ds, s))
                    keys.add((ds, q))
        return sorted(keys)


# ----------------------------------------------------------- augmentation
def yaw_matrix(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    return t


def transform(t, xyz):
    return (xyz.astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)


def degrade(xyz, cls, rng, dropout, jitter_m, spurious, class_flip):
    """The `objloc eval --degrade` model (core/src/degrade.rs), same order."""
    n = len(cls)
    keep = rng.permutation(n)[: n - int(round(dropout * n))]
    xyz, cls = xyz[keep].copy(), cls[keep].copy()
    classes = np.unique(cls)
    if len(classes) > 1:
        for i in rng.permutation(len(cls))[: int(round(class_flip * len(cls)))]:
            others = classes[classes != cls[i]]
            cls[i] = others[rng.integers(len(others))]
    if jitter_m > 0:
        xyz = xyz + rng.normal(0, jitter_m, xyz.shape).astype(np.float32)
    k = int(round(spurious * n))
    if k > 0 and len(cls) > 0:
        lo, hi = xyz.min(0), xyz.max(0)
        xyz = np.concatenate([xyz, rng.uniform(lo, hi, (k, 3)).astype(np.float32)])
        cls = np.concatenate([cls, classes[rng.integers(len(classes), size=k)]])
    return xyz, cls


def random_degrade(xyz, cls, rng):
    if rng.random() < 0.5:
        return xyz, cls
    return degrade(xyz, cls, rng, rng.uniform(0, 0.35), rng.uniform(0, 0.12), rng.uniform(0, 0.25),
                   rng.uniform(0, 0.06))


def crop(xyz, cls, rng):
    """A self-pair's partial view: keep what a sensor 5-20 m away would see."""
    a = rng.uniform(0, 2 * math.pi)
    centre = np.array([math.cos(a), math.sin(a), 0.0], dtype=np.float32) * rng.uniform(5, 20)
    radius = np.percentile(np.linalg.norm(xyz[:, :2], axis=1), 80) if len(cls) else 0
    keep = np.linalg.norm(xyz[:, :2] - centre[:2], axis=1) <= radius
    if keep.sum() < 3:
        keep[:] = True
    return xyz[keep], cls[keep], centre


def sample(data, rng, keys, frame_keys):
    """One training example: (src_xyz, src_cls, que_xyz, que_cls, T_que_to_src)."""
    if rng.random() < 0.3:
        ds, f = frame_keys[rng.integers(len(frame_keys))]
        xyz, cls = data.frames[(ds, f)]
        qxyz, qcls, centre = crop(xyz, cls, rng)
        # The query sensor sits at `centre`: express the crop in its own (yawed) frame.
        t_src_from_que = np.eye(4)
        t_src_from_que[:3, 3] = centre
        t_src_from_que = t_src_from_que @ yaw_matrix(rng.uniform(-math.pi, math.pi))
        qxyz = transform(np.linalg.inv(t_src_from_que), qxyz)
    else:
        key = keys[rng.integers(len(keys))]
        pairs = data.pairs[key]
        s, q, t_src_from_que = pairs[rng.integers(len(pairs))]
        xyz, cls = data.frames[(key[0], s)]
        qxyz, qcls = data.frames[(key[0], q)]
    qxyz, qcls = random_degrade(qxyz, qcls, rng)
    return xyz, cls, qxyz, qcls, t_src_from_que
