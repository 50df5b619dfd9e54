"""Contract test suite for attack plugins: ``check_attack`` raises AssertionError naming the failure.

Every registered attack must pass it (tests/test_attacks.py runs it on all of them); a plugin
author runs it from pytest on their own attack::

    from trajrobust.attacks.contract import check_attack

    def test_my_attack():
        check_attack("my-attack")          # or the class, or an instance

What it checks (issue 3, docs/METHOD.md §3), with the shared optimiser
(:func:`trajrobust.attacks.pgd.run_attack`):

1. the class is well formed (name, metric_name, metric_sign, step_scale; objective and metric
   return finite (B,) tensors, the objective differentiable);
2. the bound: ||adv_hist_t - hist_t|| <= eps for every scenario and frame;
3. the physical limits (raised per scenario to the benign trace's own maxima) hold on adv_hist,
   joined to the real future under the budget's ``"joined"`` feasibility rule (the default);
4. re-evaluating the predictor on adv_hist gives the recorded objective (and the benign one);
   that it is >= the benign objective holds by construction of the shared optimiser;
5. only the target's history changes: every predictor call sees the batch's neighbours, map and
   future untouched, and the caller's batch is not modified;
6. same seed, same result whatever the batch size and order (all vs halves vs reversed);
7. gradients flow through the model's normalisation and a test-time preprocessing (3-point
   smoothing): finite, non-zero per scenario, matching a finite difference (float64 predictors),
   and the attack through the smoothing still beats the benign objective somewhere.

Without a predictor it uses :class:`ContractPredictor`, a small differentiable predictor that
normalises to the target's last position and heading like the real model, on
:func:`contract_scenarios`, in float64.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

import torch
from torch import nn

from trajrobust.api import Attack, Prediction, Predictor
from trajrobust.attacks.feasibility import attack_limits, checked_future, violations
from trajrobust.attacks.pgd import AttackResult, eval_mode, resolve_attack, run_attack, truth_of
from trajrobust.batch import Batch
from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits
from trajrobust.presets import AttackBudget

METRIC_NAMES = ("ade", "fde", "lateral", "longitudinal")

from trajrobust.attacks.contract_fixtures import (CONTRACT_BUDGET, CONTRACT_LIMITS,  # noqa: F401,E402
                                                ContractPredictor, SmoothedPredictor, contract_batch,
                                                contract_scenarios, smooth3)


# ---------------------------------------------------------------------------------------------
# The suite

class _Spy:
    """Wraps a predictor and checks that every call leaves everything but the target history alone."""

    FIELDS = ("nbr_hist", "nbr_valid", "lane_ctrs", "lane_vecs", "lane_attr", "lane_mask", "fut", "has_fut",
              "anchor", "heading", "dt")

    def __init__(self, predictor: Predictor, batch: Batch, name: str):
        self.predictor, self.name = predictor, name
        self.model = getattr(predictor, "model", predictor if isinstance(predictor, nn.Module) else None)
        self.index = {sid: i for i, sid in enumerate(batch.scenario_id)}
        self.ref = {f: getattr(batch, f).clone() for f in self.FIELDS}
        self.hist = batch.hist.clone()
        self.calls = 0

    def __call__(self, batch: Batch, hist: torch.Tensor) -> Prediction:
        self.calls += 1
        if self.model is not None:
            _require(not any(m.training for m in self.model.modules()),
                     f"attack {self.name!r}: the model was in train mode during the attack (must be eval)")
        idx = torch.tensor([self.index[s] for s in batch.scenario_id], device=hist.device)
        for f in self.FIELDS:
            _require(_same(getattr(batch, f), self.ref[f][idx]),
                     f"attack {self.name!r}: the predictor received a batch whose {f} differs from the "
                     f"original (only the target's observed history may change)")
        _require(torch.equal(batch.hist, self.hist[idx]),
                 f"attack {self.name!r}: batch.hist was modified; the perturbed history must be passed "
                 f"as the `hist` argument")
        _require(hist.shape == batch.hist.shape, f"attack {self.name!r}: hist has shape {tuple(hist.shape)}, "
                 f"expected {tuple(batch.hist.shape)}")
        return self.predictor(batch, hist)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Exactly equal, NaN equal to NaN (headway and heading use NaN for "none")."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.is_floating_point():
        return bool(((a == b) | (torch.isnan(a) & torch.isnan(b))).all())
    return torch.equal(a, b)


def _param_dtype(predictor: Predictor) -> torch.dtype:
    model = predictor if isinstance(predictor, nn.Module) else getattr(predictor, "model", None)
    if isinstance(model, nn.Module):
        for p in model.parameters():
            if p.is_floating_point():
                return p.dtype
    return torch.float64


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise AssertionError(msg)


def _check_class(attack: Attack) -> str:
    name = getattr(attack, "name", None)
    _require(isinstance(name, str) and bool(name), f"{type(attack).__name__}: class attribute `name` must be "
             f"a non-empty string")
    _require(getattr(attack, "metric_name", None) in METRIC_NAMES,
             f"attack {name!r}: metric_name must be one of {METRIC_NAMES}, "
             f"got {getattr(attack, 'metric_name', None)!r}")
    _require(float(attack.metric_sign) in (1.0, -1.0), f"attack {name!r}: metric_sign must be +1 or -1, "
             f"got {attack.metric_sign!r}")
    _require(float(attack.step_scale) > 0, f"attack {name!r}: step_scale must be > 0, got {attack.step_scale!r}")
    return name


def _check_outputs(attack: Attack, predictor: Predictor, batch: Batch) -> None:
    truth = truth_of(batch)
    hist = batch.hist.clone().requires_grad_(True)
    pred = predictor(batch, hist).top()
    for what, fn in (("objective", attack.objective), ("metric", attack.metric)):
        val = fn(pred, truth)
        _require(isinstance(val, torch.Tensor) and val.shape == (batch.size,),
                 f"attack {attack.name!r}: {what} must return a ({batch.size},) tensor, got "
                 f"{type(val).__name__} {tuple(getattr(val, 'shape', ()))}")
        _require(bool(torch.isfinite(val).all()), f"attack {attack.name!r}: {what} is not finite: {val.tolist()}")
    obj = attack.objective(pred, truth)
    _require(obj.requires_grad, f"attack {attack.name!r}: the objective is not differentiable in the history "
             f"(it does not require grad; was it computed with .detach(), .item() or numpy?)")


def _check_bound_and_limits(name: str, res: AttackResult, batch: Batch, limits: PhysicalLimits,
                            budget: AttackBudget) -> None:
    eps = budget.eps_m
    dev = torch.linalg.vector_norm(res.adv_hist.double() - batch.hist.double(), dim=-1)  # (B, Th)
    worst = float(dev.max())
    b, t = divmod(int(dev.argmax()), dev.shape[1])
    _require(worst <= eps + 1e-9, f"attack {name!r}: the bound is violated: ||adv_hist - hist|| = {worst:.6g} m "
             f"> eps = {eps} m (scenario {batch.scenario_id[b]}, frame {t})")
    _require(torch.allclose(res.delta, res.adv_hist.double() - batch.hist.double(), rtol=0, atol=1e-12),
             f"attack {name!r}: result.delta is not adv_hist - hist")
    fut = checked_future(batch.fut, budget.feasibility)  # the trace the budget's rule checks
    lim = attack_limits(batch.hist, batch.dt, limits, fut, budget.over_limits)
    over = violations(res.adv_hist, batch.hist, batch.dt, eps, lim, fut)
    # under fixed limits a benign history kept as it is may break them (it was never perturbed)
    checked = (res.restart >= 0) | torch.tensor(budget.over_limits == "raise", device=lim.device)
    for i, k in enumerate(LIMIT_NAMES):
        excess = torch.where(checked, over[k] - 1e-9 * lim[:, i], torch.full_like(over[k], -1.0))
        j = int(excess.argmax())
        _require(float(excess[j]) <= 0, f"attack {name!r}: physical limit {k} violated by "
                 f"{float(over[k][j]):.6g} over {float(lim[j, i]):.6g} (scenario {batch.scenario_id[j]})")
    _require(bool(((res.theta >= 0) & (res.theta <= 1)).all()), f"attack {name!r}: theta outside [0, 1]")
    kept = res.restart < 0
    _require(bool(torch.equal(res.adv_hist[kept], batch.hist[kept])),
             f"attack {name!r}: scenarios where the benign history was kept have a perturbed adv_hist")


def _check_objective(attack: Attack, res: AttackResult, predictor: Predictor, batch: Batch, atol: float) -> None:
    name = attack.name
    truth = truth_of(batch)
    with torch.no_grad():
        again = attack.objective(predictor(batch, res.adv_hist).top(), truth).double()
        ben = attack.objective(predictor(batch, batch.hist).top(), truth).double()
    gap = float((again - res.objective).abs().max())
    _require(gap <= atol * max(1.0, float(res.objective.abs().max())),
             f"attack {name!r}: re-evaluating the predictor on adv_hist gives objectives {gap:.3g} away from "
             f"the recorded ones")
    _require(float((ben - res.benign_objective).abs().max()) <= atol * max(1.0, float(ben.abs().max())),
             f"attack {name!r}: recorded benign objective differs from the predictor's")


def _check_invariance(attack: Attack, predictor: Predictor, batch: Batch, budget: AttackBudget,
                      limits: PhysicalLimits, seed: int, full: AttackResult, atol: float) -> None:
    n = batch.size
    half = max(1, n // 2)
    orders = {"first half": list(range(half)), "second half": list(range(half, n)),
              "reversed": list(range(n))[::-1]}
    for label, idx in orders.items():
        if not idx:
            continue
        part = run_attack(predictor, batch.select(idx), attack, budget, limits, seed=seed)
        ref = full.select(idx)
        gap = float((part.objective - ref.objective).abs().max())
        _require(gap <= atol, f"attack {attack.name!r}: same seed, different result with the batch's {label}: "
                 f"objectives differ by up to {gap:.3g} (> {atol})")
        _require(float((part.theta - ref.theta).abs().max()) <= atol,
                 f"attack {attack.name!r}: same seed, different theta with the batch's {label}")


def _check_gradients(attack: Attack, predictor: Predictor, batch: Batch, budget: AttackBudget,
                     limits: PhysicalLimits, seed: int) -> None:
    name = attack.name
    smoothed = SmoothedPredictor(predictor)
    truth = truth_of(batch)
    g = torch.Generator().manual_seed(seed)
    delta = (torch.rand(batch.hist.shape, generator=g, dtype=torch.float64) * 0.1 - 0.05).to(batch.hist)
    dirs = torch.randn(batch.hist.shape, generator=g, dtype=torch.float64).to(batch.hist)
    has_dir = truth.dir_valid if attack.metric_name in ("lateral", "longitudinal") else torch.ones_like(truth.dir_valid)
    for label, pred_fn in (("the model's normalisation", predictor), ("a test-time 3-point smoothing", smoothed)):
        d = delta.clone().requires_grad_(True)
        obj = attack.objective(pred_fn(batch, batch.hist + d).top(), truth)
        (grad,) = torch.autograd.grad(obj.sum(), d)
        _require(bool(torch.isfinite(grad).all()), f"attack {name!r}: non-finite gradient through {label}")
        dead = (grad.abs().sum((1, 2)) == 0) & has_dir
        _require(not bool(dead.any()), f"attack {name!r}: zero gradient through {label} for "
                 f"{[batch.scenario_id[i] for i in torch.nonzero(dead).flatten().tolist()]}")
        if batch.hist.dtype == torch.float64:  # a finite difference is only meaningful in float64
            h = 1e-6
            with torch.no_grad():
                plus = attack.objective(pred_fn(batch, batch.hist + delta + h * dirs).top(), truth)
                minus = attack.objective(pred_fn(batch, batch.hist + delta - h * dirs).top(), truth)
            fd = (plus - minus) / (2 * h)
            an = (grad * dirs).sum((1, 2))
            err = (fd - an).abs() / (an.abs() + fd.abs()).clamp_min(1e-6)
            _require(bool((err < 1e-3).all()),
                     f"attack {name!r}: the gradient through {label} disagrees with a finite difference "
                     f"(relative error up to {float(err.max()):.3g}): part of the path is detached or "
                     f"non-differentiable")
    res = run_attack(smoothed, batch, attack, budget, limits, seed=seed)
    _require(bool((res.objective > res.benign_objective).any()),
             f"attack {name!r}: through a test-time smoothing the attack never beats the benign objective")


def check_attack(attack: Attack | type[Attack] | str, predictor: Predictor | None = None, batch: Batch | None = None,
                 *, limits: PhysicalLimits | None = None, budget: AttackBudget | None = None, seed: int = 0,
                 atol: float = 1e-4) -> dict[str, Any]:
    """Run the contract on ``attack`` (instance, class or registered name); AssertionError on failure.

    Defaults: :class:`ContractPredictor` in float64, :func:`contract_batch` (in the predictor's
    dtype), :data:`CONTRACT_LIMITS`, :data:`CONTRACT_BUDGET`. Pass your own predictor (and batch,
    with futures) to check your model; use float64 so the batch-size comparison (``atol``) and the
    finite-difference gradient check are exact (the latter runs in float64 only). Returns a summary
    (mean objective gain, share of scenarios with theta < 1, predictor calls).
    """
    attack = resolve_attack(attack)
    name = _check_class(attack)
    if predictor is None:
        predictor = ContractPredictor().double()
    if batch is None:  # in the predictor's own dtype (float64 for the default)
        batch = contract_batch(dtype=_param_dtype(predictor))
    limits = limits or CONTRACT_LIMITS
    budget = budget or CONTRACT_BUDGET
    _require(batch.size >= 2, "check_attack needs a batch of at least 2 scenarios")
    with eval_mode(predictor):
        _check_outputs(attack, predictor, batch)
    spy = _Spy(predictor, batch, name)
    modes = [(m, m.training) for m in (spy.model.modules() if spy.model is not None else ())]
    before = {f.name: getattr(batch, f.name) for f in fields(batch)}
    snapshot = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in before.items() if k != "edges"}
    res = run_attack(spy, batch, attack, budget, limits, seed=seed)
    _require(spy.calls > 0, f"attack {name!r}: the predictor was never called")
    _require(all(m.training == mode for m, mode in modes),
             f"attack {name!r}: the model's train/eval mode was not restored after the attack")
    for k, v in snapshot.items():
        now = getattr(batch, k)
        same = _same(now, v) if isinstance(v, torch.Tensor) else now == v
        _require(same, f"attack {name!r}: the caller's batch field {k} was modified in place")
    _require(res.adv_hist.shape == batch.hist.shape and res.theta.shape == (batch.size,),
             f"attack {name!r}: result shapes {tuple(res.adv_hist.shape)}, {tuple(res.theta.shape)} do not match "
             f"the batch")
    _check_bound_and_limits(name, res, batch, limits, budget)
    with eval_mode(predictor):
        _check_objective(attack, res, predictor, batch, atol)
        _check_invariance(attack, predictor, batch, budget, limits, seed, res, atol)
        _check_gradients(attack, predictor, batch, budget, limits, seed)
    return {"attack": name, "scenarios": batch.size, "predictor_calls": spy.calls,
            "mean_gain": float((res.objective - res.benign_objective).mean()),
            "limited_share": float(res.limited.double().mean()),
            "mean_iterations": float(res.iterations.double().mean())}


__all__ = ["check_attack", "ContractPredictor", "SmoothedPredictor", "contract_scenarios", "contract_batch",
           "smooth3", "CONTRACT_LIMITS", "CONTRACT_BUDGET"]
