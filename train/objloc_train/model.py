"""The paper's learned object matcher (That's My Point, ICRA 2024, section III),
at a width that trains on two CPU cores and runs in a few ms on one.

    class -> embedding(4) -> MLP(32, 64, 128)                 semantic features
    centroids -> 3 x EdgeConv(64) on k = min(30, N-1) nn       geometric features
    concat -> MLP(256, d)                                      per-object feature
    3 x [geometric self-attention, feature cross-attention]    GeoTransformer
    L2-normalise -> dual-normalised Gaussian correlation       score matrix [N, M]

The semantic mask and top-k stay in Rust (objloc-learned).

Where we differ from the paper, and why (also in train/README.md):
- EdgeConv sees yaw-invariant edge features (z_i, dz_ij, |dxy_ij|) instead of
  raw coordinates, so the whole network is invariant to yaw and to horizontal
  translation: a vehicle may face any way, and with ~3000 training pairs we
  would rather not spend capacity on learning that.
- Width d = 128 and the geometric embedding in 16 dimensions (paper: 256)
  so that a pair costs < 15 ms on one core; the relative-position term of
  attention is computed as (W_p^T q_i) . r_ij, exact and N^2 * d_r cheap.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

NUM_CLASSES = 19  # SemanticKITTI training ids 0-18 (label set v1)


class Config:
    """Every size of the model, written once. Saved beside the model."""

    def __init__(self, **kw):
        self.d = 128
        self.heads = 4
        self.blocks = 3
        self.edge_dim = 64
        self.edge_layers = 3
        self.knn = 30
        self.embed_dim = 8  # sinusoidal geometric embedding (paper: 256; 16 costs +3 ms a pair)
        self.sigma_d = 5.0  # metres: typical spacing of neighbouring objects
        self.sigma_a = 15.0  # degrees
        self.angle_k = 3
        for k, v in kw.items():
            if not hasattr(self, k):
                raise ValueError(f"unknown model setting {k}")
            setattr(self, k, v)

    def as_dict(self):
        return dict(self.__dict__)


def mlp(sizes):
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.LeakyReLU(0.2)]
    return nn.Sequential(*layers)


def squared_distances(a, b):
    """[N, M] squared Euclidean distances (explicit: cdist exports with NaNs)."""
    return ((a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(0) - 2.0 * a @ b.T).clamp(min=0.0)


def knn_indices(feat, k):
    """Indices [N, k] of each row's k nearest other rows (feature space)."""
    n = feat.shape[0]
    d = squared_distances(feat, feat) + torch.eye(n, dtype=feat.dtype) * 1e6  # never yourself
    kk = torch.clamp(torch.tensor(n - 1), min=1, max=k)
    return torch.topk(d, kk, dim=1, largest=False).indices


class EdgeConv(nn.Module):
    """DGCNN EdgeConv with one linear map: max_j act(A x_i + B (x_j - x_i))."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.center = nn.Linear(c_in, c_out)
        self.edge = nn.Linear(c_in, c_out, bias=False)

    def forward(self, x, idx):
        # A x_i + B (x_j - x_i) = (A - B) x_i + B x_j: two per-point products.
        bx = self.edge(x)
        h = (self.center(x) - bx).unsqueeze(1) + bx[idx]
        return F.leaky_relu(h, 0.2).amax(dim=1)


def first_edge_features(xyz, idx):
    """Yaw-invariant edge features [N, k, 3]: z_i, dz_ij, |dxy_ij| (in units of sigma_d)."""
    rel = xyz[idx] - xyz.unsqueeze(1)
    dz = rel[..., 2:3]
    dxy = torch.sqrt((rel[..., :2] ** 2).sum(-1, keepdim=True) + 1e-9)
    z = xyz[:, 2:3].unsqueeze(1).expand_as(dz)
    return torch.cat([z, dz, dxy], dim=-1)


class FirstEdgeConv(nn.Module):
    def __init__(self, c_out, scale_m):
        super().__init__()
        self.lin = nn.Linear(3, c_out)
        self.scale_m = scale_m  # metres -> O(1) inputs

    def forward(self, xyz, idx):
        h = self.lin(first_edge_features(xyz, idx) / self.scale_m)
        return F.leaky_relu(h, 0.2).amax(dim=1)


def sinusoid(x, dim):
    """Transformer sinusoidal embedding of a tensor of scalars [..] -> [.., dim]."""
    half = dim // 2
    freq = torch.exp(torch.arange(half, dtype=torch.float32) * (-math.log(10000.0) / half))
    a = x.unsqueeze(-1) * freq
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class GeometricEmbedding(nn.Module):
    """GeoTransformer's geometric structure embedding r_ij: pair distance and
    triplet angles (k nearest neighbours of i), max over the angles."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.proj_d = nn.Linear(cfg.embed_dim, cfg.embed_dim)
        self.proj_a = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, xyz):
        cfg = self.cfg
        n = xyz.shape[0]
        dist = torch.sqrt(squared_distances(xyz, xyz) + 1e-12)  # [N, N]
        r = self.proj_d(sinusoid(dist / cfg.sigma_d, cfg.embed_dim))
        kk = torch.clamp(torch.tensor(n - 1), min=1, max=cfg.angle_k)
        nn_idx = torch.topk(dist + torch.eye(n) * 1e6, kk, dim=1, largest=False).indices  # [N, k]
        ref = xyz[nn_idx] - xyz.unsqueeze(1)  # [N, k, 3]  x_k - x_i
        anc = xyz.unsqueeze(0) - xyz.unsqueeze(1)  # [N, N, 3]  x_j - x_i
        # angle between (x_k - x_i) and (x_j - x_i), for every i, j, k:
        # cos from the dot product, sin from |a|^2 |b|^2 - (a.b)^2 (no cross product).
        cos = ref @ anc.transpose(1, 2)  # [N, k, N]
        norms = (ref * ref).sum(-1).unsqueeze(-1) * (anc * anc).sum(-1).unsqueeze(1)
        sin = torch.sqrt((norms - cos * cos).clamp(min=0.0) + 1e-12)
        angle = torch.atan2(sin, cos)  # [N, k, N]
        a = self.proj_a(sinusoid(angle * (180.0 / (cfg.sigma_a * math.pi)), cfg.embed_dim))
        return r + a.amax(dim=1)  # [N, N, e]


