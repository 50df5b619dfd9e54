"""The leaderboard: one JSON entry per (dataset, preset, defense), rendered to Markdown and HTML.

As RobustBench keeps the paper's ``reported`` number beside its own re-evaluation, an entry keeps
the SSAT paper's Table 2 values beside ours where the paper has the same dataset (``reported``,
else null). Defenses are ranked by robust error (docs/METHOD.md §7): the mean over the paper's
three attacks of the defense's Table 2 cells (for defenses trained under an attack, each cell is
the mean over the three train attacks). Mitigation = 1 - robust error / the original model's, in
percent. With several seeds each seed's value comes first, then mean and standard deviation.

Added error (ours): attacked minus benign on the same scenarios, per attack in its own metric
(ADE, lateral, longitudinal deviation), averaged like robust error. A defense that is merely
biased (predicting 1 m behind looks robust to the forward attack) gains nothing here; one that is
merely inaccurate (a large benign error that an attack barely changes) gains nothing in robust
error. The entry ranks by both and shows the benign ADE of the attacked subset beside the whole
split's, so a reader can subtract.

Its confidence intervals are :mod:`trajrobust.report.stats`'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.io import atomic_write_json, atomic_write_text
from trajrobust.report.audit_report import worst_case_robust_error
from trajrobust.report.certified import certified_block
from trajrobust.report.cards import (
    card_for,
    entry_dir,
    entry_model,
    safe_name,
    validate_entry,
)
from trajrobust.report.data import ATTACKS3, TRAIN_ATTACKS3, ReportData, Stat, per_seed
from trajrobust.report.leaderboard_render import render_markdown
from trajrobust.report.paper import load_paper_tables
from trajrobust.report.stats import (
    BOOTSTRAP_SEED,
    added_point,
    ci95,
    over_seeds,
    paired_bootstrap,
    round6,
    scenario_values,
    seed_draws,
    stat_json,
)
from trajrobust.report.tables import table2_metric
from trajrobust.report.worst_scenario import worst_scenario
from trajrobust.store import schema as S

COLUMNS = (("ade_attack", "ade"), ("lateral_attack", "lateral"), ("longitudinal_attack", "longitudinal"),
           ("benign_ade", "benign"))


def _reported(paper, ds: str, facts: dict[str, Any]) -> dict[str, Any] | None:
    """The paper's Table 2 numbers of a defense it reports (one with a paper row)."""
    if facts["paper_order"] is None:
        return None
    name = facts["label"]
    t2 = paper[(paper["table"] == "table2") & (paper["dataset"] == ds)]
    mine = t2[t2["method"] == name]
    if mine.empty:
        return None
    vals = {c: (float(mine[mine["test_attack"] == ("none" if col == "benign" else col)]["value"].iloc[0])
                if len(mine[mine["test_attack"] == ("none" if col == "benign" else col)]) else None)
            for c, col in COLUMNS}
    re = None if any(vals[c] is None for c, _ in COLUMNS[:3]) else float(np.mean([vals[c] for c, _ in COLUMNS[:3]]))
    orig = t2[t2["method"] == "Original"]
    ore = [float(orig[orig["test_attack"] == a]["value"].iloc[0]) for a in ATTACKS3
           if len(orig[orig["test_attack"] == a])]
    mit = None if re is None or len(ore) != 3 else 100.0 * (1.0 - re / float(np.mean(ore)))
    return {"source": "SSAT paper, Table 2", "dataset": ds, **{k: round6(v) for k, v in vals.items()},
            "robust_error": round6(re), "mitigation_pct": round6(mit)}


