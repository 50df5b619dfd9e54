"""Test fixtures for the attack suite: a tiny differentiable predictor, tiny scenarios, and a
deliberately literal (slow, loop-by-loop) transliteration of Zhang et al.'s attack to check the
vectorised, batched optimiser against.

The predictor and the scenario factory live in :mod:`trajrobust.attacks.contract` (the contract
suite needs them as defaults for plugin authors); they are re-exported here under test names.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from trajrobust.api import Attack
from trajrobust.attacks.contract import (CONTRACT_LIMITS, ContractPredictor, SmoothedPredictor, contract_batch,
                                         contract_scenarios, smooth3)
from trajrobust.attacks.pgd import random_starts, truth_of
from trajrobust.batch import Batch
from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits, motion_profile
from trajrobust.presets import AttackBudget

TinyPredictor = ContractPredictor
TEST_LIMITS = CONTRACT_LIMITS
__all__ = ["TinyPredictor", "SmoothedPredictor", "tiny_batch", "tiny_scenarios", "smooth3", "TEST_LIMITS",
           "zhang_theta", "zhang_reference_attack", "ModelHolder"]


def tiny_scenarios(n: int = 6, seed: int = 0):
    return contract_scenarios(n, seed)


def tiny_batch(n: int = 6, seed: int = 0, dtype: torch.dtype = torch.float64) -> Batch:
    return contract_batch(n, seed, dtype)


class ModelHolder:
    """A predictor object that is not a Module but holds one in ``model`` (like DefendedPredictor)."""

    def __init__(self, model: torch.nn.Module):
        self.model = model
        self.training_seen: list[bool] = []

    def __call__(self, batch, hist):
        self.training_seen.append(any(m.training for m in self.model.modules()))
        return self.model(batch, hist)


def zhang_theta(hist: np.ndarray, delta: np.ndarray, dt: float, eps: float, limits: dict[str, float],
                fut: np.ndarray | None = None) -> float:
    """Zhang's ``hard_constraint`` loop as docs/METHOD.md states it, one theta at a time (float64 numpy),
    on the perturbed history joined to ``fut`` (the whole trace) when given; ``limits`` already
    raised to the benign trace's maxima. 0.0 where nothing passes."""
    for k in range(100, 1, -1):
        th = k / 100
        trace = hist + th * delta if fut is None else np.concatenate([hist + th * delta, fut])
        prof = motion_profile(trace, dt)
        if (np.linalg.norm(th * delta, axis=1) <= eps).all() and all(
                (prof[n] <= limits[n]).all() for n in LIMIT_NAMES):
            return th
    return 0.0


def zhang_reference_attack(predictor, batch: Batch, attack: Attack, budget: AttackBudget, limits: PhysicalLimits,
                           seed: int) -> dict:
    """Literal transliteration of Zhang's ``GradientAttacker.run`` for a batch of ONE scenario, with
    docs/METHOD.md's readings (no loss penalties, theta = 0 counted when infeasible, 0.01 for the step,
    best feasible kept), under ``budget.feasibility``. Plain Python loops over restarts, iterations
    and thetas; float64."""
    assert batch.size == 1 and budget.optimizer == "zhang"
    truth = truth_of(batch)
    hist = batch.hist[0].double().numpy()
    fut = batch.fut[0].double().numpy() if budget.feasibility == "joined" else None
    dt = float(batch.dt[0])
    prof = motion_profile(hist if fut is None else np.concatenate([hist, fut]), dt)
    lim = {k: max(getattr(limits, k), float(prof[k].max())) for k in LIMIT_NAMES}
    with torch.no_grad():
        benign = float(attack.objective(predictor(batch, batch.hist).top(), truth)[0])
    best = {"objective": benign, "theta": 0.0, "adv_hist": hist.copy(), "restart": -1, "iterations": 0}
    step = budget.step * attack.step_scale
    for r in range(budget.restarts):
        delta = random_starts(batch.scenario_id, [r], hist.shape[0], budget.eps_m, seed)[0].numpy()
        local_best, not_improved = -math.inf, 0
        for _ in range(budget.iterations):
            if not_improved > budget.patience:
                break
            theta = zhang_theta(hist, delta, dt, budget.eps_m, lim, fut)
            th_use = theta if theta > 0 else 0.01
            d = torch.tensor(delta, dtype=torch.float64, requires_grad=True)
            x = torch.tensor(hist, dtype=torch.float64) + th_use * d
            obj = attack.objective(predictor(batch, x[None]).top(), truth)[0]
            (grad,) = torch.autograd.grad(obj, d)
            counted = float(obj.detach()) if theta > 0 else benign
            if counted > best["objective"]:
                best.update(objective=counted, theta=theta, adv_hist=x.detach().numpy().copy(), restart=r)
            if float(obj.detach()) > local_best:  # Zhang's local best: the loss as evaluated
                local_best, not_improved = float(obj.detach()), 0
            else:
                not_improved += 1
            best["iterations"] += 1
            g = grad.numpy()
            delta = delta + step * (np.sign(g) if budget.sign_gradient else g)
            if np.abs(g).sum() < budget.min_grad_sum:
                break
    return best
