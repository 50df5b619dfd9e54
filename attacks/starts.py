"""Where each restart of the shared optimiser starts, and how its steps are smoothed.

Starts come from a generator keyed by (seed, scenario id, restart), so neither batch size nor
order changes a result (:mod:`trajrobust.attacks.pgd` explains the optimisers that use them):
``zhang`` uniform in [-eps, eps]^2 per frame, ``projected`` zero for restart 0 and smoothed draws
at half the bound for the others; the projected optimiser's step smoother lives here too, since
its smoothed starts use it.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import torch

from trajrobust.attacks.feasibility import FUTURE_FRAMES
from trajrobust.hashing import stable_hash
from trajrobust.presets import AttackBudget


def start_seed(seed: int, scenario_id: str, restart: int) -> int:
    """Seed of the generator of one restart's random start (63 bits of a stable hash)."""
    key = {"seed": int(seed), "scenario": str(scenario_id), "restart": int(restart)}
    return int(stable_hash(key), 16) & (2**63 - 1)


def random_starts(scenario_ids: Sequence[str], restarts: Sequence[int], t_hist: int, eps: float, seed: int,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """(rows, Th, 2) float64 starts, uniform in [-eps, eps]^2 per frame, one generator per row."""
    out = torch.empty((len(scenario_ids), t_hist, 2), dtype=torch.float64)
    g = torch.Generator()
    for i, (sid, r) in enumerate(zip(scenario_ids, restarts)):
        g.manual_seed(start_seed(seed, sid, r))
        out[i] = torch.rand((t_hist, 2), generator=g, dtype=torch.float64)
    return (out * (2 * eps) - eps).to(device)


@lru_cache(maxsize=32)
def _smoother64(t_hist: int, frames: float, joined: bool) -> torch.Tensor:
    n = t_hist + (FUTURE_FRAMES if joined else 0)
    d3 = torch.zeros((n - 3, n), dtype=torch.float64)
    for i in range(n - 3):
        d3[i, i:i + 4] = torch.tensor([-1.0, 3.0, -3.0, 1.0], dtype=torch.float64)
    d3 = d3[:, :t_hist]  # the future frames are not perturbed: they only anchor the end
    return torch.linalg.inv(torch.eye(t_hist, dtype=torch.float64) + frames ** 6 * d3.T @ d3)


def step_smoother(t_hist: int, frames: float, joined: bool, dtype: torch.dtype = torch.float64,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """(Th, Th) matrix M = (I + l^6 D^T D)^-1 that the projected optimiser applies to each gradient.

    D is the third difference (jerk) of the checked trace with respect to the perturbed frames; for
    the joined rule the trace continues into :data:`FUTURE_FRAMES` unperturbed future frames, so a
    step fades out towards the last observed frame instead of jumping into the real future. M is
    symmetric positive definite, so ``M g`` is still an ascent direction; it damps what the jerk
    limits would scale away (frequencies above about 1 / l per frame, l = ``frames``) and leaves
    shifts and ramps alone. ``frames = 0`` gives the identity (the raw gradient).
    """
    if frames <= 0:
        return torch.eye(t_hist, dtype=dtype, device=device)
    return _smoother64(int(t_hist), float(frames), bool(joined)).to(dtype=dtype, device=device, copy=True)


def smooth(m: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``m @ x`` per row for x (R, Th, 2), as elementwise products and one sum over a fixed axis,
    so a row's result does not depend on how many rows there are (a matrix product may pick a
    shape-dependent kernel and summation order)."""
    return (m.to(x.dtype)[None, :, :, None] * x[:, None, :, :]).sum(dim=2)


def smooth_starts(scenario_ids: Sequence[str], restarts: Sequence[int], t_hist: int, budget: AttackBudget,
                  seed: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(rows, Th, 2) float64 starts of the projected optimiser: zero for restart 0; for the others
    the keyed box draw of :func:`random_starts` smoothed by :func:`step_smoother` and scaled so the
    most-moved frame sits at eps / 2 (smooth enough that the limits keep most of it)."""
    eps = float(budget.eps_m)
    out = random_starts(scenario_ids, restarts, t_hist, eps, seed)
    m = step_smoother(t_hist, max(float(budget.smooth_frames), 2.0), budget.feasibility == "joined")
    out = smooth(m, out)
    peak = torch.linalg.vector_norm(out, dim=-1).amax(-1).clamp_min(1e-12)
    out = out * (0.5 * eps / peak)[:, None, None]
    out[torch.as_tensor(list(restarts)) == 0] = 0.0
    return out.to(device)


def restart_starts(scenario_ids: Sequence[str], restarts: Sequence[int], t_hist: int, budget: AttackBudget,
                   seed: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """The starts of the budget's optimiser: box draws (``zhang``) or :func:`smooth_starts`."""
    if budget.optimizer == "zhang":
        return random_starts(scenario_ids, restarts, t_hist, budget.eps_m, seed, device)
    return smooth_starts(scenario_ids, restarts, t_hist, budget, seed, device)


def clip_frames(delta: torch.Tensor, eps: float, hist: torch.Tensor | None = None) -> torch.Tensor:
    """Each frame's displacement projected onto the disc of radius eps (the per-frame bound).

    With ``hist`` the radius is eps less a rounding margin (a few units in the last place of the
    history's coordinates, at least 1 nm): a frame clipped to exactly eps would sit on the bound,
    where the last bit of ``hist + delta`` decides the deviation check and a projected step would
    lose 1 % of theta to rounding (or two equal computations in different batch shapes disagree).
    """
    radius = torch.full(delta.shape[:-2], float(eps), dtype=torch.float64, device=delta.device)
    if hist is not None:
        scale = 1.0 + hist.detach().abs().amax(dim=(-1, -2)).double()
        radius = radius - torch.clamp(8 * torch.finfo(hist.dtype).eps * scale, min=1e-9)
    n = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    factor = torch.clamp(radius[..., None, None].to(delta.dtype) / n.clamp_min(1e-30), max=1.0)
    return delta * factor
