"""Where ``bench tables`` reads its runs from: an MLflow store, or a committed export of one.

An export (``results/<preset>/runs/``) holds exactly what the tables, figures, claims and
leaderboard read from a store, in plain files (no pickle), so that a reader can rebuild
``results/<preset>/`` from a clone with ``bench tables --from results/<preset>/runs``:

- ``manifest.json``: format, the store it came from, preset, datasets, run count, the records file
  of each run and a SHA-256 of every file;
- ``runs.parquet``: one row per finished cell run of the preset (run info, params, provenance tags,
  every summary metric), as :func:`trajrobust.store.queries.load_cells` returns them;
- ``configs.json``: each run's logged ``config.json`` (run configuration, full spec with the
  resolved preset and budgets, keys, physical limits);
- ``records-<n>.parquet``: the per-scenario records of every run, with a ``run_id`` column, in the
  columns the report reads (:data:`REPORT_RECORD_COLUMNS`; the store keeps every column). One file
  per column layout, so no column is padded with nulls and every dtype survives, split by runs
  into files of at most :data:`RECORDS_FILE_BYTES` (a repository refuses larger files);
- ``exports.npz``: the example trajectories the figures draw (``<run>/<attack>/<array>``);
- ``matrix_runs.json``: the ``bench matrix`` invocations (wall times, executors);
- ``audits.json`` (when the store has ``bench audit`` runs of the preset): each audit's params and
  its ``audit.json``; ``audit-records-<n>.parquet``: their per-scenario records, which ``bench
  verify`` re-evaluates (:mod:`trajrobust.store.audit_records`);
- ``certified.json`` (when the store has ``bench certify`` runs of the report's models): each run's
  params and its ``certify.json``; ``certify-records-<n>.parquet``: their per-scenario records
  (:mod:`trajrobust.store.certify_records`);
- ``transfers.json`` (when the store has ``bench transfer`` runs of the preset): each transfer's
  params and its ``transfer.json``;
- ``weights.json``: each cell's model key -> the SHA-256 of its trained weights
  (``model.safetensors``; null where the store holds none), which the cards reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from trajrobust import cachepaths
from trajrobust.io import npz_headers
from trajrobust.store import audit_records as AR
from trajrobust.store import certify_records as CR
from trajrobust.store import side_records as SR
from trajrobust.store.connection import resolve_uri, sqlite_path
from trajrobust.store.export_write import (  # noqa: F401 - the writer's names, read here and by its callers
    FORMAT,
    MANIFEST,
    PLANNING_RECORD_COLUMN,
    RECORDS_FILE_BYTES,
    REPORT_RECORD_COLUMNS,
    _records_chunks,
    _sha256,
    write_export,
)
from trajrobust.store.export_checks import (
    check_audits,
    check_configs,
    check_export,
    check_manifest,
    check_matrix_runs,
    check_records,
    check_runs,
    check_digests,
    check_transfers,
    read_json,
)
from trajrobust.store.queries import (
    download_config,
    download_export,
    download_records,
    download_weights,
    load_audit_documents,
    load_cells,
    load_matrix_runs,
    weights_index,
)
from trajrobust.store.transfers import load_transfer_documents

MAX_EXPORT_BYTES = 4_000_000_000  # an array header claiming more is refused before it is read


class RunSource(Protocol):
    """What the report reads: finished cell runs, their records, configs and exports."""

    uri: str  # the store the runs were logged to (an export keeps its origin's)

    def cells(self, datasets: list[str] | None) -> pd.DataFrame: ...

    def matrix_runs(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]: ...

    def records(self, run_id: str) -> pd.DataFrame: ...

    def config(self, run_id: str) -> dict[str, Any]: ...

    def export(self, run_id: str, attack: str) -> dict[str, np.ndarray] | None: ...

    def audits(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]: ...

    def audit_records(self, run_id: str) -> pd.DataFrame | None: ...

    def certified(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]: ...

    def certify_records(self, run_id: str) -> pd.DataFrame | None: ...

    def transfers(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]: ...

    def weights_digests(self, run_ids: list[str]) -> dict[str, str | None]: ...

    def weights_bytes(self, model_key: str) -> bytes | None: ...


class StoreSource:
    """An MLflow tracking store (``sqlite:///mlflow.db``, a server URL, ...)."""

    def __init__(self, uri: str | None):
        self.uri = resolve_uri(uri)
        path = sqlite_path(self.uri)
        if path is not None and not path.exists():
            raise FileNotFoundError(f"no MLflow store at {path} (run bench matrix first, or pass --tracking-uri)")
        self._configs: dict[str, dict[str, Any]] = {}
        self._cells: dict[tuple[str, ...], pd.DataFrame] = {}
        self._exports: dict[tuple[str, str], dict[str, np.ndarray] | None] = {}
        self._weights: dict[str, str] | None = None  # model key -> the run holding its weights
        self._digests: dict[str, str | None] = {}

    def cells(self, datasets: list[str] | None) -> pd.DataFrame:
        key = tuple(datasets or ())
        if key not in self._cells:  # one store query per report, whichever part asks (tables, Table 1's predictors)
            self._cells[key] = load_cells(self.uri, datasets, None)
        return self._cells[key].copy()

    def matrix_runs(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return load_matrix_runs(self.uri, datasets, preset)

    def records(self, run_id: str) -> pd.DataFrame:
        return download_records(self.uri, run_id)

    def config(self, run_id: str) -> dict[str, Any]:
        if run_id not in self._configs:  # read per cell by the checks, provenance and export
            self._configs[run_id] = download_config(self.uri, run_id)
        return self._configs[run_id]

    def export(self, run_id: str, attack: str) -> dict[str, np.ndarray] | None:
        if (run_id, attack) not in self._exports:  # figures, pictures and the export read the same arrays
            self._exports[run_id, attack] = download_export(self.uri, run_id, attack)
        return self._exports[run_id, attack]

    def audits(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return load_audit_documents(self.uri, datasets, preset)

    def audit_records(self, run_id: str) -> pd.DataFrame | None:
        return AR.download_audit_records(self.uri, run_id)

    def certified(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return CR.load_certify_documents(self.uri, datasets, preset)

    def certify_records(self, run_id: str) -> pd.DataFrame | None:
        return SR.download_side_records(self.uri, run_id)

    def transfers(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return load_transfer_documents(self.uri, datasets, preset)

    def weights_bytes(self, model_key: str) -> bytes | None:
        """The model's weights as the run that trained it logged them; else, for a model a cell
        loaded from the cache (trained by an earlier run logged elsewhere), the cache's file of
        that model key (``$TRAJROBUST_CACHE``): the bits the cell evaluated."""
        if self._weights is None:  # every finished cell of the store: a model may be logged by another cell
            self._weights = weights_index(self.uri, [str(r) for r in self.cells(None)["run_id"]])
        run_id = self._weights.get(model_key)
        if run_id:
            return download_weights(self.uri, run_id, model_key)
        cached = cachepaths.model_weights(cachepaths.default_cache_dir(), model_key)
        return cached.read_bytes() if cached.is_file() else None

    def weights_digests(self, run_ids: list[str]) -> dict[str, str | None]:
        for key in self._model_keys(run_ids):
            if key not in self._digests:
                blob = self.weights_bytes(key)
                self._digests[key] = _sha256(blob) if blob is not None else None
        return {k: self._digests[k] for k in self._model_keys(run_ids)}

    def _model_keys(self, run_ids: list[str]) -> list[str]:
        cells = self.cells(None)
        return sorted(set(map(str, cells.loc[cells["run_id"].isin(run_ids), "model_key"])))


class ExportSource:
    """A folder written by :func:`write_export` (checked against its manifest on open)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        mpath = self.folder / MANIFEST
        if not mpath.is_file():
            raise FileNotFoundError(f"{mpath}: no run export here (write one with bench tables --export-runs)")
        self.manifest = read_json(mpath, dict, "a manifest")
        check_manifest(self.manifest, mpath, FORMAT)
        links = [p.name for p in self.folder.iterdir() if p.is_symlink()]
        if links:
            raise ValueError(f"{self.folder / links[0]}: a link; an export holds its own files")
        for name, digest in sorted(self.manifest.get("files", {}).items()):
            path = self.folder / name
            if path.is_symlink():
                raise ValueError(f"{path}: a link; an export holds its own files")
            if not path.is_file():
                raise FileNotFoundError(f"{path}: listed in {mpath} but missing")
            if _sha256(path.read_bytes()) != digest:
                raise ValueError(f"{path}: its SHA-256 differs from {mpath} (the export was changed or truncated)")
        self.uri = str(self.manifest.get("tracking_uri", ""))
        self._configs: dict[str, Any] | None = None
        self._records: dict[str, pd.DataFrame] = {}
        self._exports: dict[str, np.ndarray] | None = None
        self._checked_exports: set[str] = set()
        self._digests: dict[str, Any] | None = None
        # the small files are checked whole now: a bad one fails before any table is written
        self._runs = self._read_runs()
        missing = sorted(set(self._runs["run_id"]) - set(self.manifest.get("records", {})))
        if missing:
            raise ValueError(f"{mpath}: run {missing[0]} (and {len(missing) - 1} more) has no records file")
        self.config(str(self._runs["run_id"].iloc[0]) if len(self._runs) else "")

    def _read_runs(self) -> pd.DataFrame:
        path = self.folder / "runs.parquet"
        try:
            df = pd.read_parquet(path)
        except Exception as exc:  # not a parquet file: one line, not a traceback
            raise ValueError(f"{path}: not a parquet table ({type(exc).__name__})") from None
        check_runs(df, path, self.manifest)
        # a seed is a whole number whatever type it was stored as (0, 0.0, "0"): one cell, one identity
        return df.assign(seed=pd.to_numeric(df["seed"]).astype("int64"))

    def cells(self, datasets: list[str] | None) -> pd.DataFrame:
        df = self._runs.copy()
        return df[df["dataset"].isin(datasets)].reset_index(drop=True) if datasets else df

    def matrix_runs(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        path = self.folder / "matrix_runs.json"
        runs = read_json(path, list, "the matrix runs")
        check_matrix_runs(runs, path)
        return [m for m in runs if (not datasets or m.get("dataset") in datasets) and m.get("preset") == preset]

    def records(self, run_id: str) -> pd.DataFrame:
        files = self.manifest.get("records", {})
        if run_id not in files:
            raise ValueError(f"{self.folder}: no records of run {run_id}")
        name = files[run_id]
        if name not in self._records:
            try:
                df = pd.read_parquet(self.folder / name)
            except Exception as exc:
                raise ValueError(f"{self.folder / name}: not a parquet table ({type(exc).__name__})") from None
            check_records(df, self.folder / name)
            self._records[name] = df
        df = self._records[name]
        mine = df[df["run_id"] == run_id].drop(columns="run_id").reset_index(drop=True)
        if mine.empty:  # every finished cell has records (its benign rows at least)
            raise ValueError(f"{self.folder / name}: no records of run {run_id}, which the manifest puts there")
        return mine

    def config(self, run_id: str) -> dict[str, Any]:
        if self._configs is None:
            path = self.folder / "configs.json"
            configs = read_json(path, dict, "the runs' configurations")
            check_configs(configs, path, [str(r) for r in self._runs["run_id"]])
            self._configs = configs
        return self._configs.get(run_id, {})

    def export(self, run_id: str, attack: str) -> dict[str, np.ndarray] | None:
        if self._exports is None:
            path = self.folder / "exports.npz"
            try:
                npz_headers(path, MAX_EXPORT_BYTES)  # headers that match their bytes
                with np.load(path, allow_pickle=False) as z:
                    self._exports = {k: z[k] for k in z.files}
            except ValueError as exc:
                raise ValueError(str(exc) if str(exc).startswith(str(path)) else f"{path}: {exc}") from None
            except Exception as exc:  # not a zip of arrays: one line, not a traceback
                raise ValueError(f"{path}: not the export's arrays ({type(exc).__name__}: "
                                 f"{(str(exc).splitlines() or [''])[0][:120]})") from None
        prefix = f"{run_id}/{attack}/"
        arrays = {k[len(prefix):]: v for k, v in self._exports.items() if k.startswith(prefix)}
        if arrays and prefix not in self._checked_exports:
            check_export(arrays, self.folder / "exports.npz", prefix.rstrip("/"))
            self._checked_exports.add(prefix)
        return arrays or None

    def _documents(self, name: str, what: str, check: Any, datasets: list[str] | None,
                   preset: str) -> list[dict[str, Any]]:
        """The side runs of file ``name`` (``audits.json``...) of ``datasets`` and ``preset``, checked;
        none where the export has no such file (made before they existed, or without such runs)."""
        if name not in self.manifest.get("files", {}):
            return []
        path = self.folder / name
        every = read_json(path, list, what)
        check(every, path)
        return [d for d in every if (not datasets or d["dataset"] in datasets) and d["preset"] == preset]

    def audits(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return self._documents("audits.json", "the audits", check_audits, datasets, preset)

    def audit_records(self, run_id: str) -> pd.DataFrame | None:
        return AR.read_audit_records(self.folder, self.manifest, self._records, run_id)

    def certified(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return self._documents(CR.DOCUMENTS, "the certify runs", CR.check_certified, datasets, preset)

    def certify_records(self, run_id: str) -> pd.DataFrame | None:
        return SR.read_side_records(CR.CERTIFY, self.folder, self.manifest, self._records, run_id)

    def transfers(self, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
        return self._documents("transfers.json", "the transfers", check_transfers, datasets, preset)

    def weights_bytes(self, model_key: str) -> bytes | None:
        return None  # an export holds no weights: a results folder ships them beside it (weights/)

    def weights_digests(self, run_ids: list[str]) -> dict[str, str | None]:
        keys = sorted(set(map(str, self._runs.loc[self._runs["run_id"].isin(run_ids), "model_key"])))
        if "weights.json" not in self.manifest.get("files", {}):  # an export made before weights were hashed
            return {k: None for k in keys}
        if self._digests is None:
            path = self.folder / "weights.json"
            self._digests = read_json(path, dict, "the weights' digests")
            check_digests(self._digests, path)
        return {k: self._digests.get(k) for k in keys}
