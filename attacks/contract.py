"""Contract test suite for attack plugins: ``check_attack`` raises AssertionError naming the failure.

Every registered attack must pass it (tests/test_attacks.py runs it on all of them); a plugin
author runs it from pytest on their own attack::

    from trajrobust.attacks.contract import check_attack

    def test_my_attack():
        check_attack("my-attack")          # or the class, or an instance

What it checks (issue 3, METHOD.md section 3), with the shared optimiser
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

import numpy as np
import torch
from torch import nn

from trajrobust.api import Attack, Prediction, Predictor
from trajrobust.attacks.feasibility import attack_limits, checked_future, violations
from trajrobust.attacks.perf import cast_batch
from trajrobust.attacks.pgd import AttackResult, eval_mode, resolve_attack, run_attack, truth_of
from trajrobust.batch import Batch, collate
from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits
from trajrobust.datasets.scenario import LaneGraph, Scenario, dilate_edges
from trajrobust.presets import AttackBudget

METRIC_NAMES = ("ade", "fde", "lateral", "longitudinal")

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
