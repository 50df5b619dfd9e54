"""The joined feasibility rule (docs/METHOD.md §3, corrected): the perturbed history joined to the
real future, checked over every frame, as Zhang's ``hard_constraint`` receives it.

``tests/data/golden_feasibility_joined.json`` pins it. Its thetas come from :func:`pure_theta`
below, a second implementation written from the spec in plain Python (lists and ``math``, no numpy
or torch, nothing shared with ``trajrobust``); the tests check that the file, this implementation,
the vectorised search and Zhang's loop all agree. Regenerate the file with
``python tests/test_feasibility_joined.py --write`` (only when the rule itself changes).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from trajrobust.attacks.feasibility import feasible_theta, feasible_theta_loop, raised_limits, violations
from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits

GOLDEN = Path(__file__).resolve().parent / "data" / "golden_feasibility_joined.json"
DT, EPS = 0.1, 1.0
LIMITS = {"speed": 25.0, "lon_acc": 6.0, "lat_acc": 4.0, "lon_jerk": 60.0, "lat_jerk": 40.0}


# ---------------------------------------------------------------------------------------------
# The independent implementation

def _profile(xy: list[list[float]], dt: float) -> dict[str, list[float]]:
    """Speed, |lon/lat acceleration|, |lon/lat jerk| of a trace by the spec's finite differences."""
    v = [((b[0] - a[0]) / dt, (b[1] - a[1]) / dt) for a, b in zip(xy, xy[1:])]
    a = [((q[0] - p[0]) / dt, (q[1] - p[1]) / dt) for p, q in zip(v, v[1:])]
    j = [((q[0] - p[0]) / dt, (q[1] - p[1]) / dt) for p, q in zip(a, a[1:])]
    unit = []
    for vx, vy in v:
        n = max(math.hypot(vx, vy), 1e-9)
        unit.append((vx / n, vy / n))
    out = {"speed": [math.hypot(*x) for x in v], "lon_acc": [], "lat_acc": [], "lon_jerk": [], "lat_jerk": []}
    for (ux, uy), (qx, qy) in zip(unit, a):
        out["lon_acc"].append(abs(ux * qx + uy * qy))
        out["lat_acc"].append(abs(uy * qx - ux * qy))  # right normal (u_y, -u_x)
    for (ux, uy), (qx, qy) in zip(unit, j):
        out["lon_jerk"].append(abs(ux * qx + uy * qy))
        out["lat_jerk"].append(abs(uy * qx - ux * qy))
    return out


def pure_theta(hist: list, fut: list | None, delta: list, dt: float, eps: float, limits: dict[str, float]) -> float:
    """Largest theta of 1.00, 0.99, ..., 0.02 whose trace [hist + theta delta (+ fut)] passes, else 0."""
    benign = _profile(hist + (fut or []), dt)
    lim = {k: max(limits[k], max(benign[k])) for k in LIMIT_NAMES}  # raised to the benign trace
    for k in range(100, 1, -1):
        th = k / 100
        if any(math.hypot(th * dx, th * dy) > eps for dx, dy in delta):
            continue
        trace = [[h[0] + th * d[0], h[1] + th * d[1]] for h, d in zip(hist, delta)] + (fut or [])
        prof = _profile(trace, dt)
        if all(x <= lim[name] for name in LIMIT_NAMES for x in prof[name]):
            return th
    return 0.0


# ---------------------------------------------------------------------------------------------
# The cases

def _track(rng: np.random.Generator, n: int, speed: float, curv: float) -> np.ndarray:
    heading = rng.uniform(-math.pi, math.pi) + curv * DT * speed * np.arange(n)
    steps = speed * DT * np.stack([np.cos(heading), np.sin(heading)], -1)
    return np.cumsum(steps, 0) + rng.uniform(-50, 50, 2)


def make_cases() -> list[dict]:
    """Perturbations whose verdict differs between the rules (a rigid shift, a ramp up to the last
    frame), ones that fade out before the future (same verdict), and rough ones (scaled or rejected)."""
    rng = np.random.default_rng(20261214)
    th_, tf = 12, 8
    t = np.arange(th_) / (th_ - 1)
    cases = []
    for kind in ("shift", "ramp", "fade", "bump", "rough", "shift", "fade", "last", "reject"):
        xy = _track(rng, th_ + tf, rng.uniform(4, 15), rng.uniform(-0.02, 0.02))
        direction = rng.normal(size=2)
        direction /= np.linalg.norm(direction)
        if kind == "shift":
            shape = np.ones(th_) * rng.uniform(0.3, 0.9)
        elif kind == "ramp":
            shape = t * rng.uniform(0.05, 0.3)
        elif kind == "fade":
            shape = np.sin(np.pi * t) ** 4 * rng.uniform(0.2, 0.8)
        elif kind == "bump":
            shape = np.exp(-((t - 0.8) / 0.15) ** 2) * rng.uniform(0.1, 0.5)
        elif kind == "last":
            shape = np.where(np.arange(th_) == th_ - 1, rng.uniform(0.02, 0.1), 0.0)
        else:
            shape = rng.uniform(-0.3, 0.3, th_)
        delta = shape[:, None] * direction[None]
        if kind in ("rough", "reject"):
            amp = 0.3 if kind == "rough" else 8.0  # "reject": even theta = 0.02 breaks the jerk limit
            delta = rng.uniform(-amp, amp, (th_, 2))
        cases.append({"kind": kind, "hist": xy[:th_].tolist(), "fut": xy[th_:].tolist(), "delta": delta.tolist()})
    for c in cases:
        c["theta_joined"] = pure_theta(c["hist"], c["fut"], c["delta"], DT, EPS, LIMITS)
        c["theta_history"] = pure_theta(c["hist"], None, c["delta"], DT, EPS, LIMITS)
    return cases


