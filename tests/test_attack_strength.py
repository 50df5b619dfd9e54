"""Does the attack find what the threat model allows? Strength tests that can fail (issue 11).

(a) an analytic optimum on a predictor whose output is a known function of the history;
(b) a floor on how much of the 1 m budget the evaluation attack spends on the real smoke model;
(c) finite-difference gradient checks of every registered defense's inference path with the real
    smoke models (the attack is only as good as these gradients);
(d) a floor on the train-time attack's success rate on the smoke model.
"""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from trajrobust.api import Prediction
from trajrobust.attacks.pgd import attack_success, run_attack, truth_of
from trajrobust.batch import collate
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.predictor import DefendedPredictor
from trajrobust.presets import AttackBudget
from trajrobust.registry import ATTACKS, DEFENSES
from trajrobust.runner import RunConfig, Runner

from attack_helpers import tiny_batch  # noqa: E402

LOOSE = PhysicalLimits(speed=60.0, lon_acc=80.0, lat_acc=80.0, lon_jerk=2000.0, lat_jerk=2000.0, source="test")


class FollowsLastPoint:
    """Predicts the true future moved with the last observed point: p_t = s_t + (x_T - hist_T).

    The lateral objective is then d_T . mean_t n_t (d_T the perturbation of the last frame), whose
    best value under a per-frame bound eps is eps * |mean_t n_t|, reached by a rigid shift of the
    whole history, which the history-only rule allows (it changes no difference within the history).
    """

    def __call__(self, batch, hist: torch.Tensor) -> Prediction:
        shift = hist[:, -1] - batch.hist[:, -1]
        traj = (batch.fut + shift[:, None])[:, None]
        return Prediction(traj=traj, scores=torch.zeros(traj.shape[:2], dtype=traj.dtype))


def _right_normals(batch) -> torch.Tensor:
    """(B, Tf, 2) right normals of the true direction of travel, computed here from the spec
    (backward differences from the last observed benign point), not by trajrobust.metrics."""
    pts = torch.cat([batch.hist[:, -1:], batch.fut], 1).double()
    u = pts[:, 1:] - pts[:, :-1]
    u = u / u.norm(dim=-1, keepdim=True)
    return torch.stack([u[..., 1], -u[..., 0]], -1)


def test_lateral_attack_reaches_the_analytic_optimum():
    batch = tiny_batch(6, seed=3)
    eps = 1.0
    optimum = eps * _right_normals(batch).mean(1).norm(dim=-1)  # (B,)
    budget = AttackBudget(iterations=30, restarts=1, feasibility="history", eps_m=eps)
    res = run_attack(FollowsLastPoint(), batch, "lateral", budget, LOOSE, seed=0)
    gain = res.objective - res.benign_objective
    assert bool((gain <= optimum + 1e-6).all()), "the attack beat the analytic optimum: the bound leaks"
    ratio = gain / optimum
    assert bool((ratio >= 0.9).all()), f"lateral gain / analytic optimum = {ratio.tolist()}"
    # Zhang's literal optimiser, same budget, for the record: it stays far below (theta^2 progress)
    zhang = run_attack(FollowsLastPoint(), batch, "lateral", replace(budget, optimizer="zhang"), LOOSE, seed=0)
    assert float((zhang.objective - zhang.benign_objective).mean()) < float(gain.mean())


def test_joined_rule_keeps_the_last_point_near_the_real_future():
    """Joined, the same predictor can only be moved as far as the jump into the future allows."""
    batch = tiny_batch(6, seed=3)
    hist_rule = run_attack(FollowsLastPoint(), batch, "lateral",
                           AttackBudget(iterations=30, restarts=1, feasibility="history"), LOOSE, seed=0)
    joined = run_attack(FollowsLastPoint(), batch, "lateral", AttackBudget(iterations=30, restarts=1), LOOSE, seed=0)
    last_h = hist_rule.delta[:, -1].norm(dim=-1)
    last_j = joined.delta[:, -1].norm(dim=-1)
    assert bool((last_j < last_h).all())
    assert float(joined.objective.mean()) > float(joined.benign_objective.mean())


