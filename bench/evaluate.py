"""Evaluation: benign metrics on the test split and attacked metrics on its seeded attack subset.

Per-scenario results are a DataFrame (one row per scenario and attack, ``attack == "none"`` for
benign) so tracking, tables and bootstrap intervals all read the same records.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from trajrobust.api import Attack, ScenarioSet
from trajrobust.hashing import stable_hash
from trajrobust.metrics import Truth, constant_velocity, directions, per_scenario
from trajrobust.planning import PlanningRule, lane_impact
from trajrobust.planning import summarise as summarise_planning
from trajrobust.presets import AttackBudget
from trajrobust.progress import bar_disabled
from trajrobust.train import batches

METRICS = ("ade", "fde", "lateral", "longitudinal", "min_ade", "min_fde", "miss")


def truth_of(batch) -> Truth:
    return directions(batch.fut, batch.hist[:, -1], batch.heading, batch.hist[:, -2])


def attack_subset(scenario_ids: list[str], budget: AttackBudget, seed: int) -> np.ndarray:
    """The fixed, seeded subset of scenario positions an evaluation attack runs on (sorted;
    chosen by hashed scenario id, so it does not depend on the split's order)."""
    n = len(scenario_ids)
    if budget.subset is None or budget.subset >= n:
        return np.arange(n)
    keys = [stable_hash({"attack_subset": seed, "scenario": sid}) for sid in scenario_ids]
    return np.sort(np.array(sorted(range(n), key=lambda i: (keys[i], i))[:budget.subset], dtype=np.int64))


def _groups(test_set: ScenarioSet, idx: np.ndarray) -> list[str]:
    return [str(test_set.scenarios[i].diagnostics.get("maneuver_group", "all")) for i in idx]


def evaluate_benign(predictor: Any, test_set: ScenarioSet, *, batch_size: int, num_scales: int,
                    device: torch.device | str, progress: bool = True) -> pd.DataFrame:
    """Top-mode metrics of the predictor and of the constant-velocity baseline, per scenario."""
    rows = []
    predictor.eval()
    n_batches = -(-len(test_set) // batch_size)
    for idx, b in tqdm(batches(test_set, batch_size, num_scales, device=device), total=n_batches,
                       desc="benign evaluation", leave=False, disable=bar_disabled(progress)):
        with torch.no_grad():
            p = predictor(b, b.hist)
            truth = truth_of(b)
            m = per_scenario(p.top().double(), p.traj.double(), truth)
            cv = constant_velocity(b.hist.double(), b.fut.shape[1], b.dt.double())
            mcv = per_scenario(cv, cv[:, None], truth)
        ok = b.has_fut.cpu().numpy()
        for k, i in enumerate(idx):
            if not ok[k]:
                continue
            row = {"scenario_id": test_set.scenarios[i].scenario_id, "index": int(i),
                   "group": _groups(test_set, [i])[0], "attack": "none"}
            row.update({name: float(m[name][k]) for name in METRICS})
            row.update({f"cv_{name}": float(mcv[name][k]) for name in ("ade", "fde")})
            rows.append(row)
    return pd.DataFrame(rows)


@dataclass
class AttackOutcome:
    records: pd.DataFrame  # per scenario: benign and attacked metrics, theta, deviation, success
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # the --export arrays
    seconds: float = 0.0
    # of the split's scenarios with a future: how many, how many benign traces break the limits, how
    # many were left out of the draw (the over-limit ones under AttackBudget.over_limits == "exclude")
    counts: dict[str, int] = field(default_factory=dict)


def attack_population(test_set: ScenarioSet, budget: AttackBudget,
                      seed: int) -> tuple[np.ndarray, int, int, np.ndarray]:
    """The positions of the scenarios an evaluation attack runs on (those with a future, less the
    over-limits ones where the budget excludes them, then the seeded subset: what a run's records of
    that attack must hold, each once), the counts of usable and over-limits scenarios, and each
    scenario's over-limits flag."""
    usable = np.array([i for i, s in enumerate(test_set.scenarios) if s.has_future], dtype=np.int64)
    over = over_limits_flags(test_set, budget)
    n_usable, n_over = len(usable), int(sum(over[int(i)] for i in usable))
    if budget.over_limits == "exclude":  # never drawn, counted in the summary: nothing silently lost
        usable = np.array([i for i in usable if not over[int(i)]], dtype=np.int64)
    drawn = usable[attack_subset([test_set.scenarios[i].scenario_id for i in usable], budget, seed)]
    return drawn, n_usable, n_over, over


def evaluate_attack(predictor: Any, test_set: ScenarioSet, attack_name: "str | Attack", budget: AttackBudget, *,
                    seed: int, batch_size: int, num_scales: int, device: torch.device | str,
                    tau_m: float = 0.5, progress: bool = True, audit: bool = False,
                    planning: PlanningRule | None = None) -> AttackOutcome:
    """Run one attack (a registered name or an instance) on the seeded subset of ``test_set`` and
    measure its effect, on the road too (``planning``, default :class:`PlanningRule`: lane invasion
    and off-road columns, :mod:`trajrobust.planning`). ``audit``: also the budget curves (arrays ``metric_by_iteration``,
    ``metric_by_restarts``) and a re-check that each applied perturbation is feasible as it is
    (record ``feasible``), which the audit's worst case requires."""
    from trajrobust.attacks.pgd import run_attack
    from trajrobust.registry import ATTACKS

    attack = ATTACKS.get(attack_name)() if isinstance(attack_name, str) else attack_name
    attack_name = attack.name
    planning = planning or PlanningRule()
    idx_all, n_usable, n_over, over = attack_population(test_set, budget, seed)
    sub = ScenarioSet(**{**test_set.__dict__, "scenarios": [test_set.scenarios[i] for i in idx_all]})
    rows, arrays = [], {k: [] for k in ("scenario_id", "hist", "adv_hist", "fut", "pred_benign", "pred_adv", "theta",
                                        "metric_by_iteration", "metric_by_restarts")}
    t0 = time.time()
    n_batches = -(-len(sub) // batch_size)
    for local_idx, b in tqdm(batches(sub, batch_size, num_scales, device=device), total=n_batches,
                             desc=f"attack {attack_name}", leave=False, disable=bar_disabled(progress)):
        truth = truth_of(b)
        res = run_attack(predictor, b, attack, budget, test_set.limits, seed=seed, truth=truth)
        pb, pa, measured = measure_perturbation(predictor, b, attack, res.adv_hist, truth, tau_m, planning)
        feasible = _feasible_as_is(b, res.adv_hist, budget, test_set.limits) if audit else None
        anchor = b.anchor.cpu().numpy()[:, None]
        for k, li in enumerate(local_idx):
            i = int(idx_all[li])
            m = measured[k]
            row = {"scenario_id": test_set.scenarios[i].scenario_id, "index": i,
                   "group": _groups(test_set, [i])[0], "attack": attack_name}
            # the records' column order of every earlier run
            row.update({c: m[c] for c in (*METRICS, *(f"adv_{n}" for n in METRICS), "attack_metric_benign",
                                          "attack_metric_adv", "success")})
            row.update({"theta": float(res.theta[k]), "limited": bool(res.limited[k]),
                        "effective_deviation_m": m["effective_deviation_m"], "max_deviation_m": m["max_deviation_m"],
                        "iterations": int(res.iterations[k]), "objective": float(res.objective[k]),
                        "benign_objective": float(res.benign_objective[k])})
            row.update({c: v for c, v in m.items() if c not in row})  # lane invasion and off-road
            row["benign_over_limits"] = bool(over[i])
            if feasible is not None:
                row["feasible"] = bool(feasible[k])
            rows.append(row)
        arrays["scenario_id"] += list(b.scenario_id)
        arrays["hist"].append(b.hist.double().cpu().numpy() + anchor)
        arrays["adv_hist"].append(res.adv_hist.detach().double().cpu().numpy() + anchor)
        arrays["fut"].append(b.fut.double().cpu().numpy() + anchor)
        arrays["pred_benign"].append(pb.top().double().cpu().numpy() + anchor)
        arrays["pred_adv"].append(pa.top().double().cpu().numpy() + anchor)
        arrays["theta"].append(res.theta.double().cpu().numpy())
        if audit:
            arrays["metric_by_iteration"].append(res.metric_by_iteration.cpu().numpy())
            arrays["metric_by_restarts"].append(res.metric_by_restarts.cpu().numpy())
    seconds = time.time() - t0
    out = {"scenario_id": np.array(arrays["scenario_id"], dtype=np.str_)}
    if audit:
        for k in ("metric_by_iteration", "metric_by_restarts"):
            out[k] = np.concatenate(arrays[k]) if arrays[k] else np.zeros((0, 0))
    for k in ("hist", "adv_hist", "fut", "pred_benign", "pred_adv", "theta"):
        out[k] = np.concatenate(arrays[k]) if arrays[k] else np.zeros((0,))
    out["dt"] = np.array(test_set.dt_s)
    # the over-limits scenarios an "exclude" budget never draws
    counts = {"usable": n_usable, "over_limits": n_over, "unattacked": n_over if budget.over_limits == "exclude" else 0}
    return AttackOutcome(records=pd.DataFrame(rows), arrays=out, seconds=seconds, counts=counts)


def over_limits_flags(test_set: ScenarioSet, budget: AttackBudget) -> np.ndarray:
    """(N,) bool per scenario of the split: its benign trace breaks the dataset's limits (the
    history joined to the whole future under the joined rule, as Zhang's check sees it; the
    history alone under the history rule; False without a future)."""
    from trajrobust.datasets.limits import trace_over_limits

    out = np.zeros(len(test_set.scenarios), dtype=bool)
    for i, sc in enumerate(test_set.scenarios):
        if not sc.has_future:
            continue
        xy = sc.hist_xy_m
        if budget.feasibility == "joined":
            xy = np.concatenate([xy, sc.fut_xy_m], axis=0)
        out[i] = trace_over_limits(xy, sc.dt_s, test_set.limits)
    return out


def measure_perturbation(predictor: Any, b: Any, attack: Attack, adv_hist: torch.Tensor, truth: Truth, tau_m: float,
                         planning: PlanningRule) -> tuple[Any, Any, list[dict[str, Any]]]:
    """The benign and perturbed predictions of batch ``b`` and, per scenario, every record column a
    perturbation's effect has (benign and attacked metrics, the attack's own metric, success,
    deviation, lane invasion and off-road); shared by the attack evaluation and the replay of
    exported perturbations (:mod:`trajrobust.replay`)."""
    from trajrobust.attacks.pgd import attack_success

    with torch.no_grad():
        predictor.eval()
        pb = predictor(b, b.hist)
        pa = predictor(b, adv_hist)
        mb = per_scenario(pb.top().double(), pb.traj.double(), truth)
        ma = per_scenario(pa.top().double(), pa.traj.double(), truth)
        mb_att = attack.metric(pb.top().double(), truth)
        ma_att = attack.metric(pa.top().double(), truth)
        success = attack_success(attack, mb_att, ma_att, tau=tau_m)
    dev = (adv_hist - b.hist).detach().norm(dim=-1)
    road = lane_impact(b, pb.top(), pa.top(), planning)
    rows = []
    for k in range(b.size):
        row = {name: float(mb[name][k]) for name in METRICS}
        row.update({f"adv_{name}": float(ma[name][k]) for name in METRICS})
        row.update({"attack_metric_benign": float(mb_att[k]), "attack_metric_adv": float(ma_att[k]),
                    "success": bool(success[k]), "effective_deviation_m": float(dev[k].mean()),
                    "max_deviation_m": float(dev[k].max())})
        row.update({name: float(v[k]) for name, v in road.items()})
        rows.append(row)
    return pb, pa, rows


def _feasible_as_is(b: Any, adv_hist: torch.Tensor, budget: AttackBudget, limits: Any) -> np.ndarray:
    """(B,) bool: the applied perturbation passes the bound and the limits unscaled (theta 1)."""
    from trajrobust.attacks.feasibility import attack_limits, checked_future, feasible_theta, future_over_limits

    fut = checked_future(b.fut, budget.feasibility)
    delta = (adv_hist - b.hist).detach()
    lim = attack_limits(b.hist, b.dt, limits, fut, budget.over_limits)
    theta = feasible_theta(b.hist.detach(), delta, b.dt.double(), budget.eps_m, lim,
                           thetas=torch.ones(1, dtype=torch.float64), fut=fut)
    if budget.over_limits != "raise":  # fixed limits: a benign future over them fails every perturbation
        theta = theta.masked_fill(future_over_limits(b.hist, b.dt, lim, fut), 0.0)
    return ((theta >= 1.0) | ~delta.flatten(1).any(dim=1)).cpu().numpy()


def summarise_attack(rec: pd.DataFrame, attack_name: str, seconds: float,
                     planning: PlanningRule | None = None, counts: dict[str, int] | None = None) -> dict[str, float]:
    """The per-attack line of ``bench run``'s table, with the lane invasion and off-road rates and
    (``counts`` of :class:`AttackOutcome`) the scenarios over the limits and left unattacked."""
    out: dict[str, float] = {"attack": attack_name, "scenarios": len(rec)}
    if counts:
        out["scenarios_over_limits"] = int(counts["over_limits"])
        out["scenarios_unattacked"] = int(counts["unattacked"])
    out["seconds_per_scenario"] = seconds / max(len(rec), 1)
    if rec.empty:  # nothing attackable (every benign trace over the limits): no means, never zeros
        return out
    for name in ("ade", "fde", "lateral", "longitudinal", "min_ade", "miss"):
        out[f"{name}_benign"] = float(rec[name].mean())
        out[f"{name}_adv"] = float(rec[f"adv_{name}"].mean())
    out["success_rate"] = float(rec["success"].mean())
    out["limited_share"] = float(rec["limited"].mean())
    out["effective_deviation_m"] = float(rec["effective_deviation_m"].mean())
    out.update(summarise_planning(rec, planning or PlanningRule()))
    return out


def summarise_benign(rec: pd.DataFrame) -> dict[str, Any]:
    """Overall and per-manoeuvre benign metrics with the constant-velocity ratios."""
    def one(df: pd.DataFrame) -> dict[str, float]:
        d = {name: float(df[name].mean()) for name in METRICS}
        d["cv_ade"] = float(df["cv_ade"].mean())
        d["cv_fde"] = float(df["cv_fde"].mean())
        d["ade_over_cv"] = d["ade"] / d["cv_ade"] if d["cv_ade"] > 0 else float("nan")
        d["min_ade_over_cv"] = d["min_ade"] / d["cv_ade"] if d["cv_ade"] > 0 else float("nan")
        d["scenarios"] = len(df)
        return d
    out = {"all": one(rec)}
    for g, df in rec.groupby("group", sort=True):
        if g != "all":
            out[str(g)] = one(df)
    return out
