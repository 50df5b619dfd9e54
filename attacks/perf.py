"""Attack speed benchmark behind ``bench perf attack`` (issue 3, item 6).

Same predictor, scenarios and budget for both paths:

- batched: :func:`trajrobust.attacks.pgd.run_attack` with all scenarios and restarts in one pass;
- reference: ``restarts_batched=False``, one scenario at a time with its restarts one after
  another, as Zhang et al.'s ``GradientAttacker.run`` does.

``max_abs_diff`` compares the two paths' best objectives in float64. Both paths run the same
arithmetic on different batch shapes; matrix products sum in a shape-dependent order, so in float32
the rounding differences can flip a discrete choice (theta, best iteration) and drift apart. The
benchmark therefore runs in float64 by default (``dtype``; ``None`` keeps the caller's dtype).

``iteration_over_fwd_bwd`` is the time of one batched attack iteration with early stop off (a whole
``run_attack`` divided by its iterations, so the benign pass and the random starts are included:
an upper bound) over one bare forward + backward (gradient w.r.t. the history) of the predictor on
the same scenarios x restarts batch. All figures are medians over ``repeats``.
"""

from __future__ import annotations

import copy
import statistics
import time
from dataclasses import fields, replace
from typing import Any, Callable, Sequence

import torch
from tqdm import tqdm

from trajrobust.api import Attack, Predictor
from trajrobust.batch import Batch, collate
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.scenario import Scenario
from trajrobust.presets import AttackBudget
from trajrobust.progress import bar_disabled


def cast_batch(batch: Batch, dtype: torch.dtype) -> Batch:
    """The batch with every floating tensor in ``dtype`` except ``anchor`` (always float64)."""
    kw = {}
    for f in fields(batch):
        v = getattr(batch, f.name)
        if isinstance(v, torch.Tensor) and v.is_floating_point() and f.name != "anchor":
            kw[f.name] = v.to(dtype)
    return replace(batch, **kw)


def cast_predictor(predictor: Predictor, dtype: torch.dtype) -> Predictor:
    """A copy of the predictor with its model's parameters in ``dtype`` (the original is untouched).

    Works for an ``nn.Module`` or an object holding one in ``model`` (e.g. ``DefendedPredictor``).
    """
    if isinstance(predictor, torch.nn.Module):
        return copy.deepcopy(predictor).to(dtype)
    model = getattr(predictor, "model", None)
    if isinstance(model, torch.nn.Module):
        out = copy.copy(predictor)
        out.model = copy.deepcopy(model).to(dtype)
        return out
    raise TypeError(f"cannot cast {type(predictor).__name__} to {dtype}: it is neither an nn.Module nor holds one "
                    f"in `.model`; pass a predictor already in the wanted dtype and dtype=None")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable[[], Any], repeats: int, device: torch.device, desc: str,
           progress: bool) -> tuple[list[float], Any]:
    times, out = [], None
    for _ in tqdm(range(repeats), desc=desc, leave=False, disable=bar_disabled(progress)):
        _sync(device)
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times, out


def benchmark_attack(predictor: Predictor, data: Batch | Sequence[Scenario], attack: Attack | type[Attack] | str,
                     budget: AttackBudget, limits: PhysicalLimits, seed: int = 0, repeats: int = 3, *,
                     dtype: torch.dtype | None = torch.float64, num_scales: int | None = None,
                     progress: bool = False) -> dict[str, Any]:
    """Time the batched attack against the reference loop on the same data (see the module docstring).

    Returns ``batched_scenarios_per_s``, ``loop_scenarios_per_s``, ``speedup``, ``max_abs_diff``,
    ``iteration_over_fwd_bwd`` (the issue's keys) and, for the record, the raw seconds, the sizes
    and the dtype.
    """
    from trajrobust.attacks.pgd import eval_mode, random_starts, resolve_attack, run_attack

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    batch = data if isinstance(data, Batch) else collate(list(data), num_scales=num_scales)
    if dtype is not None:
        predictor, batch = cast_predictor(predictor, dtype), cast_batch(batch, dtype)
    attack = resolve_attack(attack)
    device = batch.hist.device
    n, r = batch.size, int(budget.restarts)
    run = lambda b, **kw: run_attack(predictor, batch, attack, b, limits, seed=seed, **kw)  # noqa: E731

    run(replace(budget, iterations=1))  # warm-up: allocator, thread pool, lazy init
    t_batched, res_b = _timed(lambda: run(budget), repeats, device, "batched attack", progress)
    t_loop, res_l = _timed(lambda: run(budget, restarts_batched=False), repeats, device, "reference loop", progress)
    max_abs_diff = float((res_b.objective - res_l.objective).abs().max())

    no_stop = replace(budget, patience=max(int(budget.iterations), 1), min_grad_sum=float("-inf"))
    iters = max(int(budget.iterations), 1)
    t_iter, _ = _timed(lambda: run(replace(no_stop, iterations=iters)), repeats, device, "no early stop", progress)

    rows = batch.repeat(r)
    starts = random_starts(rows.scenario_id, [k % r for k in range(n * r)], rows.hist.shape[1], budget.eps_m,
                           seed, device).to(rows.hist.dtype)
    x0 = rows.hist + 0.05 * starts

    def fwd_bwd() -> None:
        h = x0.clone().requires_grad_(True)
        with torch.enable_grad():
            out = predictor(rows, h).top()
            torch.autograd.grad(out.sum(), h)

    with eval_mode(predictor):
        fwd_bwd()
        t_fb, _ = _timed(fwd_bwd, max(repeats, 5), device, "forward+backward", progress)

    batched_s, loop_s = statistics.median(t_batched), statistics.median(t_loop)
    iteration_s, fwd_bwd_s = statistics.median(t_iter) / iters, statistics.median(t_fb)
    return {
        "batched_scenarios_per_s": n / batched_s,
        "loop_scenarios_per_s": n / loop_s,
        "speedup": loop_s / batched_s,
        "max_abs_diff": max_abs_diff,
        "iteration_over_fwd_bwd": iteration_s / fwd_bwd_s,
        "scenarios": n, "restarts": r, "iterations": int(budget.iterations), "attack": attack.name,
        "dtype": str(batch.hist.dtype).replace("torch.", ""), "device": str(device),
        "batched_s": batched_s, "loop_s": loop_s, "iteration_s": iteration_s, "fwd_bwd_s": fwd_bwd_s,
        "mean_iterations_per_scenario": float(res_b.iterations.double().mean()),
        "repeats": repeats,
    }
