"""The shared attack optimiser, batched: a projected gradient ascent (default) or Zhang et al.'s
literal rule (``AttackBudget.optimizer``).

Zhang et al., CVPR 2022 (https://arxiv.org/abs/2201.05057), code AdvTrajectoryPrediction,
``prediction/attack/gradient.py`` (``GradientAttacker.run``); docs/METHOD.md §3 is the authority.
Per restart r of a scenario (a "row"), for up to ``budget.iterations`` iterations:

1. theta = largest of {1.00, ..., 0.02} with ``hist + theta * delta`` feasible
   (:mod:`trajrobust.attacks.feasibility`; by default joined to the real future, Zhang's rule).
2. ``zhang``: none passes -> the result counts theta = 0 and the step below uses 0.01 (Zhang's last
   value); J is evaluated at ``hist + theta * delta`` with theta a constant, so dJ/d(delta) =
   theta * dJ/d(input) and the stored delta keeps its infeasible part.
   ``projected`` (ours): the stored perturbation becomes the applied one, delta <- theta * delta
   (none passes -> the last feasible one), and J is evaluated at ``hist + delta`` itself.
3. best tracking: the row's counted objective (J where feasible, else the benign objective, since a
   zero perturbation is what counts) replaces the row's best when strictly larger.
4. the step. ``zhang``: delta <- delta + step * grad (raw gradient; its sign with
   ``budget.sign_gradient``), step = ``budget.step * attack.step_scale``. ``projected``: the
   gradient (or its sign) is smoothed by :func:`step_smoother` (what the jerk limits would scale
   away is damped before it costs theta), scaled so that its most-moved frame moves ``step_m``
   metres (scale-free: a defense with small input gradients gets the same steps), added, and
   each frame clipped to the bound; a row that has not improved for ``halve_after`` iterations
   halves its step and goes back to its best perturbation (APGD's rule).
5. the row stops when its own best J (as evaluated, like Zhang's ``local_best_loss``; at theta 0.01
   where nothing passed, so an infeasible restart that still gains can move on) has not improved
   for more than ``budget.patience`` iterations, or when sum |grad| < ``budget.min_grad_sum``.

``budget.gradient == "spsa"`` replaces the gradient by Spall's simultaneous-perturbation estimate
(forward passes only, probes keyed by (seed, scenario, restart, iteration)), the audit's
gradient-free member; ``budget.eot_samples > 1`` averages the objective over that many forward
passes of a randomised defense (expectation over transformation). The optimiser ascends
``attack.surrogate`` (by default the top mode's objective; a score-aware attack uses every mode)
and keeps the perturbation with the largest top-mode ``objective``.

Starts come from a generator keyed by (seed, scenario id, restart), so neither batch size nor order
changes a result: ``zhang`` uniform in [-eps, eps]^2 per frame; ``projected`` zero for restart 0 and
smoothed draws at half the bound for the others (:func:`smooth_starts`). The best over restarts is
the first restart reaching the largest best (as Zhang's sequential loop keeps it).

Batching: all rows (scenarios x restarts) go through the predictor together; stopped rows are
dropped from the forward pass (the batch is re-selected only when the active set changes) and
theta is searched for all rows and candidates at once. The reference path
(``restarts_batched=False``) runs as Zhang's code does: every scenario alone (without the batch's
padding), its restarts one after another, theta tried one value after another
(:func:`~trajrobust.attacks.feasibility.feasible_theta_loop`). Both share :func:`_optimise`, so
they differ only in batching and in how the same theta rule is searched.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Callable, Sequence

import torch

from trajrobust.api import Attack, Predictor
from trajrobust.attacks.feasibility import (FALLBACK_THETA, attack_limits, checked_future,
                                           feasible_theta, feasible_theta_loop, future_over_limits)
from trajrobust.attacks.starts import (clip_frames, random_starts, restart_starts, smooth,  # noqa: F401
                                      smooth_starts, start_seed, step_smoother)
from trajrobust.batch import Batch
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.metrics import Truth
from trajrobust.presets import AttackBudget
from trajrobust.attacks.passes import (NonFiniteOutput, _evaluate, _modules, _rademacher, attack_success,  # noqa: F401
                                      eval_mode, probe_seeds, require_finite, resolve_attack, spsa_gradient,
                                      truth_of)


@dataclass
class AttackResult:
    """Per scenario (B rows, in the order of the attacked batch).

    ``adv_hist`` is exactly the history the model saw when it produced ``objective`` (the batch's
    dtype); ``delta = adv_hist - hist`` in float64. Where no perturbation beat the benign history,
    ``adv_hist`` equals ``batch.hist``, ``theta`` is 0 and ``restart`` is -1. Scenarios without a
    future (``batch.has_fut`` False) are not attacked: benign history, NaN objectives.
    """

    adv_hist: torch.Tensor  # (B, Th, 2) benign hist + theta * delta of the best feasible perturbation
    delta: torch.Tensor  # (B, Th, 2) float64, the perturbation applied (adv_hist - hist)
    # (B,) float64 scaling of the best perturbation (0 = benign kept); projected optimiser: the scale
    # its last projection applied (< 1: the limits or the bound were binding)
    theta: torch.Tensor
    objective: torch.Tensor  # (B,) float64 best objective (>= benign_objective)
    benign_objective: torch.Tensor  # (B,) float64
    iterations: torch.Tensor  # (B,) long, iterations run, summed over the scenario's restarts
    limited: torch.Tensor  # (B,) bool, theta < 1 (the bound or the limits scaled the best one down)
    restart: torch.Tensor  # (B,) long, restart of the best perturbation (-1 = benign kept)
    # the budget curves: the attack's metric (``attack.metric`` of the top mode) at the best
    # perturbation found after each iteration (B, iterations; best over restarts) and with the
    # first k restarts only (B, restarts; all iterations). Column 0 of the first = one iteration.
    metric_by_iteration: torch.Tensor
    metric_by_restarts: torch.Tensor

    @property
    def deviation_m(self) -> torch.Tensor:
        """(B,) mean over frames of ||theta * delta_t|| (the effective deviation)."""
        return torch.linalg.vector_norm(self.delta, dim=-1).mean(-1)

    def select(self, idx: torch.Tensor | Sequence[int]) -> "AttackResult":
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.theta.device)
        return AttackResult(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def cat(parts: Sequence["AttackResult"]) -> "AttackResult":
        return AttackResult(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(AttackResult)})


# ---------------------------------------------------------------------------------------------
# Helpers the callers share

@dataclass
class _Rows:
    """Best per row (scenario x restart) after :func:`_optimise`."""

    objective: torch.Tensor  # (R,) float64, starts at the benign objective
    theta: torch.Tensor  # (R,) float64, 0 = benign kept
    adv_hist: torch.Tensor  # (R, Th, 2) model dtype
    found: torch.Tensor  # (R,) bool, something beat the benign objective
    iterations: torch.Tensor  # (R,) long
    objective_trace: torch.Tensor  # (R, iterations) float64, the row's best objective after each iteration
    metric_trace: torch.Tensor  # (R, iterations) float64, the attack metric at that best


ThetaFn = Callable[..., torch.Tensor]  # (hist, delta, dt, eps, limits, fut=None) -> (N,) theta


def _theta_vectorised(hist: torch.Tensor, delta: torch.Tensor, dt: torch.Tensor, eps: float,
                      lim: torch.Tensor, fut: torch.Tensor | None = None) -> torch.Tensor:
    return feasible_theta(hist, delta, dt, eps, lim, fut=fut)


def _theta_loop(hist: torch.Tensor, delta: torch.Tensor, dt: torch.Tensor, eps: float,
                lim: torch.Tensor, fut: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`feasible_theta_loop` (Zhang's sequential search) row by row, for the reference path."""
    h, d, t, L = hist.cpu().numpy(), delta.cpu().numpy(), dt.cpu().tolist(), lim.cpu().numpy()
    f = [None] * h.shape[0] if fut is None else list(fut.cpu().numpy())
    out = [feasible_theta_loop(h[i], d[i], t[i], eps, L[i], f[i]) for i in range(h.shape[0])]
    return torch.tensor(out, dtype=torch.float64, device=hist.device)


