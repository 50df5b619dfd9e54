"""The two evaluation settings and the rule for benign traces over the limits, on the real smoke
model; exported perturbations checked against the run's own limits by an independent check
written as Zhang's ``get_metrics``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajrobust.attacks.reference_check import violations, zhang_metrics
from trajrobust.attacks.feasibility import benign_over_limits, feasible_theta, fixed_limits, future_over_limits
from trajrobust.evaluate import over_limits_flags
from trajrobust.presets import SMOKE, AttackBudget
from trajrobust.runner import RunConfig, Runner
from trajrobust.settings import scoped, setting_budget, split_scoped


def test_setting_budgets_and_names():
    paper = setting_budget(SMOKE.eval_attack, "paper")
    assert paper.optimizer == "zhang" and paper.over_limits == "strict"
    assert (paper.iterations, paper.restarts, paper.subset, paper.eps_m) == (
        SMOKE.eval_attack.iterations, SMOKE.eval_attack.restarts, SMOKE.eval_attack.subset, SMOKE.eval_attack.eps_m)
    assert setting_budget(SMOKE.eval_attack, "default") is SMOKE.eval_attack
    assert SMOKE.eval_attack.optimizer == "projected" and SMOKE.eval_attack.over_limits == "exclude"
    with pytest.raises(ValueError, match="unknown evaluation setting"):
        setting_budget(SMOKE.eval_attack, "weak")
    for a in ("ade", "lateral-left"):
        assert split_scoped(scoped(a, "paper")) == ("paper", a) and split_scoped(scoped(a, "default")) == ("default", a)
    with pytest.raises(ValueError, match="over_limits"):
        AttackBudget(iterations=1, restarts=1, over_limits="ignore")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    cache = tmp_path_factory.mktemp("settings") / "cache"
    runner = Runner(RunConfig(preset="smoke", cache_dir=cache, progress=False, test_attacks=["lateral"]))
    return runner, runner.run("original", "none")


def test_a_run_evaluates_both_settings_and_counts_the_traces_over_the_limits(smoke_run):
    runner, result = smoke_run
    assert set(result.attacks) == {"lateral", "paper.lateral"}
    rec = result.records
    default, paper = rec[rec["attack"] == "lateral"], rec[rec["attack"] == "paper.lateral"]
    assert set(default["setting"]) == {"default"} and set(paper["setting"]) == {"paper"}
    test = runner.split("test")
    over = over_limits_flags(test, runner.preset.eval_attack)
    usable = sum(s.has_future for s in test.scenarios)
    a, p = result.attacks["lateral"], result.attacks["paper.lateral"]
    # exclude: drawn from the scenarios within the limits, the others counted as left out
    assert a["scenarios_over_limits"] == p["scenarios_over_limits"] == int(over.sum()) > 0
    assert a["scenarios_unattacked"] == int(over.sum()) and p["scenarios_unattacked"] == 0
    assert len(default) == min(runner.preset.eval_attack.subset, usable - int(over.sum()))
    assert not default["benign_over_limits"].any()
    assert len(paper) == min(runner.preset.eval_attack.subset, usable) and paper["benign_over_limits"].any()
    # strict: a scenario whose benign future breaks the limits keeps its benign history
    assert result.spec.limits_source == test.limits.source and "p98.7" in test.limits.source


@pytest.mark.parametrize("key", ["lateral", "paper.lateral"])
def test_exported_perturbations_pass_zhangs_check_against_the_runs_limits(smoke_run, key):
    runner, result = smoke_run
    z = result.exports[key]
    lim = runner.split("test").limits
    dt = float(z["dt"])
    moved = 0
    for k in range(len(z["scenario_id"])):
        if not np.any(z["adv_hist"][k] - z["hist"][k]):
            continue  # the benign history kept: nothing was perturbed
        moved += 1
        assert violations(z["hist"][k], z["adv_hist"][k], z["fut"][k], dt, lim, 1.0) == [], (key, z["scenario_id"][k])
    assert moved > 0


def test_fixed_limits_block_a_row_whose_benign_future_breaks_them():
    t = torch.arange(12, dtype=torch.float64)
    hist = torch.stack([t[:6] * 1.0, torch.zeros(6, dtype=torch.float64)], -1)[None]
    fut = torch.stack([t[6:] * 1.0, torch.zeros(6, dtype=torch.float64)], -1)[None].clone()
    fut[0, 4, 1] = 0.5  # a jolt late in the future: no perturbation of the history can remove it
    dt = torch.tensor([0.5], dtype=torch.float64)
    from trajrobust.datasets.limits import PhysicalLimits

    lim = PhysicalLimits(speed=10.0, lon_acc=5.0, lat_acc=1.0, lon_jerk=10.0, lat_jerk=2.0)
    assert bool(benign_over_limits(hist, dt, lim, fut)) and bool(future_over_limits(hist, dt, fixed_limits(hist, lim), fut))
    clean = fut.clone()
    clean[0, 4, 1] = 0.0
    assert not bool(benign_over_limits(hist, dt, lim, clean))
    small = torch.zeros_like(hist)
    small[0, 2, 1] = 0.01
    assert float(feasible_theta(hist, small, dt, 1.0, fixed_limits(hist, lim), fut=clean)) == 1.0


def test_the_reference_check_is_zhangs_get_metrics():
    trace = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.1], [3.2, 0.1], [4.0, 0.5]])
    v, la, ra, laa, raa = zhang_metrics(trace)
    assert np.allclose(v, [1.0, np.hypot(1, 0.1), 1.2, np.hypot(0.8, 0.4)])
    assert len(la) == 3 and len(laa) == 2
    assert np.isclose(ra[0], abs(0.1 * -1.0 / 1.001))  # his + 0.001 in the unit vector
    from trajrobust.datasets.limits import PhysicalLimits

    loose = PhysicalLimits(speed=100.0, lon_acc=100.0, lat_acc=100.0, lon_jerk=1e4, lat_jerk=1e4)
    assert violations(trace, trace + 0.5, None, 0.5, loose, 1.0) == []
    assert violations(trace, trace + 2.0, None, 0.5, loose, 1.0)[0].startswith("deviation")


def test_the_paper_setting_is_pinned_and_overrides_are_checked():
    from dataclasses import replace

    from trajrobust.presets import QUICK
    from trajrobust.settings import for_dataset

    odd = replace(SMOKE.eval_attack, feasibility="history", sign_gradient=True, eot_samples=4)
    paper = setting_budget(odd, "paper")
    assert (paper.feasibility, paper.sign_gradient, paper.eot_samples, paper.optimizer) == ("joined", False, 1, "zhang")
    # ApolloScape's tuned optimiser settings, overridable by a --set of either kind
    assert for_dataset(QUICK, "apolloscape").eval_attack.smooth_frames == 0.625
    assert for_dataset(QUICK, "apolloscape", ["eval_attack.smooth_frames=2"]).eval_attack.smooth_frames == 2.0
    assert for_dataset(QUICK, "synthetic", ['dataset_attack={"synthetic": {"step_m": 0.25}}']).eval_attack.step_m == 0.25
    for bad, match in ((['dataset_attack={"synthetic": {"bogus": 1}}'], "no field bogus"),
                       (['dataset_attack={"synthetic": {"step_m": "x"}}'], "takes a number"),
                       (["eval_attack.subset=0"], "subset must be"), (["model.frame_frames=1"], "frame_frames")):
        with pytest.raises(ValueError, match=match):
            for_dataset(QUICK, "synthetic", bad)
