"""Feasibility scaling (docs/METHOD.md §3) against spec/golden_feasibility.json and Zhang's loop."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from trajrobust.attacks.feasibility import (THETAS, feasible_theta, feasible_theta_loop, motion_profile_torch,
                                            raised_limits, violations)
from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits, motion_profile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from attack_helpers import zhang_theta  # noqa: E402

torch.set_num_threads(1)


def _golden_path() -> Path:
    """tests/data/ (a vendored copy) first, then the project's shared spec folder beside the repository."""
    here = Path(__file__).resolve()
    cands = [here.parent / "data" / "golden_feasibility.json"]
    cands += [root / sub / "golden_feasibility.json" for root in here.parents[1:]
              for sub in ("spec", Path("shared") / "spec")]
    for cand in cands:
        if cand.exists():
            return cand
    raise FileNotFoundError("golden_feasibility.json not found; looked in " + ", ".join(map(str, cands[:3])) + ", ...")


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(_golden_path().read_text())


def _limits(g: dict) -> PhysicalLimits:
    return PhysicalLimits(**{k: float(g["limits"][k]) for k in LIMIT_NAMES}, source="golden")


def test_thetas_are_zhangs_grid():
    assert THETAS.shape == (99,)
    assert float(THETAS[0]) == 1.0 and float(THETAS[-1]) == 0.02
    assert torch.all(THETAS[:-1] > THETAS[1:])


def test_every_golden_theta_one_call_for_all_cases(golden):
    hist = torch.tensor([c["hist"] for c in golden["cases"]], dtype=torch.float64)
    delta = torch.tensor([c["delta"] for c in golden["cases"]], dtype=torch.float64)
    dt = torch.full((len(hist),), float(golden["dt"]), dtype=torch.float64)
    lim = raised_limits(hist, dt, _limits(golden))
    got = feasible_theta(hist, delta, dt, float(golden["eps"]), lim)
    want = torch.tensor([c["theta"] for c in golden["cases"]], dtype=torch.float64)
    assert torch.equal(got, want), f"thetas {got.tolist()} != golden {want.tolist()}"
    # the golden set covers all three outcomes: untouched, scaled, rejected
    assert {0.0, 1.0} <= set(want.tolist()) and any(0 < t < 1 for t in want.tolist())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_golden_cases_one_by_one_and_reversed(golden, dtype):
    cases = golden["cases"]
    dt = torch.tensor([float(golden["dt"])], dtype=torch.float64)
    for i, c in enumerate(cases):
        h = torch.tensor([c["hist"]], dtype=dtype)
        d = torch.tensor([c["delta"]], dtype=dtype)
        lim = raised_limits(h, dt, _limits(golden))
        got = float(feasible_theta(h, d, dt, float(golden["eps"]), lim)[0])
        assert got == c["theta"], f"golden case {i} ({dtype}): theta {got} != {c['theta']}"
    # order and batch composition do not matter
    hist = torch.tensor([c["hist"] for c in cases[::-1]], dtype=dtype)
    delta = torch.tensor([c["delta"] for c in cases[::-1]], dtype=dtype)
    dts = dt.expand(len(cases))
    got = feasible_theta(hist, delta, dts, float(golden["eps"]), raised_limits(hist, dts, _limits(golden)))
    assert got.tolist() == [c["theta"] for c in cases[::-1]]


def test_torch_profile_matches_numpy_motion_profile(golden):
    for c in golden["cases"]:
        xy = np.array(c["hist"]) + 0.37 * np.array(c["delta"])
        ref = motion_profile(xy, golden["dt"])
        got = motion_profile_torch(torch.tensor(xy), float(golden["dt"]))
        for k in LIMIT_NAMES:
            np.testing.assert_allclose(got[k].numpy(), ref[k], rtol=1e-12, atol=1e-9, err_msg=k)


