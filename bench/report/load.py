"""Loading a report from the store or an export: one configuration per table cell, filters, predictors."""

from __future__ import annotations

import json
from typing import Any

import pandas as pd

from trajrobust.report.certified import settings_key
from trajrobust.report.data import DEFAULT_PREDICTOR, ReportData
from trajrobust.store.source import StoreSource

CELL_KEYS = ["dataset", "defense", "train_attack", "seed"]


class MixedConfigurationError(ValueError):
    """Runs of one table cell under different configurations (result keys)."""


class DuplicateCellError(ValueError):
    """Two runs of one table cell: a report holds one run per cell, never "the latest"."""


def check_one_run_per_cell(runs: pd.DataFrame, where: str, keys: list[str] = CELL_KEYS) -> None:
    """Each (dataset, defense, train attack, seed) once in ``runs`` (one predictor, one option set),
    else :class:`DuplicateCellError` naming every run of the first such cell: which of two runs is
    the cell is the user's choice, made explicit, never the newer one by default."""
    if runs.empty:
        return
    counts = runs.groupby(keys, sort=True, dropna=False)["run_id"].agg(list)
    twice = counts[counts.map(len) > 1]
    if len(twice):
        key, ids = twice.index[0], sorted(map(str, twice.iloc[0]))
        raise DuplicateCellError(
            f"{where}: cell {'/'.join(map(str, key))} has {len(ids)} runs ({', '.join(ids)}); a report holds one "
            f"run per cell and never picks the latest (and {len(twice) - 1} more such cell(s)). Leave the others out "
            f"with --exclude-run RUN_ID, or delete them from the store (mlflow runs delete --run-id RUN_ID)")


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def differing_fields(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Dotted names of the fields in which two logged run specs differ."""
    fa, fb = _flat(a), _flat(b)
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


def _check_one_configuration(runs: pd.DataFrame, source: Any) -> None:
    """Every (dataset, defense, train attack, seed) must come from one configuration (one logged
    spec: model, evaluation budget, threshold; the attacks tested may differ); otherwise name the
    fields that differ and how to pick one."""
    problems = []
    for key, grp in runs.groupby(CELL_KEYS, sort=True, dropna=False):
        if len(grp) < 2:
            continue
        specs: dict[str, tuple[str, dict[str, Any]]] = {}  # canonical spec -> (first run id, spec)
        for r in grp.sort_values("run_id").itertuples():
            spec = (source.config(str(r.run_id)) if source is not None else {}).get("spec") or {"model_key": r.model_key}
            specs.setdefault(json.dumps(spec, sort_keys=True, default=str), (str(r.run_id), spec))
        if len(specs) < 2:
            continue
        (first_id, first), *others = specs.values()
        fields = sorted({f for _, spec in others for f in differing_fields(first, spec)})
        ids = ", ".join([first_id, *(rid for rid, _ in others)])
        problems.append(f"{'/'.join(str(v) for v in key)}: {len(specs)} configurations (runs {ids}); "
                        f"they differ in {', '.join(fields)}")
    if problems:
        raise MixedConfigurationError(
            "the store holds several configurations of the same table cell (tables would mix them):\n  "
            + "\n  ".join(problems) + "\npick one with --where PARAM=VALUE (a logged parameter, e.g. "
            "--where model_key=KEY or --where label_fraction=0.5), or report each from its own store")


def _select(runs: pd.DataFrame, source: Any = None) -> pd.DataFrame:
    """Per (dataset, defense, train attack, seed): its one run (of one configuration)."""
    if runs.empty:
        return runs
    _check_one_configuration(runs, source)
    check_one_run_per_cell(runs, getattr(source, "folder", None) or getattr(source, "uri", "the store"))
    return runs.sort_values(CELL_KEYS, kind="mergesort").reset_index(drop=True)


def apply_filters(runs: pd.DataFrame, where: dict[str, str] | None) -> pd.DataFrame:
    """Keep the runs whose logged parameter (or column) ``name`` equals ``value`` for every pair."""
    for name, value in (where or {}).items():
        if name not in runs.columns:
            raise ValueError(f"--where {name}=...: no such logged parameter (have: {', '.join(sorted(map(str, runs.columns))[:40])})")
        runs = runs[runs[name].astype(str) == str(value)]
    return runs.reset_index(drop=True)


def models_in(runs: pd.DataFrame) -> list[str]:
    """The predictors of a cells frame (runs from before predictors were plugins are LaneGCN's)."""
    return sorted(_model_column(runs).unique()) if len(runs) else []


def _model_column(runs: pd.DataFrame) -> pd.Series:
    return runs["model"].fillna(DEFAULT_PREDICTOR) if "model" in runs else pd.Series([DEFAULT_PREDICTOR] * len(runs), index=runs.index)


def load_report_data(tracking_uri: str | None, datasets: list[str] | None = None,
                     preset: str | None = None, *, source: Any = None,
                     where: dict[str, str] | None = None, model: str = DEFAULT_PREDICTOR,
                     exclude_runs: list[str] | None = None) -> ReportData:
    """Read the finished cells of ``preset`` (default: the only preset present) and predictor
    ``model`` from the store at ``tracking_uri``, or from ``source`` (a
    :mod:`trajrobust.store.source` run source, e.g. a committed export); ``where`` keeps the
    runs with those logged parameters."""

    source = StoreSource(tracking_uri) if source is None else source
    where_txt = getattr(source, "folder", None) or source.uri
    runs = source.cells(datasets)
    # an excluded run that is no cell may be a certify run (two of one model: one left out), checked below
    not_cells = sorted(set(exclude_runs or []) - set(map(str, runs["run_id"])))
    runs = runs[~runs["run_id"].astype(str).isin(exclude_runs or [])].reset_index(drop=True)
    if len(runs):
        have = models_in(runs)
        if model not in have:
            raise ValueError(f"{where_txt} has no finished runs of model {model!r} (it has: {', '.join(have)})")
        runs = runs.assign(model=_model_column(runs))
        runs = runs[runs["model"] == model].reset_index(drop=True)
    if datasets:
        unknown = sorted(set(datasets) - set(runs["dataset"].unique() if len(runs) else []))
        if unknown:
            raise ValueError(f"{where_txt} has no finished runs of dataset(s) {', '.join(unknown)}")
    presets = sorted(runs["preset"].dropna().unique()) if len(runs) else []
    if preset is None:
        if len(presets) > 1:
            raise ValueError(f"{where_txt} holds several presets ({', '.join(presets)}); choose one with --preset")
        if not presets:
            raise ValueError(f"{where_txt} holds no finished runs")
        preset = presets[0]
    elif preset not in presets:
        raise ValueError(f"{where_txt} has no finished runs of preset {preset!r} "
                         f"(it has: {', '.join(presets) or 'none'})")
    runs = apply_filters(runs[runs["preset"] == preset].reset_index(drop=True), where)
    option_runs = runs.iloc[0:0]
    if "defense_options" in runs.columns and "defense_options" not in (where or {}):
        default = runs["defense_options"].fillna("{}").isin(["{}", ""])
        runs, option_runs = runs[default].reset_index(drop=True), runs[~default].reset_index(drop=True)
    cells = _select(runs, source)
    if len(option_runs):  # a defense run with options is its own cell, once too
        check_one_run_per_cell(option_runs, where_txt, CELL_KEYS + ["defense_options"])
    audits = source.audits(datasets, preset) if hasattr(source, "audits") else []
    # an audit counts for an entry only if it audited that entry's model (its model key): never
    # another predictor's audit of the same defense
    keys = set(cells["model_key"].astype(str)) if len(cells) else set()
    audits = [a for a in audits if str(a.get("model_key")) in keys]
    certified = _certified(source, datasets, preset, keys, set(exclude_runs or []), where_txt)
    unknown_ids = sorted(set(not_cells) - {str(d["run_id"]) for d in source_certified(source, datasets, preset)}
                         ) if not_cells else []
    if unknown_ids:
        raise ValueError(f"--exclude-run {unknown_ids[0]}: no such finished run in {where_txt}")
    return ReportData(uri=source.uri, preset=preset, cells=cells, runs=runs,
                      matrix_runs=source.matrix_runs(datasets, preset), source=source, option_runs=option_runs,
                      audits=audits, certified=certified, model=model,
                      transfers=source.transfers(datasets, preset) if hasattr(source, "transfers") else [])


def source_certified(source: Any, datasets: list[str] | None, preset: str) -> list[dict[str, Any]]:
    """Every certify run of ``preset`` the source holds (a source from before they existed: none)."""
    return source.certified(datasets, preset) if hasattr(source, "certified") else []


def _certified(source: Any, datasets: list[str] | None, preset: str, model_keys: set[str], exclude: set[str],
               where: str) -> list[dict[str, Any]]:
    """The certify runs of the report's models (their model keys), one per model and seed (two: an
    error naming both, as for cells), all of one dataset under the same settings (the certified
    table's columns are one radius grid, one sigma, one N)."""
    docs = [d for d in source_certified(source, datasets, preset)
            if str(d.get("model_key")) in model_keys and str(d["run_id"]) not in exclude]
    if not docs:
        return []
    frame = pd.DataFrame([{k: d[k] for k in ("run_id", *CELL_KEYS, "model_key")} for d in docs])
    check_one_run_per_cell(frame, f"{where} (certify runs)", [*CELL_KEYS, "model_key"])
    first: dict[str, tuple[str, dict[str, Any]]] = {}
    for d in docs:
        run_id, mine = first.setdefault(d["dataset"], (str(d["run_id"]), settings_key(d)))
        fields = differing_fields(mine, settings_key(d))
        if fields:
            raise MixedConfigurationError(
                f"{where}: certify runs {run_id} and {d['run_id']} of {d['dataset']} differ in {', '.join(fields)}; "
                "a report's certified bounds are of one setting: leave one out with --exclude-run RUN_ID")
    return sorted(docs, key=lambda d: (d["dataset"], d["defense"], d["train_attack"], int(d["seed"]), str(d["run_id"])))