def _own_size(one: Batch) -> Batch:
    """A one-scenario batch without the padding of the batch it came from (what collate([s]) gives):
    collate puts valid lanes and neighbours first, and for one scenario a flat lane index is the
    node index, so edges stay valid."""
    lanes = torch.nonzero(one.lane_mask[0]).flatten()
    n_l = int(lanes.max()) + 1 if lanes.numel() else 0
    nbrs = torch.nonzero(one.nbr_valid[0].any(-1)).flatten()
    n_n = int(nbrs.max()) + 1 if nbrs.numel() else 0
    return replace(one, lane_ctrs=one.lane_ctrs[:, :n_l], lane_vecs=one.lane_vecs[:, :n_l],
                   lane_attr=one.lane_attr[:, :n_l], lane_mask=one.lane_mask[:, :n_l],
                   nbr_hist=one.nbr_hist[:, :n_n], nbr_valid=one.nbr_valid[:, :n_n])


def _optimise(predictor: Predictor, batch: Batch, scen: torch.Tensor, truth: Truth, attack: Attack,
              budget: AttackBudget, lim: torch.Tensor, benign: torch.Tensor, delta0: torch.Tensor,
              fut: torch.Tensor | None = None, theta_fn: ThetaFn = _theta_vectorised,
              benign_metric: torch.Tensor | None = None, seeds: Sequence[int] | None = None,
              blocked: torch.Tensor | None = None) -> _Rows:
    """Gradient ascent for independent rows; row i attacks scenario ``scen[i]`` of ``batch``.

    lim (R, 5) raised limits and benign (R,) objective per row; delta0 (R, Th, 2) starts; fut
    (R, Tf, 2) the future the feasibility check joins (None = history only); ``theta_fn`` the theta
    search (vectorised, or Zhang's loop for the reference path). ``budget.optimizer`` picks the
    rule (module docstring): ``zhang`` steps the unscaled delta and evaluates hist + theta * delta;
    ``projected`` stores the applied theta * delta and evaluates it as it is. ``benign_metric`` (R,)
    starts the metric trace; ``seeds`` (R,) key the SPSA probes (``budget.gradient == "spsa"``);
    ``blocked`` (R,) bool: rows no theta can make feasible (their benign future breaks fixed limits).
    """
    dtype = batch.hist.dtype
    hist = batch.hist[scen]
    dt = batch.dt[scen].double()
    n_rows, dev = scen.shape[0], hist.device
    projected = budget.optimizer == "projected"
    step = float(budget.step) * float(attack.step_scale)
    delta = delta0.to(dtype).clone()
    n_iter = int(budget.iterations)
    spsa = budget.gradient == "spsa"
    if spsa and seeds is None:
        raise ValueError("the SPSA gradient needs the rows' probe seeds")
    best_metric = torch.full_like(benign, float("nan")) if benign_metric is None else benign_metric.clone()
    best = _Rows(objective=benign.clone(), theta=torch.zeros_like(benign), adv_hist=hist.clone(),
                 found=torch.zeros(n_rows, dtype=torch.bool, device=dev),
                 iterations=torch.zeros(n_rows, dtype=torch.long, device=dev),
                 objective_trace=benign[:, None].repeat(1, n_iter), metric_trace=best_metric[:, None].repeat(1, n_iter))
    local_best = torch.full_like(benign, -torch.inf)
    stall = torch.zeros(n_rows, dtype=torch.long, device=dev)
    if projected:  # per-row step size, last feasible applied perturbation, best one of the row
        smoother = step_smoother(hist.shape[1], budget.smooth_frames, fut is not None, dtype, dev)
        step_m = torch.full((n_rows,), float(budget.step_m), dtype=torch.float64, device=dev)
        applied_prev, theta_prev = torch.zeros_like(delta), torch.zeros_like(benign)
        local_delta, since = torch.zeros_like(delta), torch.zeros_like(stall)  # the row's own best
    active = torch.arange(n_rows, device=dev)
    sub = None
    done = 0  # iterations run; the traces' later columns repeat the last best
    for it in range(n_iter):
        if active.numel() == 0:
            break
        if sub is None:  # the active set changed: re-select once, not every iteration
            sub, t_sub = batch.select(scen[active]), truth.select(scen[active])
            h_sub, dt_sub, lim_sub, ben_sub = hist[active], dt[active], lim[active], benign[active]
            f_sub = None if fut is None else fut[active]
            blk_sub = None if blocked is None else blocked[active]
            full = active.numel() == n_rows
        d = delta if full else delta[active]
        with torch.no_grad():
            theta = theta_fn(h_sub, d, dt_sub, budget.eps_m, lim_sub, f_sub)
            if blk_sub is not None:
                theta = theta.masked_fill(blk_sub, 0.0)
        feasible = theta > 0
        if projected:  # project: the applied perturbation is what gets stored and stepped from
            ok = feasible[:, None, None]
            d = torch.where(ok, theta.to(dtype)[:, None, None] * d, applied_prev[active])
            theta = torch.where(feasible, theta, theta_prev[active])
            applied_prev[active], theta_prev[active] = d, theta
            # feasible by construction; a zero perturbation is the benign history itself, and is
            # counted as such (its objective may differ from the benign pass in the last bits)
            feasible = d.flatten(1).any(dim=1)
            th_use = torch.ones_like(theta, dtype=dtype)
        else:
            th_use = torch.where(feasible, theta, torch.full_like(theta, FALLBACK_THETA)).to(dtype)
        d_req = d.detach().requires_grad_(not spsa)
        with torch.set_grad_enabled(not spsa):
            x = h_sub + th_use[:, None, None] * d_req
            obj, surr, metric = _evaluate(predictor, sub, x, attack, t_sub, budget.eot_samples)
            if obj.shape != (d.shape[0],) or surr.shape != (d.shape[0],):
                raise ValueError(f"attack {attack.name!r}: objective returned shape {tuple(obj.shape)} and "
                                 f"surrogate {tuple(surr.shape)}, expected ({d.shape[0]},)")
            if spsa:  # d(input)/d(delta) = theta, as autograd would give
                rows_seeds = [seeds[i] for i in active.tolist()]
                grad = th_use[:, None, None] * spsa_gradient(predictor, sub, x, attack, t_sub, budget, rows_seeds, it)
            else:
                (grad,) = torch.autograd.grad(surr.sum(), d_req, allow_unused=True)
        if grad is None:  # the prediction does not depend on the history at all
            grad = torch.zeros_like(d)
        require_finite(grad, sub, attack, "input gradient")
        with torch.no_grad():
            counted = torch.where(feasible, obj.detach().double(), ben_sub)
            better = counted > best.objective[active]
            if bool(better.any()):
                idx = active[better]
                best.objective[idx] = counted[better]
                best.theta[idx] = theta[better]
                best.adv_hist[idx] = x.detach()[better]
                best.found[idx] = True
                best_metric[idx] = metric[better]
            best.objective_trace[:, it] = best.objective  # rows that stopped keep their best
            best.metric_trace[:, it] = best_metric
            done = it + 1
            raw = surr.detach().double()  # what this restart optimises (at theta, or at 0.01)
            improved = raw > local_best[active]
            local_best[active] = torch.where(improved, raw, local_best[active])
            stall[active] = torch.where(improved, torch.zeros_like(stall[active]), stall[active] + 1)
            best.iterations[active] += 1
            g_sum = grad.abs().sum(dim=(1, 2)).double()
            upd = grad.sign() if budget.sign_gradient else grad
            if projected:
                local_delta[active] = torch.where(improved[:, None, None], d, local_delta[active])
                nxt = _projected_step(d, upd, smoother, step_m[active], budget.eps_m, h_sub)
                since[active] = torch.where(improved, torch.zeros_like(since[active]), since[active] + 1)
                halve = since[active] >= budget.halve_after  # stalled: halve the step, go back to its best
                if bool(halve.any()):
                    rows = active[halve]
                    step_m[rows] = step_m[rows] / 2
                    since[rows] = 0
                    nxt[halve] = local_delta[rows]
            else:
                nxt = d + step * upd
            if full:
                delta = nxt
            else:
                delta[active] = nxt
            stop = (stall[active] > budget.patience) | (g_sum < budget.min_grad_sum)
            if bool(stop.any()):
                active = active[~stop]
                sub = None
    if 0 < done < n_iter:  # every row stopped early: its best holds for the unspent iterations
        best.objective_trace[:, done:] = best.objective[:, None]
        best.metric_trace[:, done:] = best_metric[:, None]
    return best


