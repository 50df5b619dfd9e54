"""``bench tables``: the paper's Tables 1-5 (docs/METHOD.md §7) from the MLflow store only.

Writes ``DIR/table1..table5`` as ``.md``, ``.tex`` and ``.csv``, ``DIR/meta.json`` (provenance:
commits, preset, seeds, date, wall times, versions), ``DIR/paper_reference.md`` (the paper's own
numbers, labelled, never mixed into ours), ``DIR/fig2.png`` and ``DIR/fig3.png`` with their CSVs
(:mod:`trajrobust.tracking.figures`) and the leaderboard (:mod:`trajrobust.tracking.leaderboard`).

Layouts:
- Table 1: ``original`` per dataset; ADE / Lateral / Longitudinal attack, each "benign / attack"
  (both on the attacked subset).
- Table 2: the eight defense rows (all but Unsup-SSAT) x {ADE attack: ADE, Lateral attack: lateral,
  Longitudinal attack: longitudinal, Benign: ADE} per dataset; for defenses trained under an attack
  a cell is the mean over the three train attacks, and missing when any of them is missing.
- Tables 3, 4, 5 (train attack ade, lateral, longitudinal): Standard AT, SSAT, Unsup-SSAT per
  dataset; cells "without AT -> with AT", without AT = ``original`` for Standard AT and the shared
  benign AAE model ``ssat-benign`` for SSAT and Unsup-SSAT.

With several seeds every cell is computed per seed first, then mean and sample standard deviation
(ddof=1) over the seeds that have it (``n_seeds`` in the CSVs). A missing cell is "—" in Markdown
and TeX and an empty ``mean`` in the CSV; nothing is filled in. The CSVs are tidy (one row per
number), sorted in a fixed order, numbers with six decimals, no provenance, so the same store
contents always give the same bytes.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from trajrobust.io import atomic_write_json, atomic_write_text, staged_output
from trajrobust.tracking import schema as S
from trajrobust.tracking.facts import Facts, facts_from_runs
from trajrobust.tracking import store

ATTACKS3 = ("ade", "lateral", "longitudinal")
TRAIN_ATTACKS3 = ("ade", "lateral", "longitudinal")
AT_TABLES = {"table3": "ade", "table4": "lateral", "table5": "longitudinal"}
ATTACK_HEAD = {"ade": "ADE attack", "lateral": "Lateral attack", "longitudinal": "Longitudinal attack"}
METRIC_HEAD = {"ade": "ADE", "lateral": "Lateral", "longitudinal": "Longitudinal"}
MISSING = "—"
CSV_FIELDS = ("table", "dataset", "method", "defense", "train_attack", "test_attack", "metric", "kind", "n_seeds",
              "mean", "std", "model")
DEFAULT_MODEL = "lanegcn"
MODEL_NAMES = {"lanegcn": "LaneGCN", "trajectron": "Trajectron++"}


# ---------------------------------------------------------------------------------------------
# Statistics

@dataclass(frozen=True)
class Stat:
    """A cell: mean and sample std over seeds (std None for one seed); n = 0 means missing."""

    mean: float | None
    std: float | None
    n: int
    per_seed: tuple[float, ...] = ()

    @staticmethod
    def of(values: Iterable[float | None]) -> "Stat":
        vals = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
        if not vals:
            return Stat(None, None, 0)
        return Stat(float(np.mean(vals)), float(np.std(vals, ddof=1)) if len(vals) > 1 else None, len(vals),
                    tuple(vals))

    @property
    def missing(self) -> bool:
        return self.n == 0

    def text(self, digits: int = 2, pm: str = " ± ") -> str:
        if self.missing:
            return MISSING
        s = f"{self.mean:.{digits}f}"
        return s + (f"{pm}{self.std:.{digits}f}" if self.std is not None else "")


def fmt_csv(x: float | None) -> str:
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.6f}"


# ---------------------------------------------------------------------------------------------
# What the store holds

@dataclass
class ReportData:
    """The FINISHED cells of one preset, one entry per (dataset, defense, train attack, seed)."""

    uri: str
    preset: str
    cells: pd.DataFrame  # the chosen run per cell, metrics merged over runs of the same model
    runs: pd.DataFrame  # every finished cell run of the preset (for records of extra attacks)
    matrix_runs: list[dict[str, Any]] = field(default_factory=list)
    source: Any = None  # a trajrobust.tracking.source.RunSource (default: the store at ``uri``)
    # finished runs of the preset whose defense ran with non-default --option values (sweeps): kept
    # out of the tables, drawn by the figures that sweep an option
    option_runs: pd.DataFrame = field(default_factory=pd.DataFrame)
    # ``bench audit`` runs of the preset (latest per defense, train attack and seed; see
    # trajrobust.tracking.audit_report)
    audits: list[dict[str, Any]] = field(default_factory=list)
    model: str = "lanegcn"  # the predictor whose cells these are
    # Table 1's other predictors: model -> its ReportData (the same preset and source)
    other_models: dict[str, "ReportData"] = field(default_factory=dict)
    # the evaluation setting whose attacked numbers this view reads (trajrobust.settings): the
    # default setting's metrics are v1/<attack>/..., another's v1/<setting>.<attack>/...
    setting: str = "default"
    _records: dict[str, pd.DataFrame] = field(default_factory=dict)
    _facts: Any = None

    @property
    def facts(self) -> Facts:
        """Each defense's label, paper and table rows, as its runs logged them (trajrobust.tracking.facts)."""
        if self._facts is None:
            others = [o.runs for o in self.other_models.values()]
            self._facts = Facts(facts_from_runs(self.runs, self.option_runs, *others))
        return self._facts

    def settings(self) -> list[str]:
        """The evaluation settings the cells hold numbers for (``default`` always)."""
        from trajrobust.settings import EVAL_SETTINGS, split_scoped

        found = {"default"}
        for col in self.cells.columns:
            parts = str(col).split("/")
            # a setting counts where some cell has a number for it (a store's other runs add columns)
            if len(parts) == 3 and parts[0] == S.SCHEMA and self.cells[col].notna().any():
                found.add(split_scoped(parts[1])[0])
        return [s for s in EVAL_SETTINGS if s in found]

    def for_setting(self, setting: str) -> "ReportData":
        """The same cells read under ``setting`` (its attacked metrics and records)."""
        from dataclasses import replace as _replace

        others = {m: d.for_setting(setting) for m, d in self.other_models.items()}
        return _replace(self, setting=setting, other_models=others, _records={}, _facts=None)

    def _scoped(self, metric: str) -> str:
        """``metric`` as this view's setting names it (benign, run and train scopes are shared)."""
        if self.setting == "default":
            return metric
        parts = metric.split("/")
        if len(parts) != 3 or parts[1] in S.RESERVED_SCOPES or parts[1].startswith(("benign.", "train.")):
            return metric
        return f"{parts[0]}/{self.setting}.{parts[1]}/{parts[2]}"

    @property
    def datasets(self) -> list[str]:
        return sorted(self.cells["dataset"].unique()) if len(self.cells) else []

    def seeds(self, dataset: str | None = None) -> list[int]:
        df = self.cells if dataset is None else self.cells[self.cells["dataset"] == dataset]
        return sorted(int(s) for s in df["seed"].unique()) if len(df) else []

    def defenses(self, dataset: str) -> list[str]:
        return sorted(self.cells.loc[self.cells["dataset"] == dataset, "defense"].unique())

    def _row(self, dataset: str, defense: str, train_attack: str, seed: int) -> pd.Series | None:
        key = (dataset, defense, train_attack, int(seed))
        idx = self._index.get(key)
        return None if idx is None else self.cells.iloc[idx]

    def __post_init__(self) -> None:
        if self.source is None:
            from trajrobust.tracking.source import StoreSource

            self.source = StoreSource(self.uri)
        self._index = {(r.dataset, r.defense, r.train_attack, int(r.seed)): i
                       for i, r in enumerate(self.cells[["dataset", "defense", "train_attack", "seed"]].itertuples())}

    def value(self, dataset: str, defense: str, train_attack: str, seed: int, metric: str) -> float | None:
        metric = self._scoped(metric)
        row = self._row(dataset, defense, train_attack, seed)
        if row is None or metric not in row.index:
            return None
        v = row[metric]
        return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)

    def run_for(self, dataset: str, defense: str, train_attack: str, seed: int,
                attack: str | None = None) -> str | None:
        """The run id whose records hold ``attack`` (the latest run of the chosen model that tested it)."""
        row = self._row(dataset, defense, train_attack, seed)
        if row is None:
            return None
        if attack is None:
            return str(row["run_id"])
        same = self.runs[(self.runs["model_key"] == row["model_key"]) & (self.runs["dataset"] == dataset)]
        for r in same.sort_values(["end_time", "run_id"], ascending=False).itertuples():
            if attack in str(r.test_attacks).split(","):
                return str(r.run_id)
        return None

    def records(self, run_id: str) -> pd.DataFrame:
        """The run's records under this view's setting: benign rows and this setting's attack rows,
        the attack named without its setting prefix."""
        if run_id not in self._records:
            rec = self.source.records(run_id)
            if "setting" in rec.columns and len(rec):
                from trajrobust.settings import split_scoped

                parsed = [split_scoped(str(a)) for a in rec["attack"]]
                keep = np.array([a == "none" or s_ == self.setting for (s_, _), a in zip(parsed, rec["attack"])])
                rec = rec[keep].copy()
                rec["attack"] = [a if a == "none" else split_scoped(str(a))[1] for a in rec["attack"]]
                rec = rec.reset_index(drop=True)
            self._records[run_id] = rec
        return self._records[run_id]

    # -- provenance ---------------------------------------------------------------------------
    def provenance(self) -> dict[str, Any]:
        df = self.cells

        def distinct(col: str) -> list[str]:
            return sorted({str(v) for v in df[col].dropna() if str(v)}) if col in df else []

        matrix = [{"dataset": m.get("dataset"), "started": _iso(m.get("start_time")), "status": m.get("status"),
                   "wall_seconds": m.get(S.run_metric("wall_seconds")), "cells": m.get(S.run_metric("cells_total")),
                   "ran": m.get(S.run_metric("cells_ran")), "reused": m.get(S.run_metric("cells_reused")),
                   "failed": m.get(S.run_metric("cells_failed")), "executor": m.get("executor"), "jobs": m.get("jobs"),
                   "torch_threads": m.get("torch_threads"), "run_id": m.get("run_id")} for m in self.matrix_runs]
        # the invocations that did work; a rerun that only reused cells adds nothing
        walls = [m["wall_seconds"] for m in matrix if m["wall_seconds"] is not None and (m["ran"] or 0) > 0]
        cell_wall = df[S.run_metric("wall_seconds")].dropna().sum() if S.run_metric("wall_seconds") in df else 0.0
        return {
            "generated_at": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "preset": self.preset, "datasets": self.datasets, "seeds": {d: self.seeds(d) for d in self.datasets},
            "commits": distinct(S.tag("git_commit")), "git_dirty": "true" in distinct(S.tag("git_dirty")),
            "versions": {k: distinct(S.tag(k)) for k in ("version", "torch_version", "mlflow_version",
                                                         "python_version")},
            "devices": distinct(S.tag("device")), "runs": int(len(df)),
            "first_run": _iso(df["start_time"].min()) if len(df) else None,
            "last_run": _iso(df["end_time"].max()) if len(df) else None,
            "wall_seconds": float(sum(walls)) if walls else None, "matrix_runs": matrix,
            "cells_wall_seconds": float(cell_wall), "metric_schema": S.SCHEMA,
            "tables_code": store.git_info(), "tracking_uri": self.uri, "cells": self.cell_provenance(),
        }

    def cell_provenance(self) -> list[dict[str, Any]]:
        """Per table cell: its run, keys, dataset cache keys, and the resolved preset and budgets it
        ran under (from the run's logged config.json)."""
        out = []
        for r in self.cells.to_dict("records"):
            spec = (self.source.config(str(r["run_id"])) or {}).get("spec") or {}
            out.append({"dataset": r["dataset"], "defense": r["defense"], "train_attack": r["train_attack"],
                        "seed": int(r["seed"]), "run_id": r["run_id"], "result_key": r["result_key"],
                        "model_key": r["model_key"], "git_commit": r.get(S.tag("git_commit")) or None,
                        "dataset_cache_keys": spec.get("dataset_cache_keys"), "preset": spec.get("preset"),
                        "eval_budget": spec.get("eval_budget"), "train_budget": spec.get("train_budget"),
                        "limits": spec.get("limits"), "label_fraction": spec.get("label_fraction"),
                        "success_tau_m": spec.get("success_tau_m"), "defense_config": spec.get("defense_config")})
        return out

    def provenance_line(self, prov: dict[str, Any] | None = None) -> str:
        p = prov or self.provenance()
        commits = ", ".join(c[:10] for c in p["commits"]) or "unknown commit"
        wall = f"{p['wall_seconds']:.0f} s" if p["wall_seconds"] is not None else "unknown"
        seeds = "; ".join(f"{d}: {','.join(map(str, s))}" for d, s in p["seeds"].items()) or "none"
        v = p["versions"]
        dirty = p["git_dirty"] or p.get("tables_code", {}).get("git_dirty") == "true"
        return (f"Provenance: commit {commits}{' (uncommitted changes)' if dirty else ''}, "
                f"preset {p['preset']}, seeds {seeds}, {p['runs']} runs up to {p['last_run']}, "
                f"matrix wall time {wall}, "
                f"trajrobust {'/'.join(v['version']) or '?'}, torch {'/'.join(v['torch_version']) or '?'}, "
                f"mlflow {'/'.join(v['mlflow_version']) or '?'}; generated {p['generated_at']} (meta.json).")


