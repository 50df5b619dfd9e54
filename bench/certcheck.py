"""Soundness check of the certified bounds (docs/CERTIFIED.md, "Is it sound?"): our strongest
attack on the smoothed model, and a count of the scenarios whose attacked smoothed output leaves
the certified box.

The attack is PGD through the noise with expectation over transformation (Athalye et al. 2018):
each step ascends the mean, over ``eot_samples`` fresh noise draws, of an objective of the
benchmark (ADE, lateral right and left, longitudinal ahead and back) of the base model's top-1
trajectory, steps along the gradient normalised in l2 (Madry et al.'s l2 PGD), and projects onto
the l2 ball of radius r (intersected with the per-frame bound ``eps_frame_m`` when given). The
attacked smoothed output is then measured with ``check_samples`` noise draws independent of the
attack's and of the certificate's.

Two counts per radius: ``point``: the attacked smoothed output (the aggregate of the check's draws)
is outside the box somewhere; ``confident``: even its own confidence interval (order statistics of
the check's draws for the median, Hoeffding's for the clamped mean; each side 1 - alpha_check over
all coordinates) lies outside the box somewhere. A sound box is left confidently with probability
at most alpha + alpha_check per scenario, whatever the attack: :func:`allowed_violations` is the
count that allows at the check's confidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from trajrobust.api import ScenarioSet
from trajrobust.certbounds import binom_quantile, box_metric_bounds
from trajrobust.certify import CertifySettings, bounds_of, default_clamp_m
from trajrobust.evaluate import attack_population, truth_of
from trajrobust.metrics import per_scenario
from trajrobust.presets import AttackBudget
from trajrobust.progress import bar_disabled
from trajrobust.registry import ATTACKS
from trajrobust.smoothed import SmoothedPredictor, aggregate, keyed_noise, noisy_top1
from trajrobust.train import batches

# the registered attacks whose objectives the check ascends: every signed deviation the paper's
# attacks push, and its opposite
CHECK_OBJECTIVES = ("ade", "lateral", "lateral-left", "longitudinal", "longitudinal-back")


@dataclass(frozen=True)
class CheckSettings:
    iterations: int = 10
    eot_samples: int = 16
    step_scale: float = 2.5  # each step moves 2.5 r / iterations in l2 (Madry et al.'s rule)
    check_samples: int | None = None  # None: the certificate's N, as the deployed smoothed model draws
    alpha_check: float = 0.001
    eps_frame_m: float | None = None  # also keep every frame within this bound (None: the l2 ball alone)
    objectives: tuple[str, ...] = CHECK_OBJECTIVES


def project(delta: torch.Tensor, radius_m: float, eps_frame_m: float | None = None) -> torch.Tensor:
    """Onto the per-frame bound (when given), then scaled into the l2 ball of ``radius_m``; the
    result satisfies both (scaling down never breaks the per-frame bound)."""
    if eps_frame_m is not None:
        norm = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
        delta = delta * (float(eps_frame_m) / norm.clamp_min(1e-12)).clamp(max=1.0)
    total = torch.linalg.vector_norm(delta.flatten(1), dim=1).clamp_min(1e-12)
    return delta * (float(radius_m) / total).clamp(max=1.0)[:, None, None]


def eot_attack(smoothed: SmoothedPredictor, b: Any, truth: Any, attack: Any, radius_m: float, cs: CheckSettings,
               seed: int) -> torch.Tensor:
    """(B, Th, 2) the perturbation that ascends ``attack``'s objective in expectation over the noise."""
    rows = torch.arange(b.size, device=b.hist.device).repeat_interleave(cs.eot_samples)
    t_rows = truth.select(rows)
    delta = torch.zeros_like(b.hist)
    step = cs.step_scale * float(radius_m) / max(cs.iterations, 1)
    for it in range(cs.iterations):
        delta = delta.detach().requires_grad_(True)
        noise = keyed_noise(b.scenario_id, cs.eot_samples, b.hist.shape[1], smoothed.sigma_m, seed,
                            f"attack-{attack.name}-{radius_m:g}-{it}", dtype=b.hist.dtype, device=b.hist.device)
        draws = noisy_top1(smoothed.base, b, b.hist + delta, noise, smoothed.chunk_rows, grad=True)
        obj = attack.objective(draws.reshape(-1, *draws.shape[2:]), t_rows).reshape(b.size, -1).mean(1)
        (g,) = torch.autograd.grad(obj.sum(), delta)
        g_norm = torch.linalg.vector_norm(g.flatten(1), dim=1).clamp_min(1e-12)[:, None, None]
        delta = project(delta.detach() + step * g / g_norm, radius_m, cs.eps_frame_m)
    return delta.detach()


def allowed_violations(n: int, alpha_total: float, confidence: float = 0.999) -> int:
    """The most scenarios out of ``n`` that may leave sound boxes, each with probability at most
    ``alpha_total``, at ``confidence``."""
    return binom_quantile(confidence, int(n), min(float(alpha_total), 1.0))