def write_golden() -> None:
    GOLDEN.write_text(json.dumps({
        "description": "Joined feasibility rule (docs/METHOD.md §3): theta = largest of 1.00..0.02 with "
                       "[hist + theta*delta, fut] within the limits over every frame and |theta*delta_t| <= eps "
                       "on the history; limits raised to the benign trace's (hist + fut) own maxima. "
                       "theta_history: the same under the history-only rule. Computed by "
                       "tests/test_feasibility_joined.py::pure_theta.",
        "dt": DT, "eps": EPS, "limits": LIMITS, "cases": make_cases()}, indent=1) + "\n")


# ---------------------------------------------------------------------------------------------
# The tests

@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN.read_text())


def _tensors(cases: list[dict]) -> tuple[torch.Tensor, ...]:
    f = lambda k: torch.tensor([c[k] for c in cases], dtype=torch.float64)  # noqa: E731
    return f("hist"), f("fut"), f("delta"), torch.full((len(cases),), DT, dtype=torch.float64)


def test_file_is_what_the_independent_implementation_gives(golden):
    for c in golden["cases"]:
        assert pure_theta(c["hist"], c["fut"], c["delta"], DT, EPS, LIMITS) == c["theta_joined"], c["kind"]
        assert pure_theta(c["hist"], None, c["delta"], DT, EPS, LIMITS) == c["theta_history"], c["kind"]


def test_cases_cover_both_verdicts(golden):
    joined = [c["theta_joined"] for c in golden["cases"]]
    history = [c["theta_history"] for c in golden["cases"]]
    assert any(j < h for j, h in zip(joined, history)), "no case where the future junction binds"
    assert any(j == h for j, h in zip(joined, history)), "no case where both rules agree"
    assert 0.0 in joined and any(0 < j < 1 for j in joined)
    assert all(j <= h for j, h in zip(joined, history))  # joined is the stricter rule


@pytest.mark.parametrize("rule", ["joined", "history"])
def test_vectorised_search_matches_the_golden_thetas(golden, rule):
    hist, fut, delta, dt = _tensors(golden["cases"])
    f = fut if rule == "joined" else None
    lim = raised_limits(hist, dt, PhysicalLimits(**LIMITS), f)
    got = feasible_theta(hist, delta, dt, EPS, lim, fut=f).tolist()
    assert got == [c[f"theta_{rule}"] for c in golden["cases"]]


@pytest.mark.parametrize("rule", ["joined", "history"])
def test_zhangs_loop_matches_the_golden_thetas(golden, rule):
    hist, fut, delta, dt = _tensors(golden["cases"])
    f = fut if rule == "joined" else None
    lim = raised_limits(hist, dt, PhysicalLimits(**LIMITS), f).numpy()
    for i, c in enumerate(golden["cases"]):
        got = feasible_theta_loop(hist[i].numpy(), delta[i].numpy(), DT, EPS, lim[i],
                                  None if f is None else f[i].numpy())
        assert got == c[f"theta_{rule}"], c["kind"]


def test_rigid_shift_passes_the_history_rule_only():
    """The reason for the correction: a 1 m shift of the whole history changes no difference within
    it, but jumps 1 m into the benign future."""
    rng = np.random.default_rng(1)
    xy = torch.tensor(_track(rng, 20, 10.0, 0.0))[None]
    hist, fut = xy[:, :12], xy[:, 12:]
    delta = torch.zeros_like(hist)
    delta[..., 1] = 1.0
    dt = torch.tensor([DT], dtype=torch.float64)
    base = PhysicalLimits(**LIMITS)
    assert float(feasible_theta(hist, delta, dt, EPS, raised_limits(hist, dt, base))[0]) == 1.0
    lim = raised_limits(hist, dt, base, fut)
    theta = float(feasible_theta(hist, delta, dt, EPS, lim, fut=fut)[0])
    assert theta < 0.1
    v = violations(hist + theta * delta, hist, dt, EPS, lim, fut)
    assert all(float(v[k][0]) <= 1e-9 for k in LIMIT_NAMES)
    v_more = violations(hist + (theta + 0.01) * delta, hist, dt, EPS, lim, fut)
    assert max(float(v_more[k][0]) for k in LIMIT_NAMES) > 0


def test_future_limits_are_raised_to_the_whole_benign_trace():
    """A benign future that exceeds the dataset limits does not make theta = 0 infeasible."""
    rng = np.random.default_rng(2)
    xy = _track(rng, 20, 10.0, 0.0)
    xy[15:] += np.array([0.0, 0.4])  # a jump in the future alone
    t = torch.tensor(xy)[None]
    hist, fut = t[:, :12], t[:, 12:]
    dt = torch.tensor([DT], dtype=torch.float64)
    lim = raised_limits(hist, dt, PhysicalLimits(**LIMITS), fut)
    assert float(lim[0, 0]) > LIMITS["speed"] or float(lim[0, 3]) > LIMITS["lon_jerk"]
    assert float(feasible_theta(hist, torch.zeros_like(hist), dt, EPS, lim, fut=fut)[0]) == 1.0


if __name__ == "__main__":
    if "--write" in sys.argv:
        write_golden()
        print(f"wrote {GOLDEN}")
