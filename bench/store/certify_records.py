"""``certify`` runs (``bench certify``, :mod:`trajrobust.certify`) as the reports read them: one per model
and seed, holding the smoothing's parameters, ``certify.json`` (settings, per-radius summary,
checks) and ``records.parquet`` (one row per scenario and radius).

:func:`load_certify_documents` reads every FINISHED one of a preset (not the latest only: two runs of
one model are the report's error, naming both, as two runs of a cell are); an export keeps them as
``certified.json`` and their records as ``certify-records-<n>.parquet`` (:data:`CERTIFY`, the manifest
key ``certify_records``), which ``bench verify`` re-certifies.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.store.connection import KIND_CERTIFY
from trajrobust.store.queries import artifact_bytes, kind_frame
from trajrobust.store.side_records import SideRecords

#: every column of a certify run's records (trajrobust.certify.certify_batch): the summary is their
#: mean and bench verify compares each
CERTIFY_RECORD_COLUMNS = ("scenario_id", "index", "radius_m", "base_ade", "smoothed_ade", "smoothed_lateral",
                          "smoothed_longitudinal", "ade_upper", "ade_lower", "lateral_upper", "lateral_lower",
                          "longitudinal_upper", "longitudinal_lower", "box_max_width_m", "bounded", "certified_within")
REQUIRED_CERTIFY_COLUMNS = ("run_id", "scenario_id", "radius_m", "ade_upper")
CERTIFY = SideRecords("certify", "certify_records", "certify-records-", CERTIFY_RECORD_COLUMNS,
                      REQUIRED_CERTIFY_COLUMNS)
DOCUMENTS = "certified.json"  # the export's file of the certify runs (params and certify.json each)
#: the strings every exported certify run names
NAMED = ("run_id", "dataset", "preset", "defense", "train_attack", "model_key")


def load_certify_documents(uri: str, datasets: list[str] | None = None,
                           preset: str | None = None) -> list[dict[str, Any]]:
    """Every FINISHED certify run of ``preset``: which model (dataset, defense, train attack, seed,
    model key), the subset it drew (``scenarios``, ``eval_budget``) and its ``certify.json`` (``doc``)."""
    df = kind_frame(uri, KIND_CERTIFY, datasets, preset, finished=True)
    if df.empty:
        return []
    df = df.rename(columns=lambda col: col[len("params."):] if col.startswith("params.") else col)
    out = []
    for r in df.sort_values(["dataset", "defense", "train_attack", "seed", "run_id"]).to_dict("records"):
        blob = artifact_bytes(uri, r["run_id"], "certify.json")
        if blob is None:  # a FINISHED certify run always logged it: its files were not copied with the store
            raise ValueError(f"{uri}: certify run {r['run_id']} has no certify.json artifact")
        model = r.get("model") if isinstance(r.get("model"), str) else DEFAULT_PREDICTOR
        scenarios = str(r.get("scenarios"))
        out.append({**{k: str(r[k]) for k in NAMED}, "seed": int(r["seed"]),
                    **({"model": model} if model != DEFAULT_PREDICTOR else {}),
                    "scenarios": int(scenarios) if scenarios.isdigit() else None,
                    "eval_budget": json.loads(r["eval_budget"]) if isinstance(r.get("eval_budget"), str) else None,
                    "doc": json.loads(blob.decode())})
    return out


def check_certified(docs: list[Any], path: Path) -> None:
    """``certified.json``: each entry names its model in strings, a whole-number seed, and holds a
    ``doc`` with its settings and per-radius summary."""
    for i, d in enumerate(docs):
        if not isinstance(d, dict) or not all(isinstance(d.get(k), str) and d[k] for k in NAMED) \
                or isinstance(d.get("seed"), bool) or not isinstance(d.get("seed"), int):
            raise ValueError(f"{path}: entry {i} must be an object with {', '.join(NAMED)} strings and a seed")
        doc = d.get("doc")
        if not (isinstance(doc, dict) and isinstance(doc.get("settings"), dict) and isinstance(doc.get("radii"), dict)):
            raise ValueError(f"{path}: entry {i} (run {d['run_id']}): 'doc' must be an object with settings and radii")
