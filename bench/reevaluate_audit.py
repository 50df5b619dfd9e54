"""``bench verify`` for a card's audit: the worst case of ``bench audit`` (:mod:`trajrobust.audit`).

The audits that count for the card are the report's own (:func:`trajrobust.report.audit_report._audit`:
per seed and train attack, the audit of the cell's model key), read from the export beside the
card (``audits.json`` and its per-scenario records, :mod:`trajrobust.store.audit_records`). Two
steps, as for the card's cells:

1. :func:`check_audit`, its numbers are its records': each audit's summary (every member's and the
   worst case's mean attacked and benign metric, added error, success rate, infeasible count,
   wins), its per-scenario worst case (the best feasible member of each scenario, recomputed by
   the audit's own function) and its masking flags (recomputed from those means, with the audit's
   budget curves and finite-difference check) must be what its records give; then the card's
   audit (worst-case robust error, per seed, flagged, seeds, members, budget) must be what the
   report's own function gives from them. An audit without its run or its records in the export
   fails, naming what is missing.
2. :func:`reevaluate_audit`, its records come from its models: the configuration is re-created
   from the card (as :mod:`trajrobust.reevaluate` does), and its evaluation budget must be both
   the card's declared audit budget and the one the audit logged; every member's population of
   records (and the worst case's) must be exactly the scenarios the configuration draws; then the
   shipped weights are attacked again by every member on a keyed sample of those scenarios (the
   same ``--sample`` and ``--draw`` as the cells', plus the 2 that pull each member's mean most
   each way), and each scenario's attacked and benign metric, success, feasibility and
   perturbation size, and the worst case over the re-run members, are compared with the records
   at the scenario tolerance. The finite-difference check (flag F) is re-run; the budget curves
   (flag B) are re-run when the sample is every scenario (``--full``, or a subset that small).
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np

from trajrobust.checks import TOLERANCES, Check, block_checks, close
from trajrobust.reevaluate import (
    SCENARIO_TOLERANCE,
    _compare,
    declared_check,
    _plain,
    _runner,
    population_check,
    range_check,
    report_data,
    report_data_or_none,
    rerun_shipped,
    sample_ids,
    side_run_missing,
    with_extremes,
)
from trajrobust.store.audit_records import AUDIT_RECORD_COLUMNS, MANIFEST_KEY

#: the summary fields of an audit that its records give (not its timings)
SUMMARY_KEYS = ("scenarios", "benign", "attacked", "added", "success_rate", "infeasible", "wins")
#: what each member's re-run is compared on, scenario by scenario; the worst case's
MEMBER_COLUMNS = ("attack_metric_adv", "attack_metric_benign", "success", "feasible", "max_deviation_m")
WORST_COLUMNS = ("attack_metric_adv", "success")


def _audited(entry: dict[str, Any], data: Any) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
    """(card model, the audit that counts for it or None) for every model of an audited seed: the
    card's audit seeds and those the export audits in full (a card that hides one is still checked;
    a seed audited for some train attacks only counts for no card, as in the report)."""
    from trajrobust.report.audit_report import _audit, worst_case_robust_error

    full = worst_case_robust_error(data, entry["dataset"], entry["defense"]) or {"per_seed": {}}
    seeds = {int(s) for s in (entry["audit"].get("seeds") or [])} | {int(s) for s in full["per_seed"]}
    return [(m, _audit(data, entry["dataset"], entry["defense"], m["train_attack"], int(m["seed"])))
            for m in entry["card"].get("models") or [] if int(m["seed"]) in seeds]


def _settings(logged: dict[str, Any]) -> Any:
    """The audit's settings as it logged them (lists back to tuples)."""
    from trajrobust.audit import AuditSettings

    names = {f.name for f in dataclasses.fields(AuditSettings)}
    return AuditSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in logged.items() if k in names})


def _label(m: dict[str, Any]) -> str:
    return f"seed {m['seed']}, {m['train_attack']}: audit"


