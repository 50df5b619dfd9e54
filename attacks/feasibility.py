"""Feasibility of a perturbed history: Zhang et al.'s theta scaling, vectorised (docs/METHOD.md §3).

Zhang's ``hard_constraint`` (AdvTrajectoryPrediction, ``prediction/attack/constraint.py``) tries
theta = 1.00, 0.99, ... one after another until theta * delta passes every check. Here every
candidate of every row is checked at once: the (rows x 99 candidates x frames) tensor of perturbed
histories goes through the finite differences of
:func:`trajrobust.datasets.limits.motion_profile` in float64, and the largest passing theta per row
is picked with one ``argmax``. There is no Python loop over thetas or rows.

Which trace is checked (``AttackBudget.feasibility``):

- ``"joined"`` (the default, Zhang's rule: his ``hard_constraint`` receives the observed history
  *and* the real future and perturbs the first frames): ``x = [hist + theta * delta, fut]``, so the
  jump from the last perturbed point into the benign future counts;
- ``"history"`` (ours, more permissive): ``x = hist + theta * delta`` alone; a rigid 1 m shift of
  the history passes at theta = 1. ``golden_feasibility.json`` was computed under this rule.

Checks on ``x``:

- per-frame deviation ``||theta * delta_t|| <= eps`` on the history frames (also on ``x - hist``
  as the model receives it, so a float32 input never exceeds eps through rounding);
- speed, |lon_acc|, |lat_acc|, |lon_jerk|, |lat_jerk| within the limits over every frame of ``x``.

What happens to a benign trace that already breaks the limits (``AttackBudget.over_limits``):

- ``"strict"`` (Zhang's: his limits are fixed constants): the limits are the dataset's, and a row
  whose benign future alone breaks them can pass no theta (:func:`future_over_limits`), so its
  benign history is kept; a benign history over the limits passes only a perturbation that
  repairs it;
- ``"exclude"`` (ours): as ``"strict"``, and such scenarios (:func:`benign_over_limits`) are left
  out of the attacked subset and counted (``trajrobust.evaluate``);
- ``"raise"`` (ours, the old behaviour): each limit raised per row to the benign trace's own
  maximum where that is higher (:func:`raised_limits`), so theta = 0 is always feasible.

Joined, the vectorised check looks at the history and the first :data:`FUTURE_FRAMES` future
frames only: every finite difference further on spans benign future frames alone, which do not
depend on theta (they pass by construction under raised limits; under fixed limits a row where
they fail is blocked once, :func:`future_over_limits`), so this is the whole-trace rule exactly (and a last-bit difference between two ways of computing a benign future value cannot
fail a perturbation). ``tests/test_feasibility_joined.py`` checks both searches against an
independent implementation that checks the literal whole trace.

A row where no candidate passes gets theta = 0: the result counts a zero perturbation.
:func:`feasible_theta_loop` is the same rule run as Zhang's code runs it (numpy, one candidate at a
time), for the reference path of the speed benchmark.
"""

from __future__ import annotations

import numpy as np
import torch

from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits, motion_profile

#: The candidate scalings, largest first: 1.00, 0.99, ..., 0.02 (Zhang stops at 0.01 unchecked).
THETAS = torch.arange(100, 1, -1, dtype=torch.float64) / 100
#: What the gradient step uses where no candidate passes (Zhang's last theta).
FALLBACK_THETA = 0.01
#: Future frames a finite difference that touches the history can reach (jerk spans 4 frames).
FUTURE_FRAMES = 3
def checked_future(fut: torch.Tensor | None, rule: str) -> torch.Tensor | None:
    """The future that rule ``rule`` (``AttackBudget.feasibility``, validated there) joins to the
    perturbed history (``None`` = history only)."""
    return fut if rule == "joined" else None


def _joined(hist: torch.Tensor, fut: torch.Tensor | None) -> torch.Tensor:
    return hist if fut is None else torch.cat([hist, fut.to(hist.dtype)], dim=-2)