# ---------------------------------------------------------------------------------------------
# On the real smoke models

@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    runner = Runner(RunConfig(preset="smoke", cache_dir=tmp_path_factory.mktemp("strength") / "cache",
                              progress=False, threads=1))
    return runner


def _test_batch(runner: Runner, n: int = 16):
    test = runner.split("test")
    return collate([s for s in test.scenarios if s.has_future][:n], num_scales=runner.preset.model.num_scales), test


@pytest.mark.parametrize("attack", ["ade", "lateral", "longitudinal"])
def test_evaluation_attack_spends_its_budget(smoke, attack):
    """The bound is per frame (||delta_t|| <= 1 m). On the scenarios the default setting attacks
    (benign trace within the dataset's limits, ``over_limits = "exclude"``) a smooth 1 m bump that
    fades out before the future passes at theta >= 0.9, so the budget is reachable; in its 5 smoke
    iterations the evaluation attack takes its most-moved frame at least 0.35 m out on average
    (0.40-0.43 m measured) and spends far more of the budget than Zhang's literal optimiser on the
    same budget (whose box start the limits scale to a few centimetres)."""
    from trajrobust.attacks.feasibility import benign_over_limits, feasible_theta, fixed_limits

    model = smoke.model("original", "none")
    batch, test = _test_batch(smoke, n=24)
    keep = torch.nonzero(~benign_over_limits(batch.hist, batch.dt, test.limits, batch.fut)).flatten()
    assert keep.numel() >= 5
    batch = batch.select(keep)
    budget = smoke.preset.eval_attack
    fut = batch.fut
    t = torch.linspace(0, 1, batch.hist.shape[1], dtype=batch.hist.dtype)
    bump = torch.zeros_like(batch.hist)
    bump[..., 1] = torch.sin(torch.pi * t) ** 4  # peak 1 m, zero with zero slope at both ends
    lim = fixed_limits(batch.hist, test.limits)
    assert bool((feasible_theta(batch.hist, bump, batch.dt, 1.0, lim, fut=fut) >= 0.9).all())
    pred = DefendedPredictor(model, DEFENSES.get("original")())
    res = run_attack(pred, batch, attack, budget, test.limits, seed=0)
    peak = float(res.delta.norm(dim=-1).amax(-1).mean())
    assert peak >= 0.35 * budget.eps_m, f"{attack}: mean peak deviation {peak:.3f} m of the {budget.eps_m} m bound"
    zhang = run_attack(pred, batch, attack, replace(budget, optimizer="zhang"), test.limits, seed=0)
    assert float(res.deviation_m.mean()) > 2.0 * float(zhang.deviation_m.mean())
    assert float(res.delta.norm(dim=-1).amax()) <= budget.eps_m + 1e-6


def test_train_time_attack_succeeds_on_the_smoke_model(smoke):
    """The train-time budget (2 iterations, one restart at smoke) moves about half the training
    samples by more than tau = 0.5 m under the p98.7 limits (0.44-0.69 measured per objective;
    samples over the limits are attacked under their own raised limits): adversarial training
    trains on attacks, not on jitter (at quick, 3 iterations: results/quick/README.md)."""
    model = smoke.model("original", "none")
    train = smoke.split("train")
    batch = collate([s for s in train.scenarios if s.has_future][:32], num_scales=smoke.preset.model.num_scales)
    pred = DefendedPredictor(model, DEFENSES.get("original")())
    rates = {}
    for name in ("ade", "lateral", "longitudinal"):
        attack = ATTACKS.get(name)()
        truth = truth_of(batch)
        res = run_attack(pred, batch, attack, smoke.preset.train_attack, train.limits, seed=0, truth=truth)
        with torch.no_grad():
            mb = attack.metric(pred(batch, batch.hist).top().double(), truth)
            ma = attack.metric(pred(batch, res.adv_hist).top().double(), truth)
        rates[name] = float(attack_success(attack, mb, ma, tau=0.5).double().mean())
    assert min(rates.values()) >= 0.4, rates


