"""``bench verify`` for a card's certified bounds (``bench certify``, :mod:`trajrobust.certify`).

The certify runs that count for the card are the report's own (:mod:`trajrobust.report.certified`:
per seed and train attack, the run of the cell's model key), read from the export beside the card
(``certified.json`` and its per-scenario records, :mod:`trajrobust.store.certify_records`). Two
steps, as for the audit (:mod:`trajrobust.reevaluate_audit`):

1. :func:`check_certified`, its numbers are its records': each run's per-radius summary (certified
   ADE bound, lateral and longitudinal bounds, share certified within, share with a finite box)
   and benign ADEs must be what certify's own :func:`~trajrobust.certify.summarise` gives from its
   exported records, and each record's ``certified_within`` and ``bounded`` flags what its bound
   and box give; then the card's ``certified`` block must be what the report's function gives from
   them. A run or records missing from the export fails, naming what is missing.
2. :func:`reevaluate_certified`, its records come from its models: the configuration is re-created
   from the card (as :mod:`trajrobust.reevaluate` does); the run's logged evaluation budget, seed
   and history length must be the configuration's; each radius's records must be exactly the
   scenarios the configuration draws, each once, every value in its range; then the shipped weights
   are certified again, under the settings the run logged, on a keyed sample of those scenarios
   (``--sample``, ``--draw``, plus the 2 that pull each radius's bound most each way). The certify
   noise is keyed per (seed, scenario), so each scenario's bounds, box width, flags and smoothed
   and base ADE repeat; they are compared at the scenario tolerance.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, Callable

import numpy as np

from trajrobust import reevaluate as RE  # the cells' re-evaluation: sampling, checks, the re-created runner
from trajrobust.checks import Check, block_checks, diff_leaves
from trajrobust.store.certify_records import CERTIFY, CERTIFY_RECORD_COLUMNS, DOCUMENTS

#: what a re-certified scenario is compared on, at each radius
COMPARED = ("ade_upper", "ade_lower", "lateral_upper", "lateral_lower", "longitudinal_upper", "longitudinal_lower",
            "box_max_width_m", "smoothed_ade", "base_ade", "bounded", "certified_within")
#: the fields of a run's certify.json that its records give
FROM_RECORDS = ("scenarios", "benign_ade_smoothed", "benign_ade_base", "radii")


def _label(seed: int, train_attack: str) -> str:
    return f"seed {seed}, {train_attack}: certified"


def _certified_models(entry: dict[str, Any], data: Any) -> list[tuple[dict[str, Any] | None, tuple[int, str], Any]]:
    """(card model or None, (seed, train attack), the certify run that counts for it or None) for
    every model the card's block lists and every one the export certifies (a card that hides one is
    still checked)."""
    from trajrobust.report.certified import certified_block
    from trajrobust.report.data import cell_document

    full = certified_block(data, entry["dataset"], entry["defense"]) or {"runs": []}
    pairs = {(int(r["seed"]), str(r["train_attack"])) for r in [*(entry["certified"].get("runs") or []), *full["runs"]]}
    models = {(int(m["seed"]), str(m["train_attack"])): m for m in entry["card"].get("models") or []}
    return [(models.get(p), p, cell_document(data, data.certified, entry["dataset"], entry["defense"], p[1], p[0]))
            for p in sorted(pairs)]


def check_certified(entry: dict[str, Any], export: Path) -> list[Any]:
    """Step 1 (module doc): the card's certified block and each run's summary, from the exported records."""
    if not entry.get("certified"):
        return []
    try:
        data = RE.report_data(entry, export)
    except (ValueError, FileNotFoundError) as exc:  # check_card_numbers names it too
        return [Check(f"the card's certified bounds: their runs in {export}", "readable", str(exc), "exact", False)]
    out: list[Any] = []
    recomputed: dict[str, dict[str, Any]] = {}
    for m, (seed, ta), c in _certified_models(entry, data):
        label = _label(seed, ta)
        if m is None or c is None:
            out.append(RE.side_run_missing(label, "its model among the card's" if m is None else
                                        f"its certify run in {export.name}/{DOCUMENTS} (of model {m['model_key']})",
                                        export))
            continue
        run_id = str(c["run_id"])
        rec = data.source.certify_records(run_id)
        if rec is None:
            out.append(RE.side_run_missing(label, run_id[:8], export, CERTIFY.manifest_key))
            continue
        rows, doc = _from_records(label, c["doc"], rec)
        out += rows
        if doc is not None:
            recomputed[run_id] = doc
    return out + _card_block(entry, data, recomputed)


def _from_records(label: str, doc: dict[str, Any], rec: Any) -> tuple[list[Any], dict[str, Any] | None]:
    """One run's summary recomputed from its records by certify's own functions: (failed checks or
    one passed row, its certify.json with the recomputed numbers)."""
    from trajrobust.certify import CertifyResult, settings_from, summarise

    missing = [c for c in CERTIFY_RECORD_COLUMNS if c not in rec.columns]
    if missing:
        return [Check(f"{label}: its records' columns in the export", "all", f"missing {', '.join(missing)}", "exact",
                      False)], None
    try:
        settings = settings_from(doc.get("settings") or {})
    except (TypeError, ValueError) as exc:
        return [Check(f"{label}: its logged settings", "valid", str(exc), "exact", False)], None
    out = []
    flags = {"certified_within": rec["ade_upper"].astype(float) <= settings.within_m,
             "bounded": np.isfinite(rec["box_max_width_m"].astype(float))}
    for name, want in flags.items():
        bad = rec[rec[name].astype(bool) != want]
        if len(bad):
            first = f"scenario {bad['scenario_id'].iloc[0]}, r {bad['radius_m'].iloc[0]:g} m"
            out.append(Check(f"{label}: {name} of each record = its bound's", "all", f"{len(bad)} differ ({first})",
                             "exact", False))
    again = CertifyResult(records=rec, summary=summarise(rec, settings), settings=doc["settings"], seconds=0.0,
                          counts={"scenarios": int(rec["scenario_id"].nunique())}).to_dict()
    mine = {k: again[k] for k in FROM_RECORDS}
    for path, a, b in diff_leaves({k: doc.get(k) for k in FROM_RECORDS}, mine):
        out.append(Check(f"{label}: {path} = its records'", a, b, "card", False))
    if not out:
        out.append(Check(f"{label}: its summary per radius and benign ADEs = its {len(rec)} records'", "all",
                         "all equal", "card", True))
    return out, {**doc, **mine}


def _card_block(entry: dict[str, Any], data: Any, recomputed: dict[str, dict[str, Any]]) -> list[Any]:
    """The card's certified block against the report's function on the runs as their records give them."""
    from trajrobust.report.certified import certified_block

    view = copy.copy(data)
    view.certified = [{**d, "doc": recomputed[str(d["run_id"])]} if str(d["run_id"]) in recomputed else d
                      for d in data.certified]
    block = certified_block(view, entry["dataset"], entry["defense"])
    what = "the report's, from the certify records"
    if block is None:
        return [Check(f"certified = {what}", "a block", "none (no model of the entry certified)", "exact", False)]
    return block_checks(entry["certified"], block, "certified", what,
                        "the card's certified bounds (every radius, per seed, settings, runs)")


def reevaluate_certified(entry: dict[str, Any], layout: Any, *, seeds: list[int] | None, sample: int | None,
                         cache_dir: Path, device: str, progress: bool, draw: int = 0,
                         say: Callable[[str], None] = lambda _: None, root: Path | None = None) -> list[Any]:
    """Step 2 (module doc) for every certified model of ``seeds`` (default all); a run whose records
    are missing is failed by :func:`check_certified`, one whose weights are missing here."""
    data = RE.report_data_or_none(entry, layout.export) if entry.get("certified") else None
    if data is None:  # not certified, or an export check_certified failed, naming why
        return []
    out: list[Any] = []
    for m, (seed, ta), c in _certified_models(entry, data):
        rec = data.source.certify_records(str(c["run_id"])) if m is not None and c is not None else None
        incomplete = rec is None or any(col not in rec.columns for col in CERTIFY_RECORD_COLUMNS)
        if incomplete or (seeds and seed not in seeds):
            continue  # a run without its model, records or their columns: check_certified failed it, naming it
        out += RE.rerun_shipped(_label(seed, ta), m, layout, "a certified model ships its weights", "certifying again",
                             lambda path, m=m, c=c, rec=rec: _recertify(
                                 entry, m, c, rec, path, sample=sample, cache_dir=cache_dir, device=device,
                                 progress=progress, draw=draw, root=root), say)
    return out


def _in_range(label: str, rows: Any) -> Any:
    """Every record value in its range: each lower bound at most its upper one, distances >= 0, the
    flags 0 or 1."""
    v = {c: rows[c].astype(float).to_numpy() for c in COMPARED}
    bad = [f"{c} < 0" for c in ("ade_lower", "box_max_width_m", "smoothed_ade", "base_ade") if (v[c] < 0).any()]
    bad += [f"{m}_upper < {m}_lower" for m in ("ade", "lateral", "longitudinal")
            if (v[f"{m}_upper"] < v[f"{m}_lower"]).any()]  # NaN directions compare False: never flagged
    bad += [f"{c} not 0 or 1" for c in ("bounded", "certified_within") if not np.isin(v[c], (0.0, 1.0)).all()]
    return Check(f"{label}: every record value in its range", "in range", "; ".join(bad) or "in range", "exact",
                 not bad)


def _recertify(entry: dict[str, Any], m: dict[str, Any], c: dict[str, Any], rec: Any, weights: Path, *,
               sample: int | None, cache_dir: Path, device: str, progress: bool, draw: int,
               root: Path | None) -> list[Any]:
    from trajrobust.api import ScenarioSet
    from trajrobust.certify import batch_size_for, certify, settings_from
    from trajrobust.checkpoint import load_weights
    from trajrobust.evaluate import attack_population
    from trajrobust.predictor import DefendedPredictor
    from trajrobust.runkey import at_key_precision

    seed, label = int(m["seed"]), _label(int(m["seed"]), str(m["train_attack"]))
    runner = RE._runner(entry, m, cache_dir=cache_dir, device=device, progress=progress, root=root)
    p, logged = runner.preset, c["doc"].get("settings") or {}
    test = runner.split("test")
    here, claimed = (at_key_precision(RE._plain(b)) for b in (p.eval_attack.to_json(), c.get("eval_budget") or {}))
    out = [RE.declared_check(f"{label}: its logged evaluation budget is the configuration's", here, claimed),
           Check(f"{label}: its logged seed is the card's", seed, logged.get("seed"), "exact",
                 logged.get("seed") == seed),
           Check(f"{label}: its logged history length is the split's", logged.get("t_hist"), int(test.t_hist), "exact",
                 logged.get("t_hist") == int(test.t_hist))]
    if not all(x.ok for x in out):
        return out
    settings = settings_from(logged)
    budget = p.eval_attack if c.get("scenarios") is None else dataclasses.replace(p.eval_attack, subset=c["scenarios"])
    drawn = [test.scenarios[i].scenario_id for i in attack_population(test, budget, seed)[0]]
    key = {"verify": entry["defense"], "seed": seed, "train_attack": m["train_attack"], "draw": draw, "certified": True}
    chosen: set[str] = set()
    for r in settings.radii_m:
        rows = rec[rec["radius_m"] == float(r)]
        every = [str(i) for i in rows["scenario_id"]]
        out += [RE.population_check(f"{label}: r {r:g} m", every, drawn), _in_range(f"{label}: r {r:g} m", rows)]
        drawn_ids = RE.sample_ids(every, sample, {**key, "radius": float(r)})
        chosen |= set(RE.with_extremes(every, rows["ade_upper"], drawn_ids))
    if not all(x.ok for x in out) or not chosen:
        return out
    ids = [i for i in drawn if i in chosen]
    by_id = {s.scenario_id: s for s in test.scenarios}
    defense = runner.defense(entry["defense"])
    predictor = DefendedPredictor(load_weights(runner._network(defense), weights, runner.device).eval(), defense)
    got = certify(predictor, ScenarioSet(**{**test.__dict__, "scenarios": [by_id[i] for i in ids]}),
                  dataclasses.replace(budget, subset=None), settings, seed=seed, batch_size=batch_size_for(p, settings),
                  num_scales=p.model.num_scales, device=runner.device, progress=False).records
    for r in settings.radii_m:
        want, here = (f[f["radius_m"] == float(r)].set_index("scenario_id") for f in (rec, got))
        out += RE._compare(f"{label}: r {r:g} m", want, here, ids, list(COMPARED))
    return out