def motion_profile_torch(xy: torch.Tensor, dt: torch.Tensor | float) -> dict[str, torch.Tensor]:
    """Torch twin of :func:`trajrobust.datasets.limits.motion_profile` for xy (..., T, 2).

    v = diff(x)/dt, a = diff(v)/dt, j = diff(a)/dt; u = v/|v|, right normal r = (u_y, -u_x);
    lon_acc[i] = |u[i].a[i]|, lat_acc[i] = |r[i].a[i]|, lon_jerk[i] = |u[i].j[i]|,
    lat_jerk[i] = |r[i].j[i]| (i indexes the first of the differenced frames, as Zhang's
    ``get_metrics``). ``dt`` is a scalar or has the shape of ``xy[..., 0, 0]``.
    """
    dt = torch.as_tensor(dt, dtype=xy.dtype, device=xy.device)
    if dt.ndim:
        dt = dt[..., None, None]
    v = (xy[..., 1:, :] - xy[..., :-1, :]) / dt
    a = (v[..., 1:, :] - v[..., :-1, :]) / dt
    j = (a[..., 1:, :] - a[..., :-1, :]) / dt
    speed = torch.linalg.vector_norm(v, dim=-1)
    u = v / speed.clamp_min(1e-9)[..., None]
    ux, uy = u[..., 0], u[..., 1]
    na, nj = a.shape[-2], j.shape[-2]
    ax, ay, jx, jy = a[..., 0], a[..., 1], j[..., 0], j[..., 1]
    return {
        "speed": speed,
        "lon_acc": (ux[..., :na] * ax + uy[..., :na] * ay).abs(),
        "lat_acc": (uy[..., :na] * ax - ux[..., :na] * ay).abs(),
        "lon_jerk": (ux[..., :nj] * jx + uy[..., :nj] * jy).abs(),
        "lat_jerk": (uy[..., :nj] * jx - ux[..., :nj] * jy).abs(),
    }


def raised_limits(hist: torch.Tensor, dt: torch.Tensor, limits: PhysicalLimits,
                  fut: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 5) float64 limits per row (order of ``LIMIT_NAMES``): each limit raised to the benign
    trace's own maximum where that is higher, so the benign trace (theta = 0) always passes.

    The trace is the history, joined to ``fut`` (N, Tf, 2) when given (the ``"joined"`` rule)."""
    if hist.shape[-2] < 4:
        raise ValueError(f"feasibility needs at least 4 observed frames for jerk, got {hist.shape[-2]}")
    prof = motion_profile_torch(_joined(hist.double(), fut), dt.double())
    base = torch.tensor([getattr(limits, k) for k in LIMIT_NAMES], dtype=torch.float64, device=hist.device)
    own = torch.stack([prof[k].amax(dim=-1) for k in LIMIT_NAMES], dim=-1)
    return torch.maximum(base, own)


OVER_LIMITS = ("strict", "exclude", "raise")


def fixed_limits(hist: torch.Tensor, limits: PhysicalLimits) -> torch.Tensor:
    """(N, 5) float64: the dataset's limits for every row, unraised (the ``strict``/``exclude`` rules)."""
    base = torch.tensor([getattr(limits, k) for k in LIMIT_NAMES], dtype=torch.float64, device=hist.device)
    return base.expand(hist.shape[0], -1).clone()


def attack_limits(hist: torch.Tensor, dt: torch.Tensor, limits: PhysicalLimits, fut: torch.Tensor | None,
                  over_limits: str) -> torch.Tensor:
    """The (N, 5) limits an attack checks under rule ``over_limits`` (:data:`OVER_LIMITS`)."""
    if over_limits == "raise":
        return raised_limits(hist, dt, limits, fut)
    if over_limits not in OVER_LIMITS:
        raise ValueError(f"unknown over_limits rule {over_limits!r}; valid: {', '.join(OVER_LIMITS)}")
    return fixed_limits(hist, limits)


def _over(prof: dict[str, torch.Tensor], lim: torch.Tensor, start: int = 0) -> torch.Tensor:
    out = torch.zeros(lim.shape[0], dtype=torch.bool, device=lim.device)
    for i, k in enumerate(LIMIT_NAMES):
        v = prof[k][..., start:]
        if v.shape[-1]:
            out |= (v > lim[:, i:i + 1]).any(-1)
    return out


def benign_over_limits(hist: torch.Tensor, dt: torch.Tensor, limits: PhysicalLimits,
                       fut: torch.Tensor | None) -> torch.Tensor:
    """(N,) bool: the benign trace (the history, joined to the whole future ``fut`` when given, as
    Zhang's check sees it) breaks one of the dataset's limits somewhere."""
    prof = motion_profile_torch(_joined(hist.double(), fut), dt.double())
    return _over(prof, fixed_limits(hist, limits))


