"""The audit in the report: ``table_audit.md``, ``fig_budget.png`` and the leaderboard's worst case.

Reads the ``bench audit`` runs that :class:`~trajrobust.report.data.ReportData` holds (latest per
dataset, defense, train attack and seed). A defense's worst-case robust error is computed as its
Table 2 robust error is: per seed, the mean over the three objectives of the audit's worst-case
attacked metric, for a defense trained under an attack averaged over the three train attacks;
then the mean over the seeds that have every audit it needs. The audit runs on the evaluation
budget's seeded subset, so its ``pgd`` member is the matrix's own attack, number for number.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.io import atomic_write_figure, atomic_write_text
from trajrobust.report.data import ATTACKS3, MISSING, TRAIN_ATTACKS3, ReportData, cell_document

MEMBER_ORDER = ("pgd", "zhang", "sign", "expected", "spsa", "eot", "worst")


def _audit(data: ReportData, ds: str, defense: str, train_attack: str, seed: int) -> dict[str, Any] | None:
    """The audit of that cell's own model (its model key)."""
    return cell_document(data, data.audits, ds, defense, train_attack, seed)


def _summary(doc: dict[str, Any], objective: str, member: str, key: str = "attacked") -> float | None:
    for r in doc["summary"]:
        if r["objective"] == objective and r["member"] == member:
            return float(r[key])
    return None


def _train_attacks(data: ReportData, defense: str) -> tuple[str, ...]:
    return TRAIN_ATTACKS3 if data.facts.uses_train_attack(defense) else ("none",)


def worst_case_robust_error(data: ReportData, ds: str, defense: str) -> dict[str, Any] | None:
    """``{"mean", "per_seed", "flagged", "members"}`` or None when no seed has every audit needed."""
    per_seed, flagged, members, budgets = {}, False, set(), set()
    seeds = sorted({int(a["seed"]) for a in data.audits if a["dataset"] == ds and a["defense"] == defense})
    for seed in seeds:
        docs = [_audit(data, ds, defense, ta, seed) for ta in _train_attacks(data, defense)]
        if any(d is None for d in docs):
            continue
        values = [_summary(d["doc"], o, "worst") for d in docs for o in ATTACKS3]
        if any(v is None for v in values):
            continue
        per_seed[seed] = float(np.mean(values))
        flagged |= any(bool(d["doc"].get("flagged")) for d in docs)
        members |= {m for d in docs for m in d["doc"]["settings"]["members"]}
        budgets |= {json.dumps(d["doc"]["settings"].get("budget"), sort_keys=True) for d in docs}
    if not per_seed:
        return None
    return {"mean": float(np.mean(list(per_seed.values()))), "per_seed": per_seed, "flagged": flagged,
            "members": [m for m in MEMBER_ORDER if m in members],
            # the evaluation budget the audit ran under (one per entry; several: "mixed", never comparable)
            "budget": json.loads(next(iter(budgets))) if len(budgets) == 1 else "mixed"}