def test_matches_zhangs_loop_on_random_cases():
    """Smooth and rough perturbations of curved tracks under several limits: the vectorised search
    agrees with the one-theta-at-a-time loop on every case."""
    rng = np.random.default_rng(3)
    dt, eps, n = 0.1, 1.0, 40
    t = np.arange(20) * dt
    hist = []
    for _ in range(n):
        v, w, h0 = rng.uniform(0.5, 15), rng.uniform(-0.3, 0.3), rng.uniform(-np.pi, np.pi)
        ang = h0 + w * t
        hist.append(np.cumsum(np.stack([np.cos(ang), np.sin(ang)], -1) * v * dt, 0) + rng.uniform(-80, 80, 2))
    hist = np.stack(hist)
    hist[:4] = hist[:4, :1]  # parked vehicles: zero benign velocity (the 1e-9 floor of u matters)
    hist[4:6, 10:] = hist[4:6, 10:11]  # vehicles that stop inside the history
    rough = rng.uniform(-1, 1, hist.shape)
    smooth = np.cumsum(rng.normal(0, 0.05, hist.shape), 1)
    delta = np.concatenate([rough[: n // 2], smooth[n // 2:]])
    delta[0] = 0.0  # nothing to scale
    delta[1, :12] = 0.0  # a perturbation that leaves a stationary stretch untouched
    for lim in (PhysicalLimits(25, 6, 4, 60, 40), PhysicalLimits(30, 40, 40, 1500, 1500),
                PhysicalLimits(12, 3, 3, 300, 300)):
        H, D = torch.tensor(hist), torch.tensor(delta)
        dts = torch.full((n,), dt, dtype=torch.float64)
        L = raised_limits(H, dts, lim)
        got = feasible_theta(H, D, dts, eps, L).tolist()
        want = [zhang_theta(hist[i], delta[i], dt, eps, dict(zip(LIMIT_NAMES, L[i].tolist()))) for i in range(n)]
        assert got == want, f"limits {lim}: {sum(a != b for a, b in zip(got, want))} of {n} thetas differ"
        assert len(set(want)) > 3  # the cases exercise many outcomes
        # the reference path's sequential search, in float64 and float32, agrees with the vectorised one
        for dtype, np_dtype in ((torch.float64, np.float64), (torch.float32, np.float32)):
            vec = feasible_theta(H.to(dtype), D.to(dtype), dts, eps, L).tolist()
            loop = [feasible_theta_loop(hist[i].astype(np_dtype), delta[i].astype(np_dtype), dt, eps, L[i].numpy())
                    for i in range(n)]
            assert vec == loop, f"{dtype}, limits {lim}: sequential and vectorised searches differ"


def test_limits_are_raised_to_the_benign_history():
    """A benign history faster than the limit stays feasible with a zero perturbation (theta 1)."""
    t = np.arange(20) * 0.1
    fast = np.stack([40.0 * t, 0 * t], -1)  # 40 m/s > 25 m/s limit
    H = torch.tensor(fast[None])
    dt = torch.tensor([0.1], dtype=torch.float64)
    base = PhysicalLimits(25, 6, 4, 60, 40)
    lim = raised_limits(H, dt, base)
    assert float(lim[0, 0]) == pytest.approx(40.0) and float(lim[0, 1]) == base.lon_acc
    assert float(feasible_theta(H, torch.zeros_like(H), dt, 1.0, lim)[0]) == 1.0
    # without raising, no theta could pass: the benign history itself violates the speed limit
    unraised = torch.tensor(base.as_array()[None], dtype=torch.float64)
    assert float(feasible_theta(H, torch.zeros_like(H), dt, 1.0, unraised)[0]) == 0.0


def test_deviation_bound_alone_scales_theta():
    """With loose limits, a constant offset of 2 m must be scaled to exactly theta = 0.5."""
    t = np.arange(20) * 0.1
    H = torch.tensor(np.stack([10 * t, 0 * t], -1)[None])
    D = torch.zeros_like(H)
    D[..., 1] = 2.0
    dt = torch.tensor([0.1], dtype=torch.float64)
    lim = raised_limits(H, dt, PhysicalLimits(1e3, 1e3, 1e3, 1e4, 1e4))
    assert float(feasible_theta(H, D, dt, 1.0, lim)[0]) == 0.5
    v = violations(H + 0.5 * D, H, dt, 1.0, lim)
    assert float(v["deviation"][0]) <= 0 and all(float(v[k][0]) <= 0 for k in LIMIT_NAMES)
    assert float(violations(H + 0.51 * D, H, dt, 1.0, lim)["deviation"][0]) > 0