class AttentionOutput(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.ffn = nn.Sequential(nn.Linear(d, 2 * d), nn.ReLU(), nn.Linear(2 * d, d))
        self.norm = nn.LayerNorm(d)

    def forward(self, x):
        return self.norm(x + self.ffn(x))


class Attention(nn.Module):
    """Multi-head attention; with `rpe`, GeoTransformer's relative-position
    term q_i . (W_p r_ij) is added to the scores."""

    def __init__(self, d, heads, rpe_dim=None):
        super().__init__()
        self.h, self.dh = heads, d // heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.p = nn.Linear(rpe_dim, d) if rpe_dim else None
        self.norm = nn.LayerNorm(d)
        self.out = AttentionOutput(d)

    def forward(self, x, mem, rpe=None):
        n, m = x.shape[0], mem.shape[0]
        q = self.q(x).view(n, self.h, self.dh).transpose(0, 1)  # [h, n, dh]
        k = self.k(mem).view(m, self.h, self.dh).transpose(0, 1)
        v = self.v(mem).view(m, self.h, self.dh).transpose(0, 1)
        scores = q @ k.transpose(1, 2)  # [h, n, m]
        if self.p is not None:
            # q_i . (W r_ij + b) = (W^T q_i) . r_ij + q_i . b, per head.
            w = self.p.weight.view(self.h, self.dh, -1)  # [h, dh, e]
            qw = (q @ w).transpose(0, 1)  # [n, h, e]
            qb = (q * self.p.bias.view(self.h, 1, self.dh)).sum(-1, keepdim=True)  # [h, n, 1]
            scores = scores + (qw @ rpe.transpose(1, 2)).transpose(0, 1) + qb
        att = torch.softmax(scores / math.sqrt(self.dh), dim=-1)
        y = (att @ v).transpose(0, 1).reshape(n, self.h * self.dh)
        return self.out(self.norm(x + self.o(y)))


class ObjectMatcher(nn.Module):
    def __init__(self, cfg=None):
        super().__init__()
        cfg = cfg or Config()
        self.cfg = cfg
        self.embed = nn.Embedding(NUM_CLASSES, 4)
        self.sem = mlp([4, 32, 64, 128])
        self.edge1 = FirstEdgeConv(cfg.edge_dim, cfg.sigma_d)
        self.edges = nn.ModuleList(EdgeConv(cfg.edge_dim, cfg.edge_dim) for _ in range(cfg.edge_layers - 1))
        self.fuse = nn.Sequential(
            nn.Linear(cfg.edge_dim * cfg.edge_layers + 128, 256), nn.LeakyReLU(0.2), nn.Linear(256, cfg.d)
        )
        self.geo = GeometricEmbedding(cfg)
        self.self_att = nn.ModuleList(Attention(cfg.d, cfg.heads, cfg.embed_dim) for _ in range(cfg.blocks))
        self.cross_att = nn.ModuleList(Attention(cfg.d, cfg.heads) for _ in range(cfg.blocks))
        self.head = nn.Linear(cfg.d, cfg.d)

    def encode(self, xyz, cls):
        sem = self.sem(self.embed(cls))
        idx = knn_indices(xyz, self.cfg.knn)
        feats = [self.edge1(xyz, idx)]
        for layer in self.edges:
            idx = knn_indices(feats[-1], self.cfg.knn)  # dynamic graph, as in DGCNN
            feats.append(layer(feats[-1], idx))
        return self.fuse(torch.cat(feats + [sem], dim=-1))

    def features(self, xyz_a, cls_a, xyz_b, cls_b):
        """L2-normalised object features of both sets."""
        fa, fb = self.encode(xyz_a, cls_a), self.encode(xyz_b, cls_b)
        ra, rb = self.geo(xyz_a), self.geo(xyz_b)
        for s, c in zip(self.self_att, self.cross_att):
            fa, fb = s(fa, fa, ra), s(fb, fb, rb)
            fa, fb = c(fa, fb), c(fb, fa)
        return F.normalize(self.head(fa), dim=-1), F.normalize(self.head(fb), dim=-1)

    def forward(self, xyz_a, cls_a, xyz_b, cls_b):
        fa, fb = self.features(xyz_a, cls_a, xyz_b, cls_b)
        return dual_normalised_scores(fa, fb)


def dual_normalised_scores(fa, fb):
    """exp(-|h_i - h_j|^2), normalised over rows and over columns, multiplied."""
    d2 = (2.0 - 2.0 * fa @ fb.T).clamp(min=0.0)
    s = torch.exp(-d2)
    return (s / s.sum(dim=1, keepdim=True)) * (s / s.sum(dim=0, keepdim=True))