def _iso(ms: Any) -> str | None:
    if ms is None or (isinstance(ms, float) and math.isnan(ms)):
        return None
    return _dt.datetime.fromtimestamp(float(ms) / 1000, _dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


CELL_KEYS = ["dataset", "defense", "train_attack", "seed"]


class MixedConfigurationError(ValueError):
    """Runs of one table cell under different configurations (result keys)."""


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
    """Per (dataset, defense, train attack, seed): its one configuration's latest run, metrics
    completed by older runs of it (e.g. a ``bench run`` that tested one more attack)."""
    if runs.empty:
        return runs
    _check_one_configuration(runs, source)
    keys = CELL_KEYS
    runs = runs.sort_values(["end_time", "run_id"], ascending=False, kind="mergesort")
    chosen = runs.drop_duplicates(keys, keep="first")[keys + ["model_key"]]
    same = runs.merge(chosen, on=keys + ["model_key"], how="inner")
    merged = same.groupby(keys, sort=True, dropna=False).first().reset_index()  # first non-null per column
    return merged.sort_values(keys, kind="mergesort").reset_index(drop=True)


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
    return runs["model"].fillna(DEFAULT_MODEL) if "model" in runs else pd.Series([DEFAULT_MODEL] * len(runs), index=runs.index)


def load_report_data(tracking_uri: str | None, datasets: list[str] | None = None,
                     preset: str | None = None, *, source: Any = None,
                     where: dict[str, str] | None = None, model: str = "lanegcn") -> ReportData:
    """Read the finished cells of ``preset`` (default: the only preset present) and predictor
    ``model`` from the store at ``tracking_uri``, or from ``source`` (a
    :mod:`trajrobust.tracking.source` run source, e.g. a committed export); ``where`` keeps the
    runs with those logged parameters."""
    from trajrobust.tracking.source import StoreSource

    source = StoreSource(tracking_uri) if source is None else source
    where_txt = getattr(source, "folder", None) or source.uri
    runs = source.cells(datasets)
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
    audits = source.audits(datasets, preset) if hasattr(source, "audits") else []
    # an audit counts for an entry only if it audited that entry's model (its model key): never
    # another predictor's audit of the same defense
    keys = set(cells["model_key"].astype(str)) if len(cells) else set()
    audits = [a for a in audits if str(a.get("model_key")) in keys]
    return ReportData(uri=source.uri, preset=preset, cells=cells, runs=runs,
                      matrix_runs=source.matrix_runs(datasets, preset), source=source, option_runs=option_runs,
                      audits=audits, model=model)


# ---------------------------------------------------------------------------------------------
# Cells

def per_seed(data: ReportData, dataset: str, defense: str, metric: str,
             train_attack: str | None = None) -> dict[int, float | None]:
    """Seed -> the value of one table cell: for defenses trained under an attack and
    ``train_attack`` None, the mean over the three train attacks (None when any is missing)."""
    from trajrobust.registry import DEFENSES

    uses = defense in DEFENSES and DEFENSES.get(defense).uses_train_attack
    out: dict[int, float | None] = {}
    for seed in data.seeds(dataset):
        if not uses:
            out[seed] = data.value(dataset, defense, "none", seed, metric)
        elif train_attack is not None:
            out[seed] = data.value(dataset, defense, train_attack, seed, metric)
        else:
            vals = [data.value(dataset, defense, ta, seed, metric) for ta in TRAIN_ATTACKS3]
            out[seed] = None if any(v is None for v in vals) else float(np.mean(vals))
    return out


def cell(data: ReportData, dataset: str, defense: str, metric: str, train_attack: str | None = None) -> Stat:
    return Stat.of(per_seed(data, dataset, defense, metric, train_attack).values())


def table2_metric(column: str) -> str:
    return S.benign_metric("ade") if column == "benign" else S.table_value_metric(column)


# ---------------------------------------------------------------------------------------------
# Rendering helpers

@dataclass
class Table:
    name: str
    title: str
    header: list[str]
    rows: list[list[str]]
    csv_rows: list[dict[str, Any]]
    tex_header: str | None = None  # a multi-column header line for TeX
    note: str = ""
    model: str = DEFAULT_MODEL  # the predictor of rows that do not name one (CSV column ``model``)

    def markdown(self, provenance: str) -> str:
        out = [f"# {self.title}", ""]
        if self.note:
            out += [self.note, ""]
        out.append("| " + " | ".join(self.header) + " |")
        out.append("|" + "|".join("---" for _ in self.header) + "|")
        for r in self.rows:
            out.append("| " + " | ".join(r) + " |")
        out += ["", f"_{provenance}_", ""]
        return "\n".join(out)

    def tex(self, provenance: str) -> str:
        cols = "l" * 2 if self.header[0] == "Dataset" and self.header[1] in ("Method", "Predictor") else "l"
        spec = cols + "c" * (len(self.header) - len(cols))
        lines = [f"% {self.title}", f"% {provenance}", "\\begin{table}[t]", "\\centering",
                 f"\\caption{{{_tex(self.title)}}}", f"\\begin{{tabular}}{{{spec}}}", "\\toprule"]
        if self.tex_header:
            lines.append(self.tex_header)
        lines.append(" & ".join(_tex(h) for h in self.header) + " \\\\")
        lines.append("\\midrule")
        for r in self.rows:
            lines.append(" & ".join(_tex(c) for c in r) + " \\\\")
        lines += ["\\bottomrule", "\\end{tabular}", "\\end{table}", ""]
        return "\n".join(lines)

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(CSV_FIELDS), lineterminator="\n")
        w.writeheader()
        for r in self.csv_rows:
            w.writerow({**{k: r.get(k, "") for k in CSV_FIELDS}, "model": r.get("model", self.model)})
        return buf.getvalue()