def _confident_outside(draws: np.ndarray, lo: np.ndarray, hi: np.ndarray, how: str, alpha_each: float,
                       clamp_m: float | None) -> np.ndarray:
    """(B,) the check's confidence interval of the smoothed value lies outside [lo, hi] somewhere."""
    s = np.sort(np.moveaxis(draws, 1, -1), axis=-1)  # (B, Tf, 2, M)
    m = s.shape[-1]
    if how == "median":
        a = binom_quantile(alpha_each, m, 0.5)
        b = binom_quantile(1 - alpha_each, m, 0.5) + 1
        low = s[..., a - 1] if a >= 1 else np.full(s.shape[:-1], -np.inf)
        high = s[..., b - 1] if b <= m else np.full(s.shape[:-1], np.inf)
    else:
        mean = np.clip(s, -clamp_m, clamp_m).mean(-1)
        margin = 2 * clamp_m * math.sqrt(math.log(1 / alpha_each) / (2 * m))
        low, high = mean - margin, mean + margin
    return ((low > hi) | (high < lo)).reshape(len(s), -1).any(-1)


def soundness_check(predictor: Any, test_set: ScenarioSet, budget: AttackBudget, settings: CertifySettings,
                    radius_m: float, *, seed: int, batch_size: int, num_scales: int, device: torch.device | str,
                    check: CheckSettings | None = None, certify_radius_m: float | None = None,
                    scenarios: int | None = None, progress: bool = False) -> dict[str, Any]:
    """Attack the smoothed ``predictor`` at l2 radius ``radius_m`` on the seeded evaluation subset
    and count the scenarios whose attacked smoothed output leaves the box certified at
    ``certify_radius_m`` (default ``radius_m``; a smaller one is a deliberately wrong bound)."""
    cs = check or CheckSettings()
    cert_r = float(radius_m if certify_radius_m is None else certify_radius_m)
    if scenarios is not None:
        budget = replace(budget, subset=int(scenarios))
    idx, _, _, _ = attack_population(test_set, budget, seed)
    sub = ScenarioSet(**{**test_set.__dict__, "scenarios": [test_set.scenarios[i] for i in idx]})
    clamp_m = (settings.clamp_m or default_clamp_m(test_set)) if settings.aggregate == "mean" else None
    smoothed = SmoothedPredictor(predictor, settings.sigma_m, settings.samples, how=settings.aggregate, seed=seed,
                                 clamp_m=clamp_m, chunk_rows=settings.chunk_rows).eval()
    m_check = int(cs.check_samples or settings.samples)
    alpha_each = settings.alpha_each(test_set.t_fut)
    check_each = cs.alpha_check / (4 * test_set.t_fut)
    attacks = [ATTACKS.get(name)() for name in cs.objectives]
    point = np.zeros(len(sub), bool)
    confident = np.zeros(len(sub), bool)
    metric = np.zeros(len(sub), bool)
    excess = np.full(len(sub), -np.inf)
    start = 0
    bar = tqdm(total=len(sub) * len(attacks), desc=f"check r={radius_m:g} m", leave=False, disable=bar_disabled(progress))
    for _, b in batches(sub, batch_size, num_scales, device=device):
        truth = truth_of(b)
        with torch.no_grad():
            cert = smoothed.draws(b, b.hist, purpose="certify").double().cpu().numpy()
        lo, hi = bounds_of(cert, cert_r, settings, alpha_each, clamp_m)
        mb = box_metric_bounds(lo, hi, truth.fut.double().cpu().numpy(), truth.u.double().cpu().numpy(),
                               truth.n.double().cpu().numpy(), truth.dir_valid.cpu().numpy())
        sl = slice(start, start + b.size)
        for attack in attacks:
            delta = eot_attack(smoothed, b, truth, attack, float(radius_m), cs, seed)
            with torch.no_grad():
                draws = smoothed.draws(b, b.hist + delta, purpose=f"check-{attack.name}", samples=m_check).double()
                out = aggregate(draws, settings.aggregate, smoothed.clamp_range(draws))
            ms = per_scenario(out, out[:, None], truth)
            y = out.cpu().numpy()
            tol = 1e-6  # float rounding of the same sample in another batch
            over = np.maximum(y - hi, lo - y).reshape(b.size, -1).max(-1)
            excess[sl] = np.maximum(excess[sl], over)
            point[sl] |= over > tol
            confident[sl] |= _confident_outside(draws.cpu().numpy(), lo, hi, settings.aggregate, check_each, clamp_m)
            with np.errstate(invalid="ignore"):  # NaN directional values never count
                metric[sl] |= ((ms["ade"].cpu().numpy() > mb["ade_upper"] + tol)
                               | (ms["lateral"].cpu().numpy() > mb["lateral_upper"] + tol)
                               | (ms["lateral"].cpu().numpy() < mb["lateral_lower"] - tol)
                               | (ms["longitudinal"].cpu().numpy() > mb["longitudinal_upper"] + tol)
                               | (ms["longitudinal"].cpu().numpy() < mb["longitudinal_lower"] - tol))
            bar.update(b.size)
        start += b.size
    bar.close()
    n = len(sub)
    return {"radius_m": float(radius_m), "certify_radius_m": cert_r, "scenarios": n,
            "point_violations": int(point.sum()), "confident_violations": int(confident.sum()),
            "metric_violations": int(metric.sum()), "max_excess_m": float(excess.max()) if n else float("nan"),
            "allowed": allowed_violations(n, settings.alpha + cs.alpha_check) if n else 0,
            "alpha": settings.alpha, "alpha_check": cs.alpha_check, "check_samples": m_check,
            "iterations": cs.iterations, "eot_samples": cs.eot_samples, "objectives": list(cs.objectives)}
