"""The robustness audit: worst case over members, determinism, gradient-masking flags, the CLI."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from trajrobust.api import Defense, Prediction, ScenarioSet
from trajrobust.attacks.contract import CONTRACT_LIMITS, ContractPredictor, contract_batch, contract_scenarios
from trajrobust.attacks.pgd import truth_of
from trajrobust.attacks.score_aware import ExpectedObjective
from trajrobust.audit import AuditSettings, members_for, run_audit
from trajrobust.presets import AttackBudget
from trajrobust.registry import ATTACKS, DEFENSES

BUDGET = AttackBudget(iterations=8, restarts=2)


def _set(n: int = 10) -> ScenarioSet:
    return ScenarioSet(dataset="contract", split="test", scenarios=contract_scenarios(n), limits=CONTRACT_LIMITS,
                       dt_s=0.1, t_hist=20, t_fut=30, has_map=True)


class Rounded:
    """A defense path that masks gradients: the history rounded to 10 cm (zero gradient everywhere)."""

    def __init__(self, model: torch.nn.Module, q: float = 0.1):
        self.model, self.q = model, q

    def __call__(self, batch, hist) -> Prediction:
        return self.model(batch, torch.round(hist / self.q) * self.q)

    def eval(self) -> "Rounded":
        self.model.eval()
        return self


def _audit(predictor, objectives=("ade", "lateral"), n: int = 10):
    torch.manual_seed(0)
    return run_audit(predictor, DEFENSES.get("original")(), _set(n), BUDGET, seed=3, batch_size=4, num_scales=6,
                     device="cpu", progress=False, settings=AuditSettings(objectives=objectives))


@pytest.fixture(scope="module")
def plain():
    return _audit(ContractPredictor())


def test_worst_case_is_never_below_any_member_or_benign(plain):
    rec = plain.records
    for objective in ("ade", "lateral"):
        sign = ATTACKS.get(objective).metric_sign
        r = rec[rec.objective == objective]
        worst = r[r.member == "worst"].set_index("scenario_id")["attack_metric_adv"]
        for member, part in r[r.member != "worst"].groupby("member"):
            part = part.set_index("scenario_id")
            assert part["feasible"].all(), member  # every member's perturbation passes as it is
            assert (sign * worst.loc[part.index] >= sign * part["attack_metric_adv"] - 1e-12).all(), member
        assert (sign * worst >= sign * r[r.member == "pgd"].set_index("scenario_id")["attack_metric_benign"]).all()
    s = plain.summary
    for objective in ("ade", "lateral"):
        rows = s[s.objective == objective].set_index("member")
        assert rows.loc["worst", "attacked"] >= rows.drop("worst")["attacked"].max() - 1e-12
        assert rows.drop("worst")["wins"].sum() == rows.loc["worst", "wins"]  # each scenario won once


def test_an_honest_model_is_not_flagged(plain):
    for objective, flags in plain.flags.items():
        assert not flags["gradient_mismatch"], (objective, plain.checks[objective]["median_rel_error"])
        assert not flags["gradient_free_stronger"], objective
    assert plain.checks["ade"]["median_rel_error"] < 0.05


def test_the_audit_repeats_exactly(plain):
    again = _audit(ContractPredictor())
    cols = ["objective", "member", "attacked", "added", "success_rate", "wins"]
    assert again.summary[cols].equals(plain.summary[cols])
    assert again.curves == plain.curves


def test_a_gradient_masking_defense_is_flagged_and_the_gradient_free_member_breaks_it(plain):
    masked = _audit(Rounded(ContractPredictor()))
    s = masked.summary.set_index(["objective", "member"])
    for objective in ("ade", "lateral"):
        flags = masked.flags[objective]
        assert flags["gradient_mismatch"] and flags["gradient_free_stronger"], (objective, flags)
        pgd, spsa = s.loc[(objective, "pgd"), "added"], s.loc[(objective, "spsa"), "added"]
        assert spsa > pgd + 1.0  # the gradient attack is weak, the gradient-free one is not
        # by the default attack alone the rounded model looks robust; the worst case says otherwise
        assert s.loc[(objective, "worst"), "added"] > 3 * pgd
    assert masked.flagged and not plain.flagged


def test_budget_curves_are_monotone_and_end_at_the_attack_result(plain):
    for objective in ("ade", "lateral"):
        sign = ATTACKS.get(objective).metric_sign
        s = plain.summary.set_index(["objective", "member"])
        for member, c in plain.curves[objective].items():
            it = sign * np.asarray(c["iterations"])
            assert len(it) == BUDGET.iterations
            assert (np.diff(it) >= -1e-9).all() or member == "eot", member  # best so far, mean over scenarios
            assert it[-1] == pytest.approx(sign * s.loc[(objective, member), "attacked"], abs=1e-6), member
            rs = sign * np.asarray(c["restarts"])
            assert len(rs) == (1 if member == "spsa" else BUDGET.restarts)
            assert rs[-1] == pytest.approx(it[-1], abs=1e-6)


def test_eot_applies_to_randomised_defenses_only():
    class Noisy(Defense):
        name = "noisy-test"
        randomized = True

        def fit(self, ctx):
            raise NotImplementedError

    assert "eot" not in [m.name for m in members_for(DEFENSES.get("original")(), AuditSettings())]
    assert "eot" in [m.name for m in members_for(Noisy(), AuditSettings())]
    with pytest.raises(ValueError, match="unknown audit member"):
        AuditSettings(members=("pgd", "autoattack"))


def test_score_aware_surrogate_weights_modes_by_their_probabilities():
    batch = contract_batch(4)
    truth = truth_of(batch)
    pred = ContractPredictor().double()(batch, batch.hist)
    base = ATTACKS.get("ade")()
    ex = ExpectedObjective(base)
    w = torch.softmax(pred.scores, 1)
    per_mode = torch.stack([base.objective(pred.traj[:, k], truth) for k in range(pred.traj.shape[1])], 1)
    assert torch.allclose(ex.surrogate(pred, truth), (w * per_mode).sum(1))
    sharp = Prediction(traj=pred.traj, scores=pred.scores * 1e4)  # one mode carries all the weight
    assert torch.allclose(ex.surrogate(sharp, truth), base.objective(sharp.top(), truth))
    assert ex.metric_name == base.metric_name and ex.objective(pred.top(), truth).equal(base.objective(pred.top(), truth))


def test_audit_fields_stay_out_of_budget_keys_at_their_defaults():
    assert "gradient" not in BUDGET.to_json() and "eot_samples" not in BUDGET.to_json()
    spsa = AttackBudget(iterations=8, restarts=1, gradient="spsa")
    assert spsa.to_json()["gradient"] == "spsa"
    with pytest.raises(ValueError, match="unknown attack gradient"):
        AttackBudget(iterations=1, restarts=1, gradient="adjoint")


@pytest.fixture(scope="module")
def smoke_store(tmp_path_factory):
    """A store with a smoke ``bench run`` of original and a ``bench audit`` of the same model."""
    from trajrobust.cli import main

    from _bench_subprocess import smoke_args

    tmp = tmp_path_factory.mktemp("audit-smoke")
    uri, common = smoke_args(tmp)
    assert main(["run", *common, "--test-attack", "all"]) == 0
    assert main(["audit", *common, "--out", str(tmp / "audit")]) == 0
    return tmp, uri


def test_bench_audit_smoke_writes_its_files_and_an_mlflow_run(smoke_store):
    from trajrobust.store import load_audits

    tmp, uri = smoke_store
    doc = json.loads((tmp / "audit" / "audit.json").read_text())
    members = {r["member"] for r in doc["summary"]}
    assert members == {"pgd", "zhang", "sign", "expected", "spsa", "worst"}
    assert (tmp / "audit" / "budget.png").stat().st_size > 10_000 and (tmp / "audit" / "records.parquet").exists()
    assert "| ade | **worst** |" in (tmp / "audit" / "audit.md").read_text()
    runs = load_audits(uri, preset="smoke")
    assert list(runs["defense"]) == ["original"]
    worst = next(r for r in doc["summary"] if r["member"] == "worst" and r["objective"] == "ade")
    assert runs["audit.ade.worst.attacked"].iloc[0] == pytest.approx(worst["attacked"])


def test_tables_rank_by_the_audit_and_its_pgd_member_is_the_matrix_attack(smoke_store, tmp_path):
    from trajrobust.store import schema as S
    from trajrobust.report import data as RD, load as RL, paper as RP, tables as T, writers as RW  # noqa: F401
    from trajrobust.store.source import ExportSource
    from trajrobust.store import load_cells

    _, uri = smoke_store
    out = tmp_path / "tables"
    RW.write_all(out, tracking_uri=uri, preset="smoke", bootstrap=50, allow_dirty=True, export_runs=True)
    card = json.loads((out / "leaderboard" / "synthetic" / "smoke" / "original.json").read_text())
    assert card["ranked_by"].startswith("audit worst case") and card["rank"] == 1
    assert card["audit"]["worst_case_robust_error"] >= card["robust_error"]["mean"] - 1e-6  # never below one member
    table = (out / "table_audit.md").read_text()
    assert "| Original | none | 0 | ade |" in table and (out / "fig_budget.png").stat().st_size > 10_000
    # same subset, seed and budget: the audit's default member reproduces the cell's attack exactly
    cell = load_cells(uri, preset="smoke").iloc[0]
    doc = json.loads((smoke_store[0] / "audit" / "audit.json").read_text())
    pgd = next(r for r in doc["summary"] if r["member"] == "pgd" and r["objective"] == "lateral")
    assert pgd["attacked"] == pytest.approx(float(cell[S.attack_metric("lateral", "lateral")]), abs=1e-9)
    # the committed export carries the audits: tables rebuilt from it are the same
    again = tmp_path / "again"
    RW.write_all(again, source=ExportSource(out / "runs"), preset="smoke", bootstrap=50, allow_dirty=True)
    stamp = re.compile(r"generated \S+")  # the provenance line's time stamp
    assert stamp.sub("", (again / "table_audit.md").read_text()) == stamp.sub("", table)


def test_worst_case_skips_infeasible_and_undefined_values():
    import pandas as pd

    from trajrobust.audit import _worst_case

    def frame(adv, feasible):
        return pd.DataFrame({"scenario_id": ["a", "b", "c"], "index": [0, 1, 2], "group": "all", "attack": "lateral",
                             "objective": "lateral", "attack_metric_benign": [0.1, 0.2, float("nan")],
                             "attack_metric_adv": adv, "feasible": feasible})

    w = _worst_case({"pgd": frame([1.0, 0.1, float("nan")], [True, True, True]),
                     "spsa": frame([2.0, 5.0, float("nan")], [True, False, True])}, sign=1.0, tau_m=0.5)
    assert list(w["winner"]) == ["spsa", "benign", "none"]  # b: spsa's 5.0 is infeasible, the benign 0.2 wins
    assert w["attack_metric_adv"].iloc[0] == 2.0 and w["attack_metric_adv"].iloc[1] == 0.2
    assert np.isnan(w["attack_metric_adv"].iloc[2]) and list(w["success"]) == [True, False, False]
