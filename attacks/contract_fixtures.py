"""The contract suite's own predictor and scenarios (:mod:`trajrobust.attacks.contract`): a small
differentiable predictor, a smoothed variant, and seeded straight-road scenarios with noisy
10 Hz tracks, so an attack plugin can be checked without any trained model or dataset."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from trajrobust.api import Prediction, Predictor
from trajrobust.attacks.perf import cast_batch
from trajrobust.batch import Batch, collate
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.scenario import LaneGraph, Scenario, dilate_edges
from trajrobust.presets import AttackBudget

#: Limits for the contract scenarios: loose enough that gradient ascent finds feasible
#: perturbations, tight enough that random box starts get scaled down (theta < 1).
CONTRACT_LIMITS = PhysicalLimits(speed=30.0, lon_acc=40.0, lat_acc=40.0, lon_jerk=1500.0, lat_jerk=1500.0,
                                 source="contract test limits (maxima over noisy 10 Hz tracks are this large)")
CONTRACT_BUDGET = AttackBudget(iterations=6, restarts=2)


# ---------------------------------------------------------------------------------------------
# Default predictor and scenarios

def smooth3(hist: torch.Tensor) -> torch.Tensor:
    """Zhang's 3-point moving average of a (B, T, 2) history, endpoints kept (differentiable)."""
    mid = (hist[:, :-2] + hist[:, 1:-1] + hist[:, 2:]) / 3
    return torch.cat([hist[:, :1], mid, hist[:, -1:]], dim=1)


class SmoothedPredictor:
    """``predictor`` behind a test-time 3-point smoothing of the target history (a preprocessing)."""

    def __init__(self, predictor: Predictor):
        self.predictor = predictor
        self.model = getattr(predictor, "model", predictor if isinstance(predictor, nn.Module) else None)

    def __call__(self, batch: Batch, hist: torch.Tensor) -> Prediction:
        return self.predictor(batch, smooth3(hist))


class ContractPredictor(nn.Module):
    """A small differentiable trajectory predictor with the real model's interface.

    Normalises (differentiably) to the target's last observed position and the heading of its last
    4 displacements, encodes the normalised history, the nearest valid neighbour and the mean lane
    position with an MLP, and predicts K modes as constant velocity plus an MLP residual, rotated
    back to the world frame. Weights are a fixed function of ``seed``.
    """

    def __init__(self, t_hist: int = 20, t_fut: int = 30, modes: int = 3, hidden: int = 32, seed: int = 0):
        super().__init__()
        self.t_fut, self.modes = t_fut, modes
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = nn.Sequential(nn.Linear(2 * t_hist + 4, hidden), nn.Tanh(), nn.Linear(hidden, hidden),
                                     nn.Tanh(), nn.Linear(hidden, modes * (2 * t_fut + 1)))
            self.dropout = nn.Dropout(0.2)  # makes train mode visible: attacks must run in eval mode

    def forward(self, batch: Batch, hist: torch.Tensor | None = None) -> Prediction:
        hist = batch.hist if hist is None else hist
        dtype = hist.dtype
        origin = hist[:, -1]
        head = hist[:, -1] - hist[:, -5]
        norm = torch.sqrt(head.square().sum(-1) + 1e-6)
        c, s = head[:, 0] / norm, head[:, 1] / norm  # unit heading

        def to_local(p: torch.Tensor) -> torch.Tensor:  # p (B, ..., 2) world -> heading frame
            shape = (-1,) + (1,) * (p.dim() - 2)
            q = p - origin.view(*shape, 2)
            cc, ss = c.view(shape), s.view(shape)
            return torch.stack([cc * q[..., 0] + ss * q[..., 1], -ss * q[..., 0] + cc * q[..., 1]], -1)

        local = to_local(hist)
        nbr_last = to_local(batch.nbr_hist[:, :, -1].to(dtype))  # (B, N, 2)
        valid = batch.nbr_valid[:, :, -1]
        dist = torch.where(valid, nbr_last.norm(dim=-1), torch.full_like(nbr_last[..., 0], 1e6))
        nearest = torch.where(valid.any(1)[:, None],
                              nbr_last[torch.arange(hist.shape[0]), dist.argmin(1)], torch.zeros_like(origin))
        lm = batch.lane_mask.to(dtype)
        lanes = to_local(batch.lane_ctrs.to(dtype))
        lane_mean = (lanes * lm[..., None]).sum(1) / lm.sum(1).clamp_min(1)[:, None]
        feats = torch.cat([local.flatten(1) / 10, nearest / 10, lane_mean / 10], dim=1)
        out = self.net(self.dropout(feats))
        b, k, tf = hist.shape[0], self.modes, self.t_fut
        resid = out[:, : k * tf * 2].view(b, k, tf, 2)
        scores = out[:, k * tf * 2:]
        vel = (local[:, -1] - local[:, -2])  # per frame, local frame
        steps = torch.arange(1, tf + 1, dtype=dtype, device=hist.device)
        traj_local = vel[:, None, None] * steps[None, None, :, None] + resid * steps[None, None, :, None] / 10
        x, y = traj_local[..., 0], traj_local[..., 1]
        cc, ss = c.view(-1, 1, 1), s.view(-1, 1, 1)
        world = torch.stack([cc * x - ss * y, ss * x + cc * y], -1) + origin[:, None, None]
        return Prediction(traj=world, scores=scores)


