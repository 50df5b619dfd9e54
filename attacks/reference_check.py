"""An independent check of a perturbation against the limits, written as Zhang et al.'s code.

``zhang_metrics`` is ``get_metrics`` of AdvTrajectoryPrediction ``prediction/attack/constraint.py``
line for line (per-step units, unit vectors with his ``+ 0.001``), not the vectorised search of
:mod:`trajrobust.attacks.feasibility`, so the two can check each other: every perturbation the
attack stores must pass here on the joined trace (perturbed history, then the real future), with
the run's own limits converted to per-step units. A perturbation of a scenario whose benign trace
is already over the limits cannot pass; such scenarios keep their benign history.
"""

from __future__ import annotations

import numpy as np

from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits


def zhang_metrics(trace: np.ndarray) -> tuple[np.ndarray, ...]:
    """(scalar_v, linear_a, rotate_a, linear_aa, rotate_aa) of a (T, 2) trace, per step."""
    v = trace[1:, :] - trace[:-1, :]
    a = v[1:, :] - v[:-1, :]
    aa = a[1:, :] - a[:-1, :]
    scale = np.sum(v ** 2, axis=1) ** 0.5 + 0.001
    direction = np.stack([v[:, 0] / scale, v[:, 1] / scale], axis=1)
    direction_r = np.stack([direction[:, 1], -direction[:, 0]], axis=1)
    scalar_v = np.sum(v ** 2, axis=1) ** 0.5
    linear_a = np.absolute(np.sum(direction[:-1, :] * a, axis=1))
    rotate_a = np.absolute(np.sum(direction_r[:-1, :] * a, axis=1))
    linear_aa = np.absolute(np.sum(direction[:-2, :] * aa, axis=1))
    rotate_aa = np.absolute(np.sum(direction_r[:-2, :] * aa, axis=1))
    return scalar_v, linear_a, rotate_a, linear_aa, rotate_aa


def per_step_bounds(limits: PhysicalLimits | dict, dt: float) -> np.ndarray:
    """The five limits in Zhang's per-step units for a time step of ``dt`` seconds."""
    get = limits.get if isinstance(limits, dict) else (lambda k: getattr(limits, k))
    power = (1, 2, 2, 3, 3)
    return np.array([float(get(k)) * float(dt) ** p for k, p in zip(LIMIT_NAMES, power)])


def violations(hist: np.ndarray, adv_hist: np.ndarray, fut: np.ndarray | None, dt: float,
               limits: PhysicalLimits | dict, eps: float, rtol: float = 1e-9) -> list[str]:
    """What a perturbation of one scenario breaks (empty: it passes). ``fut`` None: history only."""
    problems = []
    dev = np.linalg.norm(np.asarray(adv_hist, np.float64) - np.asarray(hist, np.float64), axis=-1)
    if dev.max() > eps * (1 + 1e-6):
        problems.append(f"deviation {dev.max():.6g} m > {eps} m")
    trace = np.asarray(adv_hist, np.float64) if fut is None else np.concatenate([adv_hist, fut]).astype(np.float64)
    for name, value, bound in zip(LIMIT_NAMES, zhang_metrics(trace), per_step_bounds(limits, dt)):
        if len(value) and value.max() > bound * (1 + rtol) + 1e-12:
            problems.append(f"{name} {value.max() / dt:.6g} per step-unit > {bound / dt:.6g}")
    return problems
