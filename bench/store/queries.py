"""Reading the store: the cells, audits and matrix runs the reports are made of, and their artifacts."""

from __future__ import annotations

import io
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.store import schema as S
from trajrobust.store.connection import (
    KIND_AUDIT,
    KIND_CELL,
    KIND_MATRIX,
    _retry,
    client,
    experiments,
    resolve_uri,
)
from trajrobust.store.facts import FACTS_COLUMN
from trajrobust.store.liveness import run_is_alive


def load_audits(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> pd.DataFrame:
    """One row per FINISHED audit run (params and ``audit.*`` metrics as columns; latest per
    dataset, preset, defense, train attack and seed)."""
    df = kind_frame(uri, KIND_AUDIT, datasets, preset, finished=True)
    if df.empty:
        return df
    df = df.rename(columns=lambda c: c[len("params."):] if c.startswith("params.") else
                   c[len("metrics."):] if c.startswith("metrics.") else c)
    df["model"] = _column(df, "model").fillna(DEFAULT_PREDICTOR)  # audits from before predictors were plugins
    df = df.sort_values(["end_time", "run_id"]).drop_duplicates(
        ["dataset", "preset", "model", "defense", "train_attack", "seed"], keep="last")
    return df.sort_values(["dataset", "preset", "model", "defense", "train_attack", "seed"]).reset_index(drop=True)


# ---------------------------------------------------------------------------------------------
# Queries

def _search(uri: str, experiment_ids: list[str], filter_string: str) -> list[Any]:
    c = client(uri)
    out, token = [], None
    while True:
        page = _retry(c.search_runs, experiment_ids, filter_string=filter_string, max_results=1000,
                      page_token=token)
        out += list(page)
        token = page.token
        if not token:
            return out


def running_runs(uri: str, experiment_id: str, kind: str) -> list[Any]:
    """The runs of ``kind`` (:data:`KIND_MATRIX`...) the store says are RUNNING, alive or not."""
    return _search(uri, [experiment_id], f"attributes.status = 'RUNNING' and tags.`{S.tag('kind')}` = '{kind}'")


def find_cell_runs(uri: str, experiment_id: str, result_key: str) -> list[Any]:
    """Every cell run (any status) with this result key."""
    return _search(uri, [experiment_id], f"tags.`{S.tag('result_key')}` = '{result_key}'")


def cell_status(uri: str, runs: list[Any]) -> str:
    """``finished`` | ``running`` (alive) | ``dead`` (RUNNING, owner gone) | ``failed`` | ``missing``."""
    statuses = [r.info.status for r in runs]
    if "FINISHED" in statuses:
        return "finished"
    running = [r for r in runs if r.info.status == "RUNNING"]
    if any(run_is_alive(r) for r in running):
        return "running"
    if running:
        return "dead"
    return "failed" if runs else "missing"


def latest(runs: list[Any]) -> Any:
    """The most recent run (end time, then start time, then id: deterministic)."""
    return max(runs, key=lambda r: (r.info.end_time or 0, r.info.start_time or 0, r.info.run_id))


def search_frame(uri: str, experiment_ids: list[str], filter_string: str) -> pd.DataFrame:
    """``mlflow.search_runs`` on the store at ``uri``: one row per run, columns ``run_id status
    start_time end_time`` and ``params.*``, ``tags.*``, ``metrics.*`` (times as epoch milliseconds,
    as the runs' own ``info`` has them)."""
    import mlflow

    previous = mlflow.get_tracking_uri() if mlflow.is_tracking_uri_set() else None
    mlflow.set_tracking_uri(uri)  # search_runs reads the global store
    try:
        df = _retry(mlflow.search_runs, experiment_ids=list(experiment_ids), filter_string=filter_string,
                    output_format="pandas")
    finally:
        if previous is not None:
            mlflow.set_tracking_uri(previous)
    for col in ("start_time", "end_time"):  # integer ns -> ms: exact, unlike float seconds x 1000
        if col in df:
            df[col] = pd.Series([None if pd.isna(t) else t.value // 1_000_000 for t in pd.to_datetime(df[col], utc=True)],
                                index=df.index, dtype=object)
    return df


def _column(df: pd.DataFrame, name: str, default: Any = None) -> pd.Series:
    return df[name] if name in df else pd.Series([default] * len(df), index=df.index, dtype=object)


def kind_frame(uri: str, kind: str, datasets: list[str] | None = None, preset: str | None = None,
               finished: bool = False) -> pd.DataFrame:
    """:func:`search_frame` over the runs of ``kind`` (tag ``trajrobust.kind``) in the datasets'
    experiments (all when None), of one preset (param) and, with ``finished``, FINISHED only."""
    uri = resolve_uri(uri)
    exps = experiments(uri)
    if datasets:
        exps = {d: e for d, e in exps.items() if d in datasets}
    if not exps:
        return pd.DataFrame()
    filt = f"tags.`{S.tag('kind')}` = '{kind}'"
    if finished:
        filt = "attributes.status = 'FINISHED' and " + filt
    if preset:
        filt += f" and params.preset = '{preset}'"
    return search_frame(uri, list(exps.values()), filt)


def load_cells(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> pd.DataFrame:
    """One row per FINISHED cell run: run info, params and every schema metric as a column.

    Columns: ``run_id experiment_id dataset preset seed defense train_attack test_attacks result_key model_key
    defense_options start_time end_time``, the provenance tags, then the metric names (sorted).
    Sorted deterministically.
    """
    empty = pd.DataFrame(columns=["run_id", "dataset", "preset", "seed", "defense", "train_attack"])
    runs = kind_frame(uri, KIND_CELL, datasets, preset, finished=True)
    if runs.empty:
        return empty
    df = pd.DataFrame({"run_id": runs["run_id"], "experiment_id": _column(runs, "experiment_id")})
    for name in ("dataset", "preset", "seed", "defense", "train_attack", "test_attacks", "result_key", "model_key"):
        df[name] = _column(runs, f"params.{name}")
    df["seed"] = df["seed"].fillna(0).astype(int)
    df["model"] = _column(runs, "params.model").fillna(DEFAULT_PREDICTOR)  # runs from before predictors were plugins
    df["defense_options"] = _column(runs, "params.defense_options").fillna("{}")
    for name in ("limits_source", "over_limits", "eval_settings"):  # the threat model (runs since they existed)
        if f"params.{name}" in runs:
            df[name] = _column(runs, f"params.{name}")
    if f"tags.{S.tag(FACTS_COLUMN)}" in runs:  # runs since the tag existed (trajrobust.store.facts)
        df[FACTS_COLUMN] = _column(runs, f"tags.{S.tag(FACTS_COLUMN)}").fillna("")
    df["start_time"], df["end_time"] = runs["start_time"], runs["end_time"]
    for k in ("git_commit", "git_dirty", "version", "torch_version", "mlflow_version", "python_version", "device",
              "kernels"):
        df[S.tag(k)] = _column(runs, f"tags.{S.tag(k)}").fillna("")
    metrics = sorted(c for c in runs.columns if c.startswith("metrics."))
    df = pd.concat([df, runs[metrics].rename(columns=lambda c: c[len("metrics."):])], axis=1)
    return df.sort_values(["dataset", "preset", "defense", "train_attack", "seed", "end_time", "run_id"],
                          kind="mergesort").reset_index(drop=True)


def load_matrix_runs(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> list[dict[str, Any]]:
    """The ``bench matrix`` invocations that ran to their end (FINISHED, or FAILED when a cell
    failed): status, params and metrics, oldest first."""
    runs = kind_frame(uri, KIND_MATRIX, datasets, preset)
    out = []
    for r in runs.to_dict("records"):
        if r["status"] not in ("FINISHED", "FAILED"):
            continue
        row = {"run_id": r["run_id"], "status": r["status"], "start_time": r["start_time"], "end_time": r["end_time"]}
        for prefix in ("params.", "metrics."):  # a run has only the params and metrics it logged
            row.update({k[len(prefix):]: v for k, v in r.items() if k.startswith(prefix) and not pd.isna(v)})
        out.append(row)
    out.sort(key=lambda r: (r["start_time"] or 0, r["run_id"]))
    return out


def download_records(uri: str, run_id: str) -> pd.DataFrame:
    """A cell's per-scenario records (``records.parquet``)."""
    c = client(resolve_uri(uri))
    with tempfile.TemporaryDirectory(prefix="trajrobust-records-") as tmp:
        path = c.download_artifacts(run_id, "records.parquet", tmp)
        return pd.read_parquet(path)


def artifact_bytes(uri: str, run_id: str, name: str) -> bytes | None:
    """The bytes of the artifact ``name`` (a path under the run's artifacts) of ``run_id``, or None
    when the run holds none."""
    c = client(resolve_uri(uri))
    with tempfile.TemporaryDirectory(prefix="trajrobust-artifact-") as tmp:
        try:
            path = c.download_artifacts(run_id, name, tmp)
        except Exception:
            return None
        return Path(path).read_bytes()


def download_config(uri: str, run_id: str) -> dict[str, Any]:
    """A cell's logged ``config.json`` (empty for a run logged before it existed)."""
    blob = artifact_bytes(uri, run_id, "config.json")
    return json.loads(blob.decode()) if blob is not None else {}


def load_audit_documents(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> list[dict[str, Any]]:
    """The latest FINISHED audit run per (dataset, preset, model, defense, train attack, seed): its params
    and its logged ``audit.json`` (``doc``: summary, flags, checks, curves, settings)."""
    runs = load_audits(uri, datasets, preset)
    out = []
    c = client(resolve_uri(uri))
    for r in runs.to_dict("records"):
        with tempfile.TemporaryDirectory(prefix="trajrobust-audit-") as tmp:
            path = c.download_artifacts(r["run_id"], "audit.json", tmp)
            doc = json.loads(Path(path).read_text())
        out.append({"run_id": r["run_id"], "dataset": r["dataset"], "preset": r["preset"], "seed": int(r["seed"]),
                    "defense": r["defense"], "train_attack": r["train_attack"], "model_key": r.get("model_key"),
                    **({"model": r["model"]} if r.get("model", DEFAULT_PREDICTOR) != DEFAULT_PREDICTOR else {}), "doc": doc})
    return out


def download_export(uri: str, run_id: str, attack: str) -> dict[str, np.ndarray] | None:
    """A cell's logged export arrays for ``attack`` (None when the run has none)."""
    blob = artifact_bytes(uri, run_id, f"exports/{attack}.npz")
    if blob is None:
        return None
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def weights_index(uri: str, run_ids: list[str]) -> dict[str, str]:
    """model key -> the run (of ``run_ids``) whose artifacts hold its trained weights
    (``models/<model key>/model.safetensors``: the run that trained it logged them, once)."""
    c = client(resolve_uri(uri))
    out: dict[str, str] = {}
    for run_id in run_ids:
        try:
            entries = _retry(c.list_artifacts, run_id, "models")
        except Exception:  # a run without artifacts (a store made elsewhere, its files not copied)
            continue
        for e in entries:
            if e.is_dir:
                out.setdefault(Path(e.path).name, run_id)
    return out


def download_weights(uri: str, run_id: str, model_key: str) -> bytes | None:
    """The weights file of ``model_key`` that ``run_id`` logged (None when it holds none)."""
    return artifact_bytes(uri, run_id, f"models/{model_key}/model.safetensors")
