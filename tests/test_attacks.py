"""The attack suite (issue 3): objectives, the batched optimiser against Zhang's literal loop,
the reference path, the contract on every registered attack, the benchmark, and a plugin."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from trajrobust.attacks.contract import check_attack
from trajrobust.attacks.feasibility import raised_limits, violations
from trajrobust.attacks.perf import benchmark_attack, cast_batch
from trajrobust.attacks.pgd import (AttackResult, attack_success, eval_mode, random_starts, resolve_attack,
                                    run_attack, truth_of)
from trajrobust.batch import collate
from trajrobust.datasets.limits import LIMIT_NAMES, PhysicalLimits
from trajrobust.presets import AttackBudget
from trajrobust.registry import ATTACKS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from attack_helpers import (TEST_LIMITS, ModelHolder, TinyPredictor, tiny_batch, tiny_scenarios,  # noqa: E402
                            zhang_reference_attack)

torch.set_num_threads(1)

BUILTIN = ("ade", "fde", "lateral", "lateral-left", "longitudinal", "longitudinal-back")
SMALL = AttackBudget(iterations=8, restarts=2)


@pytest.fixture(scope="module")
def predictor() -> TinyPredictor:
    return TinyPredictor().double().eval()


@pytest.fixture(scope="module")
def batch():
    return tiny_batch(5)


# ---------------------------------------------------------------------------------------------
# Registry and objectives

def test_builtins_registered_with_their_settings():
    assert set(BUILTIN) <= set(ATTACKS.names())
    for name in BUILTIN:
        cls = ATTACKS.get(name)
        assert ATTACKS.source(name) == "built-in"
        assert cls.name == name
        assert cls.step_scale == (0.1 if name in ("ade", "fde") else 1.0)
        assert cls.metric_sign == (-1.0 if name in ("lateral-left", "longitudinal-back") else 1.0)
        assert cls.metric_name == {"ade": "ade", "fde": "ade"}.get(name, name.split("-")[0])
        assert cls.__doc__ and "Usage" in cls.__doc__


def test_objectives_and_metrics_on_a_known_shift(batch):
    """Predictions = truth shifted 1 m right and 2 m ahead along each frame's direction."""
    truth = truth_of(batch)
    pred = truth.fut.double() + truth.n.double() * 1.0 + truth.u.double() * 2.0
    want_obj = {"ade": 5.0, "fde": 5.0, "lateral": 1.0, "lateral-left": -1.0, "longitudinal": 2.0,
                "longitudinal-back": -2.0}
    want_metric = {"ade": 5 ** 0.5, "fde": 5 ** 0.5, "lateral": 1.0, "lateral-left": 1.0, "longitudinal": 2.0,
                   "longitudinal-back": 2.0}
    for name in BUILTIN:
        a = resolve_attack(name)
        torch.testing.assert_close(a.objective(pred, truth), torch.full((batch.size,), want_obj[name],
                                                                         dtype=torch.float64), msg=name)
        torch.testing.assert_close(a.metric(pred, truth), torch.full((batch.size,), want_metric[name],
                                                                      dtype=torch.float64), msg=name)
    # fde only looks at the last frame
    late = truth.fut.double().clone()
    late[:, -1] += torch.tensor([3.0, 4.0], dtype=torch.float64)
    torch.testing.assert_close(resolve_attack("fde").objective(late, truth), torch.full((batch.size,), 25.0,
                                                                                        dtype=torch.float64))
    torch.testing.assert_close(resolve_attack("ade").objective(late, truth),
                               torch.full((batch.size,), 25.0 / late.shape[1], dtype=torch.float64))


def test_attack_success_relative_absolute_and_signs():
    right, left = resolve_attack("lateral"), resolve_attack("lateral-left")
    ben = torch.tensor([0.0, 0.0, 0.2, float("nan")], dtype=torch.float64)
    adv = torch.tensor([0.6, -0.6, 0.6, 1.0], dtype=torch.float64)
    assert attack_success(right, ben, adv).tolist() == [True, False, False, False]
    assert attack_success(left, ben, adv).tolist() == [False, True, False, False]
    assert attack_success(right, ben, adv, absolute=0.5).tolist() == [True, False, True, True]
    assert attack_success(left, ben, adv, absolute=0.5).tolist() == [False, True, False, False]
    assert attack_success(right, ben, adv, tau=0.3).tolist() == [True, False, True, False]