def check_audit(entry: dict[str, Any], export: Path) -> list[Any]:
    """Step 1 (module doc): the card's audit and each audit's summary, worst case and flags, from
    the exported audit records."""
    if not entry.get("audit"):
        return []
    try:
        data = report_data(entry, export)
    except (ValueError, FileNotFoundError) as exc:  # check_card_numbers names it too; the audit is not checked
        return [Check(f"the card's audit: its runs in {export}", "readable", str(exc), "exact", False)]
    out: list[Any] = []
    recomputed: dict[str, tuple[list[dict[str, Any]], bool]] = {}
    tau = float(entry["card"]["threat_model"]["success_tau_m"])
    for m, a in _audited(entry, data):
        if a is None:
            out.append(side_run_missing(_label(m), f"its audit run in {export.name}/audits.json (of model "
                                        f"{m['model_key']})", export))
            continue
        run_id = str(a["run_id"])
        rec = data.source.audit_records(run_id)
        if rec is None:
            out.append(side_run_missing(_label(m), run_id[:8], export, MANIFEST_KEY))
            continue
        rows, summary, flagged = _from_records(_label(m), a["doc"], rec, tau)
        out += rows
        if summary is not None:
            recomputed[run_id] = (summary, flagged)
    return out + _card_audit(entry, data, recomputed)


def _from_records(label: str, doc: dict[str, Any], rec: Any, tau: float) -> tuple[list[Any], Any, Any]:
    """One audit's summary, worst case and flags recomputed from its records by the audit's own
    functions: (failed checks or one passed row, the summary rows, flagged)."""
    from trajrobust.audit import MEMBERS, _flags, _summarise, _worst_case

    tol = TOLERANCES["card"][0]
    logged = doc.get("settings") or {}
    names = list(logged.get("members") or [])
    missing = [c for c in AUDIT_RECORD_COLUMNS if c not in rec.columns]
    if missing:  # an export from before a column was kept: the worst case cannot be recomputed
        return [Check(f"{label}: its records' columns in the export", "all", f"missing {', '.join(missing)}",
                      "exact", False)], None, None
    try:
        settings = _settings(logged)
    except (TypeError, ValueError) as exc:
        return [Check(f"{label}: its logged settings", "valid", str(exc), "exact", False)], None, None
    out, summary, flags = [], [], {}
    pgd = next(x for x in MEMBERS if x.name == "pgd")
    for o in settings.objectives:
        sign = float(pgd.attack_for(o).metric_sign)  # every member judges by the same metric
        mine = rec[rec["objective"] == o]
        per_member = {n: mine[mine["member"] == n].reset_index(drop=True) for n in names}
        try:
            worst = _worst_case(per_member, sign, tau).set_index("scenario_id")
        except (RuntimeError, KeyError, ValueError) as exc:  # members of other scenarios, or none
            out.append(Check(f"{label}: {o}: every member's records, of the same scenarios", "present", str(exc),
                             "exact", False))
            continue
        exported = mine[mine["member"] == "worst"].set_index("scenario_id")
        if sorted(exported.index) != sorted(worst.index):
            out.append(Check(f"{label}: {o}: worst case: its records are the members' scenarios", len(worst),
                             len(exported), "exact", False))
            continue
        for sid in worst.index:  # the exported worst case is the best feasible member, scenario by scenario
            for c in ("attack_metric_adv", "success", "winner"):
                want, got = exported.at[sid, c], worst.at[sid, c]
                if not close(float(want) if c != "winner" else want, float(got) if c != "winner" else got, tol):
                    out.append(Check(f"{label}: {o}: worst case of scenario {sid}: {c} = the best feasible member's",
                                     want, got, "card", False))
        rows = _summarise(o, per_member, worst.reset_index(), sign)
        for r in rows:
            logged_row = next((x for x in doc.get("summary") or [] if (x.get("objective"), x.get("member"))
                               == (o, r["member"])), {})
            for k in SUMMARY_KEYS:
                if not close(logged_row.get(k), r[k], tol):
                    out.append(Check(f"{label}: {o}: {r['member']}: {k} = its records'", logged_row.get(k),
                                     round(float(r[k]), 6), "card", False))
        try:
            flags[o] = _flags(o, rows, (doc.get("curves") or {})[o], (doc.get("checks") or {})[o], per_member,
                              sign, settings)
        except KeyError as exc:
            out.append(Check(f"{label}: {o}: its budget curves and finite-difference check", "logged",
                             f"missing {exc}", "exact", False))
            continue
        for k, v in flags[o].items():
            if bool((doc.get("flags") or {}).get(o, {}).get(k)) != v:
                out.append(Check(f"{label}: {o}: flag {k} = its records'", (doc.get("flags") or {}).get(o, {}).get(k),
                                 v, "exact", False))
        summary += rows
    flagged = any(any(f.values()) for f in flags.values())
    if bool(doc.get("flagged")) != flagged:
        out.append(Check(f"{label}: flagged = its records'", doc.get("flagged"), flagged, "exact", False))
    if not out:
        out.append(Check(f"{label}: its summary, worst case and flags = its {len(rec)} records'", "all",
                         "all equal", "card", True))
    return out, summary, flagged


