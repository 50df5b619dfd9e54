"""History transforms shared by several defenses: Zhang's smoothing and feasible perturbations."""

from __future__ import annotations

import math

import torch

from trajrobust.datasets.limits import PhysicalLimits


def smooth3(hist: torch.Tensor) -> torch.Tensor:
    """3-point moving average of each history (B, T, 2), endpoints kept (Zhang et al.'s smoothing).

    Linear in ``hist``, so it is differentiable and an attack sees through it (no hidden gradient).
    """
    if hist.shape[1] < 3:
        return hist
    inner = (hist[:, :-2] + hist[:, 1:-1] + hist[:, 2:]) / 3.0
    return torch.cat([hist[:, :1], inner, hist[:, -1:]], dim=1)


def smooth_random_curves(n: int, t: int, eps_m: float, generator: torch.Generator,
                         num_waves: int = 3, max_cycles: float = 1.5) -> torch.Tensor:
    """Smooth random perturbation curves (n, t, 2) with per-frame norm at most ``eps_m``.

    A sum of ``num_waves`` sinusoids per axis with random frequency (0.2-``max_cycles`` cycles per
    window), phase and amplitude, rescaled so its largest norm is U(0.3, 1) * eps. i.i.d. noise per
    frame would be scaled to almost nothing by the jerk limits (docs/METHOD.md §4).
    """
    s = torch.linspace(0.0, 1.0, t)[None, None, :, None]  # (1, 1, t, 1)
    freq = 0.2 + (max_cycles - 0.2) * torch.rand(n, num_waves, 1, 2, generator=generator)
    phase = 2 * math.pi * torch.rand(n, num_waves, 1, 2, generator=generator)
    amp = torch.rand(n, num_waves, 1, 2, generator=generator)
    curve = (amp * torch.sin(2 * math.pi * freq * s + phase)).sum(dim=1)  # (n, t, 2)
    peak = curve.norm(dim=-1).amax(dim=-1).clamp_min(1e-9)
    scale = eps_m * (0.3 + 0.7 * torch.rand(n, generator=generator)) / peak
    return curve * scale[:, None, None]


def feasible_perturbation(hist: torch.Tensor, delta: torch.Tensor, dt: torch.Tensor, eps_m: float,
                          limits: PhysicalLimits) -> tuple[torch.Tensor, torch.Tensor]:
    """Scale ``delta`` by the attacks' feasibility rule (largest theta in 1.00..0.02 that passes the
    bound and the physical limits, else 0). Returns (theta * delta, theta)."""
    from trajrobust.attacks.feasibility import feasible_theta, raised_limits

    lim = raised_limits(hist, dt, limits)
    theta = feasible_theta(hist.detach(), delta.detach(), dt, eps_m, lim)
    return delta * theta.to(delta.dtype)[:, None, None], theta


def augmented_loss(model: torch.nn.Module, batch, applied: torch.Tensor, use: torch.Tensor) -> dict[str, torch.Tensor]:
    """Trajectory loss on ``hist + applied`` for the samples marked by ``use`` (B,) (the others stay
    benign), with the mean effective deviation of the augmented ones (logged per epoch)."""
    from trajrobust.model.factory import model_loss

    applied = applied * use[:, None, None]
    loss = model_loss(model, model(batch, batch.hist + applied), batch.fut, batch.has_fut)
    eff = applied.norm(dim=-1).mean(-1)
    return {**loss, "effective_deviation_m": eff.sum() / use.sum().clamp_min(1)}