def build_entries(data: ReportData, *, bootstrap: int = 1000, bootstrap_seed: int = BOOTSTRAP_SEED) -> list[dict[str, Any]]:
    """The leaderboard entries of every dataset in ``data``, ranked within each dataset."""
    paper = load_paper_tables()
    entries: list[dict[str, Any]] = []
    for ds in data.datasets:
        defenses = data.facts.order(data.defenses(ds))
        seeds = data.seeds(ds)
        cols = {d: {c: per_seed(data, ds, d, table2_metric(col)) for c, col in COLUMNS} for d in defenses}
        re_seed = {d: {s: (None if any(cols[d][c][s] is None for c, _ in COLUMNS[:3])
                           else float(np.mean([cols[d][c][s] for c, _ in COLUMNS[:3]]))) for s in seeds}
                   for d in defenses}
        orig = re_seed.get("original", {})
        mit_seed = {d: {s: (None if re_seed[d][s] is None or orig.get(s) in (None, 0.0)
                            else 100.0 * (1.0 - re_seed[d][s] / orig[s])) for s in seeds} for d in defenses}
        boot, sizes = paired_bootstrap(data, ds, defenses, seeds, bootstrap, bootstrap_seed) if bootstrap > 0 else ({}, {})
        added_boot = (paired_bootstrap(data, ds, defenses, seeds, bootstrap, bootstrap_seed, added=True)[0]
                      if bootstrap > 0 else {})
        ob, oab = boot.get("original", {}), added_boot.get("original", {})
        added_seed = {d: {s: added_point(data, ds, d, s) for s in seeds} for d in defenses}
        group = []
        for d in defenses:
            mine = boot.get(d, {})
            # the seeds with a point estimate; their resamples exist whenever the records do
            used = [s for s in seeds if re_seed[d][s] is not None]
            draws = seed_draws(len(used), bootstrap, bootstrap_seed) if bootstrap > 0 else None
            b = over_seeds(mine, used, draws)
            used_m = [s for s in used if mit_seed[d][s] is not None]
            mit_b = over_seeds({s: 100.0 * (1.0 - mine[s] / ob[s]) for s in used_m if s in mine and s in ob}, used_m,
                                draws if used_m == used else None)
            re = Stat.of(re_seed[d].values())
            added = added_seed[d]
            used_a = [s for s in seeds if added[s] is not None]
            add_b = over_seeds(added_boot.get(d, {}), used_a, draws if used_a == used else None)
            # mitigation on the added error: 1 - (attacked - benign) / Original's, so that a benign bias
            # (an attacked value pulled down by shorter benign predictions) cannot pass for robustness
            mit_add_seed = _mitigation(added, added_seed.get("original", {}))
            used_ma = [s for s in used_a if mit_add_seed[s] is not None]
            mine_a = added_boot.get(d, {})
            mit_add_b = over_seeds({s: 100.0 * (1.0 - mine_a[s] / oab[s]) for s in used_ma if s in mine_a and s in oab},
                                   used_ma, draws if used_ma == used else None)
            subset_benign = Stat.of({s: _subset_benign_ade(data, ds, d, s) for s in seeds}.values())
            group.append({
                # the entry's own seeds (those with a robust error), not the store's
                "dataset": ds, "preset": data.preset, "defense": d, "name": data.facts.label(d), "seeds": used,
                "metrics": {c: stat_json(Stat.of(cols[d][c].values())) for c, _ in COLUMNS},
                "benign_ade_attacked_subset": stat_json(subset_benign),
                "robust_error": {**stat_json(re), "ci95": ci95(b)},
                "added_error": {**stat_json(Stat.of(added.values())), "ci95": ci95(add_b)},
                "mitigation_pct": {**stat_json(Stat.of(mit_seed[d].values())), "ci95": ci95(mit_b)},
                "mitigation_added_pct": {**stat_json(Stat.of(mit_add_seed.values())), "ci95": ci95(mit_add_b)},
                "reported": _reported(paper, ds, data.facts.of(d)),
                "bootstrap": {"resamples": bootstrap, "seed": bootstrap_seed,
                              "scenarios_per_seed": {str(s): n for s, n in sorted(sizes.items())}},
                "metric_schema": S.SCHEMA,
                "planning": _planning(data, ds, d),
                "worst_scenario": worst_scenario(data, ds, d),
                "card": card_for(data, ds, d),
            })
        _attach_audits(data, ds, group)
        for e in group:  # the certified bounds of its models (bench certify), or None; never ranked by
            e["certified"] = certified_block(data, ds, e["defense"]) if data.certified else None
        if "paper" in data.settings():
            _attach_setting(data.for_setting("paper"), ds, group)
        entries += rank_group(group)
    return entries


PAPER_SETTING_NOTE = ("the same cells under the paper setting (Zhang et al.'s optimiser, fixed limits, "
                      "trajrobust.settings): shown beside, not ranked by")


def _attach_setting(view: ReportData, ds: str, group: list[dict[str, Any]]) -> None:
    """Each entry's robust error and mitigation under another evaluation setting (``view``)."""
    seeds = view.seeds(ds)
    re_seed = {}
    for e in group:
        cols = [per_seed(view, ds, e["defense"], table2_metric(col)) for _, col in COLUMNS[:3]]
        re_seed[e["defense"]] = {s: (None if any(c[s] is None for c in cols) else float(np.mean([c[s] for c in cols])))
                                 for s in seeds}
    orig = re_seed.get("original", {})
    orig_added = {s: added_point(view, ds, "original", s) for s in seeds}
    for e in group:
        mine = re_seed[e["defense"]]
        mit = _mitigation(mine, orig)
        added = {s: added_point(view, ds, e["defense"], s) for s in seeds}
        e[f"{view.setting}_setting"] = {"robust_error": stat_json(Stat.of(mine.values())),
                                        "mitigation_pct": stat_json(Stat.of(mit.values())),
                                        "added_error": stat_json(Stat.of(added.values())),
                                        "mitigation_added_pct": stat_json(Stat.of(_mitigation(added, orig_added).values())),
                                        "what": PAPER_SETTING_NOTE}


def _planning(data: ReportData, ds: str, defense: str) -> dict[str, dict[str, Any]]:
    """Per test attack, the lane invasion and off-road rates over seeds (trajrobust.planning); an
    attack whose runs predate the rule is left out."""
    from trajrobust.planning import COLUMNS, PlanningRule, horizon_label

    out: dict[str, dict[str, Any]] = {}
    for a in ATTACKS3:
        rates = {f"{c}_{horizon_label(h)}": Stat.of(per_seed(data, ds, defense, S.attack_metric(a, f"{c}_{horizon_label(h)}")).values())
                 for h in PlanningRule().horizons_s for c in COLUMNS}
        if any(not st.missing for st in rates.values()):
            out[a] = {k: stat_json(st) for k, st in rates.items()}
    return out


