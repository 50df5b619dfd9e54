"""The per-scenario records of the runs beside the cells (``bench audit``, ``bench certify``) in a run
export, which ``bench verify`` re-evaluates.

Each such run logs ``records.parquet`` beside its summary document (``audit.json``,
``certify.json``). An export keeps the columns its kind declares (:class:`SideRecords`) in
``<prefix><n>.parquet`` files with a ``run_id`` column (the side run's), which the manifest maps
under the kind's key (run id -> file) and hashes as it hashes every file. An export made before a
kind's records were kept has no such key: verify then fails, naming what is missing.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pandas as pd

from trajrobust.store.queries import artifact_bytes


@dataclass(frozen=True)
class SideRecords:
    """One kind of side run's records in an export."""

    what: str  # the kind, as messages name it
    manifest_key: str  # the manifest's map of run id -> records file
    file_prefix: str  # the records files' names: <prefix><n>.parquet
    columns: tuple[str, ...]  # what an export keeps
    required: tuple[str, ...]  # what every exported file must have (the rest may be absent in an older run)


def download_side_records(uri: str, run_id: str) -> pd.DataFrame | None:
    """A side run's logged ``records.parquet`` (None when the run holds none)."""
    blob = artifact_bytes(uri, run_id, "records.parquet")
    return pd.read_parquet(io.BytesIO(blob)) if blob is not None else None


def record_frames(kind: SideRecords, read: Callable[[str], pd.DataFrame | None] | None,
                  docs: list[dict[str, Any]]) -> list[tuple[str, pd.DataFrame]]:
    """(run id, its records in the exported columns, with a ``run_id`` column) of each of ``docs``, in
    run id order. A run whose source holds no records (an export from before they were kept) is
    left out: bench verify names it as missing rather than passing it."""
    frames = []
    for run_id in sorted({str(d["run_id"]) for d in docs if d.get("run_id")}):
        rec = read(run_id) if read is not None else None
        if rec is not None and len(rec):
            frames.append((run_id, rec[[c for c in kind.columns if c in rec.columns]].assign(run_id=run_id)))
    return frames


def export_side_records(kind: SideRecords, frames: list[tuple[str, pd.DataFrame]],
                        chunks: Callable[[list[tuple[str, pd.DataFrame]]], list[tuple[bytes, list[str]]]]
                        ) -> tuple[dict[str, bytes], dict[str, str]]:
    """The export's files of ``frames`` (split by ``chunks``, as the cells' records are) and the
    manifest's map of run id -> file."""
    blobs: dict[str, bytes] = {}
    files: dict[str, str] = {}
    for n, (blob, run_ids) in enumerate(chunks(frames) if frames else []):
        name = f"{kind.file_prefix}{n}.parquet"
        blobs[name] = blob
        files.update({run_id: name for run_id in run_ids})
    return blobs, dict(sorted(files.items()))


def read_side_records(kind: SideRecords, folder: Path, manifest: dict[str, Any], cache: dict[str, pd.DataFrame],
                      run_id: str) -> pd.DataFrame | None:
    """The exported records of side run ``run_id`` (None when the export has none of it); the files
    were hashed against the manifest when the export was opened."""
    name = (manifest.get(kind.manifest_key) or {}).get(run_id)
    if name is None:
        return None
    if name not in cache:
        path = folder / name
        try:
            df = pd.read_parquet(path)
        except Exception as exc:  # not a parquet file: one line, not a traceback
            raise ValueError(f"{path}: not a parquet table ({type(exc).__name__})") from None
        missing = [c for c in kind.required if c not in df.columns]
        if missing:
            raise ValueError(f"{path}: no column {', '.join(missing)} (not the {kind.what} records of a bench tables "
                             "export)")
        cache[name] = df
    mine = cache[name][cache[name]["run_id"] == run_id].drop(columns="run_id").reset_index(drop=True)
    return mine if len(mine) else None