def test_resolve_attack_accepts_name_class_instance():
    cls = ATTACKS.get("lateral")
    assert isinstance(resolve_attack("lateral"), cls)
    assert isinstance(resolve_attack(cls), cls)
    inst = cls()
    assert resolve_attack(inst) is inst
    with pytest.raises(KeyError, match="unknown attack 'nope'"):
        resolve_attack("nope")
    with pytest.raises(TypeError):
        resolve_attack(int)


# ---------------------------------------------------------------------------------------------
# The optimiser

def test_random_starts_keyed_by_seed_scenario_restart():
    a = random_starts(["s1", "s2", "s1"], [0, 0, 1], 20, 1.0, seed=7)
    b = random_starts(["s2", "s1"], [0, 1], 20, 1.0, seed=7)
    assert torch.equal(a[1], b[0]) and torch.equal(a[2], b[1])
    assert not torch.equal(a[0], a[2])  # restarts differ
    assert not torch.equal(a[0], random_starts(["s1"], [0], 20, 1.0, seed=8)[0])  # seeds differ
    assert float(a.abs().max()) <= 1.0 and float(a.abs().max()) > 0.9


@pytest.mark.parametrize("rule", ["joined", "history"])
@pytest.mark.parametrize("name,budget", [
    ("lateral", AttackBudget(iterations=8, restarts=2, optimizer="zhang")),
    ("ade", AttackBudget(iterations=6, restarts=2, patience=1, optimizer="zhang")),
    ("longitudinal", AttackBudget(iterations=5, restarts=2, sign_gradient=True, step=0.05, optimizer="zhang")),
])
def test_batched_matches_zhangs_literal_loop(predictor, name, budget, rule):
    """Vectorised theta search + batched rows + early stop == the one-theta-at-a-time loop, under
    both feasibility rules."""
    budget = replace(budget, feasibility=rule)
    batch = tiny_batch(3, seed=1)
    attack = resolve_attack(name)
    res = run_attack(predictor, batch, attack, budget, TEST_LIMITS, seed=5)
    for i in range(batch.size):
        ref = zhang_reference_attack(predictor, batch.select([i]), attack, budget, TEST_LIMITS, seed=5)
        sid = batch.scenario_id[i]
        assert float(res.objective[i]) == pytest.approx(ref["objective"], rel=1e-9, abs=1e-9), sid
        assert float(res.theta[i]) == ref["theta"], sid
        assert int(res.restart[i]) == ref["restart"], sid
        assert int(res.iterations[i]) == ref["iterations"], sid
        torch.testing.assert_close(res.adv_hist[i], torch.tensor(ref["adv_hist"]), rtol=0, atol=1e-9)


def test_reference_path_equals_batched_path(predictor):
    batch = tiny_batch(6, seed=2)
    for name in ("ade", "lateral-left"):
        a = run_attack(predictor, batch, name, SMALL, TEST_LIMITS, seed=3)
        b = run_attack(predictor, batch, name, SMALL, TEST_LIMITS, seed=3, restarts_batched=False)
        assert float((a.objective - b.objective).abs().max()) <= 1e-9
        assert torch.equal(a.theta, b.theta) and torch.equal(a.restart, b.restart)
        assert torch.equal(a.iterations, b.iterations)


def test_reference_path_drops_the_batch_padding():
    from trajrobust.attacks.pgd import _own_size

    sc = tiny_scenarios(4)
    padded = collate(sc)
    assert len({s.lanes.num_nodes for s in sc}) > 1 and len({s.nbr_hist_xy_m.shape[0] for s in sc}) > 1
    for i, s in enumerate(sc):
        own, alone = _own_size(padded.select([i])), collate([s], num_scales=len(s.lanes.pre))
        for f in ("lane_ctrs", "lane_vecs", "lane_attr", "lane_mask", "nbr_hist", "nbr_valid", "hist"):
            assert torch.equal(getattr(own, f), getattr(alone, f)), (i, f)
        for rel, e in alone.edges.items():
            assert torch.equal(own.edges[rel], e), (i, rel)