RANKED_BY_TABLE2 = "robust error under the paper's three attacks (the default evaluation attack)"


def _same_seeds(entry: dict[str, Any], seeds: list[int]) -> float | None:
    per = dict(zip(entry["seeds"], entry["robust_error"]["per_seed"]))
    if len(entry["robust_error"]["per_seed"]) != len(entry["seeds"]) or any(s not in per for s in seeds):
        return None
    return round6(float(np.mean([per[s] for s in seeds])))


def _attach_audits(data: ReportData, ds: str, group: list[dict[str, Any]]) -> None:
    """Add each entry's audit (worst-case robust error, flags, the seeds it covers) or None."""

    for e in group:
        au = worst_case_robust_error(data, ds, e["defense"]) if data.audits else None
        e["audit"] = None if au is None else {
            "worst_case_robust_error": round6(au["mean"]), "per_seed": {str(k): round6(v) for k, v in au["per_seed"].items()},
            "seeds": sorted(au["per_seed"]), "flagged": au["flagged"], "members": au["members"],
            "budget": au.get("budget"),
            # Table 2's robust error on the same seeds, for a like-for-like comparison
            "robust_error_same_seeds": _same_seeds(e, sorted(au["per_seed"]))}


def rank_group(group: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rank the entries of one (dataset, preset) in place and return them in rank order: by added
    error (``rank_added_error``), by Table 2's robust error (``rank_table2``) and, when every entry
    has an audit, by its worst-case robust error (RobustBench's rule: the strongest attack set
    decides), else by robust error (``rank``; ``ranked_by`` says which)."""
    by_added = sorted(group, key=lambda e: (e["added_error"]["mean"] is None, e["added_error"]["mean"] or 0.0,
                                            e["defense"]))
    for i, e in enumerate(by_added):
        e["rank_added_error"] = i + 1 if e["added_error"]["mean"] is not None else None
    ranked = sorted(group, key=lambda e: (e["robust_error"]["mean"] is None, e["robust_error"]["mean"] or 0.0,
                                          e["defense"]))
    for i, e in enumerate(ranked):
        e["rank"] = e["rank_table2"] = i + 1 if e["robust_error"]["mean"] is not None else None
        e["ranked_by"] = RANKED_BY_TABLE2
    audited = sorted((e for e in group if e.get("audit")),
                     key=lambda e: (e["audit"]["worst_case_robust_error"], e["defense"]))
    for i, e in enumerate(audited):
        e["audit"]["rank"] = i + 1
    if not group or len(audited) < len(group):
        return ranked
    members = sorted({m for e in group for m in e["audit"]["members"]})
    for e in group:
        e["rank"] = e["audit"]["rank"]
        e["ranked_by"] = f"audit worst case over {', '.join(members)} (seeds {','.join(map(str, e['audit']['seeds']))})"
    return audited


def _mitigation(mine: dict[int, float | None], orig: dict[int, float | None]) -> dict[int, float | None]:
    """Per seed, 100 x (1 - mine / Original's); None where either is missing or Original's is 0."""
    return {s: (None if v is None or orig.get(s) in (None, 0.0) else 100.0 * (1.0 - v / orig[s]))
            for s, v in mine.items()}


def _subset_benign_ade(data: ReportData, ds: str, defense: str, seed: int) -> float | None:
    """Benign ADE on the scenarios the ADE attack ran on (train attacks averaged)."""
    vals = []
    for ta in (TRAIN_ATTACKS3 if data.facts.uses_train_attack(defense) else ("none",)):
        run = data.run_for(ds, defense, ta, seed, "ade")
        if run is None:
            return None
        rec = data.records(run)
        vals.append(float(rec[rec["attack"] == "ade"]["ade"].astype(float).mean()))
    return float(np.mean(vals))


# ---------------------------------------------------------------------------------------------
# Rendering

def write_leaderboard(entries: list[dict[str, Any]], out: str | Path, provenance: str = "") -> list[Path]:
    """``out/leaderboard/<dataset>/<preset>/<defense>.json`` and ``leaderboard.md`` (the page,
    ``leaderboard.html``, is the site of these cards: :func:`trajrobust.report.writers.write_page`)."""
    out = Path(out)
    paths = []
    for e in entries:
        validate_entry(e)
        # names come from run tags: each must stay one path component under out/leaderboard
        p = entry_dir(out, e["dataset"], e["preset"], entry_model(e)) / f"{safe_name(e['defense'], 'defense')}.json"
        atomic_write_json(p, e)
        paths.append(p)
    for name, text in (("leaderboard.md", render_markdown(entries, provenance)),
):
        atomic_write_text(out / name, text)
        paths.append(out / name)
    return paths