def _models_by_kind(runner: Runner) -> dict[str, torch.nn.Module]:
    return {"lanegcn": runner.model("original", "none"), "ssat": runner.model("ssat", "ade")}


@pytest.mark.parametrize("defense", sorted(DEFENSES.names()))
def test_gradient_of_every_defense_matches_finite_differences(smoke, defense):
    """The attack's gradient through each registered defense's whole inference path (preprocessing,
    normalisation, the trained model) against central differences, in float64."""
    d = DEFENSES.get(defense)()
    models = _models_by_kind(smoke)
    if d.model_kind not in models:
        pytest.skip(f"no smoke model of kind {d.model_kind!r}")
    import copy

    model = copy.deepcopy(models[d.model_kind]).double().eval()
    batch, _ = _test_batch(smoke, 6)
    batch = replace(batch, **{f: getattr(batch, f).double() for f in ("hist", "fut", "nbr_hist", "lane_ctrs",
                                                                          "lane_vecs", "lane_attr", "dt")})
    pred = DefendedPredictor(model, d)
    truth = truth_of(batch)
    g = torch.Generator().manual_seed(0)
    x0 = batch.hist + 0.3 * torch.rand(batch.hist.shape, generator=g, dtype=torch.float64)
    dirs = torch.randn(batch.hist.shape, generator=g, dtype=torch.float64)
    for name in ("ade", "lateral"):
        attack = ATTACKS.get(name)()
        x = x0.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(attack.objective(pred(batch, x).top(), truth).sum(), x)
        h = 1e-6
        with torch.no_grad():
            fd = (attack.objective(pred(batch, x0 + h * dirs).top(), truth)
                  - attack.objective(pred(batch, x0 - h * dirs).top(), truth)) / (2 * h)
        an = (grad * dirs).sum((1, 2))
        err = (fd - an).abs() / (an.abs() + fd.abs()).clamp_min(1e-8)
        assert bool((err < 1e-4).all()), f"{defense}/{name}: relative error {err.tolist()}"
        assert bool((grad.abs().sum((1, 2)) > 0).all()), f"{defense}/{name}: a zero gradient"


def test_bench_perf_strength_compares_optimisers_and_rules(smoke, capsys):
    from trajrobust.cli import main

    rc = main(["perf", "strength", "--preset", "smoke", "--attack", "lateral", "--eps", "0.5,1", "--json",
               "--cache-dir", str(smoke.cache_dir)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = {(r["optimizer"], r["feasibility"]): r for r in out["rows"]}
    assert set(rows) == {(o, f) for o in ("projected", "zhang") for f in ("joined", "history")}
    default = rows[("projected", "joined")]
    assert default["effective_deviation_m"] > rows[("zhang", "joined")]["effective_deviation_m"]
    assert default["metric_adv"] > rows[("zhang", "joined")]["metric_adv"]
    curve = sorted(out["budget_curve"], key=lambda r: r["eps_m"])
    assert [r["eps_m"] for r in curve] == [0.5, 1.0]
    assert curve[1]["metric_adv"] >= curve[0]["metric_adv"]  # a larger bound is never used worse here


def test_bench_run_prints_the_train_time_attack_per_epoch(smoke, capsys):
    from trajrobust.cli import main

    args = ["run", "--preset", "smoke", "--defense", "standard-at", "--train-attack", "lateral", "--test-attack",
            "none", "--no-track", "--quiet", "--cache-dir", str(smoke.cache_dir)]
    for _ in range(2):  # trained, then loaded from the cache: the summary is shown both times
        assert main(args) == 0
        out = capsys.readouterr().out
        assert "Train-time attack" in out
        line = next(ln for ln in out.splitlines() if ln.startswith("standard-at-lateral"))
        success, deviation = float(line.split()[2]), float(line.split()[3])
        assert success >= 0.6 and 0.05 < deviation <= 1.0, line
