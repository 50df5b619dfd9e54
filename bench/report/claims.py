"""The paper's claims, each re-measured from the store as a paired difference with an interval.

A claim compares two defenses on the same attacked scenarios: "SSAT < Standard AT under the ADE
attack" is the per-scenario difference SSAT - Standard AT of the attacked ADE (for defenses trained
under an attack, each scenario's value is the mean over the three train attacks, as in Table 2;
Tables 3-5 compare one train attack). The interval is the leaderboard's paired bootstrap: scenarios
resampled per seed (the same draw for both sides), then seeds with replacement
(:func:`trajrobust.report.stats.seed_draws`). Verdict, for a claim "left < right" (or
"<="): **reproduced** when the 95% interval of left - right lies below 0, **contradicted** when it
lies above 0, **inconclusive** otherwise. Written to ``claims.md`` and ``claims.csv`` by
``bench tables``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from trajrobust.report.data import ATTACKS3, MISSING, TRAIN_ATTACKS3, ReportData, fmt_csv
from trajrobust.report.stats import BOOTSTRAP_SEED, ci95, over_seeds, scenario_values, seed_draws
from trajrobust.store.facts import Facts


@dataclass(frozen=True)
class Side:
    """One side of a comparison: a defense's per-scenario value under ``attack`` ("none" = benign
    ADE on the whole test split, "robust" = the mean over the three attacks), for one train attack
    or (None) the mean over the three."""

    defense: str
    attack: str
    train_attack: str | None = None

    def label(self, facts: Facts) -> str:
        name = facts.label(self.defense)
        return name + (f" (trained on {self.train_attack})" if self.train_attack else "")


#: the two measures of an attack claim: the attacked metric (the paper's) and the added error
#: (attacked minus benign on the same scenario), which a benign bias cannot pass
MEASURES = ("attacked", "added")


@dataclass(frozen=True)
class Claim:
    group: str  # where the paper makes it
    text: str
    left: Side
    right: Side
    measure: str = "attacked"  # MEASURES; benign claims are on the benign ADE ("attacked" = as is)


def _values(data: ReportData, ds: str, side: Side, seed: int, added: bool = False) -> dict[str, float] | None:
    """scenario id -> the side's value for one seed (``added``: attacked minus benign), None where a
    record is missing."""
    attacks = ATTACKS3 if side.attack == "robust" else (side.attack,)
    tas = (side.train_attack,) if side.train_attack else None
    return scenario_values(data, ds, side.defense, seed, attacks, tas, added=added and side.attack != "none")


def paired_difference(data: ReportData, ds: str, left: Side, right: Side, *, resamples: int = 1000,
                      bootstrap_seed: int = BOOTSTRAP_SEED, measure: str = "attacked") -> dict[str, Any]:
    """Mean over seeds of the mean per-scenario left - right (on ``measure``), its per-seed values
    and 95% CI."""
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {', '.join(MEASURES)}, got {measure!r}")
    per_seed, samples, sizes = {}, {}, {}
    for s in data.seeds(ds):
        a = _values(data, ds, left, s, measure == "added")
        b = _values(data, ds, right, s, measure == "added")
        if a is None or b is None:
            continue
        ids = sorted(set(a) & set(b))
        if not ids:
            continue
        diff = np.array([a[i] - b[i] for i in ids])
        per_seed[s], sizes[s] = float(diff.mean()), len(ids)
        idx = np.random.default_rng([bootstrap_seed, s]).integers(0, len(ids), size=(resamples, len(ids)))
        samples[s] = diff[idx].mean(axis=1)
    seeds = sorted(per_seed)
    boot = over_seeds(samples, seeds, seed_draws(len(seeds), resamples, bootstrap_seed)) if seeds else None
    ci = ci95(boot)
    return {"mean": float(np.mean(list(per_seed.values()))) if seeds else None,
            "std": float(np.std(list(per_seed.values()), ddof=1)) if len(seeds) > 1 else None,
            "per_seed": {str(s): per_seed[s] for s in seeds}, "ci95": ci, "n_seeds": len(seeds),
            "scenarios_per_seed": {str(s): sizes[s] for s in seeds}}


def verdict(ci: list[float] | None) -> str:
    if not ci:
        return "not in the store"
    lo, hi = ci
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return "not measurable"
    return "reproduced" if hi < 0 else ("contradicted" if lo > 0 else "inconclusive")


def paper_claims() -> list[Claim]:
    """The comparisons the SSAT paper draws from its Tables 2-5, and the adversarial-training check:
    each claim under an attack on both measures (the attacked metric first), benign claims once."""
    out = []
    for c in _paper_claims():
        out.append(c)
        if c.left.attack != "none":
            out.append(Claim(c.group, c.text, c.left, c.right, measure="added"))
    return out


def _paper_claims() -> list[Claim]:
    out: list[Claim] = []
    for a in ATTACKS3:
        out.append(Claim("Table 2", f"SSAT < Standard AT under the {a} attack", Side("ssat", a), Side("standard-at", a)))
        out.append(Claim("Table 2", f"Standard AT < Original under the {a} attack", Side("standard-at", a),
                         Side("original", a)))
        out.append(Claim("Table 2", f"SSAT < Original under the {a} attack", Side("ssat", a), Side("original", a)))
    for ta in TRAIN_ATTACKS3:
        for a in ATTACKS3:
            out.append(Claim("Tables 3-5", f"SSAT <= Standard AT, both trained on {ta}, under the {a} attack",
                             Side("ssat", a, ta), Side("standard-at", a, ta)))
    for a in ATTACKS3:
        out.append(Claim("Adversarial training", f"Standard AT trained on {a} < Original under the {a} attack",
                         Side("standard-at", a, a), Side("original", a)))
    out.append(Claim("Table 2 (Mixup-SSAT)", "Original < Mixup-SSAT on benign ADE", Side("original", "none"),
                     Side("mixup-ssat", "none")))
    out.append(Claim("Table 2 (Mixup-SSAT)", "Mixup-SSAT < SSAT on benign ADE", Side("mixup-ssat", "none"),
                     Side("ssat", "none")))
    out.append(Claim("Table 2 (Unsup-SSAT)", "SSAT < Unsup-SSAT on robust error (mean of the three attacks)",
                     Side("ssat", "robust"), Side("unsup-ssat", "robust")))
    out.append(Claim("Table 2 (Unsup-SSAT)", "Unsup-SSAT < Standard AT on robust error",
                     Side("unsup-ssat", "robust"), Side("standard-at", "robust")))
    return out


def build_claims(data: ReportData, *, resamples: int = 1000, bootstrap_seed: int = BOOTSTRAP_SEED) -> list[dict[str, Any]]:
    rows = []
    for ds in data.datasets:
        for c in paper_claims():
            d = paired_difference(data, ds, c.left, c.right, resamples=resamples, bootstrap_seed=bootstrap_seed,
                                  measure=c.measure)
            measure = "benign ADE" if c.left.attack == "none" else \
                ("added error" if c.measure == "added" else "attacked metric")
            rows.append({"dataset": ds, "group": c.group, "claim": c.text, "measure": measure,
                         "left": c.left.label(data.facts),
                         "right": c.right.label(data.facts), **d, "verdict": verdict(d["ci95"])})
    return rows


def _fmt(x: float | None) -> str:
    return MISSING if x is None else f"{x:+.3f}"


def render_markdown(rows: list[dict[str, Any]], provenance: str = "") -> str:
    out = ["# The paper's claims, re-measured", "",
           "Each claim is a paired difference left - right on the same attacked scenarios (metres; for "
           "defenses trained under an attack, the mean over the three train attacks unless one is named), "
           "on two measures: the attacked metric (the paper's) and the added error (attacked minus benign on "
           "the same scenario, so a defense whose benign predictions are biased cannot pass for robust). "
           "Mean over seeds ± std, 95% CI by paired bootstrap (seeds, then scenarios). Reproduced: the "
           "interval lies below 0; contradicted: above 0; inconclusive: it contains 0.", ""]
    for ds in dict.fromkeys(r["dataset"] for r in rows):
        out += [f"## {ds}", "", "| Where | Claim | Measure | left - right | 95% CI | seeds | scenarios/seed | Verdict |",
                "|---|---|---|---|---|---|---|---|"]
        for r in (r for r in rows if r["dataset"] == ds):
            ci = MISSING if not r["ci95"] else f"[{_fmt(r['ci95'][0])}, {_fmt(r['ci95'][1])}]"
            mean = _fmt(r["mean"]) + (f" ± {r['std']:.3f}" if r["std"] is not None else "")
            n = ",".join(str(v) for v in r["scenarios_per_seed"].values()) or MISSING
            out.append(f"| {r['group']} | {r['claim']} | {r.get('measure', 'attacked metric')} | {mean} | {ci} | {r['n_seeds']} | {n} | {r['verdict']} |")
        out.append("")
    if provenance:
        out += [f"_{provenance}_", ""]
    return "\n".join(out)


def render_csv(rows: list[dict[str, Any]]) -> str:
    head = ["dataset", "group", "claim", "measure", "n_seeds", "mean", "std", "ci_lo", "ci_hi", "verdict"]
    lines = [",".join(head)]
    for r in rows:
        lo, hi = (r["ci95"] or [None, None])
        cells = [r["dataset"], r["group"], f'"{r["claim"]}"', r.get("measure", "attacked metric"), str(r["n_seeds"]), fmt_csv(r["mean"]), fmt_csv(r["std"]),
                 fmt_csv(lo), fmt_csv(hi), r["verdict"]]
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"