def _projected_step(d: torch.Tensor, upd: torch.Tensor, smoother: torch.Tensor, step_m: torch.Tensor,
                    eps: float, hist: torch.Tensor) -> torch.Tensor:
    """One step of the projected optimiser: the smoothed direction, scaled so that its most-moved
    frame moves ``step_m`` metres (scale-free: the gradient's size does not matter), then each
    frame clipped to the bound (the kinematic limits are left to the next theta search)."""
    direction = smooth(smoother, upd)
    peak = torch.linalg.vector_norm(direction, dim=-1).amax(-1).clamp_min(1e-30)
    scale = torch.where(peak > 1e-30, step_m.to(d.dtype) / peak.to(d.dtype), torch.zeros_like(peak, dtype=d.dtype))
    return clip_frames(d + scale[:, None, None] * direction, eps, hist)


def run_attack(predictor: Predictor, batch: Batch, attack: Attack | type[Attack] | str, budget: AttackBudget,
               limits: PhysicalLimits, *, seed: int, truth: Truth | None = None,
               restarts_batched: bool = True) -> AttackResult:
    """Attack every scenario of ``batch`` (docs/METHOD.md §3); see the module docstring.

    ``predictor(batch, hist)`` is the defense's whole inference path (differentiable in hist);
    ``truth`` defaults to :func:`truth_of` ``(batch)`` (benign). ``budget.subset`` is not applied
    here: the caller picks the scenarios (``trajrobust.evaluate.attack_subset``).
    ``restarts_batched=False`` is the reference path (one scenario at a time, restarts one after
    another) for ``bench perf attack``.
    """
    attack = resolve_attack(attack)
    if budget.restarts < 1 or budget.iterations < 0:
        raise ValueError(f"attack budget needs restarts >= 1 and iterations >= 0, got {budget}")
    truth = truth_of(batch) if truth is None else truth
    if not bool(batch.has_fut.all()):  # no objective without a future: attack the others only
        return _without_future(predictor, batch, attack, budget, limits, seed, truth, restarts_batched)
    b, r, th = batch.size, int(budget.restarts), batch.hist.shape[1]
    dev = batch.hist.device
    fut = checked_future(batch.fut, budget.feasibility)  # None under the history-only rule
    lim = attack_limits(batch.hist, batch.dt, limits, fut, budget.over_limits)  # (B, 5)
    # fixed limits: a row whose benign future alone breaks them passes no theta (Zhang's whole-trace check)
    blocked = None if budget.over_limits == "raise" else future_over_limits(batch.hist, batch.dt, lim, fut)
    with eval_mode(predictor):
        if restarts_batched:
            with torch.no_grad():
                ben_obj, _, ben_metric = _evaluate(predictor, batch, batch.hist, attack, truth, budget.eot_samples)
            benign = ben_obj.double()
            scen = torch.arange(b, device=dev).repeat_interleave(r)
            ids, ks = [batch.scenario_id[i] for i in scen.tolist()], list(range(r)) * b
            starts = restart_starts(ids, ks, th, budget, seed, dev)
            rows = _optimise(predictor, batch, scen, truth, attack, budget, lim[scen], benign[scen], starts,
                             None if fut is None else fut[scen], benign_metric=ben_metric[scen],
                             seeds=probe_seeds(seed, ids, ks), blocked=None if blocked is None else blocked[scen])
        else:
            benign, parts = [], []
            for i in range(b):  # as Zhang's code: one scenario alone, its restarts in turn
                one, t_one = _own_size(batch.select([i])), truth.select(torch.tensor([i], device=dev))
                with torch.no_grad():
                    ben, _, ben_metric = _evaluate(predictor, one, one.hist, attack, t_one, budget.eot_samples)
                ben = ben.double()
                benign.append(ben)
                zero = torch.zeros(1, dtype=torch.long, device=dev)
                f_one = None if fut is None else fut[i:i + 1]
                for k in range(r):
                    start = restart_starts([batch.scenario_id[i]], [k], th, budget, seed, dev)
                    parts.append(_optimise(predictor, one, zero, t_one, attack, budget, lim[i:i + 1], ben, start,
                                           f_one, theta_fn=_theta_loop, benign_metric=ben_metric,
                                           seeds=probe_seeds(seed, [batch.scenario_id[i]], [k]),
                                           blocked=None if blocked is None else blocked[i:i + 1]))
            benign = torch.cat(benign)
            rows = _Rows(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(_Rows)})
    return _reduce(batch, rows, benign, b, r)


