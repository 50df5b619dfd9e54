"""The audits' per-scenario records in a run export, which ``bench verify`` re-evaluates.

A ``bench audit`` run logs ``records.parquet`` (one row per scenario, objective and member, plus
the ``worst`` rows: :func:`trajrobust.audit.run_audit`) beside its ``audit.json``. An export keeps
the columns the worst case, the summary and the re-evaluation read (:data:`AUDIT_RECORD_COLUMNS`)
in ``audit-records-<n>.parquet`` files (a ``run_id`` column: the audit run's), which the manifest
maps under :data:`MANIFEST_KEY` (audit run id -> file) and hashes as it hashes every file. An
export made before they were kept has no such key: verify then fails, naming what is missing.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import pandas as pd

from trajrobust.store.queries import artifact_bytes

#: the audit records' columns an export keeps: the scenario, its objective and member, the worst
#: case's winner, and what the worst case, the summary and bench verify compare
AUDIT_RECORD_COLUMNS = ("scenario_id", "index", "group", "attack", "objective", "member", "winner", "feasible",
                        "attack_metric_benign", "attack_metric_adv", "success", "max_deviation_m")
#: those every exported audit record file must have (the rest may be absent in an older audit)
REQUIRED_AUDIT_COLUMNS = ("run_id", "scenario_id", "objective", "member", "attack_metric_adv")
MANIFEST_KEY = "audit_records"
FILE_PREFIX = "audit-records-"


def download_audit_records(uri: str, run_id: str) -> pd.DataFrame | None:
    """An audit run's logged ``records.parquet`` (None when the run holds none)."""
    blob = artifact_bytes(uri, run_id, "records.parquet")
    return pd.read_parquet(io.BytesIO(blob)) if blob is not None else None


def audit_record_frames(source: Any, audits: list[dict[str, Any]]) -> list[tuple[str, pd.DataFrame]]:
    """(audit run id, its records in the exported columns, with a ``run_id`` column) of each of
    ``audits``, in run id order. An audit whose source holds no records (an export from before they
    were kept) is left out: bench verify names it as missing rather than passing it."""
    read = getattr(source, "audit_records", None)
    frames = []
    for run_id in sorted({str(a["run_id"]) for a in audits if a.get("run_id")}):
        rec = read(run_id) if read is not None else None
        if rec is not None and len(rec):
            frames.append((run_id, rec[[c for c in AUDIT_RECORD_COLUMNS if c in rec.columns]].assign(run_id=run_id)))
    return frames


def read_audit_records(folder: Path, manifest: dict[str, Any], cache: dict[str, pd.DataFrame],
                       run_id: str) -> pd.DataFrame | None:
    """The exported records of audit run ``run_id`` (None when the export has none of it); the
    files were hashed against the manifest when the export was opened."""
    name = (manifest.get(MANIFEST_KEY) or {}).get(run_id)
    if name is None:
        return None
    if name not in cache:
        path = folder / name
        try:
            df = pd.read_parquet(path)
        except Exception as exc:  # not a parquet file: one line, not a traceback
            raise ValueError(f"{path}: not a parquet table ({type(exc).__name__})") from None
        missing = [c for c in REQUIRED_AUDIT_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"{path}: no column {', '.join(missing)} (not a bench tables export's audit records)")
        cache[name] = df
    mine = cache[name][cache[name]["run_id"] == run_id].drop(columns="run_id").reset_index(drop=True)
    return mine if len(mine) else None