def _tex(s: str) -> str:
    s = str(s)
    for a, b in (("\\", "\\textbackslash{}"), ("&", "\\&"), ("%", "\\%"), ("_", "\\_"), ("#", "\\#")):
        s = s.replace(a, b)
    return s.replace("±", "$\\pm$").replace("→", "$\\rightarrow$").replace(MISSING, "--")


def _csv_row(facts: Facts, table: str, dataset: str, defense: str, train_attack: str, test_attack: str, metric: str,
             kind: str, st: Stat) -> dict[str, Any]:
    return {"table": table, "dataset": dataset, "method": facts.label(defense), "defense": defense,
            "train_attack": train_attack, "test_attack": test_attack, "metric": metric, "kind": kind,
            "n_seeds": st.n, "mean": fmt_csv(st.mean), "std": fmt_csv(st.std)}


# ---------------------------------------------------------------------------------------------
# The tables

def table1(data: ReportData) -> Table:
    """The original model of every predictor in the store (rows per predictor and dataset, as the
    paper's LaneGCN and Trajectron++ rows)."""
    header = ["Dataset", "Predictor"] + [f"{METRIC_HEAD[a]} (benign / attack)" for a in ATTACKS3]
    rows, csv_rows = [], []
    per_model = {data.model: data, **data.other_models}
    for model in sorted(per_model, key=lambda m: (m != DEFAULT_MODEL, m)):
        d = per_model[model]
        for ds in d.datasets:
            row = [ds, MODEL_NAMES.get(model, model)]
            for a in ATTACKS3:
                m = S.TABLE_METRIC[a]
                b = cell(d, ds, "original", S.table_benign_metric(a))
                v = cell(d, ds, "original", S.table_value_metric(a))
                row.append(f"{b.text()} / {v.text()}")
                csv_rows.append({**_csv_row(d.facts, "table1", ds, "original", "none", a, m, "benign", b), "model": model})
                csv_rows.append({**_csv_row(d.facts, "table1", ds, "original", "none", a, m, "attack", v), "model": model})
            rows.append(row)
    return Table("table1", "Table 1: the original model of each predictor, benign / under attack (metres)", header,
                 rows, csv_rows,
                 note=f"Each cell: benign / attacked, on the same attacked scenarios, {MISSING} = not in the store.")


