"""Statistics the reports share: a stat's JSON, and the paired bootstrap of the leaderboard and the claims.

Confidence intervals (ours): a paired bootstrap, seeds first, then scenarios. Every defense is
attacked on the same seeded subset, so each resample draws one set of scenario indices per seed
(from ``numpy.random.default_rng([bootstrap_seed, seed])``) and applies it to every defense and
attack; robust error is linear in the per-scenario values, so a resample's value for a seed is the
mean over the drawn scenarios of each scenario's mean over attacks (and train attacks). With
several seeds each resample then draws the seeds with replacement (the same draw for every
defense, from ``default_rng([bootstrap_seed, 2**31])``) and averages their values, so the interval
covers seed variance too; with one seed it is the scenario bootstrap alone. 95% intervals are the
2.5 and 97.5 percentiles of ``bootstrap`` resamples.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from trajrobust.report.data import ATTACKS3, TRAIN_ATTACKS3, ReportData, Stat
from trajrobust.store import schema as S

#: seeds the paired bootstrap of the leaderboard and the claims (``default_rng([seed, ...])``)
BOOTSTRAP_SEED = 0


def stat_json(st: Stat) -> dict[str, Any]:
    return {"mean": round6(st.mean), "std": round6(st.std), "n_seeds": st.n, "per_seed": [round6(v) for v in st.per_seed]}


def round6(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 6)


def scenario_values(data: ReportData, ds: str, defense: str, seed: int, attacks: tuple[str, ...] = ATTACKS3,
                    train_attacks: tuple[str, ...] | None = None, added: bool = False) -> dict[str, float] | None:
    """scenario id -> the mean over ``attacks`` and train attacks (default: the three for a defense
    trained under an attack, else none) of each scenario's value: its attacked metric (attack
    ``"none"``: its benign ADE), with ``added`` minus its benign value of the same metric. NaN values
    (no direction of travel) are left out; None when a needed record is missing."""
    tas = train_attacks or (TRAIN_ATTACKS3 if data.facts.uses_train_attack(defense) else ("none",))
    parts = []
    for attack in attacks:
        per_ta = []
        for ta in tas:
            run = data.run_for(ds, defense, ta, seed, None if attack == "none" else attack)
            if run is None:
                return None
            rec = data.records(run)
            rec = rec[rec["attack"] == attack]
            if attack == "none":
                value = rec["ade"].astype(float)
            else:
                col = S.TABLE_METRIC[attack]
                value = rec["adv_" + col].astype(float) - (rec[col].astype(float) if added else 0.0)
            ok = np.isfinite(value.to_numpy())
            per_ta.append(dict(zip(rec["scenario_id"].astype(str)[ok], value[ok])))
        ids = set.intersection(*(set(p) for p in per_ta))
        parts.append({i: float(np.mean([p[i] for p in per_ta])) for i in ids})
    ids = set.intersection(*(set(p) for p in parts))
    return {i: float(np.mean([p[i] for p in parts])) for i in ids}


def added_point(data: ReportData, ds: str, defense: str, seed: int) -> float | None:
    """A seed's added error: the mean over attacked scenarios of attacked minus benign (per attack
    in its own metric), averaged over attacks and train attacks as robust error is."""
    v = scenario_values(data, ds, defense, seed, added=True)
    return None if not v else float(np.mean(list(v.values())))


def paired_bootstrap(data: ReportData, ds: str, defenses: list[str], seeds: list[int], resamples: int,
               bootstrap_seed: int, added: bool = False) -> tuple[dict[str, dict[int, np.ndarray]], dict[int, int]]:
    """defense -> seed -> robust (or added) error per resample; the resampled scenarios are shared
    by every defense of a seed (paired)."""
    per: dict[str, dict[int, dict[str, float]]] = {}
    for d in defenses:
        per[d] = {}
        for s in seeds:
            v = scenario_values(data, ds, d, s, added=added)
            if v is not None:
                per[d][s] = v
    out: dict[str, dict[int, np.ndarray]] = {d: {} for d in defenses}
    sizes: dict[int, int] = {}
    for s in seeds:
        have = [d for d in defenses if s in per[d]]
        if not have:
            continue
        ids = sorted(set.intersection(*(set(per[d][s]) for d in have)))
        if not ids:
            continue
        sizes[s] = len(ids)
        idx = np.random.default_rng([bootstrap_seed, s]).integers(0, len(ids), size=(resamples, len(ids)))
        for d in have:
            r = np.array([per[d][s][i] for i in ids])
            out[d][s] = r[idx].mean(axis=1)
    return out, sizes


def over_seeds(per_seed_samples: dict[int, np.ndarray], seeds: list[int],
                draws: np.ndarray | None = None) -> np.ndarray | None:
    """Per resample, the mean over seeds of the per-seed resamples (None unless every seed is
    there), as the point estimate averages per-seed values. ``draws`` (resamples, len(seeds))
    indexes ``seeds`` per resample (the seed bootstrap); None = every seed once."""
    if not seeds or any(s not in per_seed_samples for s in seeds):
        return None
    stacked = np.stack([per_seed_samples[s] for s in seeds])  # (seeds, resamples)
    if draws is None or len(seeds) < 2:
        return stacked.mean(axis=0)
    cols = np.arange(stacked.shape[1])
    return stacked[draws[: stacked.shape[1]], cols[:, None]].mean(axis=1)


def seed_draws(n_seeds: int, resamples: int, bootstrap_seed: int) -> np.ndarray:
    """(resamples, n_seeds) seed indices drawn with replacement, shared by every defense (paired)."""
    return np.random.default_rng([bootstrap_seed, 2**31]).integers(0, max(n_seeds, 1), size=(resamples, n_seeds))


def ci95(samples: np.ndarray | None) -> list[float] | None:
    if samples is None or len(samples) == 0:
        return None
    lo, hi = np.percentile(samples, [2.5, 97.5])
    return [round6(float(lo)), round6(float(hi))]