def _card_audit(entry: dict[str, Any], data: Any,
                recomputed: dict[str, tuple[list[dict[str, Any]], bool]]) -> list[Any]:
    """The card's audit block against the report's function on the audits whose summaries and flags
    are the ones their records give."""
    from trajrobust.report.audit_report import worst_case_robust_error
    from trajrobust.report.stats import round6

    view = copy.copy(data)  # the report's data, each audit's document as its records give it
    view.audits = [a if str(a.get("run_id")) not in recomputed else
                   {**a, "doc": {**a["doc"], "summary": recomputed[str(a["run_id"])][0],
                                 "flagged": recomputed[str(a["run_id"])][1]}} for a in data.audits]
    au = worst_case_robust_error(view, entry["dataset"], entry["defense"])
    what = "the report's, from the audit records"
    if au is None:
        return [Check(f"audit.worst_case_robust_error = {what}", entry["audit"].get("worst_case_robust_error"),
                      "none (no seed has every audit it needs)", "exact", False)]
    mine = {"worst_case_robust_error": round6(au["mean"]),
            "per_seed": {str(k): round6(v) for k, v in au["per_seed"].items()}, "seeds": sorted(au["per_seed"]),
            "flagged": au["flagged"], "members": au["members"], "budget": au.get("budget")}
    return block_checks({k: entry["audit"].get(k) for k in mine}, mine, "audit", what,
                        "the card's audit (worst case, per seed, flagged, seeds, members, budget)")


def reevaluate_audit(entry: dict[str, Any], layout: Any, *, seeds: list[int] | None, sample: int | None,
                     cache_dir: Path, device: str, progress: bool, draw: int = 0,
                     say: Callable[[str], None] = lambda _: None, root: Path | None = None) -> list[Any]:
    """Step 2 (module doc) for every audited model of ``seeds`` (default all); an audit whose run or
    records are missing is failed by :func:`check_audit`, one whose weights are missing here."""
    data = report_data_or_none(entry, layout.export) if entry.get("audit") else None
    if data is None:  # no audit, or an export check_audit failed, naming why
        return []
    out: list[Any] = []
    for m, a in _audited(entry, data):
        rec = data.source.audit_records(str(a["run_id"])) if a is not None else None
        incomplete = rec is None or any(c not in rec.columns for c in AUDIT_RECORD_COLUMNS)
        if incomplete or (seeds and int(m["seed"]) not in seeds):
            continue  # an audit without its run, records or their columns: check_audit failed it, naming it
        out += rerun_shipped(_label(m), m, layout, "an audited model ships its weights", "re-evaluating its members",
                             lambda path, m=m, a=a, rec=rec: _reevaluate_one(
                                 entry, m, a["doc"], rec, path, sample=sample, cache_dir=cache_dir, device=device,
                                 progress=progress, draw=draw, root=root), say)
    return out


def _budget_checks(label: str, entry: dict[str, Any], doc: dict[str, Any], budget: Any) -> list[Any]:
    """The card's declared audit budget and the audit's logged one, each the re-created configuration's."""
    from trajrobust.runkey import at_key_precision

    here = at_key_precision(_plain(budget.to_json()))
    out = []
    for what, claimed in (("the card's declared", entry["audit"].get("budget")),
                          ("the audit's logged", (doc.get("settings") or {}).get("budget"))):
        claimed = at_key_precision(_plain(claimed)) if isinstance(claimed, dict) else {"budget": claimed}
        out.append(declared_check(f"{label}: {what} audit budget is the configuration's", here, claimed))
    return out