def table2(data: ReportData) -> Table:
    """Defenses x attacks; for a dataset the paper reports (its Table 2: ApolloScape, Argoverse 1
    and 2), the paper's own numbers in clearly labelled reference columns beside ours."""
    cols = [("ade", "ADE attack"), ("lateral", "Lat. attack"), ("longitudinal", "Lon. attack"), ("benign", "Benign")]
    paper = load_paper_tables()
    paper_t2 = paper[paper["table"] == "table2"]
    reported = {ds for ds in data.datasets if (paper_t2["dataset"] == ds).any()}
    multi = len(data.datasets) > 1
    header = ["Method"]
    for ds in data.datasets:
        header += [f"{ds}: {h}" if multi else h for _, h in cols]
        header += [f"{ds}: Paper, {h}" if multi else f"Paper, {h}" for _, h in cols] if ds in reported else []
    tex_header = " & " + " & ".join(f"\\multicolumn{{{8 if ds in reported else 4}}}{{c}}{{{_tex(ds)}}}"
                                     for ds in data.datasets) + " \\\\"
    rows, csv_rows = [], []
    facts = data.facts
    for d in table2_rows(data):
        row = [facts.label(d)]
        for ds in data.datasets:
            for c, _ in cols:
                st = cell(data, ds, d, table2_metric(c))
                row.append(st.text())
                metric = "ade" if c == "benign" else S.TABLE_METRIC[c]
                csv_rows.append(_csv_row(facts, "table2", ds, d, "mean" if facts.uses_train_attack(d) else "none",
                                         "none" if c == "benign" else c, metric, "value", st))
            if ds in reported:
                mine = paper_t2[(paper_t2["dataset"] == ds) & (paper_t2["method"] == facts.label(d))]
                for c, _ in cols:
                    v = mine[mine["test_attack"] == ("none" if c == "benign" else c)]["value"]
                    row.append(f"{float(v.iloc[0]):.2f}" if len(v) else "not reported")
        rows.append(row)
    paper_note = (" Paper: the SSAT paper's own Table 2 numbers for the same dataset, as printed (its split, "
                  "model and attack, not a result of this code), for comparison only." if reported else "")
    return Table("table2", "Table 2: defenses under the three attacks and on benign data (metres)", header, rows,
                 csv_rows, tex_header=tex_header,
                 note=("ADE attack: ADE; Lat. attack: lateral deviation to the right; Lon. attack: longitudinal "
                       "deviation forward; Benign: ADE on the test split. Defenses trained under an attack: mean "
                       f"over the three train attacks. {MISSING} = not in the store." + paper_note))