def _without_future(predictor: Predictor, batch: Batch, attack: Attack, budget: AttackBudget,
                    limits: PhysicalLimits, seed: int, truth: Truth, restarts_batched: bool) -> AttackResult:
    """Scenarios without a future keep their benign history (theta 0, restart -1, 0 iterations)
    and NaN objectives; the others are attacked as usual."""
    dev = batch.hist.device
    keep = torch.nonzero(batch.has_fut).flatten()
    b, th = batch.size, batch.hist.shape[1]
    nan = torch.full((b,), float("nan"), dtype=torch.float64, device=dev)
    out = AttackResult(adv_hist=batch.hist.clone(), delta=torch.zeros((b, th, 2), dtype=torch.float64, device=dev),
                       theta=torch.zeros(b, dtype=torch.float64, device=dev), objective=nan.clone(),
                       benign_objective=nan.clone(), iterations=torch.zeros(b, dtype=torch.long, device=dev),
                       limited=torch.zeros(b, dtype=torch.bool, device=dev),
                       restart=torch.full((b,), -1, dtype=torch.long, device=dev),
                       metric_by_iteration=torch.full((b, int(budget.iterations)), float("nan"), dtype=torch.float64,
                                                      device=dev),
                       metric_by_restarts=torch.full((b, int(budget.restarts)), float("nan"), dtype=torch.float64,
                                                     device=dev))
    if keep.numel():
        part = run_attack(predictor, batch.select(keep), attack, budget, limits, seed=seed, truth=truth.select(keep),
                          restarts_batched=restarts_batched)
        for f in fields(AttackResult):
            getattr(out, f.name)[keep] = getattr(part, f.name)
    return out