def contract_scenarios(n: int = 6, seed: int = 0, t_hist: int = 20, t_fut: int = 30, dt: float = 0.1) -> list[Scenario]:
    """``n`` small scenarios: a vehicle on a gently curving road at 5-15 m/s with one to three
    neighbours (one with a partial track) and a lane graph along its path; scenarios differ in
    their numbers of neighbours and lanes. Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t_all = t_hist + t_fut
        speed0 = rng.uniform(5, 15)
        acc = rng.uniform(-1.0, 1.0)
        curv = rng.uniform(-0.01, 0.01)
        heading0 = rng.uniform(-np.pi, np.pi)
        t = np.arange(t_all) * dt
        dist = speed0 * t + 0.5 * acc * t ** 2
        ang = heading0 + curv * dist
        # integrate the heading along the arc length for the positions
        ds = np.diff(dist, prepend=0.0)
        xy = np.cumsum(np.stack([np.cos(ang) * ds, np.sin(ang) * ds], -1), axis=0)
        xy += rng.uniform(-50, 50, size=2)
        hist, fut = xy[:t_hist], xy[t_hist:]
        normal = np.stack([-np.sin(ang), np.cos(ang)], -1)
        ahead = np.stack([np.cos(ang[:t_hist]), np.sin(ang[:t_hist])], -1)
        nbrs = np.stack([xy[:t_hist] + 3.5 * normal[:t_hist] + rng.uniform(3, 8) * ahead,
                         xy[:t_hist] - 3.5 * normal[:t_hist], xy[:t_hist] + rng.uniform(10, 20) * ahead])
        valid = np.ones((3, t_hist), bool)
        valid[1, : t_hist // 2] = False  # a partial track
        n_nbr = 1 + i % 3  # scenarios differ in size, so batches carry padding
        nbrs, valid = np.where(valid[..., None], nbrs, 0.0)[:n_nbr], valid[:n_nbr]
        pts = xy[:: 3 + i % 4]
        ctrs, vecs = (pts[1:] + pts[:-1]) / 2, pts[1:] - pts[:-1]
        num = len(ctrs)
        suc0 = np.stack([np.arange(num - 1), np.arange(1, num)])
        lanes = LaneGraph(ctrs_m=ctrs, vecs_m=vecs, turn=np.zeros((num, 2)), control=np.zeros(num),
                          intersect=np.zeros(num), pre=dilate_edges(suc0[::-1].copy(), num, 2),
                          suc=dilate_edges(suc0, num, 2), left=np.zeros((2, 0), np.int64),
                          right=np.zeros((2, 0), np.int64))
        out.append(Scenario(scenario_id=f"contract-{seed}-{i}", dt_s=dt, hist_xy_m=hist, fut_xy_m=fut,
                            nbr_hist_xy_m=nbrs, nbr_valid=valid, lanes=lanes, heading_rad=float(ang[t_hist - 1])))
    return out


def contract_batch(n: int = 6, seed: int = 0, dtype: torch.dtype = torch.float64) -> Batch:
    """:func:`contract_scenarios` collated, in ``dtype``."""
    return cast_batch(collate(contract_scenarios(n, seed)), dtype)