def table_at(data: ReportData, name: str) -> Table:
    ta = AT_TABLES[name]
    header = ["Dataset", "Method"] + [ATTACK_HEAD[a] for a in ATTACKS3]
    rows, csv_rows = [], []
    facts = data.facts
    for ds in data.datasets:
        for d in facts.at_rows(paper_rows(data)):
            row = [ds, facts.label(d)]
            for a in ATTACKS3:
                metric = S.table_value_metric(a)
                before = cell(data, ds, facts.without_at(d), metric)
                after = cell(data, ds, d, metric, train_attack=ta)
                row.append(f"{before.text()} → {after.text()}")
                csv_rows.append(_csv_row(facts, name, ds, d, ta, a, S.TABLE_METRIC[a], "without_at", before))
                csv_rows.append(_csv_row(facts, name, ds, d, ta, a, S.TABLE_METRIC[a], "with_at", after))
            rows.append(row)
    n = int(name[-1])
    return Table(name, f"Table {n}: adversarial training under the {ta} attack, without AT → with AT (metres)",
                 header, rows, csv_rows,
                 note=("Without AT: the defense's own benign model (`original` for Standard AT, the shared benign "
                       f"AAE model `ssat-benign` for SSAT and Unsup-SSAT). {MISSING} = not in the store."))