def future_over_limits(hist: torch.Tensor, dt: torch.Tensor, lim: torch.Tensor, fut: torch.Tensor | None) -> torch.Tensor:
    """(N,) bool: a finite difference that starts in the benign future (so no perturbation of the
    history changes it) breaks the limits ``lim`` (N, 5): under fixed limits such a row can pass no
    theta. All False under the history-only rule (``fut`` None)."""
    if fut is None:
        return torch.zeros(hist.shape[0], dtype=torch.bool, device=hist.device)
    prof = motion_profile_torch(_joined(hist.double(), fut), dt.double())
    return _over(prof, lim, start=hist.shape[-2])


def feasible_theta(hist: torch.Tensor, delta: torch.Tensor, dt: torch.Tensor, eps: float,
                   limits: torch.Tensor, thetas: torch.Tensor | None = None,
                   fut: torch.Tensor | None = None) -> torch.Tensor:
    """Largest theta in ``thetas`` (default :data:`THETAS`, descending) with ``hist + theta * delta``
    (joined to ``fut`` when given) feasible.

    hist, delta: (N, T, 2) in the model's dtype (the perturbed candidates are formed in that dtype,
    exactly as the model will receive them, then checked in float64); dt: (N,); limits: (N, 5)
    from :func:`raised_limits` (of the same trace); fut: (N, Tf, 2) or None (history only).
    Returns (N,) float64, 0 where no candidate passes.

    Same rule as :func:`motion_profile_torch` compared with the limits, written to be cheap (it runs
    every attack iteration on rows x 99 candidates x frames): differences are not divided by dt,
    the limits are multiplied by dt, dt^2, dt^3 instead; |u.a| <= L becomes
    (v.a)^2 <= L^2 max(|v|, floor)^2 (no square roots, no division); candidates above
    eps / max_t ||delta_t|| for every row are skipped, as the deviation check rejects them anyway.
    Only elementwise operations and exact reductions (all/any/max): a row's theta does not depend
    on the other rows or the batch shape.
    """
    th = (THETAS if thetas is None else thetas).to(device=hist.device, dtype=torch.float64)
    delta64 = delta.double()
    dn = torch.sqrt(delta64[..., 0] * delta64[..., 0] + delta64[..., 1] * delta64[..., 1])  # (N, T)
    # the deviation check is monotone in theta: drop candidates no row can pass
    th_dev = eps / dn.amax(-1).clamp_min(1e-300)
    k0 = int((th > th_dev.max() * (1 + 1e-12)).sum())  # margin: the exact check below decides
    zero = torch.zeros((), dtype=torch.float64, device=hist.device)
    if k0 == th.numel():
        return zero.expand(hist.shape[0]).clone()
    th = th[k0:]
    # x and y as separate (N, C, T) tensors: reductions then run over a contiguous last axis
    th_w = th.to(hist.dtype)[None, :, None]
    hx, hy = hist[..., 0].contiguous(), hist[..., 1].contiguous()
    xs = (hx[:, None] + th_w * delta[..., 0][:, None]).double()
    ys = (hy[:, None] + th_w * delta[..., 1][:, None]).double()
    # per-frame ||theta * delta_t|| <= eps, then the same on x - hist as the model receives it
    ok = (th[None, :, None] * dn[:, None, :] <= eps).all(-1)
    ex, ey = xs - hx.double()[:, None], ys - hy.double()[:, None]
    ok &= (ex * ex + ey * ey <= eps * eps).all(-1)
    if fut is not None:  # the benign future frames a difference from the history reaches
        f = fut[:, :FUTURE_FRAMES].double()
        n_c = xs.shape[1]
        xs = torch.cat([xs, f[:, None, :, 0].expand(-1, n_c, -1)], dim=-1)
        ys = torch.cat([ys, f[:, None, :, 1].expand(-1, n_c, -1)], dim=-1)
    dt = dt.double()
    sc = torch.stack([dt, dt * dt, dt * dt, dt ** 3, dt ** 3], -1) * limits  # limits in per-frame units
    sq = (sc * sc)[:, None, None, :]  # (N, 1, 1, 5)
    vx, vy = xs[..., 1:] - xs[..., :-1], ys[..., 1:] - ys[..., :-1]
    ax, ay = vx[..., 1:] - vx[..., :-1], vy[..., 1:] - vy[..., :-1]
    jx, jy = ax[..., 1:] - ax[..., :-1], ay[..., 1:] - ay[..., :-1]
    v2 = vx * vx + vy * vy  # (N, C, T-1)
    # differences starting at frame >= T_hist span benign future frames only: they pass by
    # construction, and are not re-checked (a rounding difference must not fail the benign future)
    n_hist = hist.shape[1]
    bad = v2[..., :n_hist] > sq[..., 0]  # per frame; one reduction over frames at the end
    # u = v / max(|v|, 1e-9 m/s) as in motion_profile: the same floor, per frame
    w2_all = torch.maximum(v2, ((1e-9 * dt) ** 2)[:, None, None])
    for qx, qy, lon, lat in ((ax, ay, 1, 2), (jx, jy, 3, 4)):
        n_q = min(qx.shape[-1], n_hist)
        qx, qy = qx[..., :n_q], qy[..., :n_q]
        ux, uy, w2 = vx[..., :n_q], vy[..., :n_q], w2_all[..., :n_q]
        b = bad[..., :n_q]
        b |= (ux * qx + uy * qy).square() > sq[..., lon] * w2
        b |= (uy * qx - ux * qy).square() > sq[..., lat] * w2
    ok &= ~bad.any(-1)
    first = ok.to(torch.uint8).argmax(dim=1)  # thetas are descending: the first pass is the largest
    return torch.where(ok.any(dim=1), th[first], zero)


