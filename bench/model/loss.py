"""LaneGCN's training loss, every model's default (:meth:`trajrobust.api.Model.loss`); SSAT's
decoder is trained with it too."""

from __future__ import annotations

import torch
from torch import nn

from trajrobust.model.prediction import Prediction
from trajrobust.presets import ModelConfig


def trajectory_loss(pred: Prediction, fut: torch.Tensor, has_fut: torch.Tensor | None = None,
                    margin: float = 0.2, cls_th: float = 2.0, cls_ignore: float = 0.2,
                    weights: torch.Tensor | None = None, score_weight: float = 1.0,
                    top1_weight: float = 0.0) -> dict[str, torch.Tensor]:
    """LaneGCN's loss: smooth L1 (Eq. 2 of the paper) on the best mode (by final displacement)
    plus the max-margin score loss (times ``score_weight``, LaneGCN: 1). ``weights`` (B,) weight
    scenarios (e.g. successful attacks). ``top1_weight`` > 0 (ours) adds that times the same smooth
    L1 on the highest-scored mode, the one every top-1 metric reads (LaneGCN: 0)."""
    traj, scores = pred.traj, pred.scores
    b = traj.shape[0]
    w = torch.ones(b, device=traj.device, dtype=traj.dtype) if weights is None else weights.to(traj.dtype)
    if has_fut is not None:
        w = w * has_fut.to(traj.dtype)
    denom = w.sum().clamp_min(1e-9)
    dist = (traj[:, :, -1] - fut[:, None, -1]).norm(dim=-1)  # (B, K)
    min_dist, best = dist.min(dim=1)
    ar = torch.arange(b, device=traj.device)
    reg = nn.functional.smooth_l1_loss(traj[ar, best], fut, reduction="none").sum(dim=(1, 2))
    reg_loss = (reg * w).sum() / (denom * fut.shape[1])
    # max-margin: modes clearly worse than the best must score at least `margin` lower
    mgn = scores[ar, best][:, None] - scores  # (B, K)
    mask_scn = (min_dist < cls_th).to(traj.dtype) * w
    mask_mode = ((dist - min_dist[:, None]) > cls_ignore).to(traj.dtype) * mask_scn[:, None]
    cls = (torch.relu(margin - mgn) * mask_mode).sum() / mask_mode.sum().clamp_min(1.0)
    total = reg_loss + score_weight * cls
    out = {"reg": reg_loss, "cls": cls}
    if top1_weight > 0:
        top = scores.argmax(dim=1)
        top1 = nn.functional.smooth_l1_loss(traj[ar, top], fut, reduction="none").sum(dim=(1, 2))
        out["top1"] = (top1 * w).sum() / (denom * fut.shape[1])
        total = total + top1_weight * out["top1"]
    out["total"] = total
    return out


def loss_options(cfg: ModelConfig | None) -> dict[str, float]:
    """``trajectory_loss``'s options from a model's config (LaneGCN's where it has none)."""
    return {"score_weight": float(getattr(cfg, "score_weight", 1.0)),
            "cls_th": float(getattr(cfg, "score_dist_m", 2.0)), "top1_weight": float(getattr(cfg, "top1_weight", 0.0))}