def paper_rows(data: ReportData) -> list[str]:
    """The defenses a table has rows for: the paper's (shown even when not in the store, as —) and
    every other defense in the store, in :meth:`Facts.order`."""
    from trajrobust.registry import DEFENSES

    builtin = [n for n in DEFENSES.names() if DEFENSES.get(n).paper_order is not None]
    present = [d for ds in data.datasets for d in data.defenses(ds)]
    return data.facts.order(builtin + present)


def table2_rows(data: ReportData) -> list[str]:
    return [d for d in paper_rows(data) if data.facts.of(d)["in_table2"]]


def _span(values: list[float]) -> str:
    vals = sorted({int(v) for v in values if v is not None and v == v})
    if not vals:
        return "?"
    return str(vals[0]) if vals[0] == vals[-1] else f"{vals[0]}-{vals[-1]}"


def threat_model_note(data: ReportData) -> str:
    """What every table states about its numbers: the evaluation setting, where the limits come
    from, and per attack how many scenarios were attacked and how many left out because their benign
    trace already breaks the limits. Empty for runs made before these were logged (their tables
    rebuild byte for byte)."""
    from trajrobust.settings import SETTING_TITLES

    cols = data.cells.columns
    if not any(str(c).endswith("/scenarios_unattacked") for c in cols):
        return ""
    parts = []
    for a in ATTACKS3:
        n = data._scoped(S.attack_metric(a, "scenarios"))
        left = data._scoped(S.attack_metric(a, "scenarios_unattacked"))
        over = data._scoped(S.attack_metric(a, "scenarios_over_limits"))
        if n in cols:
            parts.append(f"{a} {_span(list(data.cells[n]))} attacked ({_span(list(data.cells.get(over, [])))} of the "
                         f"test split over the limits, {_span(list(data.cells.get(left, [])))} of them left out)")
    sources = sorted({str(v) for v in data.cells.get("limits_source", pd.Series(dtype=str)).dropna()})
    rules = sorted({str(v) for v in data.cells.get("over_limits", pd.Series(dtype=str)).dropna()})
    rule = "strict" if data.setting == "paper" else "/".join(rules) or "?"
    return (f"Setting: {SETTING_TITLES.get(data.setting, data.setting)}; benign traces over the limits: "
            f"{rule}. Limits: {'; '.join(sources) or 'not logged'}. Scenarios per cell: {'; '.join(parts)}.")


def all_tables(data: ReportData) -> list[Table]:
    from trajrobust.tracking.planning_table import table_planning

    tables = [table1(data), table2(data)] + [table_at(data, n) for n in AT_TABLES] + [table_planning(data)]
    note = threat_model_note(data)
    for t in tables:
        t.model = data.model
        if note:
            t.note = f"{t.note} {note}".strip()
    return tables


# ---------------------------------------------------------------------------------------------
# The paper's numbers (reference only)

def paper_tables_path() -> Path:
    return Path(__file__).with_name("paper_tables.csv")


def load_paper_tables() -> pd.DataFrame:
    """The paper's numbers as transcribed in ``paper_tables.csv`` (package copy of the spec's)."""
    return pd.read_csv(paper_tables_path(), dtype={"train_attack": str}, keep_default_na=False)


