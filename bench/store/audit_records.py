"""The audits' per-scenario records in a run export, which ``bench verify`` re-evaluates.

A ``bench audit`` run logs ``records.parquet`` (one row per scenario, objective and member, plus
the ``worst`` rows: :func:`trajrobust.audit.run_audit`) beside its ``audit.json``. An export keeps
the columns the worst case, the summary and the re-evaluation read (:data:`AUDIT_RECORD_COLUMNS`)
in ``audit-records-<n>.parquet`` files (a ``run_id`` column: the audit run's), which the manifest
maps under :data:`MANIFEST_KEY` (audit run id -> file): :mod:`trajrobust.store.side_records`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from trajrobust.store.side_records import SideRecords, download_side_records, read_side_records, record_frames

#: the audit records' columns an export keeps: the scenario, its objective and member, the worst
#: case's winner, and what the worst case, the summary and bench verify compare
AUDIT_RECORD_COLUMNS = ("scenario_id", "index", "group", "attack", "objective", "member", "winner", "feasible",
                        "attack_metric_benign", "attack_metric_adv", "success", "max_deviation_m")
#: those every exported audit record file must have (the rest may be absent in an older audit)
REQUIRED_AUDIT_COLUMNS = ("run_id", "scenario_id", "objective", "member", "attack_metric_adv")
MANIFEST_KEY = "audit_records"
FILE_PREFIX = "audit-records-"
AUDIT = SideRecords("audit", MANIFEST_KEY, FILE_PREFIX, AUDIT_RECORD_COLUMNS, REQUIRED_AUDIT_COLUMNS)

download_audit_records = download_side_records  # an audit run's logged records.parquet


def audit_record_frames(source: Any, audits: list[dict[str, Any]]) -> list[tuple[str, pd.DataFrame]]:
    """(audit run id, its records in the exported columns, with a ``run_id`` column) of each of ``audits``."""
    return record_frames(AUDIT, getattr(source, "audit_records", None), audits)


def read_audit_records(folder: Path, manifest: dict[str, Any], cache: dict[str, pd.DataFrame],
                       run_id: str) -> pd.DataFrame | None:
    """The exported records of audit run ``run_id`` (None when the export has none of it)."""
    return read_side_records(AUDIT, folder, manifest, cache, run_id)