def _reduce(batch: Batch, rows: _Rows, benign: torch.Tensor, b: int, r: int) -> AttackResult:
    """Best restart per scenario: the first reaching the largest best (Zhang's strict '>')."""
    obj = rows.objective.view(b, r)
    k = obj.argmax(dim=1)  # argmax returns the first maximum
    ar = torch.arange(b, device=obj.device)
    pick = ar * r + k
    found = rows.found[pick]
    adv = rows.adv_hist[pick]
    theta = rows.theta[pick]
    # curves: at each iteration the restart with the largest best so far (the first on ties), and
    # the best of the first k restarts at the end
    n_iter = rows.objective_trace.shape[1]
    obj_t, met_t = rows.objective_trace.view(b, r, n_iter), rows.metric_trace.view(b, r, n_iter)
    by_iter = met_t.gather(1, obj_t.argmax(dim=1, keepdim=True)).squeeze(1)
    final_metric = met_t[:, :, -1] if n_iter else torch.full((b, r), float("nan"), dtype=torch.float64,
                                                             device=obj.device)
    by_restarts = torch.stack([final_metric[ar, obj[:, :j + 1].argmax(dim=1)] for j in range(r)], dim=1)
    return AttackResult(
        adv_hist=adv, delta=adv.double() - batch.hist.double(), theta=theta, objective=obj[ar, k],
        benign_objective=benign, iterations=rows.iterations.view(b, r).sum(1), limited=theta < 1,
        restart=torch.where(found, k, torch.full_like(k, -1)), metric_by_iteration=by_iter,
        metric_by_restarts=by_restarts)