def _num(x: Any) -> str:
    return MISSING if x in ("", None) else f"{float(x):g}"


def paper_reference_markdown() -> str:
    p = load_paper_tables()
    out = ["# Published numbers of the SSAT paper (reference only)", "",
           "These are the paper's own numbers as printed (transcribed in `paper_tables.csv`), **not results of "
           "this benchmark**; our tables are `table1.md` ... `table5.md`. The paper's tables disagree with each "
           "other in places (docs/METHOD.md §7): they are shown as printed, never reconciled.", ""]
    t1 = p[p["table"] == "table1"]
    out += ["## Table 1 (paper): benign / attack, dataset not named in the paper", "",
            "| Method | ADE | Lateral | Longitudinal |", "|---|---|---|---|"]
    for method in dict.fromkeys(t1["method"]):
        r = t1[t1["method"] == method].set_index("test_attack")
        out.append(f"| {method} | " + " | ".join(f"{_num(r.loc[a, 'value_before'])} / {_num(r.loc[a, 'value'])}"
                                                  if a in r.index else MISSING for a in ATTACKS3) + " |")
    t2 = p[p["table"] == "table2"]
    datasets = list(dict.fromkeys(t2["dataset"]))
    cols = [("ade", "ADE atk"), ("lateral", "Lat atk"), ("longitudinal", "Lon atk"), ("none", "Benign")]
    out += ["", "## Table 2 (paper)", "",
            "| Method | " + " | ".join(f"{ds}: {h}" for ds in datasets for _, h in cols) + " |",
            "|" + "---|" * (1 + len(datasets) * len(cols))]
    for method in dict.fromkeys(t2["method"]):
        r = t2[t2["method"] == method]
        vals = []
        for ds in datasets:
            for c, _ in cols:
                v = r[(r["dataset"] == ds) & (r["test_attack"] == c)]["value"]
                vals.append(_num(v.iloc[0]) if len(v) else MISSING)
        out.append(f"| {method} | " + " | ".join(vals) + " |")
    for name, ta in AT_TABLES.items():
        t = p[p["table"] == name]
        out += ["", f"## Table {name[-1]} (paper): train attack {ta}, without AT → with AT", "",
                "| Dataset | Method | ADE attack | Lateral attack | Longitudinal attack |", "|---|---|---|---|---|"]
        for (ds, method), r in t.groupby(["dataset", "method"], sort=False):
            r = r.set_index("test_attack")
            out.append(f"| {ds} | {method} | " + " | ".join(
                f"{_num(r.loc[a, 'value_before'])} → {_num(r.loc[a, 'value'])}" if a in r.index else MISSING
                for a in ATTACKS3) + " |")
    out.append("")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# Everything

class ProvenanceError(ValueError):
    """Tables that would not say truthfully which code made them."""


def check_provenance(prov: dict[str, Any], *, allow_dirty: bool, allow_mixed: bool) -> None:
    """Refuse cells or tables code with uncommitted changes, and cells from several commits,
    unless allowed (then every provenance line says so)."""
    tables_dirty = prov.get("tables_code", {}).get("git_dirty") == "true"
    if (prov["git_dirty"] or tables_dirty) and not allow_dirty:
        what = " and ".join(w for w, d in (("cells in the store", prov["git_dirty"]), ("the tables code (this checkout)", tables_dirty)) if d)
        raise ProvenanceError(f"{what}: made by uncommitted code; commit first, or pass --allow-dirty "
                              "(the tables then say 'uncommitted changes')")
    if len(prov["commits"]) > 1 and not allow_mixed:
        raise ProvenanceError(f"the cells come from {len(prov['commits'])} commits ({', '.join(c[:10] for c in prov['commits'])}): "
                              "rerun them at one commit, or pass --allow-mixed (the tables then list every commit)")


def write_setting(data: ReportData, out: Path, line: str, bootstrap: int) -> list[Path]:
    """Tables 1-5, the planning table and the claims of one evaluation setting into ``out``."""
    from trajrobust.tracking import claims

    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for t in all_tables(data):
        for ext, text in (("md", t.markdown(line)), ("tex", t.tex(line)), ("csv", t.csv())):
            atomic_write_text(out / f"{t.name}.{ext}", text)
            written.append(out / f"{t.name}.{ext}")
    rows = claims.build_claims(data, resamples=max(bootstrap, 1))
    for name, text in (("claims.md", claims.render_markdown(rows, line)), ("claims.csv", claims.render_csv(rows))):
        atomic_write_text(out / name, text)
        written.append(out / name)
    return written