def _reevaluate_one(entry: dict[str, Any], m: dict[str, Any], doc: dict[str, Any], rec: Any, weights: Path, *,
                    sample: int | None, cache_dir: Path, device: str, progress: bool, draw: int,
                    root: Path | None) -> list[Any]:
    from trajrobust.api import ScenarioSet
    from trajrobust.audit import _worst_case, gradient_check, members_for
    from trajrobust.checkpoint import load_weights
    from trajrobust.evaluate import attack_population, evaluate_attack
    from trajrobust.predictor import DefendedPredictor

    label, seed = _label(m), int(m["seed"])
    runner = _runner(entry, m, cache_dir=cache_dir, device=device, progress=progress, root=root)
    budget, p = runner.preset.eval_attack, runner.preset
    out = _budget_checks(label, entry, doc, budget)
    defense = runner.defense(entry["defense"])
    logged = list((doc.get("settings") or {}).get("members") or [])
    try:
        settings = _settings(doc.get("settings") or {})
        members = members_for(defense, settings)
    except (TypeError, ValueError) as exc:
        return out + [Check(f"{label}: its logged settings", "valid", str(exc), "exact", False)]
    names = [x.name for x in members]
    out.append(Check(f"{label}: its members, those of its settings that apply to the defense", logged, names,
                     "exact", logged == names))
    if not all(c.ok for c in out):
        return out
    predictor = DefendedPredictor(load_weights(runner._network(defense), weights, runner.device).eval(), defense)
    test, tau = runner.split("test"), float(runner.cfg.success_tau_m)
    by_id = {s.scenario_id: s for s in test.scenarios}
    ev = dict(batch_size=p.eval_batch_size, num_scales=p.model.num_scales, device=runner.device)
    drawn = [test.scenarios[i].scenario_id for i in attack_population(test, budget, seed)[0]]
    key = {"verify": entry["defense"], "seed": seed, "train_attack": m["train_attack"], "draw": draw, "audit": True}
    for o in settings.objectives:
        mine, chosen, ok = rec[rec["objective"] == o], set(), True
        for name in [*names, "worst"]:
            rows = mine[mine["member"] == name]
            every = [str(i) for i in rows["scenario_id"]]
            out.append(population_check(f"{label}: {o}: {name}", every, drawn))
            out.append(range_check(f"{label}: {o}: {name}", rows[["success", "max_deviation_m"]], float(budget.eps_m)))
            ok = ok and out[-1].ok and out[-2].ok
            if ok:
                chosen |= set(with_extremes(every, rows["attack_metric_adv"],
                                            sample_ids(every, sample, {**key, "objective": o, "member": name})))
        if not ok or not chosen:
            continue
        ids = [i for i in drawn if i in chosen]
        sub = ScenarioSet(**{**test.__dict__, "scenarios": [by_id[i] for i in ids]})
        sign = float(members[0].attack_for(o).metric_sign)
        # each member under its own budget (the re-created one with the member's changes), on the sample
        got = {x.name: evaluate_attack(predictor, sub, x.attack_for(o),
                                       dataclasses.replace(x.budget_for(budget), subset=None), seed=seed, tau_m=tau,
                                       progress=False, audit=True, **ev) for x in members}
        for name in names:
            out += _compare(f"{label}: {o}: {name}", mine[mine["member"] == name].set_index("scenario_id"),
                            got[name].records.set_index("scenario_id"), ids, list(MEMBER_COLUMNS))
        worst = _worst_case({n: got[n].records for n in names}, sign, tau).set_index("scenario_id")
        out += _compare(f"{label}: {o}: worst", mine[mine["member"] == "worst"].set_index("scenario_id"), worst, ids,
                        list(WORST_COLUMNS))
        if len(ids) == len(drawn):  # every scenario re-run: the members' mean budget curves too (flag B)
            out += _curves(f"{label}: {o}", (doc.get("curves") or {}).get(o) or {}, got)
        if not defense.randomized:  # the audit skips it for a randomised path (its noise, not masking)
            fd = gradient_check(predictor, test, o, settings, seed=seed, num_scales=p.model.num_scales,
                                device=runner.device)
            flag, want = not fd["median_rel_error"] <= settings.fd_tolerance, ((doc.get("checks") or {}).get(o) or {})
            logged_flag = bool(((doc.get("flags") or {}).get(o) or {}).get("gradient_mismatch"))
            out.append(Check(f"{label}: {o}: flag gradient_mismatch, finite differences vs autograd re-run (median "
                             f"relative error {want.get('median_rel_error', float('nan')):.3g} logged, "
                             f"{fd['median_rel_error']:.3g} re-run)", logged_flag, flag, "exact", logged_flag == flag))
    return out


def _curves(label: str, logged: dict[str, Any], got: dict[str, Any]) -> list[Any]:
    """Each member's mean budget curves (iterations, restarts), re-run on every scenario."""
    out = []
    for name, outcome in got.items():
        gaps = []
        for k, array in (("iterations", "metric_by_iteration"), ("restarts", "metric_by_restarts")):
            want = np.asarray((logged.get(name) or {}).get(k) or [], dtype=float)
            here = np.nanmean(outcome.arrays[array], axis=0) if len(outcome.records) else np.zeros(0)
            gaps.append(float(np.nanmax(np.abs(want - here))) if want.shape == here.shape and want.size else np.inf)
        worst = max(gaps)
        out.append(Check(f"{label}: {name}: budget curves (iterations, restarts), every scenario", "logged",
                         "re-run", "scenario", worst <= SCENARIO_TOLERANCE, worst=worst))
    return out
