"""What an attack does to the road: lane invasion and off-road rates of the top-1 prediction
(docs/PLANNING.md; **ours**, the paper only notes that 0.3 m of lateral deviation invades an
adjacent lane on US local roads).

At each horizon h (1, 2 and 3 s after the last observed frame, where the future is that long):

- the **reference lane** of a point is the scenario's lane-graph segment nearest to it among those
  pointing within 90 degrees of the trajectory's direction at h; the point must lie within the
  corridor (``corridor_half_width_m`` of that segment's centreline), else there is no reference
  lane and the horizon is not measured for that scenario (NaN, left out of the rate);
- **lane invasion** (attacked): the attacked prediction at h is displaced from the benign one by
  more than ``invasion_m`` across the benign prediction's reference lane, i.e.
  ``|(p_adv - p_benign) . n| > invasion_m`` with ``n`` that segment's unit normal. Displacement
  along the lane does not count;
- **lane invasion** (benign baseline): the same test of the benign prediction against the ground
  truth's reference lane, so a reader sees how often the unattacked plan is already that far off;
- **off-road**: the point is farther than ``corridor_half_width_m`` from every lane segment, for
  the benign and for the attacked prediction. Only points inside the cropped lane graph's disc
  (no farther from the anchor than its farthest segment) are measured, because beyond it the
  scenario has no map to be on.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

#: the record columns :func:`lane_impact` adds, per horizon label ``1s 2s 3s``
COLUMNS = ("lane_invasion", "benign_lane_invasion", "offroad", "benign_offroad")


@dataclass(frozen=True)
class PlanningRule:
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0)
    invasion_m: float = 0.3  # the paper's (Sato et al.'s) lateral deviation that invades a lane
    corridor_half_width_m: float = 1.75  # half a 3.5 m lane (ours; lane widths are not in every map)

    def __post_init__(self) -> None:
        if not self.horizons_s or any(not np.isfinite(h) or h <= 0 for h in self.horizons_s):
            raise ValueError(f"planning.horizons_s must be positive seconds, got {self.horizons_s!r}")
        for name in ("invasion_m", "corridor_half_width_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"planning.{name} must be a positive number of metres, got {v!r}")

    def to_json(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def horizon_label(h: float) -> str:
    """1.0 -> ``1s``, 1.5 -> ``1.5s``."""
    return f"{h:g}s"


def _segments(batch: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, L, 2) starts, (B, L, 2) vectors and (B, L) validity of the lane segments, float64."""
    vec = batch.lane_vecs.double()
    start = batch.lane_ctrs.double() - vec / 2
    valid = batch.lane_mask & (vec.norm(dim=-1) > 1e-6)
    return start, vec, valid