def test_result_fields_are_consistent(predictor, batch):
    res = run_attack(predictor, batch, "ade", SMALL, TEST_LIMITS, seed=0)
    b = batch.size
    assert isinstance(res, AttackResult)
    for f, shape in (("theta", (b,)), ("objective", (b,)), ("benign_objective", (b,)), ("iterations", (b,)),
                     ("limited", (b,)), ("restart", (b,)), ("adv_hist", tuple(batch.hist.shape)),
                     ("delta", tuple(batch.hist.shape))):
        assert tuple(getattr(res, f).shape) == shape, f
    assert res.objective.dtype == torch.float64 and res.delta.dtype == torch.float64
    assert bool((res.objective > res.benign_objective).all())  # the tiny model is easy to push
    assert bool((res.iterations <= SMALL.iterations * SMALL.restarts).all())
    assert torch.equal(res.limited, res.theta < 1)
    assert bool(((res.restart >= 0) == (res.theta > 0)).all())
    torch.testing.assert_close(res.deviation_m, res.delta.norm(dim=-1).mean(-1))
    part = res.select([2, 0])
    assert torch.equal(part.theta, res.theta[[2, 0]])


def test_nothing_feasible_keeps_the_benign_history(predictor, batch):
    """Limits no perturbation can meet: every iteration counts theta = 0, the benign history is kept."""
    tight = PhysicalLimits(0.0, 0.0, 0.0, 0.0, 0.0, source="impossible")
    res = run_attack(predictor, batch, "lateral", SMALL, tight, seed=0)
    assert bool((res.theta == 0).all()) and bool((res.restart == -1).all())
    assert torch.equal(res.adv_hist, batch.hist)
    assert torch.equal(res.objective, res.benign_objective)


def test_early_stop_rules(predictor, batch):
    # sum |grad| below the threshold: every restart stops after its first iteration
    res = run_attack(predictor, batch, "ade", replace(SMALL, min_grad_sum=1e12), TEST_LIMITS, seed=0)
    assert res.iterations.tolist() == [SMALL.restarts] * batch.size
    # no stopping: every restart runs its full budget
    res = run_attack(predictor, batch, "ade", replace(SMALL, patience=99, min_grad_sum=float("-inf")),
                     TEST_LIMITS, seed=0)
    assert res.iterations.tolist() == [SMALL.iterations * SMALL.restarts] * batch.size
    # a predictor that ignores the history: the objective never improves after the first iteration
    def blind(b, hist):
        return predictor(b, b.hist)

    res = run_attack(blind, batch, "ade", SMALL, TEST_LIMITS, seed=0)  # zero gradient: grad-sum rule
    assert res.iterations.tolist() == [SMALL.restarts] * batch.size
    for patience in (0, 3):
        res = run_attack(blind, batch, "ade", replace(SMALL, patience=patience, min_grad_sum=float("-inf")),
                         TEST_LIMITS, seed=0)
        assert res.iterations.tolist() == [(patience + 2) * SMALL.restarts] * batch.size
        assert bool((res.restart == -1).all())  # never better than benign


def test_sign_gradient_mode_changes_the_path(predictor, batch):
    raw = run_attack(predictor, batch, "lateral", SMALL, TEST_LIMITS, seed=0)
    sgn = run_attack(predictor, batch, "lateral", replace(SMALL, sign_gradient=True, step=0.02), TEST_LIMITS, seed=0)
    assert not torch.equal(raw.adv_hist, sgn.adv_hist)
    assert bool((sgn.objective > sgn.benign_objective).any())  # sign steps still make progress


def test_seed_changes_the_result_and_same_seed_repeats(predictor, batch):
    a = run_attack(predictor, batch, "ade", SMALL, TEST_LIMITS, seed=0)
    b = run_attack(predictor, batch, "ade", SMALL, TEST_LIMITS, seed=0)
    c = run_attack(predictor, batch, "ade", SMALL, TEST_LIMITS, seed=1)
    assert torch.equal(a.adv_hist, b.adv_hist)
    assert not torch.equal(a.adv_hist, c.adv_hist)


def test_eval_mode_during_attack_and_restored_after():
    model = TinyPredictor().double().train()
    holder = ModelHolder(model)
    batch = tiny_batch(3)
    run_attack(holder, batch, "ade", SMALL, TEST_LIMITS, seed=0)
    assert holder.training_seen and not any(holder.training_seen)
    assert model.training and model.dropout.training
    model.dropout.eval()  # a mixed state comes back exactly as it was
    with eval_mode(holder):
        assert not model.training
    assert model.training and not model.dropout.training