def write_all(out_dir: str | Path, *, tracking_uri: str | None = None, datasets: list[str] | None = None,
              preset: str | None = None, bootstrap: int = 1000, source: Any = None,
              where: dict[str, str] | None = None, allow_dirty: bool = False, allow_mixed: bool = False,
              export_runs: bool = False, force: bool = False, model: str = DEFAULT_MODEL) -> list[Path]:
    """Write the tables, figures, leaderboard, claims, reference tables and meta.json; returns the
    paths. ``source`` (default: the store at ``tracking_uri``) may be a committed run export;
    ``export_runs`` also writes ``out_dir/runs/`` (:mod:`trajrobust.tracking.source`). The folder
    is replaced whole, in one step, when every file is written."""
    from trajrobust.tracking import leaderboard

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "meta.json").exists() and not force:
        raise ValueError(f"--out {out}: not empty and not an earlier bench tables output (no meta.json); "
                         f"its files could be replaced: choose another folder or pass --force")
    data = load_report_data(tracking_uri, datasets, preset, source=source, where=where, model=model)
    # Table 1 has a row per predictor: the other predictors' original cells of the same preset
    for other in models_in(data.source.cells(datasets)):
        if other != model:
            try:
                data.other_models[other] = load_report_data(tracking_uri, datasets, data.preset, source=data.source,
                                                            where=where, model=other)
            except ValueError:  # no finished cell of that predictor under this preset
                continue
    prov = data.provenance()
    prov["model"] = model
    check_provenance(prov, allow_dirty=allow_dirty, allow_mixed=allow_mixed)
    prov["bootstrap"] = {"resamples": int(bootstrap), "levels": "seeds, then scenarios within each seed",
                         "seed": leaderboard.BOOTSTRAP_SEED, "interval": "95 % percentile"}
    prov["where"] = dict(where or {})
    line = data.provenance_line(prov)
    # everything goes to a staging folder that replaces ``out`` whole at the end: a kill leaves the
    # previous output complete, and the earlier run's files this one no longer writes are gone
    with staged_output(out, keep=_not_ours(out, export_runs)) as stage:
        written = _write_outputs(data, stage, prov, line, bootstrap, export_runs)
    return [out / p.relative_to(stage) for p in written]


def _not_ours(out: Path, export_runs: bool) -> Any:
    """Which of ``out``'s files a rewrite keeps: those an earlier ``bench tables`` did not write (its
    meta.json lists them; a README or a script's table beside them stays), and ``runs/`` unless
    this run writes a new export."""
    meta = out / "meta.json"
    ours: set[str] = set()
    if meta.is_file():
        try:
            files = json.loads(meta.read_text()).get("files", [])
        except (json.JSONDecodeError, AttributeError) as exc:
            raise ValueError(f"{meta}: not the meta.json of a bench tables output ({exc}); "
                             "move it away or choose another --out") from None
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise ValueError(f"{meta}: 'files' is not a list of paths; move it away or choose another --out")
        ours = set(files)
    return lambda rel: rel not in ours and not (export_runs and rel.split("/", 1)[0] == "runs")


def _write_outputs(data: ReportData, out: Path, prov: dict[str, Any], line: str, bootstrap: int,
                   export_runs: bool) -> list[Path]:
    from trajrobust.tracking import audit_report, claims, figures, leaderboard, worst_scenario
    from trajrobust.tracking.source import write_export

    written: list[Path] = []
    for t in all_tables(data):
        for ext, text in (("md", t.markdown(line)), ("tex", t.tex(line)), ("csv", t.csv())):
            path = out / f"{t.name}.{ext}"
            atomic_write_text(path, text)
            written.append(path)
    path = out / "paper_reference.md"
    atomic_write_text(path, paper_reference_markdown())
    written.append(path)
    written += figures.write_figures(data, out)
    entries = leaderboard.build_entries(data, bootstrap=bootstrap)
    written += leaderboard.write_leaderboard(entries, out, line)
    written += worst_scenario.write_worst_figures(data, entries, out)
    written += audit_report.write_audit_report(data, entries, out, line)
    rows = claims.build_claims(data, resamples=max(bootstrap, 1))
    for name, text in (("claims.md", claims.render_markdown(rows, line)), ("claims.csv", claims.render_csv(rows))):
        atomic_write_text(out / name, text)
        written.append(out / name)
    for setting in data.settings()[1:]:  # the other evaluation settings: their tables and claims
        written += write_setting(data.for_setting(setting), out / setting, line, bootstrap)
    if export_runs:
        shown = {ds: data.facts.order(data.defenses(ds)) for ds in data.datasets}
        pairs = figures.fig2_runs(data) + worst_scenario.worst_runs(data, shown)
        # the other settings' arrays of the same runs and attacks, so an export shows both settings
        from trajrobust.settings import scoped

        pairs += [(run, scoped(a, s)) for s in data.settings()[1:] for run, a in pairs]
        written += write_export(data, out / "runs", pairs)
    prov["files"] = sorted(str(p.relative_to(out)) for p in written if p.parent.name != "runs") + ["meta.json"]
    atomic_write_json(out / "meta.json", prov)
    written.append(out / "meta.json")
    return written
