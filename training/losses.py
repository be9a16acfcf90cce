"""IST-Net's training objective (../shared/design/ISTNET.md, "Targets and
losses"): the pose distance of the main estimator and of both enhancers,
the world-coordinate SmoothL1 and the world-feature MSE.

`terms` selects which parts train, for the ablation of the paper's E1-E5:
`main` (always), `qo` (IST supervision of the world coordinates), `cam`
(the camera-space enhancer), `world` (the world-space enhancer and the
feature loss it makes possible).
"""

import torch
from torch.nn import functional as F

ALL_TERMS = ("main", "qo", "cam", "world")
QO_WEIGHT = 1.0
FEATURE_WEIGHT = 10.0


def pose_distance(r, t, s, r_gt, t_gt, s_gt):
    """mean over batch and columns of |R - R*| (L2 per column) + mean |t - t*|
    + mean |s - s*|."""
    return ((r - r_gt).norm(dim=1).mean() + (t - t_gt).norm(dim=1).mean()
            + (s - s_gt).norm(dim=1).mean())


def smooth_l1(p, q, threshold=0.1):
    """Per coordinate d²/(2τ) below τ and d - τ/2 above, summed over xyz,
    averaged over points and batch."""
    d = (p - q).abs()
    v = torch.where(d > threshold, d - threshold / 2, d * d / (2 * threshold))
    return v.sum(-1).mean()


def forward_train(model, batch, terms=ALL_TERMS):
    """The outputs every selected term needs, as a dict."""
    from .data import index_dict
    cfg = model.cfg
    points = batch["points"]
    centre = points.mean(1, keepdim=True)
    pts = points - centre
    idx = index_dict(cfg, batch)
    f_rgb, f_pts, f_q, q = model.features(batch["rgb"], batch["choose"], pts, batch["category"], idx)
    out = {"qo": q}
    r, t, s = model.main_estimator(pts, f_rgb, f_pts, q, f_q)
    out["main"] = (r, t + centre[:, 0], s)
    if "cam" in terms:
        r, t, s = model.cam_enhancer(pts, f_rgb, f_pts)
        out["cam"] = (r, t + centre[:, 0], s)
    if "world" in terms:
        f_qo, (r, t, s) = model.world_enhancer(pts, f_rgb, f_pts, batch["qo"],
                                               index_dict(cfg, batch, "world_"))
        out["world"] = (r, t + centre[:, 0], s)
        out["feature"] = (f_q, f_qo)
    return out


def loss(out, batch, terms=ALL_TERMS):
    """(total, parts): the weighted sum and each part as a float."""
    gt = (batch["rotation"], batch["translation"], batch["size"])
    parts = {}
    for name in ("main", "cam", "world"):
        if name in out:
            parts[name] = pose_distance(*[v.float() for v in out[name]], *gt)
    if "qo" in terms:
        parts["qo"] = QO_WEIGHT * smooth_l1(out["qo"].float(), batch["qo"])
    if "feature" in out:
        f_q, f_qo = out["feature"]
        parts["feature"] = FEATURE_WEIGHT * F.mse_loss(f_q.float(), f_qo.float())
    total = sum(parts.values())
    return total, {k: float(v.detach()) for k, v in parts.items()}