def test_float32_batch_bound_and_limits_hold_exactly():
    """In float32 the perturbed candidates are formed as the model receives them: no rounding
    pushes a reported history past eps or a limit."""
    pred32 = TinyPredictor().eval()
    batch = tiny_batch(6, dtype=torch.float32)
    res = run_attack(pred32, batch, "lateral", SMALL, TEST_LIMITS, seed=0)
    assert res.adv_hist.dtype == torch.float32
    lim = raised_limits(batch.hist, batch.dt, TEST_LIMITS)
    v = violations(res.adv_hist, batch.hist, batch.dt, SMALL.eps_m, lim)
    assert float(v["deviation"].max()) <= 0
    for i, k in enumerate(LIMIT_NAMES):
        assert float((v[k] - 1e-9 * lim[:, i]).max()) <= 0, k


def test_scenarios_without_future_are_left_benign(predictor):
    sc = tiny_scenarios(3)
    full = run_attack(predictor, cast_batch(collate(sc), torch.float64), "ade", SMALL, TEST_LIMITS, seed=0)
    sc[1].fut_xy_m[:] = float("nan")
    batch = cast_batch(collate(sc), torch.float64)
    res = run_attack(predictor, batch, "ade", SMALL, TEST_LIMITS, seed=0)
    assert torch.equal(res.adv_hist[1], batch.hist[1]) and int(res.restart[1]) == -1 and int(res.iterations[1]) == 0
    assert bool(torch.isnan(res.objective[1])) and bool(torch.isnan(res.benign_objective[1]))
    # the others are attacked exactly as without the futureless neighbour in the batch
    torch.testing.assert_close(res.objective[[0, 2]], full.objective[[0, 2]], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Contract, benchmark, plugin

@pytest.mark.parametrize("name", sorted(ATTACKS.names()))
def test_contract_for_every_registered_attack(name):
    summary = check_attack(name)
    assert summary["mean_gain"] > 0 and summary["predictor_calls"] > 0


def test_contract_catches_a_broken_attack():
    from trajrobust.api import Attack

    class Detached(Attack):  # computes its objective off the graph: no gradient reaches the history
        name = "detached-test"
        metric_name = "ade"

        def objective(self, pred, truth):
            return (pred.detach() - truth.fut.to(pred.dtype)).square().sum(-1).mean(-1)

        def metric(self, pred, truth):
            return (pred - truth.fut.to(pred.dtype)).norm(dim=-1).mean(-1)

    with pytest.raises(AssertionError, match="not differentiable"):
        check_attack(Detached)

    class WrongSign(Detached):
        name = "wrong-sign-test"
        metric_sign = 2.0

    with pytest.raises(AssertionError, match="metric_sign"):
        check_attack(WrongSign)


def test_benchmark_attack_reports_the_issue_keys():
    res = benchmark_attack(TinyPredictor(), tiny_scenarios(6), "lateral", AttackBudget(iterations=4, restarts=2),
                           TEST_LIMITS, seed=0, repeats=1)
    for k in ("batched_scenarios_per_s", "loop_scenarios_per_s", "speedup", "max_abs_diff", "iteration_over_fwd_bwd"):
        assert isinstance(res[k], float) and res[k] >= 0, k
    assert res["max_abs_diff"] <= 1e-4  # speed itself is the benchmark's to print, not a test's to assert
    assert res["dtype"] == "float64" and res["scenarios"] == 6


@pytest.mark.slow
def test_example_plugin_installs_lists_and_passes_the_contract(tmp_path):
    src = Path(__file__).resolve().parent / "plugins" / "example_attack"
    work = tmp_path / "src"
    shutil.copytree(src, work)  # build in a copy: setuptools writes build/ and egg-info beside the sources
    site = tmp_path / "site"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                          "--target", str(site), str(work)], capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}

    def py(*args: str) -> str:
        out = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout

    try:
        import trajrobust.cli  # noqa: F401
        listing = py("-m", "trajrobust.cli", "list", "attacks")
    except ImportError:  # the CLI is not there yet: read the registry the CLI lists
        listing = py("-c", "from trajrobust.registry import ATTACKS\n"
                           "for e in ATTACKS.entries(): print(e.name, e.source)")
    line = next((ln for ln in listing.splitlines() if ln.split() and ln.split()[0] == "speed-up"), None)
    assert line is not None, listing
    assert "trajrobust-example-attack" in line or "trajrobust_example_attack" in line, line
    out = py("-c", "import torch; torch.set_num_threads(1)\n"
                   "from trajrobust.attacks.contract import check_attack\n"
                   "s = check_attack('speed-up'); assert s['mean_gain'] > 0, s; print('contract ok', s)")
    assert "contract ok" in out
