"""Certified bounds in the report: each entry's ``certified`` block, from the ``bench certify`` runs that
:class:`~trajrobust.report.data.ReportData` holds (one per model key and seed; docs/CERTIFIED.md).

A defense's certified numbers are computed as its Table 2 cells are, except that a defense trained
under an attack is averaged over the train attacks that were certified (the block and the table say
which): per seed, the mean over those models of each run's own per-radius summary (itself the mean
over the run's scenarios); then the mean over the seeds that have one. Every run of one dataset has
the same settings (sigma, N, alpha, radii, scenarios: :func:`settings_key`, checked when loaded), so
the scenarios are the same and the mean over seeds of the means is the mean over seeds and scenarios.
A bound with no finite value in some scenario (N too small for the radius) is null: no finite bound.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from trajrobust.report.data import TRAIN_ATTACKS3, ReportData, cell_document
from trajrobust.report.stats import round6

#: the radius of the leaderboard's and the site's certified column (m), as the runs key it
COLUMN_RADIUS = "0.5"
#: what a certified bound covers, as the card and the table state it
COVERS = ("every perturbation of the target's whole observed history with l2 norm at most the radius, feasible or "
          "not; the threat model's 1 m per-frame bound reaches sqrt(T) m in l2 (T observed frames), beyond every "
          "certified radius; the physical limits are not certified. Per scenario with probability 1 - alpha over "
          "the certificate's own noise.")
#: the settings every certify run of one dataset must share
SETTINGS = ("sigma_m", "samples", "alpha", "radii_m", "aggregate", "clamp_m", "within_m")


def settings_key(doc: dict[str, Any]) -> dict[str, Any]:
    """What one certify run's numbers depend on besides its model: the smoothing's settings and the
    scenarios it drew."""
    s = doc["doc"]["settings"]
    return {**{k: s.get(k) for k in SETTINGS}, "scenarios": doc.get("scenarios"), "t_hist": s.get("t_hist")}


def _finite(x: Any) -> float | None:
    return round6(float(x)) if x is not None and math.isfinite(float(x)) else None


def _over_train_attacks(per_seed: dict[int, list[dict[str, Any]]], get: Callable[[dict[str, Any]], Any]
                        ) -> dict[int, float | None]:
    """Per seed, the mean over its certified models of ``get(certify.json)`` (None where any is not finite)."""
    out = {}
    for seed, docs in per_seed.items():
        vals = [float(get(d["doc"])) if get(d["doc"]) is not None else math.nan for d in docs]
        out[seed] = float(np.mean(vals)) if all(math.isfinite(v) for v in vals) else None
    return out


def _stat(values: dict[int, float | None], key: str = "mean") -> dict[str, Any]:
    """``{key: mean over seeds, "per_seed": {seed: value}}``; the mean is null where a seed's is."""
    vals = list(values.values())
    mean = None if any(v is None for v in vals) else float(np.mean(vals))
    return {key: _finite(mean), "per_seed": {str(s): _finite(v) for s, v in sorted(values.items())}}


def certified_runs(data: ReportData, ds: str, defense: str) -> dict[int, list[dict[str, Any]]]:
    """Seed -> the certify runs of that seed's models of ``defense`` (train attacks in Table 2's order)."""
    tas = TRAIN_ATTACKS3 if data.facts.uses_train_attack(defense) else ("none",)
    seeds = sorted({int(d["seed"]) for d in data.certified if (d["dataset"], d["defense"]) == (ds, defense)})
    out = {}
    for seed in seeds:
        found = [d for d in (cell_document(data, data.certified, ds, defense, ta, seed) for ta in tas) if d]
        if found:
            out[seed] = found
    return out


def certified_block(data: ReportData, ds: str, defense: str) -> dict[str, Any] | None:
    """The entry's ``certified`` block (module doc), or None when no model of it was certified."""
    per_seed = certified_runs(data, ds, defense)
    if not per_seed:
        return None
    docs = [d for found in per_seed.values() for d in found]
    s = docs[0]["doc"]["settings"]
    radii = {}
    for r in (f"{float(x):g}" for x in s["radii_m"]):
        def at(key: str, r: str = r) -> Callable[[dict[str, Any]], Any]:
            return lambda doc: (doc["radii"].get(r) or {}).get(key)

        bound, within = _stat(_over_train_attacks(per_seed, at("ade_upper")), "ade_upper"), \
            _stat(_over_train_attacks(per_seed, at("certified_within")), "certified_within")
        radii[r] = {**bound, "certified_within": within["certified_within"],
                    "certified_within_per_seed": within["per_seed"],
                    "bounded_share": _stat(_over_train_attacks(per_seed, at("bounded_share")))["mean"]}
    return {"radii": radii,
            "benign_ade_smoothed": _stat(_over_train_attacks(per_seed, lambda doc: doc.get("benign_ade_smoothed"))),
            "benign_ade_base": _stat(_over_train_attacks(per_seed, lambda doc: doc.get("benign_ade_base"))),
            **{k: s.get(k) for k in SETTINGS if k != "radii_m"}, "t_hist": s.get("t_hist"),
            "scenarios": int(docs[0]["doc"].get("scenarios", 0)), "seeds": sorted(per_seed),
            "train_attacks": [ta for ta in (*TRAIN_ATTACKS3, "none") if any(d["train_attack"] == ta for d in docs)],
            "runs": [{"seed": int(d["seed"]), "train_attack": str(d["train_attack"]), "run_id": str(d["run_id"])}
                     for d in docs],
            "covers": COVERS}