def feasible_theta_loop(hist: np.ndarray, delta: np.ndarray, dt: float, eps: float,
                        limits: np.ndarray, fut: np.ndarray | None = None) -> float:
    """Zhang's ``hard_constraint`` as his code runs it: one row, one theta after another from 1.00
    down, :func:`trajrobust.datasets.limits.motion_profile` on each (of the perturbed history joined
    to ``fut`` when given; as in :func:`feasible_theta`, differences that start in the future are
    benign and not re-checked), stop at the first that passes.

    The reference path of the benchmark (``run_attack(..., restarts_batched=False)``). hist, delta:
    (T, 2) numpy arrays in the model's dtype (candidates formed in it, as in :func:`feasible_theta`);
    limits: (5,) raised limits; fut: (Tf, 2) or None. Returns 0.0 where none passes.
    """
    hist64, delta64 = hist.astype(np.float64), delta.astype(np.float64)
    dn = np.sqrt(delta64[:, 0] * delta64[:, 0] + delta64[:, 1] * delta64[:, 1])
    for th in THETAS.tolist():
        if not (th * dn <= eps).all():
            continue
        x = (hist + hist.dtype.type(th) * delta).astype(np.float64)
        if (((x - hist64) ** 2).sum(-1) > eps * eps).any():
            continue
        if fut is not None:  # as the vectorised search: what a difference from the history reaches
            x = np.concatenate([x, fut[:FUTURE_FRAMES].astype(np.float64)], axis=0)
        prof = motion_profile(x, dt)
        n = hist.shape[0]  # differences starting in the future are benign and pass by construction
        if all((prof[k][:n] <= limits[i]).all() for i, k in enumerate(LIMIT_NAMES)):
            return th
    return 0.0


def violations(xy: torch.Tensor, hist: torch.Tensor, dt: torch.Tensor, eps: float,
               limits: torch.Tensor, fut: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per row, how far ``xy`` (N, T, 2) exceeds each check (<= 0 means it passes), float64.

    For reports and the contract suite: ``deviation`` is max_t ||xy_t - hist_t|| - eps and each
    kinematic entry is max over frames (of ``xy`` joined to ``fut`` when given) of the quantity
    minus its (raised) limit.
    """
    xy64, hist64 = xy.double(), hist.double()
    out = {"deviation": torch.linalg.vector_norm(xy64 - hist64, dim=-1).amax(-1) - eps}
    prof = motion_profile_torch(_joined(xy64, fut), dt.double())
    for i, name in enumerate(LIMIT_NAMES):
        out[name] = prof[name].amax(-1) - limits[:, i]
    return out