def _fmt(x: float | None) -> str:
    return MISSING if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def render_table(data: ReportData, entries: list[dict[str, Any]], provenance: str = "") -> str:
    """Per audited model and objective, each member's attacked metric and the worst case; then the
    ranking by the worst case beside Table 2's."""
    lines = ["# Audit: attack ensemble with worst-case scoring", "",
             "Per audited model (seed, train attack) and objective: each member's mean attacked metric on the "
             "evaluation subset (ADE in m; lateral and longitudinal: signed deviation in m, larger = further in "
             "the attack's direction), the per-scenario worst case over the members' feasible perturbations, the "
             "members that gave it (share of scenarios) and the gradient-masking flags (G: gradient-free member "
             "stronger; B: budget curve still rising; F: finite differences disagree with autograd). "
             "Members: `bench audit --help` and README \"The audit\".", ""]
    members = [m for m in MEMBER_ORDER if any(r["member"] == m for a in data.audits for r in a["doc"]["summary"])]
    for ds in data.datasets:
        audits = sorted((a for a in data.audits if a["dataset"] == ds),
                        key=lambda a: (data.facts.sort_key(a["defense"]), a["train_attack"], a["seed"]))
        if not audits:
            continue
        lines += [f"## {ds} (preset {data.preset})", "",
                  "| Defense | Train attack | Seed | Objective | " + " | ".join(members) + " | Worst case from | Flags |",
                  "|" + "---|" * (len(members) + 6)]
        for a in audits:
            doc = a["doc"]
            for o in ATTACKS3:
                if _summary(doc, o, "worst") is None:
                    continue
                n = _summary(doc, o, "worst", "scenarios") or 1
                wins = ", ".join(f"{m} {_summary(doc, o, m, 'wins') / n:.0%}" for m in members
                                 if m != "worst" and (_summary(doc, o, m, "wins") or 0) > 0)
                f = doc["flags"].get(o, {})
                flags = "".join(c for c, k in (("G", "gradient_free_stronger"), ("B", "budget_not_saturated"),
                                               ("F", "gradient_mismatch")) if f.get(k)) or "-"
                cells = [_fmt(_summary(doc, o, m)) for m in members]
                cells[-1] = f"**{cells[-1]}**"
                lines.append(f"| {data.facts.label(a['defense'])} | {a['train_attack']} | {a['seed']} | {o} | "
                             + " | ".join(cells) + f" | {wins} | {flags} |")
        lines += ["", "Ranking by the audit's worst-case robust error (mean over the three objectives; train "
                  "attacks averaged as in Table 2) beside Table 2's robust error (the paper's attack):", "",
                  "| Defense | Table 2 robust error (m) | Table 2 rank | Table 2 robust error, audited seeds (m) | "
                  "Worst-case robust error (m) | Worst case - Table 2 (m) | Audit rank | Flagged | Audit seeds |",
                  "|---|---|---|---|---|---|---|---|---|"]
        group = [e for e in entries if e["dataset"] == ds]
        for e in sorted(group, key=lambda e: (e.get("audit") is None, (e.get("audit") or {}).get("rank") or 0,
                                              e["defense"])):
            au = e.get("audit")
            same = au.get("robust_error_same_seeds") if au else None
            gap = au["worst_case_robust_error"] - same if au and same is not None else None
            lines.append(f"| {e['name']} | {_fmt(e['robust_error']['mean'])} | {e.get('rank_table2') or MISSING} | "
                         f"{_fmt(same)} | {_fmt(au['worst_case_robust_error']) if au else MISSING} | "
                         f"{'+' if gap is not None and gap >= 0 else ''}{_fmt(gap)} | "
                         f"{au['rank'] if au and au.get('rank') else MISSING} | "
                         f"{('yes' if au['flagged'] else 'no') if au else MISSING} | "
                         f"{','.join(map(str, au['seeds'])) if au else MISSING} |")
        lines.append("")
    if provenance:
        lines += [f"_{provenance}_", ""]
    return "\n".join(lines)


def fig_budget(data: ReportData, out: Path) -> list[Path]:
    """``fig_budget.png``: the default attack's budget curves per audited defense (train attack ADE for
    defenses trained under one; the first audited seed): the attacked metric (mean over the subset)
    after 1 to the preset's iterations (best of all restarts) and with 1 to all restarts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(ATTACKS3), figsize=(4.6 * len(ATTACKS3), 7.2), squeeze=False)
    drawn = 0
    for ds in data.datasets:
        for d in sorted({a["defense"] for a in data.audits if a["dataset"] == ds},
                        key=data.facts.sort_key):
            ta = "ade" if data.facts.uses_train_attack(d) else "none"
            seeds = sorted(int(a["seed"]) for a in data.audits
                           if (a["dataset"], a["defense"], a["train_attack"]) == (ds, d, ta))
            if not seeds:
                continue
            doc = _audit(data, ds, d, ta, seeds[0])["doc"]
            for j, o in enumerate(ATTACKS3):
                c = (doc["curves"].get(o) or {}).get("pgd")
                if c and c["iterations"]:
                    label = data.facts.label(d) + (" (still rising)" if doc["flags"][o]["budget_not_saturated"] else "")
                    line, = axes[0, j].plot(range(1, len(c["iterations"]) + 1), c["iterations"], label=label)
                    axes[1, j].plot(range(1, len(c["restarts"]) + 1), c["restarts"], marker="o", color=line.get_color(),
                                    label=label)
                    drawn += 1
    if not drawn:
        plt.close(fig)
        return []
    for j, o in enumerate(ATTACKS3):
        axes[0, j].set_title(f"{o} attack (default optimiser)")
        axes[0, j].set_xlabel("iterations")
        axes[0, j].set_ylabel("ADE (m)" if o == "ade" else f"{o} deviation (m)")
        axes[0, j].grid(alpha=0.3)
        axes[1, j].set_xlabel("restarts (all iterations)")
        axes[1, j].set_ylabel(axes[0, j].get_ylabel())
        axes[1, j].xaxis.get_major_locator().set_params(integer=True)
        axes[1, j].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    path = atomic_write_figure(out / "fig_budget.png", fig, dpi=110)  # a planted symlink is replaced, not followed
    plt.close(fig)
    return [path]


def write_audit_report(data: ReportData, entries: list[dict[str, Any]], out: Path, provenance: str = "") -> list[Path]:
    """``table_audit.md`` and ``fig_budget.png`` when ``data`` holds audits; nothing otherwise."""
    if not data.audits:
        return []
    path = out / "table_audit.md"
    atomic_write_text(path, render_table(data, entries, provenance))
    return [path, *fig_budget(data, out)]
