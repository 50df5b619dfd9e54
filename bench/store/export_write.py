"""Writing a run export (``bench tables --export-runs``): the files :class:`trajrobust.store.source.ExportSource`
reads back, each hashed in the manifest (the layout: :mod:`trajrobust.store.source`)."""

from __future__ import annotations

import hashlib
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajrobust.io import atomic_write_bytes, atomic_write_json
from trajrobust.planning import COLUMNS as PLANNING_COLUMNS
from trajrobust.store import audit_records as AR
from trajrobust.store import certify_records as CR
from trajrobust.store import side_records as SR

FORMAT = "trajrobust-runs/1"
MANIFEST = "manifest.json"
#: the per-scenario columns that the tables, claims, leaderboard and figures read
#: (trajrobust.report.stats, .leaderboard, .data); an export drops the others, which are not needed
#: to rebuild a results folder and would triple its size (ApolloScape: 19.5 MB -> 7.2 MB)
REPORT_RECORD_COLUMNS = ("scenario_id", "index", "attack", "setting", "ade", "lateral", "longitudinal",
                         "adv_ade", "adv_lateral", "adv_longitudinal", "theta",
                         # what bench verify re-evaluates beside the metrics: each scenario's success
                         # (the declared threshold) and its perturbation's size (the declared bound)
                         "success", "max_deviation_m")
#: ... and the planning columns (trajrobust.planning.COLUMNS at each horizon, ``lane_invasion_1s``):
#: the cards' lane-invasion and off-road rates are their means, which bench verify re-evaluates
PLANNING_RECORD_COLUMN = re.compile(r"^(%s)_[0-9.]+s$" % "|".join(PLANNING_COLUMNS))
RECORDS_FILE_BYTES = 4_000_000  # GitHub warns at 50 MB; this project's repository refuses files over 5 MB


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False, compression="zstd")
    return buf.getvalue()


def _records_chunks(frames: list[tuple[str, pd.DataFrame]],
                    limit: int = RECORDS_FILE_BYTES) -> list[tuple[bytes, list[str]]]:
    """One layout's runs as parquet files of at most ``limit`` bytes each (a run is never split;
    runs keep their order): (file bytes, its run ids)."""
    blob = _parquet_bytes(pd.concat([f for _, f in frames], ignore_index=True))
    if len(blob) <= limit or len(frames) == 1:
        return [(blob, [run_id for run_id, _ in frames])]
    half = len(frames) // 2
    return _records_chunks(frames[:half], limit) + _records_chunks(frames[half:], limit)


def write_export(data: Any, folder: str | Path, exports: list[tuple[str, str]]) -> list[Path]:
    """Write the runs behind ``data`` (a :class:`trajrobust.report.data.ReportData`) to
    ``folder``; ``exports`` are the (run id, attack) pairs whose example arrays the figures draw."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    sides = ((AR.AUDIT, data.audits, "audit_records"), (CR.CERTIFY, getattr(data, "certified", []), "certify_records"))
    prefixes = ["records-", *(kind.file_prefix for kind, _, _ in sides)]
    for stale in [p for prefix in prefixes for p in out.glob(f"{prefix}*.parquet")]:  # a re-export may have fewer
        stale.unlink()
    # the other predictors' runs too: Table 1 has a row for each (trajrobust.report.writers.write_all)
    parts = [data.runs, data.option_runs, *(o.runs for o in getattr(data, "other_models", {}).values())]
    every = pd.concat([p for p in parts if len(p)], ignore_index=True)
    runs = every.sort_values("run_id", kind="mergesort").reset_index(drop=True)
    blobs: dict[str, bytes] = {"runs.parquet": _parquet_bytes(every)}
    layouts: dict[tuple[str, ...], list[tuple[str, pd.DataFrame]]] = {}
    for run_id in map(str, runs["run_id"]):
        rec = data.source.records(run_id)  # every setting's rows, not the view's
        rec = rec[[c for c in REPORT_RECORD_COLUMNS if c in rec.columns]
                  + sorted(c for c in rec.columns if PLANNING_RECORD_COLUMN.match(str(c)))]
        layout = tuple(f"{c}:{rec[c].dtype}" for c in rec.columns)
        layouts.setdefault(layout, []).append((run_id, rec.assign(run_id=run_id)))
    record_files: dict[str, str] = {}
    chunks = [chunk for _, frames in sorted(layouts.items()) for chunk in _records_chunks(frames)]
    for n, (blob, run_ids) in enumerate(chunks):
        name = f"records-{n}.parquet"
        blobs[name] = blob
        record_files.update({run_id: name for run_id in run_ids})
    configs = {str(r): data.source.config(str(r)) for r in runs["run_id"]}
    blobs["configs.json"] = (json.dumps(configs, indent=1, sort_keys=True, default=str) + "\n").encode()
    arrays = {}
    for run_id, attack in sorted(set(exports)):
        for k, v in (data.source.export(run_id, attack) or {}).items():
            arrays[f"{run_id}/{attack}/{k}"] = v
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    blobs["exports.npz"] = buf.getvalue()
    matrix = [{**m, "preset": m.get("preset", data.preset)} for m in data.matrix_runs]
    blobs["matrix_runs.json"] = (json.dumps(matrix, indent=1, sort_keys=True, default=str) + "\n").encode()
    digests = data.source.weights_digests(list(map(str, runs["run_id"])))
    blobs["weights.json"] = (json.dumps(digests, indent=1, sort_keys=True) + "\n").encode()
    side_files: dict[str, dict[str, str]] = {}  # the side runs' per-scenario records, which bench verify re-evaluates
    for kind, docs, read in sides:
        frames = SR.record_frames(kind, getattr(data.source, read, None), docs)
        files, side_files[kind.manifest_key] = SR.export_side_records(kind, frames, _records_chunks)
        blobs.update(files)
    for name, docs in (("audits.json", data.audits), ("transfers.json", getattr(data, "transfers", [])),
                       (CR.DOCUMENTS, getattr(data, "certified", []))):
        if docs:
            blobs[name] = (json.dumps(docs, indent=1, sort_keys=True, default=str) + "\n").encode()
        elif (out / name).exists():  # an earlier export's, no longer in the store
            (out / name).unlink()
    written = []
    for name, blob in blobs.items():
        atomic_write_bytes(out / name, blob)
        written.append(out / name)
    manifest = {"format": FORMAT, "tracking_uri": data.uri, "preset": data.preset, "datasets": data.datasets,
                "runs": int(len(runs)), "records": dict(sorted(record_files.items())),
                **{key: files for key, files in side_files.items() if files},
                "files": {name: _sha256(blob) for name, blob in sorted(blobs.items())}}
    atomic_write_json(out / MANIFEST, manifest)
    return [*written, out / MANIFEST]
