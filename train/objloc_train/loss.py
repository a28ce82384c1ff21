"""The paper's semantic distance-aware circle loss (section III-D), on
GeoTransformer's weighted circle loss.

Positives: same class and within tau of each other under ground truth, each
weighted by sqrt(rho) with rho = 1 - d/tau (the paper's distance awareness:
an object that is really the same centroid counts more than one that is
merely close). Negatives: another class, or the same class beyond 1.5 tau
(the band tau..1.5 tau is neither, as GeoTransformer leaves a gap).
"""

import torch
import torch.nn.functional as F

TAU_M = 1.0
GAMMA = 40.0
DELTA_P = 0.1
DELTA_N = 1.4


def gt_masks(src_xyz, src_cls, que_xyz_in_src, que_cls):
    d = torch.cdist(src_xyz, que_xyz_in_src)
    same = src_cls.unsqueeze(1) == que_cls.unsqueeze(0)
    pos = same & (d < TAU_M)
    neg = ~same | (d > 1.5 * TAU_M)
    rho = (1.0 - d / TAU_M).clamp(min=0.0)
    return pos, neg, rho


def circle_loss(fa, fb, pos, neg, rho):
    """fa [N, C], fb [M, C] L2-normalised; masks [N, M]."""
    feat = torch.sqrt((2.0 - 2.0 * fa @ fb.T).clamp(min=1e-12))
    big = 1e5
    with torch.no_grad():
        w_pos = (feat - big * (~pos).float() - DELTA_P).clamp(min=0.0) * torch.sqrt(rho)
        w_neg = (DELTA_N - (feat + big * (~neg).float())).clamp(min=0.0)
    lp = GAMMA * (feat - DELTA_P) * w_pos
    ln = GAMMA * (DELTA_N - feat) * w_neg
    lp = lp.masked_fill(~pos, -big)
    ln = ln.masked_fill(~neg, -big)
    rows = pos.any(1) & neg.any(1)
    cols = pos.any(0) & neg.any(0)
    terms = []
    if rows.any():
        terms.append((F.softplus(torch.logsumexp(lp, 1) + torch.logsumexp(ln, 1)) / GAMMA)[rows].mean())
    if cols.any():
        terms.append((F.softplus(torch.logsumexp(lp, 0) + torch.logsumexp(ln, 0)) / GAMMA)[cols].mean())
    if not terms:
        return None
    return sum(terms) / len(terms)