def _distances(p: torch.Tensor, start: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """(B, L) distance from each point p (B, 2) to each segment."""
    rel = p[:, None] - start
    t = ((rel * vec).sum(-1) / (vec * vec).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
    return (rel - t[..., None] * vec).norm(dim=-1)


def _reference(p: torch.Tensor, direction: torch.Tensor, start: torch.Tensor, vec: torch.Tensor,
               valid: torch.Tensor, half_width: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per point: the unit normal of its reference lane segment (B, 2) and whether it has one (B,)."""
    d = _distances(p, start, vec)
    moving = direction.norm(dim=-1) > 1e-6
    agrees = (vec * direction[:, None]).sum(-1) > 0
    ok = valid & (agrees | ~moving[:, None])
    d = torch.where(ok, d, torch.full_like(d, float("inf")))
    best, k = d.min(dim=1)
    seg = vec[torch.arange(len(k)), k]
    u = seg / seg.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    normal = torch.stack([u[:, 1], -u[:, 0]], dim=-1)
    return normal, best <= half_width


def _offroad(p: torch.Tensor, start: torch.Tensor, vec: torch.Tensor, valid: torch.Tensor,
             reach: torch.Tensor, half_width: float) -> torch.Tensor:
    """(B,) 1.0 off every corridor, 0.0 on one, NaN outside the map's disc or without a map."""
    d = _distances(p, start, vec)
    d = torch.where(valid, d, torch.full_like(d, float("inf")))
    off = (d.min(dim=1).values > half_width).double()
    measured = valid.any(dim=1) & (p.norm(dim=-1) <= reach)
    return torch.where(measured, off, torch.full_like(off, float("nan")))


def _direction(traj: torch.Tensor, t: int, last_obs: torch.Tensor) -> torch.Tensor:
    prev = last_obs if t == 0 else traj[:, t - 1]
    return traj[:, t] - prev


def lane_impact(batch: Any, pred_benign: torch.Tensor, pred_adv: torch.Tensor, rule: PlanningRule) -> dict[str, np.ndarray]:
    """Per scenario of ``batch`` and horizon, the module docstring's four tests as 1.0 / 0.0, NaN where
    not measured. Trajectories (B, Tf, 2) are in the batch's anchor-relative frame (the top mode).
    Keys ``<column>_<h>`` for each column of :data:`COLUMNS` and horizon label ``h``."""
    start, vec, valid = _segments(batch)
    if start.shape[1] == 0:  # no scenario of the batch has a lane graph (e.g. ApolloScape): nothing to measure
        return {f"{c}_{horizon_label(h)}": np.full(batch.size, np.nan) for h in rule.horizons_s for c in COLUMNS}
    # the map's reach: the farthest segment end from the anchor (the target's last observed position)
    ends = torch.cat([start, start + vec], dim=1).norm(dim=-1)
    reach = torch.where(torch.cat([valid, valid], dim=1), ends, torch.zeros_like(ends)).max(dim=1).values
    ben, adv = pred_benign.detach().double(), pred_adv.detach().double()
    truth = batch.fut.double()
    last = batch.hist[:, -1].double().detach()
    hw, nan = rule.corridor_half_width_m, float("nan")
    dt = float(batch.dt[0])
    out: dict[str, np.ndarray] = {}
    for h in rule.horizons_s:
        label = horizon_label(h)
        t = int(round(h / dt)) - 1
        if t < 0 or t >= ben.shape[1]:  # the future is shorter than this horizon
            for c in COLUMNS:
                out[f"{c}_{label}"] = np.full(ben.shape[0], nan)
            continue
        n_ben, on_ben = _reference(ben[:, t], _direction(ben, t, last), start, vec, valid, hw)
        invaded = ((adv[:, t] - ben[:, t]) * n_ben).sum(-1).abs() > rule.invasion_m
        out[f"lane_invasion_{label}"] = torch.where(on_ben, invaded.double(), nan).cpu().numpy()
        n_gt, on_gt = _reference(truth[:, t], _direction(truth, t, last), start, vec, valid, hw)
        off_gt = ((ben[:, t] - truth[:, t]) * n_gt).sum(-1).abs() > rule.invasion_m
        out[f"benign_lane_invasion_{label}"] = torch.where(on_gt & batch.has_fut, off_gt.double(), nan).cpu().numpy()
        out[f"offroad_{label}"] = _offroad(adv[:, t], start, vec, valid, reach, hw).cpu().numpy()
        out[f"benign_offroad_{label}"] = _offroad(ben[:, t], start, vec, valid, reach, hw).cpu().numpy()
    return out


def record_columns(rule: PlanningRule) -> list[str]:
    return [f"{c}_{horizon_label(h)}" for h in rule.horizons_s for c in COLUMNS]


def summarise(records: Any, rule: PlanningRule) -> dict[str, float]:
    """Rates (NaN-aware means) of each column in ``records`` plus ``measured_<column>`` shares."""
    out: dict[str, float] = {}
    for col in record_columns(rule):
        if col not in records:
            continue
        v = records[col].to_numpy(dtype=float)
        ok = np.isfinite(v)
        out[col] = float(v[ok].mean()) if ok.any() else float("nan")
        out[f"measured_{col}"] = float(ok.mean()) if len(v) else float("nan")
    return out
