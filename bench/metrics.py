"""Prediction metrics of docs/METHOD.md §2, on the top-scoring mode, in metres.

Direction of travel u_t = normalise(s_t - s_{t-1}) with s_0 the last observed (benign) position:
the backward difference of Zhang's code, which also defines the last frame. Where a step is
shorter than 1e-3 m the previous direction is reused; for t = 1 the heading at the last observed
frame (the dataset's heading, else the last observed displacement, else the first moving future
step). A scenario with no direction at all is excluded from directional metrics (``dir_valid``).
Right normal n_t = (u_t.y, -u_t.x): lateral > 0 means "to the right", longitudinal > 0 "ahead".
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

STATIONARY_M = 1e-3
MISS_THRESHOLD_M = 2.0


@dataclass
class Truth:
    """Ground truth of a batch with its per-frame directions (computed once from benign data)."""

    fut: torch.Tensor  # (B, Tf, 2)
    u: torch.Tensor  # (B, Tf, 2) unit direction of travel
    n: torch.Tensor  # (B, Tf, 2) unit right normal
    dir_valid: torch.Tensor  # (B,) bool

    def select(self, idx: torch.Tensor) -> "Truth":
        return Truth(self.fut[idx], self.u[idx], self.n[idx], self.dir_valid[idx])


def directions(fut: torch.Tensor, last_obs: torch.Tensor, heading: torch.Tensor,
               prev_obs: torch.Tensor | None = None) -> Truth:
    """Per-frame travel directions of the true future (B, Tf, 2) after ``last_obs`` (B, 2).

    ``heading`` (B,) is the dataset's heading at the last observed frame (NaN where unknown);
    ``prev_obs`` (B, 2), the observed position before last, gives the fallback displacement.
    """
    fut = fut.double()
    prev = torch.cat([last_obs.double()[:, None], fut[:, :-1]], dim=1)
    step = fut - prev
    norm = step.norm(dim=-1)
    moving = norm >= STATIONARY_M
    b = fut.shape[0]
    # initial direction for t=1 when the first step is stationary
    init = torch.stack([torch.cos(heading.double()), torch.sin(heading.double())], -1)
    init_ok = torch.isfinite(heading)
    if prev_obs is not None:
        disp = last_obs.double() - prev_obs.double()
        dn = disp.norm(dim=-1)
        use = ~init_ok & (dn >= STATIONARY_M)
        init = torch.where(use[:, None], disp / dn.clamp_min(1e-12)[:, None], init)
        init_ok = init_ok | use
    has_moving = moving.any(dim=1)
    first_idx = moving.double().argmax(dim=1)
    first_dir = step[torch.arange(b), first_idx] / norm[torch.arange(b), first_idx].clamp_min(1e-12)[:, None]
    use_first = ~init_ok & has_moving
    init = torch.where(use_first[:, None], first_dir, init)
    init_ok = init_ok | use_first
    init = torch.where(init_ok[:, None], init, torch.zeros_like(init))
    u_steps = step / norm.clamp_min(1e-12)[..., None]
    us = []
    cur = init
    for t in range(fut.shape[1]):
        cur = torch.where(moving[:, t, None], u_steps[:, t], cur)
        us.append(cur)
    u = torch.stack(us, dim=1)
    n = torch.stack([u[..., 1], -u[..., 0]], dim=-1)
    return Truth(fut=fut.to(last_obs.dtype if last_obs.is_floating_point() else torch.float32),
                 u=u.to(fut.dtype).float(), n=n.float(), dir_valid=init_ok)


def ade(pred: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    """Mean over frames of the displacement; pred, fut (B, Tf, 2) -> (B,)."""
    return (pred - fut).norm(dim=-1).mean(dim=-1)


def fde(pred: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    return (pred[:, -1] - fut[:, -1]).norm(dim=-1)


def lateral(pred: torch.Tensor, truth: Truth) -> torch.Tensor:
    """Signed mean lateral deviation, positive = to the right of the direction of travel."""
    return ((pred - truth.fut.to(pred.dtype)) * truth.n.to(pred.dtype)).sum(-1).mean(-1)


def longitudinal(pred: torch.Tensor, truth: Truth) -> torch.Tensor:
    """Signed mean longitudinal deviation, positive = ahead."""
    return ((pred - truth.fut.to(pred.dtype)) * truth.u.to(pred.dtype)).sum(-1).mean(-1)


def multimodal(traj: torch.Tensor, fut: torch.Tensor) -> dict[str, torch.Tensor]:
    """minADE_K, minFDE_K (best mode by FDE, as the Argoverse benchmark) and miss (> 2 m)."""
    d = (traj - fut[:, None]).norm(dim=-1)  # (B, K, Tf)
    fde_k = d[..., -1]
    best = fde_k.argmin(dim=1)
    ar = torch.arange(traj.shape[0], device=traj.device)
    return {"min_ade": d.mean(-1)[ar, best], "min_fde": fde_k[ar, best],
            "miss": (fde_k[ar, best] > MISS_THRESHOLD_M).float()}


def per_scenario(pred_top: torch.Tensor, traj: torch.Tensor, truth: Truth) -> dict[str, torch.Tensor]:
    """Every metric per scenario (B,). Directional ones are NaN where ``dir_valid`` is False."""
    fut = truth.fut.to(pred_top.dtype)
    nan = torch.full_like(pred_top[:, 0, 0], float("nan"))
    out = {"ade": ade(pred_top, fut), "fde": fde(pred_top, fut),
           "lateral": torch.where(truth.dir_valid, lateral(pred_top, truth), nan),
           "longitudinal": torch.where(truth.dir_valid, longitudinal(pred_top, truth), nan)}
    out.update(multimodal(traj, fut))
    return out


def constant_velocity(hist: torch.Tensor, t_fut: int, dt: torch.Tensor, window_s: float = 0.5) -> torch.Tensor:
    """Constant-velocity forecast with the mean velocity over the last ``window_s`` of history."""
    k = torch.clamp(torch.round(window_s / dt).long(), min=1, max=hist.shape[1] - 1)  # (B,)
    ar = torch.arange(hist.shape[0], device=hist.device)
    v = (hist[:, -1] - hist[ar, -1 - k]) / (k.to(hist.dtype) * dt.to(hist.dtype))[:, None]
    steps = torch.arange(1, t_fut + 1, device=hist.device, dtype=hist.dtype)
    return hist[:, -1][:, None] + v[:, None] * (steps[None, :, None] * dt.to(hist.dtype)[:, None, None])
